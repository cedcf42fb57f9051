//! The CoE SDO server (ETG.1000.6 §5.6.2): expedited, normal and segmented uploads (a string
//! longer than the mailbox goes in segments), expedited and normal downloads, aborts with the
//! abort codes of ETG.1000.6 Table 41. Complete access is not announced (SII general category)
//! and is refused with 0x06010000.

use crate::coe::{abort, Dictionary};
use crate::mailbox::{self, coe_service, Mailbox, HEADER};

/// Bytes of the longest value (a string object).
pub const MAX_VALUE: usize = 64;

/// A segmented upload in progress.
#[derive(Debug, Clone, Copy)]
pub struct Upload {
    index: u16,
    sub: u8,
    data: [u8; MAX_VALUE],
    len: usize,
    offset: usize,
    toggle: u8,
}

/// A CoE SDO reply (`sdo`: the SDO bytes after the CoE header) into `resp`; its length.
fn reply(mbx: &mut Mailbox, resp: &mut [u8], service: u16, sdo: &[u8]) -> usize {
    let n = (2 + sdo.len()).min(resp.len() - HEADER);
    let c = mbx.next_counter();
    mailbox::header(resp, n, mailbox::kind::COE, c);
    resp[6..8].copy_from_slice(&(service << 12).to_le_bytes());
    resp[8..HEADER + n].copy_from_slice(&sdo[..n - 2]);
    HEADER + n
}

fn abort_reply(mbx: &mut Mailbox, resp: &mut [u8], index: u16, sub: u8, code: u32) -> usize {
    mbx.upload = None;
    let mut b = [0u8; 8];
    b[0] = 0x80;
    b[1..3].copy_from_slice(&index.to_le_bytes());
    b[3] = sub;
    b[4..8].copy_from_slice(&code.to_le_bytes());
    reply(mbx, resp, coe_service::SDO_REQUEST, &b)
}

/// Answers one SDO request (`sdo`: after the CoE header); the reply's length (0: none, for an
/// abort from the master).
pub fn serve(mbx: &mut Mailbox, od: &mut Dictionary, preop: bool, sdo: &[u8], resp: &mut [u8]) -> usize {
    if sdo.len() < 8 {
        let c = mbx.next_counter();
        return mailbox::error_reply(mailbox::error::SIZE_TOO_SHORT, c, resp);
    }
    let cmd = sdo[0];
    let index = u16::from_le_bytes([sdo[1], sdo[2]]);
    let sub = sdo[3];
    let complete_access = cmd & 0x10 != 0;
    match cmd >> 5 {
        // Upload (read) initiate.
        2 => {
            mbx.upload = None;
            if complete_access {
                return abort_reply(mbx, resp, index, sub, abort::UNSUPPORTED_ACCESS);
            }
            let mut data = [0u8; MAX_VALUE];
            let n = match od.upload(index, sub, &mut data) {
                Ok(n) => n,
                Err(code) => return abort_reply(mbx, resp, index, sub, code),
            };
            let mut b = [0u8; 8 + MAX_VALUE];
            b[1..3].copy_from_slice(&index.to_le_bytes());
            b[3] = sub;
            if n <= 4 {
                b[0] = 0x40 | 0x02 | 0x01 | (((4 - n) as u8) << 2);
                b[4..4 + n].copy_from_slice(&data[..n]);
                return reply(mbx, resp, coe_service::SDO_RESPONSE, &b[..8]);
            }
            b[0] = 0x41; // size indicated, not expedited
            b[4..8].copy_from_slice(&(n as u32).to_le_bytes());
            if HEADER + 2 + 8 + n <= resp.len() {
                b[8..8 + n].copy_from_slice(&data[..n]);
                return reply(mbx, resp, coe_service::SDO_RESPONSE, &b[..8 + n]);
            }
            // Too long for this mailbox: segments follow on the master's requests.
            mbx.upload = Some(Upload { index, sub, data, len: n, offset: 0, toggle: 0 });
            reply(mbx, resp, coe_service::SDO_RESPONSE, &b[..8])
        }
        // Upload segment.
        3 => {
            let Some(mut u) = mbx.upload else { return abort_reply(mbx, resp, index, sub, abort::COMMAND) };
            let toggle = (cmd >> 4) & 1;
            if toggle != u.toggle {
                return abort_reply(mbx, resp, u.index, u.sub, abort::TOGGLE);
            }
            let room = resp.len() - HEADER - 2 - 1;
            let n = (u.len - u.offset).min(room);
            let last = u.offset + n == u.len;
            let mut b = [0u8; 1 + MAX_VALUE];
            b[0] = (toggle << 4) | if n < 7 { ((7 - n) as u8) << 1 } else { 0 } | last as u8;
            b[1..1 + n].copy_from_slice(&u.data[u.offset..u.offset + n]);
            u.offset += n;
            u.toggle ^= 1;
            mbx.upload = if last { None } else { Some(u) };
            reply(mbx, resp, coe_service::SDO_RESPONSE, &b[..1 + n.max(7)])
        }
        // Download (write) initiate: expedited (e = 1) or normal (size in bytes 4..8, data after).
        1 => {
            mbx.upload = None;
            if complete_access {
                return abort_reply(mbx, resp, index, sub, abort::UNSUPPORTED_ACCESS);
            }
            let data: &[u8] = if cmd & 0x02 != 0 {
                let n = if cmd & 0x01 != 0 { 4 - ((cmd >> 2) & 0x03) as usize } else { 4 };
                &sdo[4..4 + n]
            } else {
                let n = u32::from_le_bytes([sdo[4], sdo[5], sdo[6], sdo[7]]) as usize;
                if let Err(code) = od.entry(index, sub) {
                    return abort_reply(mbx, resp, index, sub, code);
                }
                match sdo.get(8..8usize.saturating_add(n)) {
                    Some(d) => d,
                    // Segments would follow: no object here is longer than one mailbox.
                    None => return abort_reply(mbx, resp, index, sub, abort::LENGTH),
                }
            };
            match od.download(index, sub, data, preop) {
                Ok(()) => {
                    let mut b = [0u8; 8];
                    b[0] = 0x60;
                    b[1..3].copy_from_slice(&index.to_le_bytes());
                    b[3] = sub;
                    reply(mbx, resp, coe_service::SDO_RESPONSE, &b)
                }
                Err(code) => abort_reply(mbx, resp, index, sub, code),
            }
        }
        // Abort from the master: no reply.
        4 => {
            mbx.upload = None;
            0
        }
        _ => abort_reply(mbx, resp, index, sub, abort::COMMAND),
    }
}
