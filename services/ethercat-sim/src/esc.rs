//! The EtherCAT SubDevice controller (ESC) at register level: the register space and process
//! RAM, the datagram commands with their working counters, the AL state machine, the
//! SyncManagers (mailbox and buffered), the FMMUs, the SII EEPROM interface and the SM
//! watchdog. One SubDevice; DC is not implemented (0x0008 reports no DC support).
//!
//! Every access is bounds-checked and refused the way an ESC refuses it (ETG.1000.4, the ESC
//! datasheets' SyncManager rules), never by a panic: an access entirely outside the register
//! space and the process RAM that 0x0006 declares is not counted; a write to the mailbox-out
//! (SM0) while it holds a request not yet taken, a read of the mailbox-in (SM1) while it is
//! empty, and an access against a mailbox's direction (reading SM0's buffer, writing SM1's) is
//! neither performed nor counted (working counter 0); a mailbox configuration outside
//! the process RAM, overlapping, or of a size outside [`MBX_MIN_SIZE`]..=[`MBX_MAX_SIZE`] is
//! refused at INIT → PRE-OP with AL status code 0x0016 and, written in PRE-OP or above, takes the
//! device back to INIT with the same code (the mailbox stops).

use crate::sii;

/// Registers (0x0000–0x0FFF) before the process RAM.
pub const REGISTERS: usize = 0x1000;
/// Process RAM (KiB) as register 0x0006 declares it: 0x1000–0x2FFF.
pub const RAM_KIB: usize = 8;
/// Size of the emulated register space + process RAM (bytes).
pub const MEMORY: usize = REGISTERS + RAM_KIB * 1024;
/// The mailbox sizes the device's application accepts (SM0/SM1 lengths, bytes): at least a
/// mailbox header and an SDO with a 4-byte name fragment (34, ETG's SSC `MIN_MBX_SIZE`), at
/// most what its buffers hold.
pub const MBX_MIN_SIZE: u16 = 34;
pub const MBX_MAX_SIZE: u16 = 512;

/// FMMUs and SyncManagers implemented (an ET1100's 8 each); the registers of further ones
/// (0x0680–0x06FF, 0x0840–0x08FF) and of the distributed clocks (0x0910–0x09FF, not
/// implemented; the port receive times 0x0900–0x090F are) are not there: an access entirely inside them is not counted in the working
/// counter, as the ESCs of ethercrab's captures do (`tests/captures.rs`).
pub const FMMUS: usize = 8;
pub const SYNC_MANAGERS: usize = 8;

/// Whether `len` bytes at `ado` lie entirely in register space this ESC does not implement, or
/// entirely beyond its process RAM (0x0006).
pub fn unimplemented(ado: usize, len: usize) -> bool {
    let (a, b) = (ado, ado + len);
    let inside = |lo: usize, hi: usize| a >= lo && b <= hi;
    len > 0
        && (inside(0x0600 + 16 * FMMUS, 0x0700)
            || inside(0x0800 + 8 * SYNC_MANAGERS, 0x0900)
            || inside(0x0910, 0x0A00)
            || a >= MEMORY)
}

/// Registers used here.
pub mod reg {
    pub const TYPE: u16 = 0x0000;
    pub const FMMU_COUNT: u16 = 0x0004;
    pub const SM_COUNT: u16 = 0x0005;
    pub const RAM_SIZE: u16 = 0x0006;
    pub const PORTS: u16 = 0x0007;
    pub const FEATURES: u16 = 0x0008;
    pub const STATION_ADDRESS: u16 = 0x0010;
    pub const STATION_ALIAS: u16 = 0x0012;
    pub const DL_STATUS: u16 = 0x0110;
    pub const AL_CONTROL: u16 = 0x0120;
    pub const AL_STATUS: u16 = 0x0130;
    pub const AL_STATUS_CODE: u16 = 0x0134;
    pub const PDI_CONTROL: u16 = 0x0140;
    pub const WATCHDOG_DIVIDER: u16 = 0x0400;
    pub const WATCHDOG_SM_TIME: u16 = 0x0420;
    pub const WATCHDOG_SM_STATUS: u16 = 0x0440;
    pub const SII_CONFIG: u16 = 0x0500;
    pub const SII_CONTROL: u16 = 0x0502;
    pub const SII_ADDRESS: u16 = 0x0504;
    pub const SII_DATA: u16 = 0x0508;
    pub const FMMU0: u16 = 0x0600;
    pub const SM0: u16 = 0x0800;
    pub const DC_RECEIVE_TIME: u16 = 0x0900;
}

/// AL states (0x0120/0x0130 low nibble).
pub mod al {
    pub const INIT: u8 = 1;
    pub const PREOP: u8 = 2;
    pub const BOOT: u8 = 3;
    pub const SAFEOP: u8 = 4;
    pub const OP: u8 = 8;
    pub const ERROR: u8 = 0x10;
}

/// AL status codes (0x0134).
pub mod al_code {
    pub const INVALID_STATE_CHANGE: u16 = 0x0011;
    pub const UNKNOWN_STATE: u16 = 0x0012;
    pub const BOOTSTRAP_UNSUPPORTED: u16 = 0x0013;
    pub const INVALID_MAILBOX_CONFIG: u16 = 0x0016;
    pub const SM_WATCHDOG: u16 = 0x001B;
    pub const INVALID_OUTPUT_CONFIG: u16 = 0x001D;
    pub const INVALID_INPUT_CONFIG: u16 = 0x001E;
}

/// EtherCAT commands.
pub mod cmd {
    pub const NOP: u8 = 0;
    pub const APRD: u8 = 1;
    pub const APWR: u8 = 2;
    pub const APRW: u8 = 3;
    pub const FPRD: u8 = 4;
    pub const FPWR: u8 = 5;
    pub const FPRW: u8 = 6;
    pub const BRD: u8 = 7;
    pub const BWR: u8 = 8;
    pub const BRW: u8 = 9;
    pub const LRD: u8 = 10;
    pub const LWR: u8 = 11;
    pub const LRW: u8 = 12;
    pub const ARMW: u8 = 13;
    pub const FRMW: u8 = 14;
}

/// What the ESC tells its application (the drive) after a datagram.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Events {
    /// The mailbox out (SM0) was written completely: a request to serve.
    pub mailbox_written: bool,
    /// The process-data outputs (SM2) were written.
    pub outputs_written: bool,
    /// The process-data inputs (SM3) were read.
    pub inputs_read: bool,
    /// The mailbox in (SM1) was read out: room for the next reply.
    pub mailbox_read: bool,
}

/// One ESC.
#[derive(Clone)]
pub struct Esc {
    pub mem: Vec<u8>,
    pub eeprom: Vec<u8>,
    al_state: u8,
    al_error: bool,
    al_code: u16,
    /// Mailbox in (SM1) holds an unread reply.
    mbx_in_full: bool,
    /// Mailbox out (SM0) holds a request the application has not taken yet.
    mbx_out_full: bool,
    mailbox_epoch: u32,
    /// Time of the last outputs write (ns of the emulator's clock) for the SM watchdog.
    last_outputs_ns: u64,
    now_ns: u64,
    /// The sizes the application expects on SM2/SM3 (from the PDO mapping).
    pub expected_outputs: u16,
    pub expected_inputs: u16,
    /// Watchdog trips (OP → SAFE-OP).
    pub watchdog_trips: u64,
}

fn le16(m: &[u8], a: u16) -> u16 {
    u16::from_le_bytes([m[a as usize], m[a as usize + 1]])
}

/// Whether the byte ranges `[a, a + n)` and `[b, b + m)` overlap.
fn overlap(a: usize, n: usize, b: usize, m: usize) -> bool {
    n > 0 && m > 0 && a < b + m && b < a + n
}

fn put16(m: &mut [u8], a: u16, v: u16) {
    m[a as usize..a as usize + 2].copy_from_slice(&v.to_le_bytes());
}

/// A SyncManager's configuration (0x0800 + 8·n).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sm {
    pub start: u16,
    pub len: u16,
    pub control: u8,
    pub enabled: bool,
}

impl Sm {
    /// The addresses the SyncManager guards, wherever they are.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start as usize..self.start as usize + self.len as usize
    }
    /// The buffer `[start, end)` if it lies in the process RAM.
    pub fn buffer(&self) -> Option<std::ops::Range<usize>> {
        let (a, b) = (self.start as usize, self.start as usize + self.len as usize);
        (self.len > 0 && a >= REGISTERS && b <= MEMORY).then_some(a..b)
    }
    /// Enabled as a mailbox (mode bits 1:0 = 10) of direction `write` (ECAT writes: bits 3:2 = 01).
    fn is_mailbox(&self, write: bool) -> bool {
        self.enabled && self.control & 0x0F == if write { 0x06 } else { 0x02 }
    }
}

impl Esc {
    pub fn new(eeprom: Vec<u8>) -> Self {
        let mut mem = vec![0u8; MEMORY];
        mem[reg::TYPE as usize] = 0x04; // ESC type (an ET1100-like ESC)
        mem[reg::TYPE as usize + 1] = 0x01;
        mem[reg::FMMU_COUNT as usize] = FMMUS as u8;
        mem[reg::SM_COUNT as usize] = SYNC_MANAGERS as u8;
        mem[reg::RAM_SIZE as usize] = RAM_KIB as u8;
        mem[reg::PORTS as usize] = 0x0F; // port 0 MII, ports 1–3 not implemented
        put16(&mut mem, reg::FEATURES, 0x0000); // no DC, no 64-bit DC
                                                // DL status: PDI operational (bit 0), port 0 link (bit 4), loop port 0 open with
                                                // communication (bit 9 communication on port 0), ports 1–3 closed (loop).
        put16(&mut mem, reg::DL_STATUS, 0x0001 | 0x0010 | 0x0200 | 0x0400 | 0x1000 | 0x4000);
        put16(&mut mem, reg::WATCHDOG_DIVIDER, 2498); // 100 µs units
        put16(&mut mem, reg::WATCHDOG_SM_TIME, 1000); // 100 ms
                                                      // SII: read 8 bytes per access (bit 6), EEPROM emulated by the PDI (bit 0 of 0x0500 = 0).
        put16(&mut mem, reg::SII_CONTROL, 0x0040);
        let mut esc = Esc {
            mem,
            eeprom,
            al_state: al::INIT,
            al_error: false,
            al_code: 0,
            mbx_in_full: false,
            mbx_out_full: false,
            mailbox_epoch: 0,
            last_outputs_ns: 0,
            now_ns: 0,
            expected_outputs: 0,
            expected_inputs: 0,
            watchdog_trips: 0,
        };
        esc.update_al_registers();
        esc
    }

    pub fn al_state(&self) -> u8 {
        self.al_state
    }

    pub fn al_code(&self) -> u16 {
        self.al_code
    }

    pub fn station_address(&self) -> u16 {
        le16(&self.mem, reg::STATION_ADDRESS)
    }

    pub fn sm(&self, n: u16) -> Sm {
        let a = reg::SM0 + 8 * n;
        Sm {
            start: le16(&self.mem, a),
            len: le16(&self.mem, a + 2),
            control: self.mem[a as usize + 4],
            enabled: self.mem[a as usize + 6] & 1 != 0,
        }
    }

    fn update_al_registers(&mut self) {
        let s = self.al_state | if self.al_error { al::ERROR } else { 0 };
        put16(&mut self.mem, reg::AL_STATUS, s as u16);
        put16(&mut self.mem, reg::AL_STATUS_CODE, self.al_code);
        // SM1 status (0x080D) bit 3: mailbox full; SM0 status (0x0805): empty after a write is
        // consumed at once.
        let st1 = (reg::SM0 + 8 + 5) as usize;
        self.mem[st1] = if self.mbx_in_full { 0x08 } else { 0x00 };
        self.mem[(reg::SM0 + 5) as usize] = if self.mbx_out_full { 0x08 } else { 0x00 };
    }

    fn fail(&mut self, code: u16) {
        self.al_error = true;
        self.al_code = code;
    }

    /// A write to AL control: the requested transition, checked as an ESC's application does.
    fn al_request(&mut self) {
        let c = self.mem[reg::AL_CONTROL as usize];
        let (req, ack) = (c & 0x0F, c & 0x10 != 0);
        if ack {
            self.al_error = false;
            self.al_code = 0;
        }
        if self.al_error && !ack {
            return; // an error must be acknowledged first
        }
        let cur = self.al_state;
        let next = match req {
            al::INIT => Ok(al::INIT),
            al::BOOT => Err(al_code::BOOTSTRAP_UNSUPPORTED),
            al::PREOP if matches!(cur, al::INIT | al::PREOP | al::SAFEOP | al::OP) => {
                if cur == al::INIT && !self.mailbox_config_ok() {
                    Err(al_code::INVALID_MAILBOX_CONFIG)
                } else {
                    Ok(al::PREOP)
                }
            }
            al::SAFEOP if matches!(cur, al::PREOP | al::SAFEOP | al::OP) => {
                if cur == al::PREOP {
                    self.process_data_config().map(|_| al::SAFEOP)
                } else {
                    Ok(al::SAFEOP)
                }
            }
            al::OP if matches!(cur, al::SAFEOP | al::OP) => {
                // Entering OP arms the watchdog from now.
                self.last_outputs_ns = self.now_ns;
                Ok(al::OP)
            }
            al::PREOP | al::SAFEOP | al::OP => Err(al_code::INVALID_STATE_CHANGE),
            _ => Err(al_code::UNKNOWN_STATE),
        };
        match next {
            Ok(s) => self.al_state = s,
            Err(code) => self.fail(code),
        }
        if self.al_state == al::INIT {
            self.reset_mailbox();
        }
    }

    /// Both mailboxes empty (INIT, or a new mailbox configuration).
    fn reset_mailbox(&mut self) {
        self.mbx_in_full = false;
        self.mbx_out_full = false;
        self.mailbox_epoch = self.mailbox_epoch.wrapping_add(1);
    }

    /// Counts the mailbox resets (INIT, a new SM0/SM1 configuration): the application drops
    /// what it still owed the old mailbox.
    pub fn mailbox_epoch(&self) -> u32 {
        self.mailbox_epoch
    }

    /// SM0/SM1 as a mailbox the application can run: enabled in mailbox mode (SM0 written by
    /// the master, SM1 read), each in the process RAM with a length in
    /// [`MBX_MIN_SIZE`]..=[`MBX_MAX_SIZE`], not overlapping. The SII's (0x1000/128, 0x1080/128)
    /// is one; a master may move and resize them (SOEM's `amend_mbx`).
    pub fn mailbox_config_ok(&self) -> bool {
        let (out, inp) = (self.sm(0), self.sm(1));
        let size_ok = |s: &Sm| (MBX_MIN_SIZE..=MBX_MAX_SIZE).contains(&s.len);
        match (out.buffer(), inp.buffer()) {
            (Some(o), Some(i)) => {
                out.is_mailbox(true)
                    && inp.is_mailbox(false)
                    && size_ok(&out)
                    && size_ok(&inp)
                    && !overlap(o.start, o.len(), i.start, i.len())
            }
            _ => false,
        }
    }

    /// SM0 or SM1 was rewritten: a new mailbox. In PRE-OP and above an invalid one takes the
    /// device back to INIT with 0x0016, as the application stops its mailbox.
    fn mailbox_reconfigured(&mut self) {
        self.reset_mailbox();
        if self.al_state != al::INIT && !self.mailbox_config_ok() {
            self.al_state = al::INIT;
            self.fail(al_code::INVALID_MAILBOX_CONFIG);
        }
    }

    /// SM2/SM3 as the PDO mapping needs them (buffered; lengths equal to the mapped bytes).
    fn process_data_config(&self) -> Result<(), u16> {
        let (o, i) = (self.sm(2), self.sm(3));
        if self.expected_outputs > 0
            && !(o.enabled
                && o.start == sii::OUTPUTS_START
                && o.len == self.expected_outputs
                && o.control & 0x0F == 0x04)
        {
            return Err(al_code::INVALID_OUTPUT_CONFIG);
        }
        if self.expected_inputs > 0
            && !(i.enabled && i.start == sii::INPUTS_START && i.len == self.expected_inputs && i.control & 0x0F == 0x00)
        {
            return Err(al_code::INVALID_INPUT_CONFIG);
        }
        Ok(())
    }

    /// The SII control register was written: serve a read command (bit 8).
    fn sii_command(&mut self) {
        let c = le16(&self.mem, reg::SII_CONTROL);
        if c & 0x0100 != 0 {
            let word = u32::from_le_bytes(
                self.mem[reg::SII_ADDRESS as usize..reg::SII_ADDRESS as usize + 4].try_into().unwrap(),
            ) as usize;
            for i in 0..8 {
                let b = self.eeprom.get(word * 2 + i).copied().unwrap_or(0xFF);
                self.mem[reg::SII_DATA as usize + i] = b;
            }
        }
        // Done at once: not busy (bit 15), no error bits, 8-byte reads (bit 6).
        put16(&mut self.mem, reg::SII_CONTROL, 0x0040);
    }

    /// Advances the ESC's clock; in OP, outputs older than the SM watchdog's time drop the
    /// device to SAFE-OP with error 0x001B.
    pub fn set_time_ns(&mut self, now_ns: u64) {
        self.now_ns = now_ns;
        if self.al_state == al::OP && self.watchdog_ns() > 0 && now_ns > self.last_outputs_ns + self.watchdog_ns() {
            self.al_state = al::SAFEOP;
            self.fail(al_code::SM_WATCHDOG);
            self.watchdog_trips += 1;
            self.mem[reg::WATCHDOG_SM_STATUS as usize] = 0; // expired
            self.update_al_registers();
        }
    }

    /// The SM watchdog's time (ns): (divider + 2) × 40 ns × 0x0420.
    pub fn watchdog_ns(&self) -> u64 {
        (le16(&self.mem, reg::WATCHDOG_DIVIDER) as u64 + 2) * 40 * le16(&self.mem, reg::WATCHDOG_SM_TIME) as u64
    }

    /// Register writes the ESC does not take from the master (read-only registers).
    fn writable(a: usize) -> bool {
        !(a < 0x0010
            || (0x0110..0x0112).contains(&a)
            || (0x0130..0x0136).contains(&a)
            || (0x0508..0x0510).contains(&a)
            || (0x0440..0x0442).contains(&a)
            || a == (reg::SM0 + 5) as usize
            || a == (reg::SM0 + 8 + 5) as usize
            || a >= MEMORY)
    }

    /// Reads `data.len()` bytes at `ado` into `data` (OR-ing for a broadcast read); false (not
    /// read, not counted) for a read of the mailbox-in buffer while it is empty.
    fn read(&mut self, ado: usize, data: &mut [u8], or: bool, ev: &mut Events) -> bool {
        let end = ado + data.len();
        let mbx_in = self.sm(1);
        let in_buf = Some(mbx_in.range()).filter(|_| mbx_in.is_mailbox(false));
        if let Some(b) = &in_buf {
            if !self.mbx_in_full && overlap(ado, data.len(), b.start, b.len()) {
                return false;
            }
        }
        // The mailbox-out buffer is the master's to write, not to read.
        let mbx_out = self.sm(0);
        if let Some(b) = Some(mbx_out.range()).filter(|_| mbx_out.is_mailbox(true)) {
            if overlap(ado, data.len(), b.start, b.len()) {
                return false;
            }
        }
        for (i, d) in data.iter_mut().enumerate() {
            let v = self.mem.get(ado + i).copied().unwrap_or(0);
            *d = if or { *d | v } else { v };
        }
        if let Some(b) = in_buf {
            if self.mbx_in_full && !b.is_empty() && (ado..end).contains(&(b.end - 1)) {
                self.mbx_in_full = false; // reading the last byte empties the mailbox
                ev.mailbox_read = true;
                self.update_al_registers();
            }
        }
        let inputs = self.sm(3);
        if inputs.enabled && overlap(ado, data.len(), inputs.start as usize, inputs.len as usize) {
            ev.inputs_read = true;
        }
        true
    }

    /// Writes `data` at `ado`; false (not written, not counted) for a write to the mailbox-out
    /// buffer while it holds a request not yet taken.
    fn write(&mut self, ado: usize, data: &[u8], ev: &mut Events) -> bool {
        let mbx_out = self.sm(0);
        let out_buf = Some(mbx_out.range()).filter(|_| mbx_out.is_mailbox(true));
        if let Some(b) = &out_buf {
            if self.mbx_out_full && overlap(ado, data.len(), b.start, b.len()) {
                return false;
            }
        }
        // The mailbox-in buffer is the master's to read, not to write.
        let mbx_in = self.sm(1);
        if let Some(b) = Some(mbx_in.range()).filter(|_| mbx_in.is_mailbox(false)) {
            if overlap(ado, data.len(), b.start, b.len()) {
                return false;
            }
        }
        let sm_regs = reg::SM0 as usize..reg::SM0 as usize + 16;
        let mut old_mbx = [0u8; 16];
        old_mbx.copy_from_slice(&self.mem[sm_regs.clone()]);
        for (i, d) in data.iter().enumerate() {
            if Self::writable(ado + i) {
                self.mem[ado + i] = *d;
            }
        }
        let touches = |a: usize, n: usize| overlap(ado, data.len(), a, n);
        if touches(reg::AL_CONTROL as usize, 2) {
            self.al_request();
        }
        if touches(reg::SII_CONTROL as usize, 2) {
            self.sii_command();
        }
        if self.mem[sm_regs] != old_mbx {
            self.mailbox_reconfigured();
        } else if let Some(b) = out_buf {
            // The last byte written completes the request (the mailbox runs from PRE-OP on).
            if self.al_state != al::INIT && !b.is_empty() && (ado..ado + data.len()).contains(&(b.end - 1)) {
                self.mbx_out_full = true;
                ev.mailbox_written = true;
            }
        }
        let outputs = self.sm(2);
        if outputs.enabled && touches(outputs.start as usize, outputs.len as usize) {
            ev.outputs_written = true;
            self.last_outputs_ns = self.now_ns;
            self.mem[reg::WATCHDOG_SM_STATUS as usize] = 1;
        }
        self.update_al_registers();
        true
    }

    /// Whether SM1 can take a reply (the mailbox runs and the last one was read).
    pub fn mailbox_in_free(&self) -> bool {
        self.al_state != al::INIT && !self.mbx_in_full && self.mailbox_config_ok()
    }

    /// Puts a mailbox reply into SM1 (at most its length) and marks it full; false if SM1 is
    /// not free ([`Esc::mailbox_in_free`]).
    pub fn put_mailbox_reply(&mut self, reply: &[u8]) -> bool {
        let sm = self.sm(1);
        let (true, Some(b)) = (self.mailbox_in_free(), sm.buffer()) else { return false };
        let n = reply.len().min(b.len());
        self.mem[b.start..b.start + n].copy_from_slice(&reply[..n]);
        self.mem[b.start + n..b.end].fill(0);
        self.mbx_in_full = true;
        self.update_al_registers();
        true
    }

    /// The request in the mailbox out (SM0), if one is there, copied into `out` (at most its
    /// length); the mailbox is empty again afterwards. Returns the request's length.
    pub fn take_mailbox_request(&mut self, out: &mut [u8]) -> Option<usize> {
        let sm = self.sm(0);
        let b = sm.buffer().filter(|_| self.mbx_out_full && self.mailbox_config_ok())?;
        let n = b.len().min(out.len());
        out[..n].copy_from_slice(&self.mem[b.start..b.start + n]);
        self.mbx_out_full = false;
        self.update_al_registers();
        Some(n)
    }

    /// Whether a request waits in SM0.
    pub fn mailbox_request_pending(&self) -> bool {
        self.mbx_out_full
    }

    /// The mailbox-in SyncManager's length (the largest reply), 0 if no mailbox runs.
    pub fn mailbox_in_len(&self) -> usize {
        if self.mailbox_config_ok() {
            self.sm(1).len as usize
        } else {
            0
        }
    }

    /// The FMMUs: (logical start, length, physical start, type: 1 read, 2 write, active) of
    /// each one.
    fn fmmus(&self) -> [(u32, u16, u16, u8, bool); FMMUS] {
        let mut out = [(0, 0, 0, 0, false); FMMUS];
        for (n, o) in out.iter_mut().enumerate() {
            let a = reg::FMMU0 as usize + 16 * n;
            let m = &self.mem;
            *o = (
                u32::from_le_bytes([m[a], m[a + 1], m[a + 2], m[a + 3]]),
                le16(m, a as u16 + 4),
                le16(m, a as u16 + 8),
                m[a + 11],
                m[a + 12] & 1 != 0,
            );
        }
        out
    }

    /// Processes one datagram in place (`data`, its working counter `wkc`); `adp` is the
    /// position/station field (updated for auto-increment and broadcast commands).
    pub fn datagram(&mut self, command: u8, adp: &mut u16, ado: u16, data: &mut [u8], wkc: &mut u16) -> Events {
        let mut ev = Events::default();
        let logical = (*adp as u32) | ((ado as u32) << 16);
        match command {
            cmd::NOP => {}
            cmd::APRD | cmd::APWR | cmd::APRW | cmd::ARMW => {
                let me = *adp == 0;
                *adp = adp.wrapping_add(1);
                if me {
                    self.rw(command, ado, data, wkc, false, &mut ev);
                }
            }
            cmd::FPRD | cmd::FPWR | cmd::FPRW | cmd::FRMW => {
                if *adp == self.station_address() {
                    self.rw(command, ado, data, wkc, false, &mut ev);
                }
            }
            cmd::BRD | cmd::BWR | cmd::BRW => {
                *adp = adp.wrapping_add(1);
                self.rw(command, ado, data, wkc, true, &mut ev);
            }
            cmd::LRD | cmd::LWR | cmd::LRW => self.logical(command, logical, data, wkc, &mut ev),
            _ => {}
        }
        ev
    }

    /// Register access: +1 for a read, +1 for a write, +3 for a read-write of both (a part the
    /// ESC refuses is not counted). The counter wraps as the ESC's 16-bit adder does.
    fn rw(&mut self, command: u8, ado: u16, data: &mut [u8], wkc: &mut u16, broadcast: bool, ev: &mut Events) {
        let ado = ado as usize;
        if unimplemented(ado, data.len()) {
            return; // no such registers: not read, not written, not counted
        }
        let add = match command {
            cmd::APRD | cmd::FPRD | cmd::BRD | cmd::ARMW | cmd::FRMW => {
                // The addressed device of a read-multiple-write reads (the others would write).
                self.read(ado, data, broadcast, ev) as u16
            }
            cmd::APWR | cmd::FPWR | cmd::BWR => self.write(ado, data, ev) as u16,
            cmd::APRW | cmd::FPRW | cmd::BRW => {
                let mut old = [0u8; crate::MAX_FRAME];
                let old = &mut old[..data.len().min(crate::MAX_FRAME)];
                let read = self.read(ado, old, false, ev);
                let wrote = self.write(ado, data, ev);
                if read {
                    data[..old.len()].copy_from_slice(old);
                }
                read as u16 + 2 * wrote as u16
            }
            _ => 0,
        };
        *wkc = wkc.wrapping_add(add);
    }

    /// LRD/LWR/LRW through the FMMUs: +1 if a read FMMU matched, +2 (LRW) or +1 (LWR) if a
    /// write FMMU did (outputs only in OP). Outside SAFE-OP/OP the process-data FMMUs do not
    /// respond (as an ESC whose SyncManagers 2/3 are disabled by the application). Addresses are
    /// computed wide: an FMMU or a datagram reaching past 4 GiB or 64 KiB touches nothing there.
    fn logical(&mut self, command: u8, start: u32, data: &mut [u8], wkc: &mut u16, ev: &mut Events) {
        let (mut read, mut wrote) = (false, false);
        let pd_ok = matches!(self.al_state, al::SAFEOP | al::OP);
        let start = start as u64;
        for (lstart, len, phys, kind, active) in self.fmmus() {
            if !active || len == 0 {
                continue;
            }
            let (lstart, len) = (lstart as u64, len as u64);
            let (a, b) = (start.max(lstart), (start + data.len() as u64).min(lstart + len));
            if a >= b {
                continue;
            }
            let frame = (a - start) as usize..(b - start) as usize;
            let p0 = phys as usize + (a - lstart) as usize;
            let is_pd = p0 >= sii::OUTPUTS_START as usize;
            if is_pd && !pd_ok {
                continue;
            }
            if kind & 0x01 != 0 && command != cmd::LWR {
                read |= self.read(p0, &mut data[frame.clone()], false, ev);
            }
            if kind & 0x02 != 0 && command != cmd::LRD && (self.al_state == al::OP || !is_pd) {
                // SAFE-OP: the application keeps the outputs SyncManager deactivated (0x0807
                // bit 0): the outputs are neither taken nor counted.
                wrote |= self.write(p0, &data[frame], ev);
            }
        }
        let add = read as u16
            + if wrote {
                if command == cmd::LRW {
                    2
                } else {
                    1
                }
            } else {
                0
            };
        *wkc = wkc.wrapping_add(add);
    }
}
