//! The CoE SDO information service (ETG.1000.6 §5.6.3): the object dictionary list (in
//! fragments when it is longer than one mailbox), object descriptions and entry descriptions
//! (no optional value information), and the SDO information error (opcode 7, an SDO abort
//! code) for an unknown opcode, object or sub-index.

use crate::coe::{abort, dtype, Access, Dictionary, Entry};
use crate::mailbox::{self, coe_service, Mailbox, Owed, HEADER};
use backdrive_cia402::obj;

/// SDO information opcodes.
pub mod op {
    pub const OD_LIST_REQ: u8 = 0x01;
    pub const OD_LIST_RES: u8 = 0x02;
    pub const OBJ_DESC_REQ: u8 = 0x03;
    pub const OBJ_DESC_RES: u8 = 0x04;
    pub const ENTRY_DESC_REQ: u8 = 0x05;
    pub const ENTRY_DESC_RES: u8 = 0x06;
    pub const ERROR: u8 = 0x07;
    /// Bit 7 of the opcode: more fragments follow.
    pub const INCOMPLETE: u8 = 0x80;
}

/// Object codes.
const VAR: u8 = 7;
const ARRAY: u8 = 8;
const RECORD: u8 = 9;

/// The object's name (CiA 301, ETG.1000.6, CiA 402).
pub fn name(index: u16) -> &'static str {
    match index {
        0x1000 => "Device type",
        0x1001 => "Error register",
        0x1008 => "Device name",
        0x1009 => "Hardware version",
        0x100A => "Software version",
        0x1018 => "Identity",
        0x10F1 => "Error settings",
        0x1600 => "RxPDO 1 mapping",
        0x1A00 => "TxPDO 1 mapping",
        0x1C00 => "Sync manager type",
        0x1C12 => "RxPDO assign",
        0x1C13 => "TxPDO assign",
        0x1C32 => "SM output parameter",
        0x1C33 => "SM input parameter",
        0x2001 => "Joint torque",
        0x603F => "Error code",
        0x6040 => "Controlword",
        0x6041 => "Statusword",
        0x605A => "Quick stop option code",
        0x6060 => "Modes of operation",
        0x6061 => "Modes of operation display",
        0x6064 => "Position actual value",
        0x606C => "Velocity actual value",
        0x6071 => "Target torque",
        0x6072 => "Max torque",
        0x6076 => "Motor rated torque",
        0x6077 => "Torque actual value",
        0x6080 => "Max motor speed",
        0x6502 => "Supported drive modes",
        _ => "",
    }
}

/// A sub-index's name.
fn entry_name(e: &Entry, var: bool) -> &'static str {
    match (e.index, e.sub) {
        _ if var => name(e.index),
        (_, 0) => "Number of entries",
        (0x1018, 1) => "Vendor ID",
        (0x1018, 2) => "Product code",
        (0x1018, 3) => "Revision",
        (0x1018, 4) => "Serial number",
        (0x10F1, 1) => "Local error reaction",
        (0x10F1, 2) => "Sync error counter limit",
        (0x1C32 | 0x1C33, 1) => "Sync mode",
        (0x1C32 | 0x1C33, 2) => "Cycle time",
        (0x1C32 | 0x1C33, 4) => "Sync modes supported",
        (0x1C32 | 0x1C33, 5) => "Minimum cycle time",
        _ => "Subindex",
    }
}

/// The header of an SDO information reply of `n` payload bytes (after the opcode's 4 bytes).
fn info_header(mbx: &mut Mailbox, resp: &mut [u8], opcode: u8, left: u16, n: usize) -> usize {
    let c = mbx.next_counter();
    mailbox::header(resp, 2 + 4 + n, mailbox::kind::COE, c);
    resp[6..8].copy_from_slice(&(coe_service::SDO_INFO << 12).to_le_bytes());
    resp[8] = opcode | if left > 0 { op::INCOMPLETE } else { 0 };
    resp[9] = 0;
    resp[10..12].copy_from_slice(&left.to_le_bytes());
    HEADER + 2 + 4 + n
}

/// The SDO information error reply (an abort code).
fn info_error(mbx: &mut Mailbox, resp: &mut [u8], code: u32) -> usize {
    resp[12..16].copy_from_slice(&code.to_le_bytes());
    info_header(mbx, resp, op::ERROR, 0, 4)
}

fn single_var(od: &Dictionary, index: u16) -> bool {
    od.object(index).all(|e| e.sub == 0)
}

/// The objects of list type `list` (1 all, 2 RxPDO-mappable, 3 TxPDO-mappable, 4 backup and 5
/// settings: none here).
fn listed(od: &Dictionary, list: u16) -> impl Iterator<Item = u16> + '_ {
    od.indices().filter(move |&i| match list {
        1 => true,
        2 => od.object(i).any(|e| e.mappable && e.access == Access::ReadWrite),
        3 => od.object(i).any(|e| e.mappable && e.access == Access::ReadOnly),
        _ => false,
    })
}

/// One OD-list fragment: the list type first (in the first fragment, `next == 0`), then as
/// many indices from position `next` as `resp` holds; `left` fragments after it.
pub fn od_list_fragment(
    mbx: &mut Mailbox,
    od: &Dictionary,
    list: u16,
    next: usize,
    left: u16,
    resp: &mut [u8],
) -> usize {
    let first = next == 0;
    let mut at = HEADER + 2 + 4;
    if first {
        resp[at..at + 2].copy_from_slice(&list.to_le_bytes());
        at += 2;
    }
    let mut count = 0;
    for i in listed(od, list).skip(next) {
        if at + 2 > resp.len() {
            break;
        }
        resp[at..at + 2].copy_from_slice(&i.to_le_bytes());
        at += 2;
        count += 1;
    }
    mbx.owed = if left > 0 { Owed::OdList { list, next: next + count, left: left - 1 } } else { Owed::Nothing };
    info_header(mbx, resp, op::OD_LIST_RES, left, at - HEADER - 6)
}

/// Answers one SDO information request (`req`: after the CoE header).
pub fn serve(mbx: &mut Mailbox, od: &Dictionary, req: &[u8], resp: &mut [u8]) -> usize {
    if req.len() < 6 {
        let c = mbx.next_counter();
        return mailbox::error_reply(mailbox::error::SIZE_TOO_SHORT, c, resp);
    }
    let opcode = req[0] & 0x7F;
    let arg = u16::from_le_bytes([req[4], req[5]]);
    let room = resp.len() - HEADER - 2 - 4;
    match opcode {
        op::OD_LIST_REQ => {
            if arg == 0 {
                // The number of objects of each list type.
                for (k, list) in (1..=5u16).enumerate() {
                    let n = listed(od, list).count() as u16;
                    resp[12 + 2 + 2 * k..14 + 2 + 2 * k].copy_from_slice(&n.to_le_bytes());
                }
                resp[12..14].copy_from_slice(&0u16.to_le_bytes());
                return info_header(mbx, resp, op::OD_LIST_RES, 0, 12);
            }
            if arg > 5 {
                return info_error(mbx, resp, abort::VALUE_RANGE);
            }
            let total = listed(od, arg).count();
            let (first_cap, cap) = ((room - 2) / 2, room / 2);
            let fragments = if total <= first_cap { 1 } else { 1 + (total - first_cap).div_ceil(cap) };
            od_list_fragment(mbx, od, arg, 0, (fragments - 1) as u16, resp)
        }
        op::OBJ_DESC_REQ => {
            let index = arg;
            let Some(first) = od.object(index).next().copied() else { return info_error(mbx, resp, abort::NO_OBJECT) };
            let var = single_var(od, index);
            let max_sub = od.object(index).map(|e| e.sub).max().unwrap_or(0);
            let (code, data_type) = match index {
                _ if var => (VAR, first.dtype),
                obj::RXPDO_MAP | obj::TXPDO_MAP | obj::SM2_ASSIGN | obj::SM3_ASSIGN | 0x1C00 => {
                    (ARRAY, od.entry(index, 1).map_or(dtype::UNSIGNED32, |e| e.dtype))
                }
                obj::IDENTITY => (RECORD, 0x0023),
                _ => (RECORD, 0x0000),
            };
            resp[12..14].copy_from_slice(&index.to_le_bytes());
            resp[14..16].copy_from_slice(&data_type.to_le_bytes());
            resp[16] = max_sub;
            resp[17] = code;
            let text = name(index).as_bytes();
            let n = text.len().min(room - 6);
            resp[18..18 + n].copy_from_slice(&text[..n]);
            info_header(mbx, resp, op::OBJ_DESC_RES, 0, 6 + n)
        }
        op::ENTRY_DESC_REQ => {
            let (index, sub) = (arg, if req.len() > 6 { req[6] } else { 0 });
            let e = match od.entry(index, sub) {
                Ok(e) => *e,
                Err(code) => return info_error(mbx, resp, code),
            };
            // Object access: read in PRE-OP/SAFE-OP/OP (bits 0–2), write (3–5), RxPDO (6) and
            // TxPDO (7) mappable.
            let access: u16 = match e.access {
                Access::ReadOnly => 0x07,
                Access::ReadWrite => 0x3F,
                Access::ReadWritePreOp => 0x0F,
            } | match (e.mappable, e.access) {
                (true, Access::ReadOnly) => 0x80,
                (true, _) => 0x40,
                _ => 0,
            };
            resp[12..14].copy_from_slice(&index.to_le_bytes());
            resp[14] = sub;
            resp[15] = 0; // no value information follows
            resp[16..18].copy_from_slice(&e.dtype.to_le_bytes());
            resp[18..20].copy_from_slice(&e.bits.to_le_bytes());
            resp[20..22].copy_from_slice(&access.to_le_bytes());
            let text = entry_name(&e, single_var(od, index)).as_bytes();
            let n = text.len().min(room - 10);
            resp[22..22 + n].copy_from_slice(&text[..n]);
            info_header(mbx, resp, op::ENTRY_DESC_RES, 0, 10 + n)
        }
        _ => info_error(mbx, resp, abort::COMMAND),
    }
}
