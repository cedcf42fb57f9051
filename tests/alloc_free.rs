//! Our own cycle code allocates nothing: every stage's per-cycle computation, the plant's
//! integration and supervision, and the histogram records run for thousands of cycles under
//! the real-time TLSF allocator with zero allocations on this thread.
//!
//! The cycles also do what the stage and plant loops do for `backdrive monitor`: the heartbeat
//! and its live view (a bucket increment and a few stores per cycle), with a reader on another
//! thread copying the live view all the while, as the launcher's sampler does while a monitor
//! is attached.
//!
//! (iceoryx2's own allocation per `loan_uninit` is measured per process, in both clocks and
//! both joints, by `sim_clock.rs`, `realtime.rs`, `joint_b.rs` and `faults.rs`.)

#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

use backdrive_config::LaunchConfig;
use backdrive_rt::alloc::thread_allocations;
use backdrive_rt::histo::{Counters, StageTiming};
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, Command};

/// A failing assert must report, not hang: with RUST_BACKTRACE=1 the default hook's
/// symbolisation runs out of the TLSF pool under the backtrace lock, and the OOM hook then
/// waits for that lock forever. The message alone is enough here.
fn report_panics_without_backtrace() {
    std::panic::set_hook(Box::new(|info| backdrive_rt::elogln!("{info}")));
}

/// What a run of [`exercise`] leaves to assert on.
struct Exercised {
    /// Allocations on this thread in the 10 000 measured cycles.
    allocations: u64,
    switches: u64,
    seen: Seen,
    /// The link (joint A) or arm (joint B) angle at the end, rad.
    final_angle_rad: f64,
    /// Copies of the live view the reader thread took while the cycles ran, and the wake-ups
    /// the live view counted in the end.
    live_reads: u64,
    live_wakeups: u64,
}

/// A heartbeat page as the launcher creates it and a stage maps it, and a reader thread that
/// copies its live view (and computes its percentiles) until `stop`, as the launcher's sampler
/// does for an attached monitor. Set-up: allocates.
fn live_view(
    name: &str,
) -> (
    backdrive_rt::heartbeat::Heartbeat,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
    std::thread::JoinHandle<(u64, u64)>,
) {
    use std::sync::atomic::Ordering;
    let path = std::env::temp_dir().join(format!("bd-alloc-live-{name}-{}", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let reader = backdrive_rt::heartbeat::Heartbeat::create(&path).unwrap();
    let writer = backdrive_rt::heartbeat::Heartbeat::open(&path).unwrap();
    reader.unlink();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let t = std::thread::spawn(move || {
        let mut reads = 0u64;
        let mut last = None;
        while !stop2.load(Ordering::Acquire) {
            let r = reader.read_live(reads);
            if let Some(l) = &last {
                std::hint::black_box(r.since(l));
            }
            std::hint::black_box(r.since_start());
            last = Some(r);
            reads += 1;
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        let end = reader.read_live(reads);
        (reads, end.since_start().map_or(0, |p| p.count))
    });
    (writer, stop, t)
}

/// Runs 100 warm-up and 10 000 measured cycles of every stage of one joint (plant, its
/// supervisor, sensor-reader, estimator, controller behind the generation arbiter,
/// actuator-writer), in the processes' order and through their code, minus the IPC, with a
/// hot-swap every 1000 cycles and the fault windows of [`Phase`]; counts this thread's
/// allocations over the measured cycles.
fn exercise<E: estimator::JointEstimator, C: controller::ControlStep>(
    cfg: &LaunchConfig,
    new_estimator: &dyn Fn(u32) -> estimator::EstimatorStage<E>,
    mut ctl: controller::Arbitrated<C>,
) -> Exercised {
    // Set-up: allocations allowed here.
    let mut plant = plant::process::LoopbackPlant::from_config(cfg);
    let mut sup = plant::process::CommandSupervisor::new(cfg.plant.watchdog_cycles);
    sup.use_voltage = plant.joint_b.is_some();
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let mut sensor = sensor_reader::SensorReader::new(cfg.sensor.clone()).with_period_s(period_s);
    let mut est = new_estimator(1);
    // A hot-swap candidate: a second estimator generation restored from the first's snapshot.
    // The candidates are built beforehand (a real candidate is a new process: its start-up is
    // not on the loop's path), one generation each.
    let mut candidates: Vec<_> = (2..=13).rev().map(new_estimator).collect();
    let mut est2 = new_estimator(2);
    let mut next_gen = 1u32; // the generation of the latest candidate
    let mut seq = 0u64;
    let mut act = actuator_writer::ActuatorWriter::new(cfg.actuator.clone());
    let mut timing = StageTiming::new(cfg.period_ns());
    let mut c = Counters::default();
    let mut cmd = Command::default();
    let mut seen = Seen::default();
    static PAGES: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let page = PAGES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let (hb, stop_reader, reader) = live_view(&page.to_string());
    let mut run = |from: u64, to: u64| {
        for k in from..to {
            let phase = Phase::of(k);
            // the plant's watchdog: no command delivered for 10 cycles (> watchdog_cycles = 4)
            let delivered = (phase != Phase::NoCommand).then_some(cmd);
            let (u, f) = sup.apply(k, delivered);
            seen.plant(f);
            let truth = plant.truth(k, k * 500_000, u, sup.held(), f);
            plant.advance(k, u);
            let mut regs = plant.registers(k + 1, (k + 1) * 500_000);
            if phase == Phase::SensorRange {
                regs.motor_encoder_counts = i64::MAX / 2; // far beyond sensor.max_abs_theta_m_rad
            }
            let s = sensor.cycle(k + 1, Some(&regs), true, &mut c);
            seen.sensor(s.header.flags);
            let mut e = est.cycle(k + 1, Some(&s), true, &mut c);
            e.header.cycle = k + 1;
            // Every 1000 cycles a swap: snapshot → restore → shadow → switch (50 cycles), all
            // through the same code as the processes, minus the IPC.
            if k % 1000 == 100 {
                est2 = candidates.pop().unwrap_or_else(|| unreachable!());
                next_gen += 1;
                let _ = est2.restore(&est.snapshot(k + 1, next_gen));
                seq += 1;
                let mut m = backdrive_types::SwapControl { candidate_generation: next_gen, ..Default::default() };
                m.header.cycle = seq;
                ctl.arbiter.apply_control(&m);
            }
            ctl.arbiter.offer(&e);
            if k % 1000 > 100 {
                let mut e2 = est2.cycle(k + 1, Some(&s), true, &mut c);
                e2.header.cycle = k + 1;
                ctl.arbiter.offer(&e2);
            }
            let input = ctl.arbiter.select(Some(k + 1));
            // stale estimates for 10 cycles (> hold_cycles = 3): hold, then the safe zero
            let mut k_cmd = ctl.cycle(k + 1, input.as_ref(), phase != Phase::Stale, &mut c);
            seen.controller(k_cmd.header.flags);
            if k_cmd.header.flags & flags::SWITCHED != 0 {
                std::mem::swap(&mut est, &mut est2);
            }
            k_cmd.header.cycle = k + 1;
            cmd = act.cycle(k + 1, Some(&k_cmd), phase != Phase::Stale, &mut c);
            seen.actuator(cmd.header.flags);
            cmd.header.cycle = k + 1;
            est.on_applied_command(&cmd);
            if k % 1000 >= 100 {
                est2.on_applied_command(&cmd); // the candidate sees the same applied commands
            }
            // also the fault paths
            let mut bad = s;
            bad.header.flags = flags::FAULT_NAN;
            let _ = est.cycle(k + 1, Some(&bad), true, &mut c);
            let _ = act.cycle(k + 1, None, false, &mut c);
            timing.on_wake(k, k * 500_000, k * 500_000 + 20_000 + (k % 7) * 1000);
            timing.wakeup_corrected.record_correct(2_000_000, 500_000);
            timing.on_done(k * 500_000, k * 500_000 + 20_000, k * 500_000 + 30_000);
            // the loops' heartbeat and live view (`stage::run`, `plant::process::run`)
            hb.cycle_done(k, true);
            hb.live().cycle(20_000 + (k % 7) * 1000, timing.counters.missed_releases, c.stale_inputs);
            hb.live().plant(
                sup.observed.missed_releases,
                sup.watchdog_trips,
                plant.link_angle_rad(),
                sup.last_applied_nm,
            );
            std::hint::black_box(&truth);
        }
    };
    run(0, 100); // warm-up (first-use paths)
    let before = thread_allocations();
    run(100, 10_100);
    let allocations = thread_allocations() - before;
    stop_reader.store(true, std::sync::atomic::Ordering::Release);
    let (live_reads, live_wakeups) = reader.join().unwrap();
    Exercised {
        allocations,
        switches: ctl.arbiter.status().switches,
        seen,
        final_angle_rad: plant.link_angle_rad(),
        live_reads,
        live_wakeups,
    }
}

#[test]
fn the_cycle_code_of_every_joint_a_stage_allocates_zero_times() {
    report_panics_without_backtrace();
    let cfg = LaunchConfig::default();
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let new_estimator =
        |g: u32| estimator::EstimatorStage::new(estimator::JointAEstimator::from_config(&cfg).unwrap(), period_s, g);
    let ctl = controller::Arbitrated::new(
        controller::ControllerStage::new(
            controller::PaperController::new(controller::params_from_config(&cfg).unwrap()),
            &cfg.controller,
            period_s,
        ),
        controller::arbiter::ArbiterParams { shadow_cycles: 50, tolerance: 1e-3, settled_bound: 1e-2 },
    );
    let x = exercise(&cfg, &new_estimator, ctl);
    assert_eq!(x.allocations, 0, "allocations in 10 000 cycles of stage code");
    assert_eq!(x.live_wakeups, 10_100, "the live view counted every cycle");
    assert!(x.live_reads > 0, "the reader ran alongside");
    assert!(x.switches >= 9, "the swaps happened: {}", x.switches);
    x.seen.assert_all_paths(10);
    // The loop really controlled the joint: the step of one motor turn at 0.1 s (the default
    // reference) is reached. Tolerance as in sim_clock.rs: the PD loop's static friction
    // band F_s/K_p = 0.33 rad motor (3.3 mrad link) plus one encoder count; the last fault
    // window ends 490 cycles (0.25 s) before the end, twice the loop's settling time.
    let target = std::f64::consts::TAU / 100.0;
    assert!((x.final_angle_rad - target).abs() < 4e-3, "link at {}, target {target}", x.final_angle_rad);
}

/// The same for joint B (paper 001, `configs/joint-b.toml`): the voltage plant, the DOB and
/// feed-forward estimator, the 2-DOF PID servo, the 12 V actuator path.
#[test]
fn the_cycle_code_of_every_joint_b_stage_allocates_zero_times() {
    report_panics_without_backtrace();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/joint-b.toml");
    let cfg = LaunchConfig::load(&path).unwrap();
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let new_estimator =
        |g: u32| estimator::EstimatorStage::new(estimator::JointBEstimator::from_config(&cfg).unwrap(), period_s, g);
    let ctl = controller::Arbitrated::new(
        controller::joint_b::ServoStage::new(&cfg),
        controller::arbiter::ArbiterParams { shadow_cycles: 50, tolerance: 1e-3, settled_bound: 1e-2 },
    );
    let x = exercise(&cfg, &new_estimator, ctl);
    assert_eq!(x.allocations, 0, "allocations in 10 000 cycles of joint-B stage code");
    assert_eq!(x.live_wakeups, 10_100, "the live view counted every cycle");
    assert!(x.live_reads > 0, "the reader ran alongside");
    assert!(x.switches >= 9, "the swaps happened: {}", x.switches);
    x.seen.assert_all_paths(10);
    // The 5° step at 0.5 s is held: the last fault window ends 0.245 s before the end, 1.6 ×
    // the design t90 of 0.1495 s (tests/paper001.rs), and the PID's integral removes the
    // static error; 5 % of the step covers the rest of the recovery.
    let target = 5f64.to_radians();
    assert!((x.final_angle_rad - target).abs() < 0.05 * target, "arm at {}, target {target}", x.final_angle_rad);
}

/// The fault windows, repeating every 1000 cycles of the measured run (10 cycles each).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Phase {
    Normal,
    /// The sensor's incremental torque channel out of range: `FAULT_RANGE` at the
    /// sensor-reader, an invalid estimate, the controller's hold-then-safe path.
    SensorRange,
    /// The controller and the actuator-writer see stale inputs.
    Stale,
    /// The plant receives no command: its watchdog trips.
    NoCommand,
}

impl Phase {
    fn of(k: u64) -> Phase {
        match k % 1000 {
            200..210 => Phase::SensorRange,
            400..410 => Phase::Stale,
            600..610 => Phase::NoCommand,
            _ => Phase::Normal,
        }
    }
}

/// Counts of the paths the run took (from the flags of each stage's output), so the test
/// proves its zero allocations cover them.
#[derive(Default, Debug)]
struct Seen {
    sensor_range: u64,
    fallback: u64,
    safe: u64,
    actuator_stale: u64,
    watchdog: u64,
}

impl Seen {
    fn sensor(&mut self, f: u32) {
        self.sensor_range += (f & flags::FAULT_RANGE != 0) as u64;
    }
    fn controller(&mut self, f: u32) {
        self.fallback += (f & flags::FALLBACK != 0) as u64;
        self.safe += (f & flags::SAFE_OUTPUT != 0) as u64;
    }
    fn actuator(&mut self, f: u32) {
        self.actuator_stale += (f & (flags::STALE_INPUT | flags::FALLBACK | flags::SAFE_OUTPUT) != 0) as u64;
    }
    fn plant(&mut self, f: u32) {
        self.watchdog += (f & flags::WATCHDOG != 0) as u64;
    }
    /// Each path at least once in each of `windows` fault windows.
    fn assert_all_paths(&self, windows: u64) {
        assert!(self.sensor_range >= 10 * windows, "sensor range faults: {self:?}");
        assert!(self.fallback >= windows && self.safe >= windows, "hold then safe: {self:?}");
        assert!(self.actuator_stale >= windows, "actuator on stale input: {self:?}");
        // 10 cycles without a command, the watchdog trips after 4: at least 5 per window
        assert!(self.watchdog >= 5 * windows, "plant watchdog: {self:?}");
    }
}

/// The counter the test above relies on does count this thread's allocations.
#[test]
fn the_allocation_counter_sees_an_allocation() {
    let before = thread_allocations();
    let v: Vec<u64> = std::hint::black_box(Vec::with_capacity(16));
    assert_eq!(thread_allocations() - before, 1);
    drop(v);
}

/// The debug-build cycle check (`OwnAllocations`, asserted around every cycle of the stage and
/// plant loops) counts the project's own allocations and not those inside an iceoryx2 call
/// (`in_ipc`).
#[test]
fn own_allocations_exclude_those_inside_ipc_calls() {
    let own = backdrive_rt::alloc::OwnAllocations::begin();
    let v: Vec<u64> = backdrive_rt::alloc::in_ipc(|| std::hint::black_box(Vec::with_capacity(4)));
    assert_eq!(own.since(), 0, "an allocation inside in_ipc is iceoryx2's");
    let w: Vec<u64> = std::hint::black_box(Vec::with_capacity(4));
    assert_eq!(own.since(), 1, "one of our own");
    drop((v, w));
}

/// The EtherCAT back-end's cycle code allocates nothing either: the CiA 402 master (inputs to
/// registers, outputs for the next frame), the process-image packing, and on the simulated
/// clock the drive emulator answering the cyclic LRW frame with the loopback plant's joint A
/// behind it, for 10 000 cycles, with a wrong working counter, a lost frame, a late frame and a
/// drive fault (each followed by the operator's reset) on the way.
#[test]
fn the_ethercat_cycle_code_allocates_zero_times() {
    use backdrive_cia402::{CycleInput, Master, Scaling, TxPdo};
    report_panics_without_backtrace();
    let cfg = LaunchConfig::default();
    let scaling = Scaling::new(1000, 1.0, 1.0);
    let id = ethercat_sim::sii::Identity { vendor_id: 0xB4D, product_code: 0x10402, revision: 1, serial: 1 };
    let mut emu = ethercat_sim::Emulator::new(id, scaling, plant::process::LoopbackPlant::from_config(&cfg));
    ethercat_sim::testing::to_op(&mut emu);
    let frame = ethercat_sim::testing::lrw_frame();
    let d0 = ethercat_sim::testing::LRW_DATA;
    let (mut tx, mut rx) = (frame.clone(), vec![0u8; frame.len()]);
    let mut master = Master::new(scaling);
    let mut out = master.output(0.0);
    let (mut valid, mut faulted, mut max_tau) = (0u64, 0u64, 0.0f64);
    let mut run = |from: u64, to: u64| {
        for k in from..to {
            match k % 2000 {
                500 => emu.inject.wrong_wkc_frames = 1,
                1000 => emu.inject.drop_frames = 1,
                1500 => emu.inject.late_frames = 1,
                1900 => emu.inject.drive_fault = Some(0x2310),
                0 | 520 | 1020 | 1520 | 1920 => master.reset(),
                _ => {}
            }
            tx[d0..d0 + 2].copy_from_slice(&out.controlword.to_le_bytes());
            tx[d0 + 2] = out.mode as u8;
            tx[d0 + 3..d0 + 5].copy_from_slice(&out.target_torque.to_le_bytes());
            let n = emu.process(&tx, &mut rx);
            let late = emu.take_late(&mut rx[..]);
            let input = if n == 0 || late > 0 {
                CycleInput::Lost
            } else {
                let wkc = u16::from_le_bytes([rx[d0 + 18], rx[d0 + 19]]);
                let i = &rx[d0 + 5..d0 + 18];
                let pdo = TxPdo {
                    statusword: u16::from_le_bytes([i[0], i[1]]),
                    mode_display: i[2] as i8,
                    position: i32::from_le_bytes([i[3], i[4], i[5], i[6]]),
                    velocity: i32::from_le_bytes([i[7], i[8], i[9], i[10]]),
                    torque_actual: i16::from_le_bytes([i[11], i[12]]),
                    joint_torque: 0,
                };
                if wkc == 3 {
                    CycleInput::Ok(pdo)
                } else {
                    CycleInput::BadWkc { got: wkc, expected: 3 }
                }
            };
            let r = master.receive(k, k * 500_000, input);
            if r.header.is_valid() {
                valid += 1;
            } else if r.header.flags & flags::ANY_FAULT != 0 {
                faulted += 1;
            }
            // A small oscillating torque command, as a controller would send.
            out = master.output(0.2 * ((k as f64) * 0.01).sin());
            emu.step(k, (k + 1) * 500_000);
            max_tau = max_tau.max(emu.applied_torque_nm().abs());
        }
    };
    run(0, 100);
    let before = thread_allocations();
    run(100, 10_100);
    let allocations = thread_allocations() - before;
    assert_eq!(allocations, 0, "allocations in 10 000 EtherCAT cycles");
    assert!(valid > 9000, "the drive was enabled most of the time: {valid} valid");
    assert!(faulted >= 20, "the fault paths ran: {faulted}");
    assert!(max_tau > 0.15, "torque reached the joint: {max_tau}");
    assert!(emu.stats.dropped >= 5 && emu.stats.late >= 5 && emu.stats.wrong_wkc >= 5, "{:?}", emu.stats);
}

/// The whole [`backdrive_ethercat::EthercatBackend`] cycle on the simulated transport allocates
/// nothing on this thread: the hardware loop's `truth`, `apply` (the CiA 402 master's outputs,
/// the process image, ethercrab's `group.tx_rx` polled with a no-op waker, the emulator answering
/// its LRW, the joint-A physics stepping) and `registers` (the input frame, its working counter,
/// `Master::receive`), for 10 000 cycles, with a lost frame, a wrong working counter, a late reply
/// and a drive fault (each followed by the operator's reset) on the way. (ethercrab's per-frame
/// PDU timer is `async_io::Timer::never()` on this transport: no reactor thread is involved,
/// `services/ethercat/src/backend.rs`.)
#[test]
fn the_ethercat_backend_cycle_allocates_zero_times() {
    use backdrive_hardware::JointBackend;
    report_panics_without_backtrace();
    let mut cfg = LaunchConfig::default();
    cfg.pipeline.clock = backdrive_config::ClockMode::Sim;
    cfg.hardware.backend = backdrive_config::Backend::Ethercat;
    cfg.hardware.ethercat = Some(backdrive_config::EthercatConfig {
        rated_torque_nm: 0.5,
        joint_torque: Some(backdrive_config::JointTorqueChannel {
            index: 0x2001,
            subindex: 0,
            nm_per_count: cfg.sensor.te_incremental_resolution_nm,
        }),
        ..Default::default()
    });
    let mut b = backdrive_ethercat::EthercatBackend::from_config(&cfg).expect("start-up");
    let p = cfg.period_ns();
    let cmd = Command::default();
    let (mut valid, mut faulted, mut max_tau) = (0u64, 0u64, 0.0f64);
    let mut run = |b: &mut backdrive_ethercat::EthercatBackend, from: u64, to: u64| {
        for k in from..to {
            let inj = &mut b.emulator_mut().unwrap().inject;
            match k % 2000 {
                500 => inj.wrong_wkc_frames = 1,
                1000 => inj.drop_frames = 1,
                1500 => inj.late_frames = 1,
                1900 => inj.drive_fault = Some(0x2310),
                0 | 520 | 1020 | 1520 | 1920 => b.master.reset(),
                _ => {}
            }
            let u = 0.2 * ((k as f64) * 0.01).sin();
            std::hint::black_box(b.truth(k, k * p, u, &cmd, 0));
            b.apply(k, u, None);
            let r = b.registers(k + 1, (k + 1) * p);
            if r.header.is_valid() {
                valid += 1;
            } else if r.header.flags & flags::ANY_FAULT != 0 {
                faulted += 1;
            }
            max_tau = max_tau.max(b.emulator().unwrap().applied_torque_nm().abs());
        }
    };
    b.registers(0, 0);
    run(&mut b, 0, 100);
    let before = thread_allocations();
    run(&mut b, 100, 10_100);
    let allocations = thread_allocations() - before;
    assert_eq!(allocations, 0, "allocations in 10 000 EtherCAT back-end cycles");
    assert!(valid > 9000, "the drive was enabled most of the time: {valid} valid");
    assert!(faulted >= 20, "the fault paths ran: {faulted}");
    assert!(max_tau > 0.15, "torque reached the joint: {max_tau}");
    let s = b.emulator().unwrap().stats;
    assert!(s.dropped >= 5 && s.late >= 5 && s.wrong_wkc >= 5, "{s:?}");
    assert!(b.counters.lost >= 10 && b.counters.bad_wkc >= 5, "{:?}", b.counters);
}
