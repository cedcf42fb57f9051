//! The object dictionary (CiA 301 communication objects, ETG.1000.6 0x1C00–0x1C33, CiA 402
//! drive objects) and the CoE constants; the SDO server is [`crate::sdo`], the SDO information
//! service [`crate::sdo_info`].

use backdrive_cia402::obj;

/// SDO abort codes (ETG.1000.6 Table 41).
pub mod abort {
    pub const TOGGLE: u32 = 0x0503_0000;
    pub const COMMAND: u32 = 0x0504_0001;
    /// Unsupported access to an object (complete access, which the SII's general category
    /// does not announce).
    pub const UNSUPPORTED_ACCESS: u32 = 0x0601_0000;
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

/// CoE data types (ETG.1000.6 Table 63).
pub mod dtype {
    pub const INTEGER8: u16 = 0x0002;
    pub const INTEGER16: u16 = 0x0003;
    pub const INTEGER32: u16 = 0x0004;
    pub const UNSIGNED8: u16 = 0x0005;
    pub const UNSIGNED16: u16 = 0x0006;
    pub const UNSIGNED32: u16 = 0x0007;
    pub const VISIBLE_STRING: u16 = 0x0009;
}

/// One sub-index: its size in bits (8, 16, 32, or 8 × a string's length), data type, access,
/// mappability, value (a string's bytes in `text`).
#[derive(Debug, Clone, Copy)]
pub struct Entry {
    pub index: u16,
    pub sub: u8,
    pub bits: u16,
    pub dtype: u16,
    pub access: Access,
    pub mappable: bool,
    pub value: u32,
    pub text: Option<&'static str>,
}

/// The object dictionary: a fixed table.
#[derive(Debug, Clone)]
pub struct Dictionary {
    pub entries: Vec<Entry>,
}

const fn e(index: u16, sub: u8, bits: u16, access: Access, mappable: bool, value: u32) -> Entry {
    let dtype = match bits {
        8 => dtype::UNSIGNED8,
        16 => dtype::UNSIGNED16,
        _ => dtype::UNSIGNED32,
    };
    Entry { index, sub, bits, dtype, access, mappable, value, text: None }
}

const fn text(index: u16, t: &'static str) -> Entry {
    Entry {
        index,
        sub: 0,
        bits: 8 * t.len() as u16,
        dtype: dtype::VISIBLE_STRING,
        access: Access::ReadOnly,
        mappable: false,
        value: 0,
        text: Some(t),
    }
}

/// The objects of a signed type (the others are unsigned or strings).
const SIGNED: [u16; 7] = [0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6077, JOINT_TORQUE];

/// The communication objects added for a standard master (issue #30): error register, device
/// name, versions, error settings, SM communication types.
pub const ERROR_REGISTER: u16 = 0x1001;
pub const DEVICE_NAME: u16 = 0x1008;
pub const HW_VERSION: u16 = 0x1009;
pub const SW_VERSION: u16 = 0x100A;
pub const ERROR_SETTINGS: u16 = 0x10F1;
pub const SM_COMM_TYPE: u16 = 0x1C00;
/// 0x6072 max torque (‰ of 0x6076): the drive limits the target torque to it.
pub const MAX_TORQUE: u16 = 0x6072;
/// 0x6080 max motor speed (rpm): kept for the master, not a limit in CST here.
pub const MAX_MOTOR_SPEED: u16 = 0x6080;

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
            e(ERROR_REGISTER, 0, 8, ReadOnly, true, 0),
            text(DEVICE_NAME, crate::sii::DEVICE_NAME),
            text(HW_VERSION, "1"),
            text(SW_VERSION, env!("CARGO_PKG_VERSION")),
            // Error settings (ETG.1020): local error reaction, sync error counter limit.
            e(ERROR_SETTINGS, 0, 8, ReadOnly, false, 2),
            e(ERROR_SETTINGS, 1, 32, ReadWrite, false, 0),
            e(ERROR_SETTINGS, 2, 16, ReadWrite, false, 4),
            // SM communication types: mailbox out, mailbox in, outputs, inputs.
            e(SM_COMM_TYPE, 0, 8, ReadOnly, false, 4),
            e(SM_COMM_TYPE, 1, 8, ReadOnly, false, 1),
            e(SM_COMM_TYPE, 2, 8, ReadOnly, false, 2),
            e(SM_COMM_TYPE, 3, 8, ReadOnly, false, 3),
            e(SM_COMM_TYPE, 4, 8, ReadOnly, false, 4),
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
            e(MAX_TORQUE, 0, 16, ReadWrite, true, i16::MAX as u32),
            e(MAX_MOTOR_SPEED, 0, 32, ReadWrite, false, 6000),
            e(obj::MOTOR_RATED_TORQUE, 0, 32, ReadOnly, false, rated_torque_mnm),
            e(obj::TORQUE_ACTUAL, 0, 16, ReadOnly, true, 0),
            e(obj::SUPPORTED_MODES, 0, 32, ReadOnly, false, backdrive_cia402::mode::CST_SUPPORTED_BIT),
        ]);
        for x in v.iter_mut().filter(|x| SIGNED.contains(&x.index)) {
            x.dtype = match x.bits {
                8 => dtype::INTEGER8,
                16 => dtype::INTEGER16,
                _ => dtype::INTEGER32,
            };
        }
        v.sort_by_key(|x| (x.index, x.sub));
        Dictionary { entries: v }
    }

    /// The entry `index`:`sub`.
    pub fn entry(&self, index: u16, sub: u8) -> Result<&Entry, u32> {
        self.find(index, sub).map(|i| &self.entries[i])
    }

    /// The object indices in ascending order.
    pub fn indices(&self) -> impl Iterator<Item = u16> + '_ {
        self.entries
            .iter()
            .enumerate()
            .filter(|(i, x)| *i == 0 || self.entries[i - 1].index != x.index)
            .map(|(_, x)| x.index)
    }

    /// The entries of object `index`.
    pub fn object(&self, index: u16) -> impl Iterator<Item = &Entry> + '_ {
        self.entries.iter().filter(move |x| x.index == index)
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

    /// An SDO upload: the value's bytes into `out` (a string's, at most `out.len()`); their
    /// number.
    pub fn upload(&self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, u32> {
        let x = &self.entries[self.find(index, sub)?];
        let bytes: &[u8] = match x.text {
            Some(t) => t.as_bytes(),
            None => &x.value.to_le_bytes()[..x.bits as usize / 8],
        };
        let n = bytes.len().min(out.len());
        out[..n].copy_from_slice(&bytes[..n]);
        Ok(n)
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
                if !t.mappable || t.bits != bits as u16 {
                    return Err(abort::NOT_MAPPABLE);
                }
            }
        }
        if (x.index == obj::SM2_ASSIGN || x.index == obj::SM3_ASSIGN) && sub == 0 && value > 1 {
            return Err(abort::VALUE_RANGE);
        }
        // 0x6060: the modes 0x6502 announces (CST), or none (0); CSP, CSV, … are refused.
        if x.index == obj::MODES_OF_OPERATION && ![0, backdrive_cia402::mode::CST as u8 as u32].contains(&value) {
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

/// CoE mailbox framing (the constants; the service is [`crate::mailbox`]).
pub mod mbx {
    pub const HEADER: usize = crate::mailbox::HEADER;
    pub const TYPE_COE: u8 = crate::mailbox::kind::COE;
    pub const COE_SDO_REQUEST: u16 = crate::mailbox::coe_service::SDO_REQUEST;
    pub const COE_SDO_RESPONSE: u16 = crate::mailbox::coe_service::SDO_RESPONSE;
}
