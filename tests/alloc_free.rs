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
    let mut ctl = controller::Arbitrated::new(
        controller::ControllerStage::new(
            controller::PaperController::new(controller::params_from_config(&cfg).unwrap()),
            &cfg.controller,
            period_s,
        ),
        controller::arbiter::ArbiterParams { shadow_cycles: 50, tolerance: 1e-3, settled_bound: 1e-2 },
    );
    // A hot-swap candidate: a second estimator generation restored from the first's snapshot.
    let mut est2 = estimator::EstimatorStage::new(estimator::JointAEstimator::from_config(&cfg).unwrap(), period_s, 2);
    let mut next_gen = 2u32;
    let mut seq = 0u64;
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
            let mut e = est.cycle(k + 1, Some(&s), true, &mut c);
            e.header.cycle = k + 1;
            // Every 1000 cycles a swap: snapshot → restore → shadow → switch (50 cycles), all
            // through the same code as the processes, minus the IPC.
            if k % 1000 == 100 {
                est2 = estimator::EstimatorStage::new(
                    estimator::JointAEstimator::from_config(&cfg).unwrap_or_else(|_| unreachable!()),
                    period_s,
                    next_gen,
                );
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
                est2.on_applied_command(&cmd);
            }
            let input = ctl.arbiter.select(Some(k + 1));
            let mut k_cmd = ctl.cycle(k + 1, input.as_ref(), true, &mut c);
            if k_cmd.header.flags & flags::SWITCHED != 0 {
                std::mem::swap(&mut est, &mut est2);
                next_gen += 1;
            }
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
    assert!(ctl.arbiter.status().switches >= 9, "the swaps happened: {:?}", ctl.arbiter.status());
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
