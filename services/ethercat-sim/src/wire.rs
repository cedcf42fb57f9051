//! The emulator on a real network path: an `AF_PACKET` raw socket bound to one interface and
//! EtherType 0x88A4 ([`RawSocket`]), and the walk over a frame's datagrams that tells a cyclic
//! (logical) frame from a start-up one ([`is_cyclic`]).
//!
//! Everything here is allocation-free after [`RawSocket::open`]: the caller owns fixed-size
//! buffers ([`crate::MAX_FRAME`]) and every wait has a deadline (`poll` with a timeout).

use crate::{esc::cmd, ETHERTYPE};
use std::io;

/// Why the raw socket could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("interface name `{0}` is empty or longer than 15 bytes")]
    BadName(String),
    #[error("no interface `{name}`: {source}")]
    NoInterface { name: String, source: io::Error },
    #[error("AF_PACKET raw socket: {0} (root or CAP_NET_RAW is needed)")]
    Socket(io::Error),
    #[error("binding the raw socket to `{name}`: {source}")]
    Bind { name: String, source: io::Error },
}

/// An `AF_PACKET`/`SOCK_RAW` socket receiving and sending EtherCAT frames (EtherType 0x88A4)
/// on one interface. Closed on drop.
pub struct RawSocket {
    fd: libc::c_int,
}

impl RawSocket {
    /// Opens the socket on `interface` (needs root or CAP_NET_RAW).
    pub fn open(interface: &str) -> Result<Self, WireError> {
        if interface.is_empty() || interface.len() > 15 || interface.contains('\0') {
            return Err(WireError::BadName(interface.to_string()));
        }
        let cname = std::ffi::CString::new(interface).map_err(|_| WireError::BadName(interface.to_string()))?;
        // SAFETY: a NUL-terminated name.
        let ifindex = unsafe { libc::if_nametoindex(cname.as_ptr()) };
        if ifindex == 0 {
            return Err(WireError::NoInterface { name: interface.to_string(), source: io::Error::last_os_error() });
        }
        let proto = (ETHERTYPE).to_be() as libc::c_int;
        // SAFETY: plain socket(2).
        let fd = unsafe { libc::socket(libc::AF_PACKET, libc::SOCK_RAW | libc::SOCK_CLOEXEC, proto) };
        if fd < 0 {
            return Err(WireError::Socket(io::Error::last_os_error()));
        }
        let sock = RawSocket { fd };
        // SAFETY: a zeroed sockaddr_ll filled in; its size passed.
        let rc = unsafe {
            let mut sa: libc::sockaddr_ll = std::mem::zeroed();
            sa.sll_family = libc::AF_PACKET as u16;
            sa.sll_protocol = ETHERTYPE.to_be();
            sa.sll_ifindex = ifindex as i32;
            libc::bind(
                fd,
                &sa as *const libc::sockaddr_ll as *const libc::sockaddr,
                std::mem::size_of::<libc::sockaddr_ll>() as libc::socklen_t,
            )
        };
        if rc != 0 {
            return Err(WireError::Bind { name: interface.to_string(), source: io::Error::last_os_error() });
        }
        Ok(sock)
    }

    /// Waits at most `timeout_ms` for a frame and reads it into `buf`: `Ok(Some(len))`, or
    /// `Ok(None)` on the timeout or a signal (EINTR: the caller checks its stop flag), and for a
    /// frame this host sent out of the interface (`PACKET_OUTGOING`: another socket's, e.g. a
    /// second emulator's reply): only frames that came in from the wire are returned, whatever
    /// their source MAC.
    pub fn recv(&self, buf: &mut [u8], timeout_ms: i32) -> io::Result<Option<usize>> {
        let mut p = libc::pollfd { fd: self.fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd.
        let rc = unsafe { libc::poll(&mut p, 1, timeout_ms) };
        if rc < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::Interrupted { Ok(None) } else { Err(e) };
        }
        if rc == 0 {
            return Ok(None);
        }
        // SAFETY: `buf` is valid for `buf.len()` bytes; `from` is a zeroed sockaddr_ll of the
        // size passed.
        let mut from: libc::sockaddr_ll = unsafe { std::mem::zeroed() };
        let mut from_len = std::mem::size_of::<libc::sockaddr_ll>() as libc::socklen_t;
        let n = unsafe {
            libc::recvfrom(
                self.fd,
                buf.as_mut_ptr().cast(),
                buf.len(),
                libc::MSG_DONTWAIT,
                &mut from as *mut libc::sockaddr_ll as *mut libc::sockaddr,
                &mut from_len,
            )
        };
        if n < 0 {
            let e = io::Error::last_os_error();
            return match e.kind() {
                io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock => Ok(None),
                _ => Err(e),
            };
        }
        if from.sll_pkttype == libc::PACKET_OUTGOING as u8 {
            return Ok(None);
        }
        Ok(Some(n as usize))
    }

    /// Sends one whole Ethernet frame.
    pub fn send(&self, frame: &[u8]) -> io::Result<()> {
        // SAFETY: `frame` is valid for its length.
        let n = unsafe { libc::send(self.fd, frame.as_ptr().cast(), frame.len(), 0) };
        if n < 0 {
            return Err(io::Error::last_os_error());
        }
        if n as usize != frame.len() {
            return Err(io::Error::other(format!("short send: {n} of {} bytes", frame.len())));
        }
        Ok(())
    }
}

impl Drop for RawSocket {
    fn drop(&mut self) {
        // SAFETY: our own descriptor, closed once.
        unsafe { libc::close(self.fd) };
    }
}

/// Whether an EtherCAT frame carries a logical datagram (LRD/LWR/LRW): the cyclic
/// process-data exchange, as opposed to the register and mailbox traffic of start-up.
pub fn is_cyclic(frame: &[u8]) -> bool {
    if frame.len() < 16 || u16::from_be_bytes([frame[12], frame[13]]) != ETHERTYPE {
        return false;
    }
    let ecat_len = (u16::from_le_bytes([frame[14], frame[15]]) & 0x07FF) as usize;
    let end = (16 + ecat_len).min(frame.len());
    let mut off = 16;
    while off + 12 <= end {
        if matches!(frame[off], cmd::LRD | cmd::LWR | cmd::LRW) {
            return true;
        }
        let lenf = u16::from_le_bytes([frame[off + 6], frame[off + 7]]);
        off += 10 + (lenf & 0x07FF) as usize + 2;
        if lenf & 0x8000 == 0 {
            break;
        }
    }
    false
}
