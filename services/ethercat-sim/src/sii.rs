//! The SII EEPROM image (ETG.2010): the fixed words (identity, mailbox) and the categories
//! (strings, general, FMMU, SyncManager, TxPDO, RxPDO: the default mapping), word-addressed.

/// Where the mailboxes and process data buffers are in the ESC's RAM, and their sizes.
pub const MBX_OUT_START: u16 = 0x1000;
pub const MBX_IN_START: u16 = 0x1080;
pub const MBX_SIZE: u16 = 128;
pub const OUTPUTS_START: u16 = 0x1100;
pub const INPUTS_START: u16 = 0x1180;

/// The device's identity (SII words 0x08–0x0F and 0x1018).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Identity {
    pub vendor_id: u32,
    pub product_code: u32,
    pub revision: u32,
    pub serial: u32,
}

/// CRC-8 of the SII's first 14 bytes (polynomial 0x07, initial 0xFF), stored in word 7.
pub fn crc8(bytes: &[u8]) -> u8 {
    let mut c: u8 = 0xFF;
    for b in bytes {
        c ^= b;
        for _ in 0..8 {
            c = if c & 0x80 != 0 { (c << 1) ^ 0x07 } else { c << 1 };
        }
    }
    c
}

fn push_u16(v: &mut Vec<u8>, x: u16) {
    v.extend_from_slice(&x.to_le_bytes());
}

fn category(v: &mut Vec<u8>, kind: u16, data: &[u8]) {
    let mut d = data.to_vec();
    if d.len() % 2 == 1 {
        d.push(0);
    }
    push_u16(v, kind);
    push_u16(v, (d.len() / 2) as u16);
    v.extend_from_slice(&d);
}

/// SII category types.
pub mod cat {
    pub const STRINGS: u16 = 10;
    pub const GENERAL: u16 = 30;
    pub const FMMU: u16 = 40;
    pub const SYNC_MANAGER: u16 = 41;
    pub const TXPDO: u16 = 50;
    pub const RXPDO: u16 = 51;
    pub const END: u16 = 0xFFFF;
}

/// The device name in the strings category (string 1).
pub const DEVICE_NAME: &str = "backdrive CiA402 emu";

/// A PDO for the TxPDO/RxPDO categories: its index, the SyncManager it is assigned to, and its
/// entries (`index << 16 | sub << 8 | bits`, as in 0x1600/0x1A00) with their CoE data types.
#[derive(Debug, Clone, Copy)]
pub struct Pdo<'a> {
    pub index: u16,
    pub sm: u8,
    pub entries: &'a [(u32, u16)],
}

impl Pdo<'_> {
    /// The process data bytes.
    pub fn bytes(&self) -> u16 {
        self.entries.iter().map(|(m, _)| (*m & 0xFF) as u16).sum::<u16>() / 8
    }

    /// The category's data (ETG.2010 Table 12/13): the PDO header (index, entries, SM, DC
    /// sync, name, flags), then 8 bytes per entry (index, sub-index, name, data type, bit
    /// length, flags).
    fn category(&self) -> Vec<u8> {
        let mut d = Vec::new();
        push_u16(&mut d, self.index);
        d.extend_from_slice(&[self.entries.len() as u8, self.sm, 0, 0]);
        push_u16(&mut d, 0);
        for (m, dtype) in self.entries {
            push_u16(&mut d, (m >> 16) as u16);
            d.extend_from_slice(&[(m >> 8) as u8, 0, *dtype as u8, *m as u8]);
            push_u16(&mut d, 0);
        }
        d
    }
}

/// Builds the EEPROM image (bytes, little-endian words) for `id` with the default PDOs `rx`
/// (outputs, SM2) and `tx` (inputs, SM3), also described in the TxPDO/RxPDO categories.
pub fn image(id: Identity, rx: Pdo, tx: Pdo) -> Vec<u8> {
    let (rx_len, tx_len) = (rx.bytes(), tx.bytes());
    let mut v = vec![0u8; 0x80]; // words 0x00..0x3F
    let w = |v: &mut Vec<u8>, word: usize, x: u16| v[word * 2..word * 2 + 2].copy_from_slice(&x.to_le_bytes());
    w(&mut v, 0x00, 0x0C08); // PDI control: SPI (typical of an ESC with a µC)
    w(&mut v, 0x01, 0x0000);
    let crc = crc8(&v[0..14]);
    w(&mut v, 0x07, crc as u16);
    for (word, x) in [(0x08, id.vendor_id), (0x0A, id.product_code), (0x0C, id.revision), (0x0E, id.serial)] {
        w(&mut v, word, x as u16);
        w(&mut v, word + 1, (x >> 16) as u16);
    }
    // Bootstrap mailbox (unused: same as standard), standard mailbox, protocols (CoE = bit 2).
    for base in [0x14, 0x18] {
        w(&mut v, base, MBX_OUT_START);
        w(&mut v, base + 1, MBX_SIZE);
        w(&mut v, base + 2, MBX_IN_START);
        w(&mut v, base + 3, MBX_SIZE);
    }
    w(&mut v, 0x1C, 0x0004);
    w(&mut v, 0x3E, 0x0001); // 2 KiB − 1 in KiB units
    w(&mut v, 0x3F, 0x0001); // version 1
                             // Strings: 1 = the device name, 2 = "Outputs", 3 = "Inputs".
    let mut s = vec![3u8];
    for t in [DEVICE_NAME, "Outputs", "Inputs"] {
        s.push(t.len() as u8);
        s.extend_from_slice(t.as_bytes());
    }
    category(&mut v, cat::STRINGS, &s);
    // General: order and name string 1; CoE details: SDO (bit 0), PDO assign (bit 2), PDO config (bit 3);
    // no complete access.
    let mut g = [0u8; 32];
    g[2] = 1; // order string index (what ethercrab shows as the device's name)
    g[3] = 1; // name string index
    g[5] = 0b0000_1101;
    g[9] = 1; // DS402 channels
    category(&mut v, cat::GENERAL, &g);
    // FMMUs: 0 outputs, 1 inputs, 2 mailbox state.
    category(&mut v, cat::FMMU, &[1, 2, 3, 0]);
    // SyncManagers: start, length, control, status, enable, type.
    let mut sm = Vec::new();
    for (start, len, ctrl, kind) in [
        (MBX_OUT_START, MBX_SIZE, 0x26u8, 1u8),
        (MBX_IN_START, MBX_SIZE, 0x22, 2),
        (OUTPUTS_START, rx_len, 0x64, 3),
        (INPUTS_START, tx_len, 0x20, 4),
    ] {
        push_u16(&mut sm, start);
        push_u16(&mut sm, len);
        sm.extend_from_slice(&[ctrl, 0, 1, kind]);
    }
    category(&mut v, cat::SYNC_MANAGER, &sm);
    // The default mapping, for a master that maps from the SII (SOEM without CoE PDO
    // assignment reads these).
    category(&mut v, cat::TXPDO, &tx.category());
    category(&mut v, cat::RXPDO, &rx.category());
    category(&mut v, cat::END, &[]);
    v.resize(2048, 0xFF);
    v
}
