//! Layer 2: the real I/O path. The test makes a network namespace and a veth pair, runs the
//! `ethercat-sim` binary inside the namespace on one end (an `AF_PACKET` raw socket), and drives
//! it from the other end with ethercrab's `tx_rx_task_io_uring` on its own thread: init to OP
//! with the identity check, `configure` (the PDO mapping through CoE SDO), cyclic CST with the
//! CiA 402 [`Master`] (drive enabled, torque applied, positions coming back), then a wrong
//! working counter and a lost frame injected into the emulator by signal: each flagged, and
//! the drive reports zero torque within 2 periods.
//!
//! A second test pins down the other limitation found here: a reply that comes back after its
//! PDU timed out (the emulator's late-frame injection) ends the io_uring task with an error, so
//! a back-end must treat the TX/RX thread's exit as a bus fault and restart it. If a newer
//! ethercrab survives it, that test fails and the README's warning is to be revised.
//!
//! Found here: after a lost frame, ethercrab 0.7.1's `tx_rx_task_io_uring` stays blocked in
//! `submit_and_wait` for the missing reply, so every later frame times out and the drive keeps
//! the last torque until its SM watchdog trips. The test (and a back-end on a real segment)
//! recovers by sending one empty EtherCAT frame after the PDU timeout ([`KICK`]): the
//! SubDevice echoes it, its arrival completes the blocked read, ethercrab ignores it.
//!
//! Needs root (or CAP_NET_ADMIN + CAP_NET_RAW + CAP_SYS_ADMIN) and `ip`: in CI (`CI` set, as
//! `.ci/run` does, as root) their absence fails the test with the reason ([`require`]);
//! elsewhere it prints one `SKIP` line on the real stderr and passes. Timing is never asserted:
//! the cycle count to each event is searched for, with generous PDU timeouts.

use backdrive_cia402::{CycleInput, Master, Scaling, State};
use backdrive_config::EthercatConfig;
use backdrive_ethercat::{check_image, configure, pack_outputs, unpack_inputs, EXPECTED_WKC};
use backdrive_types::flags;
use ethercat_sim::netns::{self, ChildGuard, VethPair};
use ethercat_sim::testing::require;
use ethercrab::{
    std::{ethercat_now, tx_rx_task_io_uring},
    subdevice_group::Op,
    MainDevice, MainDeviceConfig, PduStorage, SubDeviceGroup, Timeouts,
};
use futures_lite::future::block_on;

use std::sync::mpsc;
use std::time::Duration;

const MAX_FRAMES: usize = 16;
const MAX_PDU_DATA: usize = PduStorage::element_size(1100);
/// The cycle's pacing (not asserted; the emulator steps its physics per frame).
const PERIOD_NS: u64 = 1_000_000;

/// What one cycle saw.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    flags: u32,
    /// Position actual (counts, unwrapped) the drive reported.
    position_counts: i64,
    /// Torque actual 0x6077 (‰) the drive reported.
    torque_actual_permille: i64,
    /// Target torque 0x6071 (‰) sent in the next frame.
    target_next_permille: i16,
}

/// The wake-up frame after a lost frame: the back-end's own.
use backdrive_ethercat::backend::WAKE_UP_FRAME as KICK;

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(pid as i32, sig) }, 0, "signal {sig} to the emulator");
}

/// The test set-up: namespace, veth pair, the emulator inside, ethercrab's io_uring task on the
/// master end, the drive in OP. Dropped in field order: the emulator is stopped before the pair
/// is deleted.
struct Rig {
    emulator: ChildGuard,
    pid: u32,
    lines: mpsc::Receiver<String>,
    bus: Option<std::thread::JoinHandle<std::io::Result<()>>>,
    md: Option<MainDevice<'static>>,
    group: Option<SubDeviceGroup<2, 32, ethercrab::DefaultLock, Op>>,
    master: Master,
    out: backdrive_cia402::RxPdo,
    t0_ns: u64,
    k: u64,
    errors: Vec<String>,
    kick: ethercat_sim::wire::RawSocket,
    pair: VethPair,
}

impl Rig {
    /// None (after one SKIP line, outside CI: [`require`]) where a namespace and raw sockets
    /// are not allowed.
    fn up(storage: &'static PduStorage<MAX_FRAMES, MAX_PDU_DATA>, what: &str) -> Option<Rig> {
        if let Err(why) = netns::available() {
            require(
                false,
                &format!("veth layer-2 test `{what}` (ethercrab io_uring ↔ ethercat-sim over a veth pair): {why}"),
            );
            return None;
        }
        let pair = VethPair::create().expect("veth pair and namespace");
        let (emulator, pid, lines) =
            pair.spawn_emulator(std::path::Path::new(env!("CARGO_BIN_EXE_ethercat-sim")), 2000);

        let (tx, rx, pdu_loop) = storage.try_split().expect("split once");
        let iface = pair.master.clone();
        let bus = std::thread::Builder::new()
            .name("ecat-io-uring".into())
            .spawn(move || tx_rx_task_io_uring(&iface, tx, rx).map(|_| ()))
            .unwrap();
        let timeouts = Timeouts {
            pdu: Duration::from_millis(100),
            state_transition: Duration::from_secs(10),
            mailbox_response: Duration::from_secs(2),
            eeprom: Duration::from_millis(500),
            ..Default::default()
        };
        let md = MainDevice::new(pdu_loop, timeouts, MainDeviceConfig::default());
        let cfg = EthercatConfig { interface: pair.master.clone(), ..Default::default() };
        let group = block_on(md.init_single_group::<2, 32>(ethercat_now)).expect("init over veth");
        assert_eq!(group.len(), 1, "one SubDevice behind the veth");
        block_on(configure(&md, &group, &cfg)).expect("identity check, PDO mapping through SDO, CST");
        let group = block_on(group.into_op(&md)).expect("PRE-OP → SAFE-OP → OP");
        {
            let sd = group.subdevice(&md, 0).unwrap();
            assert_eq!(sd.name(), ethercat_sim::sii::DEVICE_NAME);
            let io = sd.io_raw();
            check_image(io.inputs().len(), io.outputs().len(), &cfg).expect("process image of the mapping");
        }
        let mut master = Master::new(Scaling::new(cfg.encoder_counts_per_rev, cfg.gear_ratio, cfg.rated_torque_nm));
        let out = master.output(0.0);
        let kick = ethercat_sim::wire::RawSocket::open(&pair.master).expect("raw socket for the wake-up frame");
        Some(Rig {
            emulator,
            pid,
            lines,
            bus: Some(bus),
            md: Some(md),
            group: Some(group),
            master,
            out,
            t0_ns: backdrive_rt::clock::now_ns(),
            k: 0,
            errors: Vec::new(),
            kick,
            pair,
        })
    }

    /// Runs `n` cycles at `tau_nm` and returns what each saw; `hook(i, pid)` runs before cycle i.
    fn run(&mut self, n: u64, tau_nm: f64, hook: &mut dyn FnMut(u64, u32)) -> Vec<Cycle> {
        let (md, group) = (self.md.as_ref().unwrap(), self.group.as_ref().unwrap());
        let sd = group.subdevice(md, 0).unwrap();
        let mut seen = Vec::with_capacity(n as usize);
        for i in 0..n {
            hook(i, self.pid);
            pack_outputs(&self.out, &mut sd.outputs_raw_mut());
            let input = match block_on(group.tx_rx(md)) {
                Ok(r) if r.working_counter == EXPECTED_WKC => CycleInput::Ok(unpack_inputs(&sd.inputs_raw())),
                Ok(r) => CycleInput::BadWkc { got: r.working_counter, expected: EXPECTED_WKC },
                Err(e) => {
                    let finished = self.bus.as_ref().is_none_or(|b| b.is_finished());
                    if self.errors.len() < 5 {
                        self.errors.push(format!("cycle {}: {e:?} (io_uring thread finished: {finished})", self.k));
                    }
                    // ethercrab 0.7.1's io_uring task is blocked in `submit_and_wait` for the
                    // lost frame's reply: an empty frame, echoed by the SubDevice and ignored by
                    // ethercrab, completes that read so the next frames go out.
                    self.kick.send(&KICK).expect("send the wake-up frame");
                    CycleInput::Lost
                }
            };
            let regs = self.master.receive(self.k, 0, input);
            self.out = self.master.output(tau_nm);
            seen.push(Cycle {
                flags: regs.header.flags,
                position_counts: regs.motor_encoder_counts,
                torque_actual_permille: regs.aux_counts[0],
                target_next_permille: self.out.target_torque,
            });
            self.k += 1;
            backdrive_rt::clock::sleep_until_ns(self.t0_ns + self.k * PERIOD_NS);
        }
        seen
    }

    /// Releases ethercrab and waits (at most 5 s) for the io_uring thread; its result.
    fn release_bus(&mut self) -> std::io::Result<()> {
        self.group = None;
        let md = self.md.take().unwrap();
        // SAFETY: the group is gone; every frame has returned or timed out.
        let _ = unsafe { md.release_all() };
        let bus = self.bus.take().unwrap();
        let t = std::time::Instant::now();
        while !bus.is_finished() {
            // A TX/RX task still blocked on a frame that never came back fails here, not hangs.
            assert!(t.elapsed() < Duration::from_secs(5), "the io_uring task did not exit: {:?}", self.errors);
            std::thread::sleep(Duration::from_millis(10));
        }
        bus.join().expect("io_uring thread")
    }

    /// Stops the emulator (SIGTERM): its stats line.
    fn stop_emulator(&mut self) -> String {
        let out = self.emulator.stop().expect("the emulator's exit");
        assert!(out.status.success(), "ethercat-sim exited with {:?}", out.status);
        self.lines.recv_timeout(Duration::from_secs(2)).expect("the emulator's stats line")
    }
}

/// A field of the emulator's stats line.
fn field(stats: &str, name: &str) -> u64 {
    let mut it = stats.split_whitespace();
    it.by_ref().find(|w| *w == name);
    it.next().and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{name} in {stats}"))
}

#[test]
fn ethercrab_io_uring_drives_the_emulator_over_veth() {
    static STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();
    let Some(mut rig) = Rig::up(&STORAGE, "drive") else { return };

    // 1. Enable and apply 0.2 Nm (200 ‰ of the 1 Nm rated torque): the joint turns.
    let a = rig.run(300, 0.2, &mut |_, _| {});
    let first_valid = a.iter().position(|x| x.flags == flags::VALID).expect("the drive was enabled");
    assert!(first_valid < 20, "enabled after {first_valid} cycles: {:x?}", &a[..30]);
    assert!(a[first_valid..].iter().all(|x| x.flags == flags::VALID), "no fault in normal running");
    let settled = &a[first_valid + 3..];
    assert!(settled.iter().all(|x| x.torque_actual_permille == 200), "the drive applies the target torque");
    let (p0, p1) = (settled[0].position_counts, a.last().unwrap().position_counts);
    assert!(p1 - p0 > 10, "positions come back and move with the positive torque: {p0} → {p1}");

    // 2. A wrong working counter (SIGUSR2: the next cyclic frame): flagged, zero torque
    //    sent at once and reported by the drive within 2 periods.
    let b = rig.run(200, 0.2, &mut |i, pid| {
        if i == 0 {
            signal(pid, libc::SIGUSR2)
        }
    });
    let f = b.iter().position(|x| x.flags & flags::FAULT_BUS != 0).expect("the wrong working counter was flagged");
    assert!(b[..f].iter().all(|x| x.flags == flags::VALID), "{:x?}", &b[..f]);
    assert_eq!(b[f].target_next_permille, 0, "zero torque in the very next frame");
    assert!(f + 3 < b.len(), "the fault came too late in the window to check: cycle {f}");
    assert!(b[f + 2..].iter().all(|x| x.torque_actual_permille == 0), "{:?}", &b[f..(f + 6).min(b.len())]);
    assert_eq!(rig.master.state(), State::SwitchOnDisabled, "quick stop completed");

    // 3. The operator's reset re-enables; then a lost frame (SIGUSR1: no reply, ethercrab's PDU
    //    timeout): flagged, zero torque within 2 periods as well.
    rig.master.reset();
    let c3 = rig.run(60, 0.2, &mut |_, _| {});
    assert!(c3.iter().rev().take(20).all(|x| x.flags == flags::VALID && x.torque_actual_permille == 200));
    let d = rig.run(200, 0.2, &mut |i, pid| {
        if i == 0 {
            signal(pid, libc::SIGUSR1)
        }
    });
    rig.release_bus().expect("io_uring TX/RX ended cleanly");
    let stats = rig.stop_emulator();
    println!("emulator: {stats}");
    let f = d.iter().position(|x| x.flags & flags::FAULT_BUS != 0).expect("the lost frame was flagged");
    assert!(d[..f].iter().all(|x| x.flags == flags::VALID));
    assert_eq!(d[f].target_next_permille, 0);
    assert!(f + 3 < d.len(), "the fault came too late in the window to check: cycle {f}");
    assert!(
        d[f + 2..].iter().all(|x| x.torque_actual_permille == 0),
        "{:?}; errors {:?}",
        &d[f..(f + 6).min(d.len())],
        rig.errors
    );

    assert_eq!(field(&stats, "dropped"), 1, "{stats}");
    assert_eq!(field(&stats, "wrong_wkc"), 1, "{stats}");
    assert!(field(&stats, "sdo_requests") >= 20, "the mapping went through SDO: {stats}");
    assert!(field(&stats, "cyclic") >= 760, "{stats}");
    assert_eq!(field(&stats, "watchdog_trips"), 0, "{stats}");
    println!(
        "veth layer-2 test: {} cycles over {} ↔ {} ({}); {stats}",
        rig.k, rig.pair.master, rig.pair.subdevice, rig.pair.netns
    );
}

/// ethercrab 0.7.1's limitation pinned down: a reply arriving after its PDU timed out (the
/// emulator holds it back until the next frame; the next frame is the wake-up frame) makes
/// `receive_frame` fail, and that ends `tx_rx_task_io_uring` with the error: every later
/// exchange is lost. The flags show it at once, the master's output is zero torque.
#[test]
fn a_late_reply_ends_ethercrabs_io_uring_task() {
    static STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();
    let Some(mut rig) = Rig::up(&STORAGE, "late reply") else { return };
    let a = rig.run(100, 0.0, &mut |_, _| {});
    assert!(a.iter().rev().take(50).all(|x| x.flags == flags::VALID), "{:x?}", a);
    let d = rig.run(20, 0.0, &mut |i, pid| {
        if i == 0 {
            signal(pid, libc::SIGRTMIN())
        }
    });
    assert!(d.iter().all(|x| x.flags & flags::FAULT_BUS != 0), "every exchange from the late one on is lost: {d:x?}");
    assert!(d.iter().all(|x| x.target_next_permille == 0));
    let bus = rig.release_bus();
    let stats = rig.stop_emulator();
    assert_eq!(field(&stats, "late"), 1, "{stats}");
    let e = bus.expect_err("the io_uring task ended with the late reply's error");
    assert!(format!("{e:?}").contains("InvalidIndex"), "{e:?}; {:?}", rig.errors);
    println!("late reply: io_uring task ended with {e:?}; errors {:?}", rig.errors);
}
