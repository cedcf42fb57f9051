//! Our own cycle code allocates nothing: every stage's per-cycle computation, the plant's
//! integration and supervision, and the histogram records run for thousands of cycles under
//! the real-time TLSF allocator with zero allocations on this thread.
//!
//! (iceoryx2's own allocation per `loan_uninit` is measured per process in `sim_clock.rs`.)

#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

use backdrive_rt::alloc::thread_allocations;
use backdrive_rt::config::LaunchConfig;
use backdrive_rt::histo::{Counters, StageTiming};
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, Command};

#[test]
fn the_cycle_code_of_every_stage_allocates_zero_times() {
    let cfg = LaunchConfig::default();
    let period_s = cfg.period_ns() as f64 * 1e-9;
    // Set-up: allocations allowed here.
    let mut plant = plant::process::LoopbackPlant::from_config(&cfg);
    let mut sup = plant::process::CommandSupervisor::new(cfg.plant.watchdog_cycles);
    let mut sensor = sensor_reader::SensorReader::new(cfg.sensor.clone());
    let mut est = estimator::EstimatorStage::new(estimator::JointAEstimator::from_config(&cfg).unwrap(), period_s, 1);
    let mut ctl = controller::ControllerStage::new(
        controller::PaperController::new(controller::params_from_config(&cfg).unwrap()),
        &cfg.controller,
        period_s,
    );
    let mut act = actuator_writer::ActuatorWriter::new(cfg.actuator.clone());
    let mut timing = StageTiming::new(cfg.period_ns());
    let mut c = Counters::default();
    let mut cmd = Command::default();

    let mut run = |from: u64, to: u64| {
        for k in from..to {
            let (u, f) = sup.apply(k, Some(cmd));
            let truth = plant.truth(k, k * 500_000, u, sup.held(), f);
            plant.advance(k, u);
            let regs = plant.registers(k + 1, (k + 1) * 500_000);
            let s = sensor.cycle(k + 1, Some(&regs), true, &mut c);
            let e = est.cycle(k + 1, Some(&s), true, &mut c);
            let mut k_cmd = ctl.cycle(k + 1, Some(&e), true, &mut c);
            k_cmd.header.cycle = k + 1;
            cmd = act.cycle(k + 1, Some(&k_cmd), true, &mut c);
            cmd.header.cycle = k + 1;
            est.on_applied_command(&cmd);
            // also the fault paths
            let mut bad = s;
            bad.header.flags = flags::FAULT_NAN;
            let _ = est.cycle(k + 1, Some(&bad), true, &mut c);
            let _ = act.cycle(k + 1, None, false, &mut c);
            timing.on_wake(k, k * 500_000, k * 500_000 + 20_000 + (k % 7) * 1000);
            timing.wakeup_corrected.record_correct(2_000_000, 500_000);
            timing.on_done(k * 500_000, k * 500_000 + 20_000, k * 500_000 + 30_000);
            std::hint::black_box(&truth);
        }
    };
    run(0, 100); // warm-up (first-use paths)
    let before = thread_allocations();
    run(100, 10_100);
    let after = thread_allocations();
    assert_eq!(after - before, 0, "allocations in 10 000 cycles of stage code");
    // and the joint really moved: the loop was not optimised into nothing
    assert!(cmd.header.cycle == 10_100);
}

/// The counter the test above relies on does count this thread's allocations.
#[test]
fn the_allocation_counter_sees_an_allocation() {
    let before = thread_allocations();
    let v: Vec<u64> = std::hint::black_box(Vec::with_capacity(16));
    assert_eq!(thread_allocations() - before, 1);
    drop(v);
}
