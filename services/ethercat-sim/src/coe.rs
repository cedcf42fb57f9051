//! The object dictionary and the CoE SDO server (expedited and normal transfers, abort codes).

use backdrive_cia402::obj;

/// SDO abort codes (ETG.1000.6 Table 41).
pub mod abort {
    pub const TOGGLE: u32 = 0x0503_0000;
    pub const COMMAND: u32 = 0x0504_0001;
    pub const READ_ONLY: u32 = 0x0601_0002;
    pub const NO_OBJECT: u32 = 0x0602_0000;
    pub const NOT_MAPPABLE: u32 = 0x0604_0041;
    pub const PDO_TOO_LONG: u32 = 0x0604_0042;
    pub const LENGTH: u32 = 0x0607_0010;
    pub const NO_SUBINDEX: u32 = 0x0609_0011;
    pub const VALUE_RANGE: u32 = 0x0609_0030;
    pub const STATE: u32 = 0x0800_0022;
}

/// Access of an entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    ReadOnly,
    ReadWrite,
    /// Writable in PRE-OP only (PDO mapping and assignment).
    ReadWritePreOp,
}

/// One sub-index: its size in bits (8, 16, 32), access, mappability, value.
#[derive(Debug, Clone, Copy)]
pub struct Entry {
    pub index: u16,
    pub sub: u8,
    pub bits: u8,
    pub access: Access,
    pub mappable: bool,
    pub value: u32,
}

/// The object dictionary: a fixed table.
#[derive(Debug, Clone)]
pub struct Dictionary {
    pub entries: Vec<Entry>,
}

const fn e(index: u16, sub: u8, bits: u8, access: Access, mappable: bool, value: u32) -> Entry {
    Entry { index, sub, bits, access, mappable, value }
}

/// The default RxPDO 0x1600 entries (controlword, mode, target torque): 5 bytes.
pub const RXPDO: [u32; 3] = [0x6040_0010, 0x6060_0008, 0x6071_0010];
/// The default TxPDO 0x1A00 entries (statusword, mode display, position, velocity, torque): 13 bytes.
pub const TXPDO: [u32; 5] = [0x6041_0010, 0x6061_0008, 0x6064_0020, 0x606C_0020, 0x6077_0010];
/// The joint-torque channel object (manufacturer-specific, i32 counts).
pub const JOINT_TORQUE: u16 = 0x2001;
/// Mapping slots per PDO.
pub const MAP_SLOTS: u8 = 8;

impl Dictionary {
    pub fn new(vendor_id: u32, product_code: u32, rated_torque_mnm: u32) -> Self {
        use Access::*;
        let mut v = vec![
            e(obj::DEVICE_TYPE, 0, 32, ReadOnly, false, backdrive_cia402::DEVICE_TYPE_SERVO),
            e(obj::IDENTITY, 0, 8, ReadOnly, false, 4),
            e(obj::IDENTITY, 1, 32, ReadOnly, false, vendor_id),
            e(obj::IDENTITY, 2, 32, ReadOnly, false, product_code),
            e(obj::IDENTITY, 3, 32, ReadOnly, false, 1),
            e(obj::IDENTITY, 4, 32, ReadOnly, false, 0x0000_0001),
        ];
        for (pdo, defaults) in [(obj::RXPDO_MAP, &RXPDO[..]), (obj::TXPDO_MAP, &TXPDO[..])] {
            v.push(e(pdo, 0, 8, ReadWritePreOp, false, defaults.len() as u32));
            for s in 1..=MAP_SLOTS {
                let val = defaults.get(s as usize - 1).copied().unwrap_or(0);
                v.push(e(pdo, s, 32, ReadWritePreOp, false, val));
            }
        }
        v.extend([
            e(obj::SM2_ASSIGN, 0, 8, ReadWritePreOp, false, 1),
            e(obj::SM2_ASSIGN, 1, 16, ReadWritePreOp, false, obj::RXPDO_MAP as u32),
            e(obj::SM3_ASSIGN, 0, 8, ReadWritePreOp, false, 1),
            e(obj::SM3_ASSIGN, 1, 16, ReadWritePreOp, false, obj::TXPDO_MAP as u32),
        ]);
        // 0x1C32/0x1C33 SM output/input parameters: free run or SM-synchronous; no DC
        // (sync modes supported bit 0 free run, bit 1 SM2 event; DC bits 2–3 clear).
        for sm in [obj::SM2_SYNC, obj::SM3_SYNC] {
            v.extend([
                e(sm, 0, 8, ReadOnly, false, 32),
                e(sm, 1, 16, ReadWrite, false, 0),       // sync mode: free run
                e(sm, 2, 32, ReadWrite, false, 500_000), // cycle time (ns)
                e(sm, 3, 32, ReadOnly, false, 0),        // shift time
                e(sm, 4, 16, ReadOnly, false, 0b0000_0011),
                e(sm, 5, 32, ReadOnly, false, 125_000), // minimum cycle time (ns)
                e(sm, 6, 32, ReadOnly, false, 20_000),  // calc and copy time (ns)
                e(sm, 9, 32, ReadOnly, false, 0),       // delay time
                e(sm, 12, 16, ReadOnly, false, 0),      // cycle time too small count
                e(sm, 32, 8, ReadOnly, false, 0),       // sync error
            ]);
        }
        v.extend([
            e(JOINT_TORQUE, 0, 32, ReadOnly, true, 0),
            e(obj::ERROR_CODE, 0, 16, ReadOnly, true, 0),
            e(obj::CONTROLWORD, 0, 16, ReadWrite, true, 0),
            e(obj::STATUSWORD, 0, 16, ReadOnly, true, 0),
            e(obj::QUICK_STOP_OPTION, 0, 16, ReadWrite, false, 2),
            e(obj::MODES_OF_OPERATION, 0, 8, ReadWrite, true, 0),
            e(obj::MODES_OF_OPERATION_DISPLAY, 0, 8, ReadOnly, true, 0),
            e(obj::POSITION_ACTUAL, 0, 32, ReadOnly, true, 0),
            e(obj::VELOCITY_ACTUAL, 0, 32, ReadOnly, true, 0),
            e(obj::TARGET_TORQUE, 0, 16, ReadWrite, true, 0),
            e(obj::MOTOR_RATED_TORQUE, 0, 32, ReadOnly, false, rated_torque_mnm),
            e(obj::TORQUE_ACTUAL, 0, 16, ReadOnly, true, 0),
            e(obj::SUPPORTED_MODES, 0, 32, ReadOnly, false, backdrive_cia402::mode::CST_SUPPORTED_BIT),
        ]);
        Dictionary { entries: v }
    }

    fn find(&self, index: u16, sub: u8) -> Result<usize, u32> {
        match self.entries.iter().position(|x| x.index == index && x.sub == sub) {
            Some(i) => Ok(i),
            None if self.entries.iter().any(|x| x.index == index) => Err(abort::NO_SUBINDEX),
            None => Err(abort::NO_OBJECT),
        }
    }

    /// The value of an entry (0 if absent: for the drive's own use).
    pub fn get(&self, index: u16, sub: u8) -> u32 {
        self.find(index, sub).map_or(0, |i| self.entries[i].value)
    }

    /// Sets an entry from the drive side (no access check).
    pub fn set(&mut self, index: u16, sub: u8, value: u32) {
        if let Ok(i) = self.find(index, sub) {
            self.entries[i].value = value;
        }
    }

    /// An SDO upload: the value's bytes.
    pub fn upload(&self, index: u16, sub: u8) -> Result<(u32, usize), u32> {
        let i = self.find(index, sub)?;
        Ok((self.entries[i].value, self.entries[i].bits as usize / 8))
    }

    /// An SDO download in AL state `preop` (true in PRE-OP).
    pub fn download(&mut self, index: u16, sub: u8, data: &[u8], preop: bool) -> Result<(), u32> {
        let i = self.find(index, sub)?;
        let x = self.entries[i];
        match x.access {
            Access::ReadOnly => return Err(abort::READ_ONLY),
            Access::ReadWritePreOp if !preop => return Err(abort::STATE),
            _ => {}
        }
        if data.len() != x.bits as usize / 8 {
            return Err(abort::LENGTH);
        }
        let mut b = [0u8; 4];
        b[..data.len()].copy_from_slice(data);
        let value = u32::from_le_bytes(b);
        // Mapping entries must name a mappable object of the stated size; counts ≤ slots.
        if x.index == obj::RXPDO_MAP || x.index == obj::TXPDO_MAP {
            if sub == 0 {
                if value > MAP_SLOTS as u32 {
                    return Err(abort::VALUE_RANGE);
                }
            } else if value != 0 {
                let (oi, os, bits) = ((value >> 16) as u16, (value >> 8) as u8, value as u8);
                let j = self.find(oi, os).map_err(|_| abort::NOT_MAPPABLE)?;
                let t = self.entries[j];
                if !t.mappable || t.bits != bits {
                    return Err(abort::NOT_MAPPABLE);
                }
            }
        }
        if (x.index == obj::SM2_ASSIGN || x.index == obj::SM3_ASSIGN) && sub == 0 && value > 1 {
            return Err(abort::VALUE_RANGE);
        }
        self.entries[i].value = value;
        Ok(())
    }

    /// The mapping of a PDO (entries as `index << 16 | sub << 8 | bits`), assigned to `sm_assign`
    /// (0x1C12/0x1C13): empty if nothing is assigned.
    pub fn mapping(&self, sm_assign: u16, out: &mut [u32; MAP_SLOTS as usize]) -> usize {
        if self.get(sm_assign, 0) == 0 {
            return 0;
        }
        let pdo = self.get(sm_assign, 1) as u16;
        let n = (self.get(pdo, 0) as usize).min(MAP_SLOTS as usize);
        for (s, o) in out.iter_mut().enumerate().take(n) {
            *o = self.get(pdo, s as u8 + 1);
        }
        n
    }

    /// The size (bytes) of the process data of `sm_assign`.
    pub fn pdo_bytes(&self, sm_assign: u16) -> usize {
        let mut m = [0; MAP_SLOTS as usize];
        let n = self.mapping(sm_assign, &mut m);
        m[..n].iter().map(|x| (*x & 0xFF) as usize / 8).sum()
    }
}

/// CoE mailbox framing.
pub mod mbx {
    pub const HEADER: usize = 6;
    pub const TYPE_COE: u8 = 3;
    pub const COE_SDO_REQUEST: u16 = 2;
    pub const COE_SDO_RESPONSE: u16 = 3;
}

/// Answers one mailbox write (`req`, the whole SM0 buffer) into `resp` (the SM1 buffer).
/// Returns false if the request is no CoE SDO request (no answer).
pub fn serve(dict: &mut Dictionary, preop: bool, counter: &mut u8, req: &[u8], resp: &mut [u8]) -> bool {
    if req.len() < mbx::HEADER + 2 + 8 {
        return false;
    }
    let len = u16::from_le_bytes([req[0], req[1]]) as usize;
    let kind = req[5] & 0x0F;
    if kind != mbx::TYPE_COE || len < 10 {
        return false;
    }
    let coe = u16::from_le_bytes([req[6], req[7]]);
    if coe >> 12 != mbx::COE_SDO_REQUEST {
        return false;
    }
    let sdo = &req[8..];
    let cmd = sdo[0];
    let index = u16::from_le_bytes([sdo[1], sdo[2]]);
    let sub = sdo[3];
    resp.fill(0);
    *counter = if *counter >= 7 { 1 } else { *counter + 1 };
    let mut reply = |resp: &mut [u8], body: &[u8], service: u16| {
        let n = 2 + body.len();
        resp[0..2].copy_from_slice(&(n as u16).to_le_bytes());
        resp[2..4].copy_from_slice(&[0, 0]);
        resp[4] = 0;
        resp[5] = mbx::TYPE_COE | (*counter << 4);
        resp[6..8].copy_from_slice(&(service << 12).to_le_bytes());
        resp[8..8 + body.len()].copy_from_slice(body);
    };
    let abort_with = |resp: &mut [u8], code: u32, reply: &mut dyn FnMut(&mut [u8], &[u8], u16)| {
        let mut b = [0u8; 8];
        b[0] = 0x80;
        b[1..3].copy_from_slice(&index.to_le_bytes());
        b[3] = sub;
        b[4..8].copy_from_slice(&code.to_le_bytes());
        reply(resp, &b, mbx::COE_SDO_REQUEST);
    };
    let ccs = cmd >> 5;
    match ccs {
        // Upload (read) request: expedited for ≤ 4 bytes (all our entries).
        2 => match dict.upload(index, sub) {
            Ok((value, size)) => {
                let mut b = [0u8; 8];
                b[0] = 0x40 | 0x02 | 0x01 | (((4 - size) as u8) << 2);
                b[1..3].copy_from_slice(&index.to_le_bytes());
                b[3] = sub;
                b[4..8].copy_from_slice(&value.to_le_bytes());
                reply(resp, &b, mbx::COE_SDO_RESPONSE);
            }
            Err(code) => abort_with(resp, code, &mut reply),
        },
        // Download (write) request: expedited (e = 1) or normal (size in bytes 4..8, data after).
        1 => {
            let expedited = cmd & 0x02 != 0;
            let data: &[u8] = if expedited {
                let n = if cmd & 0x01 != 0 { 4 - ((cmd >> 2) & 0x03) as usize } else { 4 };
                &sdo[4..4 + n]
            } else {
                let n = u32::from_le_bytes([sdo[4], sdo[5], sdo[6], sdo[7]]) as usize;
                if cmd & 0x10 != 0 || 8 + n > len.saturating_sub(2) || 8 + n > sdo.len() {
                    // Complete access or segmented: not supported.
                    abort_with(resp, abort::COMMAND, &mut reply);
                    return true;
                }
                &sdo[8..8 + n]
            };
            match dict.download(index, sub, data, preop) {
                Ok(()) => {
                    let mut b = [0u8; 8];
                    b[0] = 0x60;
                    b[1..3].copy_from_slice(&index.to_le_bytes());
                    b[3] = sub;
                    reply(resp, &b, mbx::COE_SDO_RESPONSE);
                }
                Err(code) => abort_with(resp, code, &mut reply),
            }
        }
        _ => abort_with(resp, abort::COMMAND, &mut reply),
    }
    true
}
