//! Layer 1: ethercrab 0.7 drives the drive emulator in-process through `PduTx`/`PduRx` (no
//! network, no privileges): initialisation to OP with the identity check, the PDO mapping
//! through SDO, the cyclic CST exchange with the CiA 402 master, and the bus faults.
//!
//! The bus thread takes each frame ethercrab queues, hands it to the emulator and gives the
//! emulator's reply back to ethercrab's receiver. Not a replay: every reply is computed by the
//! emulator's ESC from the frame.

use backdrive_cia402::{CycleInput, Master, Scaling, State};
use backdrive_config::EthercatConfig;
use backdrive_ethercat::{check_image, configure, pack_outputs, unpack_inputs, StartError, EXPECTED_WKC};
use backdrive_types::flags;
use ethercat_sim::{sii::Identity, Emulator, NoPhysics};
use ethercrab::{std::ethercat_now, MainDevice, MainDeviceConfig, PduRx, PduStorage, PduTx, Timeouts};
use futures_lite::future::block_on;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const MAX_FRAMES: usize = 16;
const MAX_PDU_DATA: usize = PduStorage::element_size(1100);

type Emu = Arc<Mutex<Emulator<NoPhysics>>>;

fn cfg() -> EthercatConfig {
    EthercatConfig { interface: String::new(), ..Default::default() }
}

fn emulator(vendor_id: u32, product_code: u32) -> Emu {
    let id = Identity { vendor_id, product_code, revision: 1, serial: 1 };
    Arc::new(Mutex::new(Emulator::new(id, Scaling::new(1000, 1.0, 1.0), NoPhysics)))
}

/// The bus: ethercrab's frames to the emulator and back, until `stop`.
fn spawn_bus(
    mut tx: PduTx<'static>,
    mut rx: PduRx<'static>,
    emu: Emu,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let (mut buf, mut reply) = ([0u8; 1514], [0u8; 1514]);
        while !stop.load(Ordering::Relaxed) {
            let mut any = false;
            while let Some(frame) = tx.next_sendable_frame() {
                any = true;
                let mut n = 0;
                frame
                    .send_blocking(|b| {
                        buf[..b.len()].copy_from_slice(b);
                        n = b.len();
                        Ok(b.len())
                    })
                    .expect("send");
                let m = emu.lock().unwrap().process(&buf[..n], &mut reply);
                if m > 0 {
                    rx.receive_frame(&reply[..m]).expect("receive");
                }
                let late = emu.lock().unwrap().take_late(&mut reply);
                if late > 0 {
                    let _ = rx.receive_frame(&reply[..late]);
                }
            }
            if !any {
                std::thread::sleep(Duration::from_micros(20));
            }
        }
    })
}

fn timeouts() -> Timeouts {
    Timeouts { pdu: Duration::from_millis(20), ..Default::default() }
}

#[test]
fn init_to_op_pdo_mapping_and_cyclic_cst_with_bus_faults() {
    static STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();
    let (tx, rx, pdu_loop) = STORAGE.try_split().expect("split once");
    let c = cfg();
    let emu = emulator(c.vendor_id, c.product_code);
    let stop = Arc::new(AtomicBool::new(false));
    let bus = spawn_bus(tx, rx, emu.clone(), stop.clone());
    let md = MainDevice::new(pdu_loop, timeouts(), MainDeviceConfig::default());
    let group = block_on(md.init_single_group::<2, 32>(ethercat_now)).expect("init");
    assert_eq!(group.len(), 1);
    block_on(configure(&md, &group, &c)).expect("configure");
    {
        let e = emu.lock().unwrap();
        assert_eq!(e.od.get(0x1C12, 1), 0x1600);
        assert_eq!(e.od.get(0x1600, 0), 3, "the RxPDO mapping written through SDO");
        assert_eq!(e.od.get(0x1A00, 0), 5);
        assert!(e.stats.sdo_requests >= 20, "{}", e.stats.sdo_requests);
    }
    let group = block_on(group.into_op(&md)).expect("PRE-OP → OP");
    let sd = group.subdevice(&md, 0).unwrap();
    {
        let io = sd.io_raw();
        check_image(io.inputs().len(), io.outputs().len(), &c).expect("image of the mapping");
    }
    assert_eq!(emu.lock().unwrap().esc.al_state(), ethercat_sim::esc::al::OP);

    // Cyclic CST: the master enables the drive, then passes 0.3 Nm (300 ‰ of 1 Nm rated).
    let mut master = Master::new(Scaling::new(c.encoder_counts_per_rev, c.gear_ratio, c.rated_torque_nm));
    let mut out = master.output(0.0);
    let mut flags_at = Vec::new();
    let mut applied = Vec::new();
    for k in 0..40u64 {
        pack_outputs(&out, &mut sd.outputs_raw_mut());
        if k == 25 {
            emu.lock().unwrap().inject.wrong_wkc_frames = 1;
        }
        let input = match block_on(group.tx_rx(&md)) {
            Ok(r) if r.working_counter == EXPECTED_WKC => CycleInput::Ok(unpack_inputs(&sd.inputs_raw())),
            Ok(r) => CycleInput::BadWkc { got: r.working_counter, expected: EXPECTED_WKC },
            Err(_) => CycleInput::Lost,
        };
        let regs = master.receive(k, 0, input);
        out = master.output(0.3);
        flags_at.push(regs.header.flags);
        let mut e = emu.lock().unwrap();
        e.step(k, (k + 1) * 500_000);
        applied.push(e.applied_torque_nm());
    }
    let first_valid = flags_at.iter().position(|f| *f == flags::VALID).expect("the drive was enabled");
    assert!(first_valid < 10, "enabled after {first_valid} cycles: {flags_at:x?}");
    assert!((applied[20] - 0.3).abs() < 1e-12, "{applied:?}");
    // The wrong working counter of cycle 25: flagged at once, zero torque within 2 periods.
    assert_ne!(flags_at[25] & flags::FAULT_BUS, 0, "{:x?}", &flags_at[20..30]);
    assert!(flags_at[24] == flags::VALID);
    assert!(applied[26..].iter().all(|&t| t == 0.0), "{:?}", &applied[20..]);
    assert_eq!(master.state(), State::SwitchOnDisabled, "quick stop completed");

    // The operator's reset re-enables; then a lost frame (no reply: ethercrab's PDU timeout)
    // is flagged and zeroes the motor within 2 periods as well.
    master.reset();
    let (mut flags_at, mut applied) = (Vec::new(), Vec::new());
    for k in 40..70u64 {
        pack_outputs(&out, &mut sd.outputs_raw_mut());
        if k == 55 {
            emu.lock().unwrap().inject.drop_frames = 1;
        }
        let input = match block_on(group.tx_rx(&md)) {
            Ok(r) if r.working_counter == EXPECTED_WKC => CycleInput::Ok(unpack_inputs(&sd.inputs_raw())),
            Ok(r) => CycleInput::BadWkc { got: r.working_counter, expected: EXPECTED_WKC },
            Err(_) => CycleInput::Lost,
        };
        flags_at.push(master.receive(k, 0, input).header.flags);
        out = master.output(0.3);
        let mut e = emu.lock().unwrap();
        e.step(k, (k + 1) * 500_000);
        applied.push(e.applied_torque_nm());
    }
    assert_eq!(flags_at[14], flags::VALID, "re-enabled after the reset: {flags_at:x?}");
    assert!((applied[14] - 0.3).abs() < 1e-12);
    assert_ne!(flags_at[15] & flags::FAULT_BUS, 0, "the lost frame: {flags_at:x?}");
    assert!(applied[16..].iter().all(|&t| t == 0.0), "{applied:?}");
    assert_eq!(emu.lock().unwrap().stats.dropped, 1);

    // The frames stop: the SM watchdog drops the drive to SAFE-OP; the next exchange shows it
    // (working counter 1: inputs only).
    emu.lock().unwrap().step(100, 70 * 500_000 + 200_000_000);
    let r = block_on(group.tx_rx(&md)).expect("tx_rx");
    assert_eq!(r.working_counter, 1);
    assert_eq!(emu.lock().unwrap().esc.al_code(), ethercat_sim::esc::al_code::SM_WATCHDOG);

    stop.store(true, Ordering::Relaxed);
    bus.join().unwrap();
}

#[test]
fn another_device_is_refused_with_a_clear_message() {
    static STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();
    let (tx, rx, pdu_loop) = STORAGE.try_split().expect("split once");
    let emu = emulator(0x0000_0002, 0x1234_5678); // someone else's device
    let stop = Arc::new(AtomicBool::new(false));
    let bus = spawn_bus(tx, rx, emu.clone(), stop.clone());
    let md = MainDevice::new(pdu_loop, timeouts(), MainDeviceConfig::default());
    let group = block_on(md.init_single_group::<2, 32>(ethercat_now)).expect("init");
    let e = block_on(configure(&md, &group, &cfg())).unwrap_err();
    assert!(matches!(e, StartError::WrongDevice { found_vendor: 2, found_product: 0x1234_5678, .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("0x00000002") && msg.contains("0x12345678") && msg.contains("refusing"), "{msg}");
    assert!(msg.contains(ethercat_sim::sii::DEVICE_NAME), "{msg}");
    assert_eq!(emu.lock().unwrap().od.get(0x1600, 0), 3, "nothing was written to the wrong device");
    stop.store(true, Ordering::Relaxed);
    bus.join().unwrap();
}
