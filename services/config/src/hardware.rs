//! `[hardware]`: which back-end the sensor-reader's registers come from and the actuator-writer's
//! commands go to, and the EtherCAT drive's identity and scaling.
//!
//! * `backend = "loopback"` (the default): the loopback plant process (`services/plant`) is the
//!   hardware; nothing else is read.
//! * `backend = "ethercat"`: a CiA 402 drive in cyclic synchronous torque mode (CST) on an
//!   EtherCAT segment; `[hardware.ethercat]` names the interface, the drive's identity (start-up
//!   refuses any other device) and the scaling of its objects to the pipeline's SI units.

use serde::{Deserialize, Serialize};

/// The hardware back-end of the sensor-reader and actuator-writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The loopback plant (simulated joint A or B) over the pipeline's register topics.
    #[default]
    Loopback,
    /// A CiA 402 drive over EtherCAT (ethercrab), or its emulator on the simulated clock.
    Ethercat,
}

/// `[hardware]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HardwareConfig {
    pub backend: Backend,
    /// Required with `backend = "ethercat"`, refused otherwise (a forgotten switch).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ethercat: Option<EthercatConfig>,
}

/// An optional joint-torque sensor read through the drive (a manufacturer-specific object in
/// the TxPDO, e.g. an analogue input or a strain-gauge channel).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointTorqueChannel {
    /// Object index of the channel (0x2000..=0x5FFF: manufacturer-specific), a 32-bit signed
    /// value.
    pub index: u32,
    /// Sub-index of the object.
    #[serde(default)]
    pub subindex: u32,
    /// Joint torque per count (Nm, link side).
    pub nm_per_count: f64,
}

/// `[hardware.ethercat]`: one SubDevice, a CiA 402 drive in CST.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EthercatConfig {
    /// The network interface of the segment (`enp2s0`); on the simulated clock the emulator is
    /// used and the interface is not opened.
    pub interface: String,
    /// The drive's vendor id (SII and 0x1018:01); start-up refuses another.
    pub vendor_id: u32,
    /// The drive's product code (SII and 0x1018:02); start-up refuses another.
    pub product_code: u32,
    /// Counts of position actual 0x6064 per revolution of the shaft its encoder measures.
    pub encoder_counts_per_rev: u32,
    /// Motor revolutions per revolution of the shaft 0x6064 measures: 1 for a motor-side
    /// encoder (the usual case), the joint's gear ratio for a link-side one.
    pub gear_ratio: f64,
    /// The motor's rated torque (Nm), the unit of 0x6071/0x6077 (per mille of it); the drive's
    /// 0x6076 (mNm) is checked against it at start-up.
    pub rated_torque_nm: f64,
    /// Optional joint-torque channel (the estimator's τ_t); without it the Torque Encoder
    /// registers stay zero and flagged channels must not be relied on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joint_torque: Option<JointTorqueChannel>,
    /// Test hook, simulated clock only: a fault the drive emulator injects mid-run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim_fault: Option<SimFault>,
    /// Real time: the longest the cycle waits for its process-data reply (µs). The frame goes out
    /// at `plant.deadline_us` into the period, so `plant.deadline_us + reply_budget_us` must be
    /// within the period: the wait ends by the next cycle's release. A reply not back by then
    /// leaves the cycle without fresh inputs (`extra.ethercat.late_cycles`: not valid, not a
    /// fault) and the frame in flight for the next cycles.
    pub reply_budget_us: u64,
    /// Real time: how long after its send a frame's reply may still come, across cycles, before
    /// the frame is lost (`FAULT_BUS`, zero torque, quick stop) (µs). No cycle waits this long:
    /// each waits its budget. Giving up a frame whose reply still comes ends ethercrab 0.7.1's
    /// io_uring task (a bus fault; a spare thread takes over once), so this is longer than the
    /// delays the host adds to a reply; it is also the bus's fault reaction time to a drive
    /// that goes silent.
    pub reply_give_up_us: u64,
}

/// What the drive emulator injects ([`SimFault::kind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SimFaultKind {
    /// The drive faults (0x603F = [`SimFault::error_code`]): fault reaction, then fault.
    Drive,
    /// The cyclic frames' replies are lost (no reply).
    LostFrame,
    /// The cyclic frames come back with a wrong working counter.
    WrongWkc,
    /// The replies come after the cycle's deadline.
    LateFrame,
}

/// `[hardware.ethercat.sim_fault]`: a fault injected by the emulator on the simulated clock,
/// from cycle ⌈`at_s` / period⌉ on, for `frames` frames (a drive fault happens once).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimFault {
    pub kind: SimFaultKind,
    /// Simulated time of the fault (s).
    pub at_s: f64,
    /// Frames affected (lost, wrong working counter, late); ignored for a drive fault.
    #[serde(default = "one")]
    pub frames: u32,
    /// The drive fault's error code 0x603F (e.g. 0x2310, over-current).
    #[serde(default = "overcurrent")]
    pub error_code: u32,
}

fn one() -> u32 {
    1
}

fn overcurrent() -> u32 {
    0x2310
}

impl Default for EthercatConfig {
    /// The emulator's drive (`services/ethercat-sim`): a joint-A motor with a 1000-count encoder.
    fn default() -> Self {
        EthercatConfig {
            interface: String::new(),
            vendor_id: DEFAULT_VENDOR_ID,
            product_code: DEFAULT_PRODUCT_CODE,
            encoder_counts_per_rev: 1000,
            gear_ratio: 1.0,
            rated_torque_nm: 1.0,
            joint_torque: None,
            sim_fault: None,
            reply_budget_us: 100,
            reply_give_up_us: 10_000,
        }
    }
}

/// The emulator's vendor id (unassigned by the ETG; a test value, not a real vendor's).
pub const DEFAULT_VENDOR_ID: u32 = 0x0000_0B4D;
/// The emulator's product code.
pub const DEFAULT_PRODUCT_CODE: u32 = 0x0001_0402;

impl EthercatConfig {
    /// Motor angle per count of 0x6064 (rad, motor side).
    pub fn motor_rad_per_count(&self) -> f64 {
        std::f64::consts::TAU * self.gear_ratio / self.encoder_counts_per_rev as f64
    }
}
