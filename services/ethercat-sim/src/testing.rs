//! Building frames and bringing the emulator to OP through them, for tests, the fuzz test and
//! the allocation proof (set-up code: it allocates).

use crate::{esc, sii, DrivePhysics, Emulator, ETHERTYPE};

/// The master's MAC in test frames.
pub const MASTER_MAC: [u8; 6] = [0x10, 0x10, 0x10, 0x10, 0x10, 0x10];

/// An Ethernet frame with one datagram.
pub fn frame(command: u8, adp: u16, ado: u16, data: &[u8]) -> Vec<u8> {
    let mut f = vec![0xFFu8; 6];
    f.extend_from_slice(&MASTER_MAC);
    f.extend_from_slice(&ETHERTYPE.to_be_bytes());
    f.extend_from_slice(&(((12 + data.len()) as u16) | 0x1000).to_le_bytes());
    f.extend_from_slice(&[command, 0x42]);
    f.extend_from_slice(&adp.to_le_bytes());
    f.extend_from_slice(&ado.to_le_bytes());
    f.extend_from_slice(&(data.len() as u16).to_le_bytes());
    f.extend_from_slice(&[0, 0]);
    f.extend_from_slice(data);
    f.extend_from_slice(&[0, 0]);
    f.resize(f.len().max(60), 0);
    f
}

/// The 8 bytes of a SyncManager's registers (enabled).
pub fn sm_bytes(start: u16, len: u16, control: u8) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&start.to_le_bytes());
    b[2..4].copy_from_slice(&len.to_le_bytes());
    b[4] = control;
    b[6] = 1;
    b
}

/// A CoE SDO request of 8 bytes (`body`) in a mailbox buffer of `size` bytes.
pub fn sdo_mailbox(body: [u8; 8], size: usize) -> Vec<u8> {
    let mut m = vec![0u8; size];
    m[0..2].copy_from_slice(&10u16.to_le_bytes());
    m[5] = crate::coe::mbx::TYPE_COE | 0x10;
    m[6..8].copy_from_slice(&(2u16 << 12).to_le_bytes());
    m[8..16].copy_from_slice(&body);
    m
}

/// The frames of a master's start-up to OP: station 0x1000, mailboxes, CST through SDO, SM2/SM3
/// and FMMUs (outputs at logical 0, 5 B; inputs at 5, 13 B), then SAFE-OP and OP.
pub fn startup_frames() -> Vec<Vec<u8>> {
    use esc::{cmd, reg};
    let mut v = vec![frame(cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes())];
    let sm = |n: u16, start: u16, len: u16, control: u8| {
        frame(cmd::FPWR, 0x1000, reg::SM0 + 8 * n, &sm_bytes(start, len, control))
    };
    v.push(sm(0, sii::MBX_OUT_START, sii::MBX_SIZE, 0x26));
    v.push(sm(1, sii::MBX_IN_START, sii::MBX_SIZE, 0x22));
    v.push(frame(cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::PREOP, 0]));
    let m = sdo_mailbox([0x2F, 0x60, 0x60, 0, 10, 0, 0, 0], sii::MBX_SIZE as usize);
    v.push(frame(cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m));
    v.push(frame(cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; sii::MBX_SIZE as usize]));
    v.push(sm(2, sii::OUTPUTS_START, 5, 0x64));
    v.push(sm(3, sii::INPUTS_START, 13, 0x20));
    for (n, logical, len, phys, kind) in [(0u16, 0u32, 5u16, sii::OUTPUTS_START, 2u8), (1, 5, 13, sii::INPUTS_START, 1)]
    {
        let mut b = [0u8; 16];
        b[0..4].copy_from_slice(&logical.to_le_bytes());
        b[4..6].copy_from_slice(&len.to_le_bytes());
        b[7] = 7;
        b[8..10].copy_from_slice(&phys.to_le_bytes());
        b[11] = kind;
        b[12] = 1;
        v.push(frame(cmd::FPWR, 0x1000, reg::FMMU0 + 16 * n, &b));
    }
    v.push(frame(cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::SAFEOP, 0]));
    v.push(frame(cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::OP, 0]));
    v
}

/// Brings the emulator to OP through [`startup_frames`].
pub fn to_op<P: DrivePhysics>(e: &mut Emulator<P>) {
    for f in startup_frames() {
        let mut r = vec![0u8; f.len()];
        e.process(&f, &mut r);
    }
    assert_eq!(e.esc.al_state(), esc::al::OP, "AL status code {:#06x}", e.esc.al_code());
}

/// The cyclic LRW frame of [`to_op`]'s layout (18 bytes of process data).
pub fn lrw_frame() -> Vec<u8> {
    frame(esc::cmd::LRW, 0, 0, &[0u8; 18])
}

/// Offset of the process data in [`lrw_frame`].
pub const LRW_DATA: usize = 26;

/// Why a capture is not one [`pcapng_frames`] reads.
#[derive(Debug, thiserror::Error)]
pub enum PcapngError {
    #[error("no pcapng section header")]
    NoSectionHeader,
    #[error("not a little-endian pcapng")]
    NotLittleEndian,
    #[error("block at {at}: length {len}")]
    BlockLength { at: usize, len: usize },
    #[error("block at {at}: captured length {caplen}")]
    CapturedLength { at: usize, caplen: usize },
}

/// The Enhanced Packet Blocks' frames of a little-endian pcapng file (ethercrab's captures).
pub fn pcapng_frames(bytes: &[u8]) -> Result<Vec<Vec<u8>>, PcapngError> {
    let u32at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    if bytes.len() < 12 || u32at(0) != 0x0A0D_0D0A {
        return Err(PcapngError::NoSectionHeader);
    }
    if u32at(8) != 0x1A2B_3C4D {
        return Err(PcapngError::NotLittleEndian);
    }
    let (mut o, mut out) = (0, Vec::new());
    while o + 12 <= bytes.len() {
        let (kind, len) = (u32at(o), u32at(o + 4) as usize);
        if len < 12 || o + len > bytes.len() {
            return Err(PcapngError::BlockLength { at: o, len });
        }
        if kind == 6 {
            let caplen = u32at(o + 20) as usize;
            if o + 28 + caplen > o + len {
                return Err(PcapngError::CapturedLength { at: o, caplen });
            }
            out.push(bytes[o + 28..o + 28 + caplen].to_vec());
        }
        o += len;
    }
    Ok(out)
}

/// One datagram of a frame as an ESC walks them: (offset of its header, command, adp, ado,
/// data length, working counter).
pub type Datagram = (usize, u8, u16, u16, usize, u16);

/// The datagrams of an EtherCAT frame, up to the first that does not fit (none if it is not
/// one).
pub fn datagrams(f: &[u8]) -> Vec<Datagram> {
    let mut v = Vec::new();
    if f.len() < 16 || f[12..14] != [0x88, 0xA4] {
        return v;
    }
    let end = (16 + (u16::from_le_bytes([f[14], f[15]]) & 0x07FF) as usize).min(f.len());
    let mut o = 16;
    while o + 12 <= end {
        let le = |a: usize| u16::from_le_bytes([f[a], f[a + 1]]);
        let lenf = le(o + 6);
        let n = (lenf & 0x07FF) as usize;
        if o + 12 + n > end {
            break;
        }
        v.push((o, f[o], le(o + 2), le(o + 4), n, le(o + 10 + n)));
        o += 12 + n;
        if lenf & 0x8000 == 0 {
            break;
        }
    }
    v
}

/// A test's precondition (`ok`; `what`: the test and why it cannot run). In CI (`CI` set, as
/// `.ci/run` does) a missing one fails the test with the reason; elsewhere it returns false and
/// says `SKIP` on the real stderr, past libtest's capture (the root package's
/// `tests/support` has the same rule).
pub fn require(ok: bool, what: &str) -> bool {
    if ok {
        return true;
    }
    let in_ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "0" && v != "false");
    assert!(!in_ci, "cannot run in CI: {what}");
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIP {what}");
    false
}
