//! The mailbox service (ETG.1000.4 §5.6, ETG.1000.6 §5.6): a request taken from SM0 is checked
//! (its length against the mailbox, its type) and dispatched, CoE SDO to [`crate::sdo`], CoE SDO
//! information to [`crate::sdo_info`]; anything else gets a mailbox error reply (type 0) with
//! the ETG.1000.4 error code, never silence. A reply longer than one mailbox (the OD list) goes
//! out in fragments, each when the master has read the previous one out of SM1.
//!
//! Every buffer here is a fixed array of [`MBX_MAX_SIZE`] bytes and every length is checked
//! against the mailbox the master configured (any valid SM0/SM1, not only the SII's).

use crate::coe::Dictionary;
use crate::esc::MBX_MAX_SIZE;

/// Mailbox header bytes (length, address, channel/priority, type/counter).
pub const HEADER: usize = 6;

/// Mailbox types (the low nibble of header byte 5).
pub mod kind {
    pub const ERROR: u8 = 0x00;
    pub const AOE: u8 = 0x01;
    pub const EOE: u8 = 0x02;
    pub const COE: u8 = 0x03;
    pub const FOE: u8 = 0x04;
    pub const SOE: u8 = 0x05;
    pub const VOE: u8 = 0x0F;
}

/// Mailbox error codes (ETG.1000.4 Table 30).
pub mod error {
    pub const SYNTAX: u16 = 0x0001;
    pub const UNSUPPORTED_PROTOCOL: u16 = 0x0002;
    pub const INVALID_CHANNEL: u16 = 0x0003;
    pub const SERVICE_NOT_SUPPORTED: u16 = 0x0004;
    pub const INVALID_HEADER: u16 = 0x0005;
    pub const SIZE_TOO_SHORT: u16 = 0x0006;
    pub const NO_MORE_MEMORY: u16 = 0x0007;
    pub const INVALID_SIZE: u16 = 0x0008;
}

/// CoE services (the top 4 bits of the CoE header).
pub mod coe_service {
    pub const EMERGENCY: u16 = 1;
    pub const SDO_REQUEST: u16 = 2;
    pub const SDO_RESPONSE: u16 = 3;
    pub const SDO_INFO: u16 = 8;
}

/// Writes a mailbox header of `len` data bytes, type `kind`, counter `counter` into `resp`.
pub fn header(resp: &mut [u8], len: usize, kind: u8, counter: u8) {
    resp[0..2].copy_from_slice(&(len as u16).to_le_bytes());
    resp[2..5].fill(0);
    resp[5] = kind | (counter << 4);
}

/// A mailbox error reply (type 0: service 0x0001, then the error code); its length.
pub fn error_reply(code: u16, counter: u8, resp: &mut [u8]) -> usize {
    header(resp, 4, kind::ERROR, counter);
    resp[6..8].copy_from_slice(&1u16.to_le_bytes());
    resp[8..10].copy_from_slice(&code.to_le_bytes());
    HEADER + 4
}

/// What the mailbox still owes the master after a reply.
#[derive(Debug, Default, Clone, Copy)]
pub enum Owed {
    #[default]
    Nothing,
    /// OD list fragments: the list type, the position of the next index, fragments left.
    OdList { list: u16, next: usize, left: u16 },
}

/// The mailbox's application state: the reply counter, a segmented upload in progress, the
/// fragments owed.
#[derive(Debug, Default, Clone)]
pub struct Mailbox {
    counter: u8,
    pub(crate) upload: Option<crate::sdo::Upload>,
    pub(crate) owed: Owed,
    epoch: u32,
}

impl Mailbox {
    /// The counter of the next reply (1..=7, as ETG.1000.4: 0 is reserved).
    pub(crate) fn next_counter(&mut self) -> u8 {
        self.counter = if self.counter >= 7 { 1 } else { self.counter + 1 };
        self.counter
    }

    /// The ESC reset its mailbox (INIT, a new configuration): nothing is owed any more.
    pub fn sync_epoch(&mut self, epoch: u32) {
        if epoch != self.epoch {
            *self = Mailbox { epoch, ..Mailbox::default() };
        }
    }

    /// Whether a fragment waits for SM1 to be free.
    pub fn owes(&self) -> bool {
        !matches!(self.owed, Owed::Nothing)
    }

    /// The next fragment owed into `resp` (SM1's length); its length, 0 if none.
    pub fn next_fragment(&mut self, od: &Dictionary, resp: &mut [u8]) -> usize {
        match self.owed {
            Owed::Nothing => 0,
            Owed::OdList { list, next, left } => crate::sdo_info::od_list_fragment(self, od, list, next, left, resp),
        }
    }

    /// Answers the request `req` (the SM0 buffer) into `resp` (at most SM1's length, at least
    /// [`crate::esc::MBX_MIN_SIZE`]); returns the reply's length (0: no reply).
    pub fn serve(&mut self, od: &mut Dictionary, preop: bool, req: &[u8], resp: &mut [u8]) -> usize {
        // A new request ends whatever was still owed (SSC drops the rest of a fragmented reply).
        self.owed = Owed::Nothing;
        let cap = resp.len().min(MBX_MAX_SIZE as usize);
        let resp = &mut resp[..cap];
        if req.len() < HEADER + 2 || resp.len() < crate::esc::MBX_MIN_SIZE as usize {
            let c = self.next_counter();
            return error_reply(error::SIZE_TOO_SHORT, c, resp);
        }
        let len = u16::from_le_bytes([req[0], req[1]]) as usize;
        let req_kind = req[5] & 0x0F;
        if HEADER + len > req.len() {
            let c = self.next_counter();
            return error_reply(error::INVALID_SIZE, c, resp);
        }
        let body = &req[HEADER..HEADER + len];
        if req_kind != kind::COE {
            let c = self.next_counter();
            return error_reply(error::UNSUPPORTED_PROTOCOL, c, resp);
        }
        if body.len() < 2 {
            let c = self.next_counter();
            return error_reply(error::SIZE_TOO_SHORT, c, resp);
        }
        match u16::from_le_bytes([body[0], body[1]]) >> 12 {
            coe_service::SDO_REQUEST => crate::sdo::serve(self, od, preop, &body[2..], resp),
            coe_service::SDO_INFO => crate::sdo_info::serve(self, od, &body[2..], resp),
            _ => {
                let c = self.next_counter();
                error_reply(error::SERVICE_NOT_SUPPORTED, c, resp)
            }
        }
    }
}
