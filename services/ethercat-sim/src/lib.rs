//! A CiA 402 drive emulator that answers real EtherCAT frames: the test partner of the EtherCAT
//! back-end. It is not a mock of the master: it implements one SubDevice at register level
//! ([`esc`]: register space, AL state machine, SyncManagers, FMMUs, working counters per
//! datagram, SII EEPROM ([`sii`]), SM watchdog), a CoE SDO server with an object dictionary
//! ([`coe`]), and behind it a CiA 402 drive in CST ([`backdrive_cia402::DriveStateMachine`])
//! driving a joint model ([`DrivePhysics`]; the loopback plant's joint A in the back-end).
//!
//! Replies carry the master's source MAC with the locally-administered bit set, as a real first
//! SubDevice does (ethercrab ignores frames from its own address); a frame is answered whatever
//! its source MAC. Distributed clocks are not supported: 0x0008 reports no DC and 0x1C32:04 no
//! DC sync mode. No frame and no configuration makes it panic ([`esc`]'s bounds and refusals,
//! `tests/fuzz.rs`).
//!
//! Fault injection ([`Inject`]): dropped frames, late frames (answered one frame later),
//! a wrong working counter, and a drive fault.

pub mod coe;
pub mod esc;
pub mod mailbox;
pub mod netns;
pub mod sdo;
pub mod sdo_info;
pub mod sii;
pub mod testing;
pub mod wire;

use backdrive_cia402::{obj, DriveStateMachine, Scaling};
use esc::{al, Esc};

/// EtherType of EtherCAT.
pub const ETHERTYPE: u16 = 0x88A4;
/// Largest frame handled.
pub const MAX_FRAME: usize = 1514;

/// The joint behind the drive: the emulator applies the drive's torque and reads the encoder.
pub trait DrivePhysics {
    /// Integrates cycle `k` (one period) with motor torque `tau_m_nm`.
    fn step(&mut self, k: u64, tau_m_nm: f64);
    /// Motor angle (rad).
    fn motor_angle_rad(&self) -> f64;
    /// Motor speed (rad/s).
    fn motor_speed_rad_s(&self) -> f64;
    /// Joint torque (Nm, link side), for the optional joint-torque channel.
    fn joint_torque_nm(&self) -> f64;
}

/// The loopback plant's joint (A) behind the drive: the same physics as the loopback back-end.
impl DrivePhysics for plant::process::LoopbackPlant {
    fn step(&mut self, k: u64, tau_m_nm: f64) {
        self.advance(k, tau_m_nm);
    }
    fn motor_angle_rad(&self) -> f64 {
        plant::process::LoopbackPlant::motor_angle_rad(self)
    }
    fn motor_speed_rad_s(&self) -> f64 {
        self.joint.state().omega_m_rad_s
    }
    fn joint_torque_nm(&self) -> f64 {
        self.joint.tau_t_nm()
    }
}

/// A still joint (for protocol tests).
#[derive(Debug, Default, Clone, Copy)]
pub struct NoPhysics;

impl DrivePhysics for NoPhysics {
    fn step(&mut self, _k: u64, _tau_m_nm: f64) {}
    fn motor_angle_rad(&self) -> f64 {
        0.0
    }
    fn motor_speed_rad_s(&self) -> f64 {
        0.0
    }
    fn joint_torque_nm(&self) -> f64 {
        0.0
    }
}

/// Faults to inject into the next frames.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Inject {
    /// Frames to drop (no reply).
    pub drop_frames: u32,
    /// Frames whose reply is held back and sent after the next frame's (late).
    pub late_frames: u32,
    /// Frames whose logical datagrams' working counter is off by one.
    pub wrong_wkc_frames: u32,
    /// A drive fault (0x603F error code) to raise at the next frame.
    pub drive_fault: Option<u16>,
}

/// Counters of what the emulator did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SimStats {
    pub frames: u64,
    pub datagrams: u64,
    pub dropped: u64,
    pub late: u64,
    pub wrong_wkc: u64,
    pub sdo_requests: u64,
    /// Drive periods not integrated because the frames stopped for longer than
    /// [`MAX_CATCH_UP_PERIODS`] ([`Emulator::step_to`]).
    pub periods_skipped: u64,
}

/// The most periods [`Emulator::step_to`] integrates at one cyclic frame (100 ms at 0.5 ms, the
/// default SM watchdog time): after a longer silence the joint resumes from where it was.
pub const MAX_CATCH_UP_PERIODS: u64 = 200;

/// The drive emulator.
pub struct Emulator<P: DrivePhysics> {
    pub esc: Esc,
    pub od: coe::Dictionary,
    pub drive: DriveStateMachine,
    pub physics: P,
    pub scaling: Scaling,
    /// Joint torque per count of the joint-torque channel 0x2001.
    pub joint_torque_nm_per_count: f64,
    pub inject: Inject,
    pub stats: SimStats,
    mailbox: mailbox::Mailbox,
    late: Option<([u8; MAX_FRAME], usize)>,
    /// The torque the drive applies now (‰).
    applied_permille: i16,
    /// Unwrapped position counts (0x6064 is their low 32 bits).
    position_offset_counts: i64,
    /// The drive's period (ns): the physics integrates whole periods of it ([`Emulator::step_to`]).
    pub period_ns: u64,
    /// The ESC time up to which the joint has been integrated, and the periods integrated.
    integrated_to_ns: Option<u64>,
    periods: u64,
}

impl<P: DrivePhysics> Emulator<P> {
    pub fn new(identity: sii::Identity, scaling: Scaling, physics: P) -> Self {
        let od = coe::Dictionary::new(identity.vendor_id, identity.product_code, scaling.rated_torque_mnm());
        let rx = od.pdo_bytes(obj::SM2_ASSIGN) as u16;
        let tx = od.pdo_bytes(obj::SM3_ASSIGN) as u16;
        let typed = |m: &[u32]| -> Vec<(u32, u16)> {
            m.iter().map(|&m| (m, od.entry((m >> 16) as u16, (m >> 8) as u8).map_or(0, |e| e.dtype))).collect()
        };
        let (rx_map, tx_map) = (typed(&coe::RXPDO), typed(&coe::TXPDO));
        let rx_pdo = sii::Pdo { index: obj::RXPDO_MAP, sm: 2, entries: &rx_map };
        let tx_pdo = sii::Pdo { index: obj::TXPDO_MAP, sm: 3, entries: &tx_map };
        let mut esc = Esc::new(sii::image(identity, rx_pdo, tx_pdo));
        esc.expected_outputs = rx;
        esc.expected_inputs = tx;
        let mut e = Emulator {
            esc,
            od,
            drive: DriveStateMachine::new(),
            physics,
            scaling,
            joint_torque_nm_per_count: 0.01,
            inject: Inject::default(),
            stats: SimStats::default(),
            mailbox: mailbox::Mailbox::default(),
            late: None,
            applied_permille: 0,
            position_offset_counts: 0,
            period_ns: 500_000,
            integrated_to_ns: None,
            periods: 0,
        };
        e.refresh_inputs();
        e
    }

    /// The torque the drive applies (Nm): the target while operation is enabled, else 0.
    pub fn applied_torque_nm(&self) -> f64 {
        self.scaling.permille_to_torque_nm(self.applied_permille)
    }

    /// The drive and its joint up to the ESC time `now_ns` (a cyclic frame's arrival): the
    /// joint integrates as many whole periods ([`Emulator::period_ns`]) as the time since the
    /// last call covers (the remainder carries over; at most [`MAX_CATCH_UP_PERIODS`]), so it
    /// moves by the real time between frames, not by one period per frame. The first call only
    /// sets the start. Returns the periods integrated.
    pub fn step_to(&mut self, now_ns: u64) -> u64 {
        let from = *self.integrated_to_ns.get_or_insert(now_ns);
        let p = self.period_ns.max(1);
        let due = now_ns.saturating_sub(from) / p;
        let n = due.min(MAX_CATCH_UP_PERIODS);
        self.stats.periods_skipped += due - n;
        self.integrated_to_ns = Some(if n < due { now_ns } else { from + n * p });
        if n == 0 {
            self.esc.set_time_ns(now_ns);
        }
        for _ in 0..n {
            self.periods += 1;
            self.step(self.periods, now_ns);
        }
        n
    }

    /// One period of the drive and its joint: the emulator's clock moves to `now_ns` (the SM
    /// watchdog), the joint integrates cycle `k` with the applied torque (the simulated clock,
    /// where a frame is one period by construction; on a real network [`Emulator::step_to`]).
    pub fn step(&mut self, k: u64, now_ns: u64) {
        self.esc.set_time_ns(now_ns);
        if self.esc.al_state() != al::OP && self.drive.torque_enabled() {
            // Leaving OP (the watchdog, or the master) takes the drive out of operation: a
            // communication fault (0x8130: heartbeat/watchdog).
            self.drive.fault(0x8130);
        }
        self.drive.tick();
        self.applied_permille = self.target_permille();
        let tau = self.applied_torque_nm();
        self.physics.step(k, tau);
        self.refresh_inputs();
    }

    /// The drive's state into the object dictionary and the inputs buffer (SM3).
    fn refresh_inputs(&mut self) {
        let counts = self.scaling.rad_to_counts(self.physics.motor_angle_rad()) + self.position_offset_counts;
        let vel = self.scaling.rad_s_to_velocity(self.physics.motor_speed_rad_s());
        let jt = (self.physics.joint_torque_nm() / self.joint_torque_nm_per_count).round() as i32;
        self.od.set(obj::STATUSWORD, 0, self.drive.statusword() as u32);
        self.od.set(obj::MODES_OF_OPERATION_DISPLAY, 0, self.drive.mode_display() as u8 as u32);
        self.od.set(obj::POSITION_ACTUAL, 0, counts as i32 as u32);
        self.od.set(obj::VELOCITY_ACTUAL, 0, vel as u32);
        self.od.set(obj::TORQUE_ACTUAL, 0, self.applied_permille as u16 as u32);
        self.od.set(obj::ERROR_CODE, 0, self.drive.error_code() as u32);
        // 0x1001 bit 0: generic error, while the drive reports an error code.
        self.od.set(coe::ERROR_REGISTER, 0, (self.drive.error_code() != 0) as u32);
        self.od.set(coe::JOINT_TORQUE, 0, jt as u32);
        let mut map = [0u32; coe::MAP_SLOTS as usize];
        let n = self.od.mapping(obj::SM3_ASSIGN, &mut map);
        let mut a = sii::INPUTS_START as usize;
        for m in &map[..n] {
            let bytes = (*m & 0xFF) as usize / 8;
            let v = self.od.get((*m >> 16) as u16, (*m >> 8) as u8).to_le_bytes();
            self.esc.mem[a..a + bytes].copy_from_slice(&v[..bytes]);
            a += bytes;
        }
    }

    /// The outputs buffer (SM2) into the dictionary and the drive.
    fn take_outputs(&mut self) {
        let mut map = [0u32; coe::MAP_SLOTS as usize];
        let n = self.od.mapping(obj::SM2_ASSIGN, &mut map);
        let mut a = sii::OUTPUTS_START as usize;
        for m in &map[..n] {
            let bytes = (*m & 0xFF) as usize / 8;
            let mut v = [0u8; 4];
            v[..bytes].copy_from_slice(&self.esc.mem[a..a + bytes]);
            self.od.set((*m >> 16) as u16, (*m >> 8) as u8, u32::from_le_bytes(v));
            a += bytes;
        }
        self.drive.set_mode(self.od.get(obj::MODES_OF_OPERATION, 0) as u8 as i8);
        self.drive.controlword(self.od.get(obj::CONTROLWORD, 0) as u16);
        // Enable operation takes effect in this cycle's output stage.
        self.applied_permille = self.target_permille();
    }

    /// The torque to apply (‰): the target 0x6071 limited to ± 0x6072 while operation is
    /// enabled, else 0.
    fn target_permille(&self) -> i16 {
        if !self.drive.torque_enabled() {
            return 0;
        }
        let max = self.od.get(coe::MAX_TORQUE, 0).min(i16::MAX as u32) as i16;
        (self.od.get(obj::TARGET_TORQUE, 0) as u16 as i16).clamp(-max, max)
    }

    /// The mailbox's application: once SM1 is free, the request waiting in SM0 is answered (a
    /// new request drops the fragments still owed), else the next fragment owed goes out. A
    /// request that arrives while the master has not read the last reply waits in SM0 (which
    /// refuses further writes meanwhile, as an ESC's full mailbox does).
    fn serve_mailbox(&mut self) {
        self.mailbox.sync_epoch(self.esc.mailbox_epoch());
        if !self.esc.mailbox_in_free() {
            return;
        }
        const MAX: usize = esc::MBX_MAX_SIZE as usize;
        let cap = self.esc.mailbox_in_len().min(MAX);
        let mut resp = [0u8; MAX];
        let n = if self.esc.mailbox_request_pending() {
            let mut req = [0u8; MAX];
            let Some(len) = self.esc.take_mailbox_request(&mut req) else { return };
            let preop = self.esc.al_state() == al::PREOP;
            self.stats.sdo_requests += 1;
            let n = self.mailbox.serve(&mut self.od, preop, &req[..len], &mut resp[..cap]);
            // The PDO mapping may have changed: the SyncManagers must match it.
            self.esc.expected_outputs = self.od.pdo_bytes(obj::SM2_ASSIGN) as u16;
            self.esc.expected_inputs = self.od.pdo_bytes(obj::SM3_ASSIGN) as u16;
            self.drive.set_mode(self.od.get(obj::MODES_OF_OPERATION, 0) as u8 as i8);
            n
        } else if self.mailbox.owes() {
            self.mailbox.next_fragment(&self.od, &mut resp[..cap])
        } else {
            0
        };
        if n > 0 {
            self.esc.put_mailbox_reply(&resp[..n]);
        }
    }

    /// Answers one Ethernet frame (`frame`) into `reply`; returns the reply's length, 0 for
    /// no reply (not EtherCAT, or dropped). A late frame's reply comes after the next frame's
    /// ([`Emulator::take_late`]).
    pub fn process(&mut self, frame: &[u8], reply: &mut [u8]) -> usize {
        if frame.len() < 16
            || u16::from_be_bytes([frame[12], frame[13]]) != ETHERTYPE
            || frame.len() > reply.len()
            || frame.len() > MAX_FRAME
        {
            return 0;
        }
        self.stats.frames += 1;
        if let Some(code) = self.inject.drive_fault.take() {
            // Raised just before this frame: its inputs already show it.
            self.drive.fault(code);
            self.applied_permille = 0;
            self.refresh_inputs();
        }
        let n = frame.len();
        reply[..n].copy_from_slice(frame);
        // Source MAC: the master's with the locally-administered bit (bit 1 of byte 0).
        reply[6..12].copy_from_slice(&frame[6..12]);
        reply[6] |= 0x02;
        let hdr = u16::from_le_bytes([frame[14], frame[15]]);
        let ecat_len = (hdr & 0x07FF) as usize;
        let wrong_wkc = self.inject.wrong_wkc_frames > 0;
        let mut off = 16;
        let end = (16 + ecat_len).min(n);
        let mut any_logical = false;
        while off + 12 <= end {
            let command = reply[off];
            let mut adp = u16::from_le_bytes([reply[off + 2], reply[off + 3]]);
            let ado = u16::from_le_bytes([reply[off + 4], reply[off + 5]]);
            let lenf = u16::from_le_bytes([reply[off + 6], reply[off + 7]]);
            let len = (lenf & 0x07FF) as usize;
            let more = lenf & 0x8000 != 0;
            let (d0, d1) = (off + 10, off + 10 + len);
            if d1 + 2 > end {
                break;
            }
            let mut wkc = u16::from_le_bytes([reply[d1], reply[d1 + 1]]);
            let ev = self.esc.datagram(command, &mut adp, ado, &mut reply[d0..d1], &mut wkc);
            self.stats.datagrams += 1;
            if matches!(command, esc::cmd::LRD | esc::cmd::LWR | esc::cmd::LRW) {
                any_logical = true;
                if wrong_wkc {
                    wkc = wkc.wrapping_sub(1);
                }
            }
            reply[off + 2..off + 4].copy_from_slice(&adp.to_le_bytes());
            reply[d1..d1 + 2].copy_from_slice(&wkc.to_le_bytes());
            if ev.outputs_written && self.esc.al_state() == al::OP {
                self.take_outputs();
            }
            if ev.mailbox_written || ev.mailbox_read {
                self.serve_mailbox();
            }
            // Reads of later datagrams in the frame see the drive's new state.
            self.refresh_inputs();
            off = d1 + 2;
            if !more {
                break;
            }
        }
        if wrong_wkc && any_logical {
            self.inject.wrong_wkc_frames -= 1;
            self.stats.wrong_wkc += 1;
        }
        if self.inject.drop_frames > 0 {
            self.inject.drop_frames -= 1;
            self.stats.dropped += 1;
            return 0;
        }
        if self.inject.late_frames > 0 {
            self.inject.late_frames -= 1;
            self.stats.late += 1;
            let mut held = [0u8; MAX_FRAME];
            held[..n].copy_from_slice(&reply[..n]);
            self.late = Some((held, n));
            return 0;
        }
        n
    }

    /// The reply held back by a late-frame injection, if any.
    pub fn take_late(&mut self, reply: &mut [u8]) -> usize {
        match self.late.take() {
            Some((f, n)) => {
                reply[..n].copy_from_slice(&f[..n]);
                n
            }
            None => 0,
        }
    }
}

#[cfg(test)]
mod tests;
