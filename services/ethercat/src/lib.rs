//! The EtherCAT back-end's master side on ethercrab: start-up (one SubDevice group, the
//! identity check, the PDO mapping configured through SDO, CST selected and checked), and the
//! process-data layout of the cyclic exchange, packed and unpacked without allocation.
//!
//! The cyclic CiA 402 logic is [`backdrive_cia402::Master`]; this crate moves its
//! [`RxPdo`]/[`TxPdo`] in and out of ethercrab's process image. ethercrab's async
//! `tx_rx_task` allocates per poll and must not run on the real-time path: on a real segment the
//! frames go through `tx_rx_task_io_uring` on its own pinned thread.

pub mod backend;
pub mod in_flight;
pub mod process;
mod rt_bus;
mod sim_bus;

pub use backend::{BackendError, EthercatBackend};

use backdrive_cia402::{mode, obj, RxPdo, TxPdo};
use backdrive_config::EthercatConfig;
use ethercrab::{subdevice_group::PreOp, MainDevice, SubDeviceGroup};

/// The RxPDO 0x1600 this back-end maps: controlword, modes of operation, target torque (5 B).
pub const RXPDO_ENTRIES: [u32; 3] = [0x6040_0010, 0x6060_0008, 0x6071_0010];
/// The TxPDO 0x1A00: statusword, mode display, position, velocity, torque actual (13 B).
pub const TXPDO_ENTRIES: [u32; 5] = [0x6041_0010, 0x6061_0008, 0x6064_0020, 0x606C_0020, 0x6077_0010];
/// Outputs bytes.
pub const OUTPUT_BYTES: usize = 5;
/// Inputs bytes without / with the joint-torque channel.
pub const INPUT_BYTES: usize = 13;

/// Why start-up refused the segment.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("EtherCAT: {0}")]
    Bus(#[from] ethercrab::error::Error),
    #[error("EtherCAT: {found} SubDevices on the segment; the back-end drives exactly one CiA 402 drive")]
    DeviceCount { found: usize },
    #[error(
        "EtherCAT: the SubDevice `{name}` is vendor {found_vendor:#010x} product {found_product:#010x}, \
         but hardware.ethercat names vendor_id = {want_vendor:#010x}, product_code = {want_product:#010x}: \
         refusing to drive another device"
    )]
    WrongDevice { name: String, found_vendor: u32, found_product: u32, want_vendor: u32, want_product: u32 },
    #[error("EtherCAT: the drive does not support cyclic synchronous torque (0x6502 = {supported:#010x})")]
    NoCst { supported: u32 },
    #[error(
        "EtherCAT: the drive's rated torque 0x6076 is {drive_mnm} mNm, hardware.ethercat.rated_torque_nm is \
         {config_nm} Nm: the per-mille torque scaling would be wrong"
    )]
    RatedTorque { drive_mnm: u32, config_nm: f64 },
    #[error("EtherCAT: the mode display 0x6061 is {display} after selecting CST (10)")]
    ModeNotTaken { display: i8 },
    #[error(
        "EtherCAT: the process image is {inputs} B in / {outputs} B out, the mapping needs {want_in} / {want_out}"
    )]
    ImageSize { inputs: usize, outputs: usize, want_in: usize, want_out: usize },
}

/// The inputs' size for `cfg` (with the joint-torque channel: 4 more bytes).
pub fn input_bytes(cfg: &EthercatConfig) -> usize {
    INPUT_BYTES + if cfg.joint_torque.is_some() { 4 } else { 0 }
}

/// PRE-OP start-up of the group from `init_single_group`: checks there is one SubDevice with
/// the configured identity, maps the PDOs through SDO, selects CST and checks it is shown, and
/// checks the rated torque. Then the caller takes the group to OP (`into_op`).
pub async fn configure<const N: usize, const PDI: usize>(
    maindevice: &MainDevice<'_>,
    group: &SubDeviceGroup<N, PDI, ethercrab::DefaultLock, PreOp>,
    cfg: &EthercatConfig,
) -> Result<(), StartError> {
    if group.len() != 1 {
        return Err(StartError::DeviceCount { found: group.len() });
    }
    let sd = group.subdevice(maindevice, 0)?;
    let id = sd.identity();
    if id.vendor_id != cfg.vendor_id || id.product_id != cfg.product_code {
        return Err(StartError::WrongDevice {
            name: sd.name().to_string(),
            found_vendor: id.vendor_id,
            found_product: id.product_id,
            want_vendor: cfg.vendor_id,
            want_product: cfg.product_code,
        });
    }
    let supported: u32 = sd.sdo_read(obj::SUPPORTED_MODES, 0).await?;
    if supported & mode::CST_SUPPORTED_BIT == 0 {
        return Err(StartError::NoCst { supported });
    }
    let rated_mnm: u32 = sd.sdo_read(obj::MOTOR_RATED_TORQUE, 0).await?;
    if (rated_mnm as f64 - cfg.rated_torque_nm * 1000.0).abs() > 0.5 {
        return Err(StartError::RatedTorque { drive_mnm: rated_mnm, config_nm: cfg.rated_torque_nm });
    }
    // PDO mapping: unassign, map, count, assign (ETG.1020's order).
    let mut tx: heapless_like::Entries = heapless_like::Entries::default();
    for e in TXPDO_ENTRIES {
        tx.push(e);
    }
    if let Some(j) = cfg.joint_torque {
        tx.push((j.index << 16) | (j.subindex << 8) | 0x20);
    }
    for (assign, pdo, entries) in
        [(obj::SM2_ASSIGN, obj::RXPDO_MAP, &RXPDO_ENTRIES[..]), (obj::SM3_ASSIGN, obj::TXPDO_MAP, tx.as_slice())]
    {
        sd.sdo_write(assign, 0, 0u8).await?;
        sd.sdo_write(pdo, 0, 0u8).await?;
        for (i, e) in entries.iter().enumerate() {
            sd.sdo_write(pdo, i as u8 + 1, *e).await?;
        }
        sd.sdo_write(pdo, 0, entries.len() as u8).await?;
        sd.sdo_write(assign, 1, pdo).await?;
        sd.sdo_write(assign, 0, 1u8).await?;
    }
    sd.sdo_write(obj::MODES_OF_OPERATION, 0, mode::CST).await?;
    let display: i8 = sd.sdo_read(obj::MODES_OF_OPERATION_DISPLAY, 0).await?;
    if display != mode::CST {
        return Err(StartError::ModeNotTaken { display });
    }
    Ok(())
}

/// A fixed-capacity list of mapping entries (no allocation).
mod heapless_like {
    #[derive(Default)]
    pub struct Entries {
        v: [u32; 8],
        n: usize,
    }
    impl Entries {
        pub fn push(&mut self, x: u32) {
            self.v[self.n] = x;
            self.n += 1;
        }
        pub fn as_slice(&self) -> &[u32] {
            &self.v[..self.n]
        }
    }
}

/// Checks the process image's sizes against the mapping (after `into_op`).
pub fn check_image(inputs: usize, outputs: usize, cfg: &EthercatConfig) -> Result<(), StartError> {
    let want_in = input_bytes(cfg);
    if inputs != want_in || outputs != OUTPUT_BYTES {
        return Err(StartError::ImageSize { inputs, outputs, want_in, want_out: OUTPUT_BYTES });
    }
    Ok(())
}

/// Writes the outputs into the process image (5 bytes, little-endian).
pub fn pack_outputs(o: &RxPdo, out: &mut [u8]) {
    out[0..2].copy_from_slice(&o.controlword.to_le_bytes());
    out[2] = o.mode as u8;
    out[3..5].copy_from_slice(&o.target_torque.to_le_bytes());
}

/// Reads the inputs from the process image.
pub fn unpack_inputs(i: &[u8]) -> TxPdo {
    let u32at = |a: usize| u32::from_le_bytes([i[a], i[a + 1], i[a + 2], i[a + 3]]);
    TxPdo {
        statusword: u16::from_le_bytes([i[0], i[1]]),
        mode_display: i[2] as i8,
        position: u32at(3) as i32,
        velocity: u32at(7) as i32,
        torque_actual: i16::from_le_bytes([i[11], i[12]]),
        joint_torque: if i.len() >= 17 { u32at(13) as i32 } else { 0 },
    }
}

/// The working counter a cyclic LRW of one SubDevice with inputs and outputs returns.
pub const EXPECTED_WKC: u16 = 3;
