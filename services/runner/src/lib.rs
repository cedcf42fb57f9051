//! The in-process runner of the simulated clock (`launch --sim --in-process`,
//! `pipeline.runner = "in-process"`): the plant, the four stages and the recorder's row
//! writer in one process and one thread, in the lock-step order of the multi-process
//! simulated clock, with no iceoryx2 in between.
//!
//! Each cycle k, as the processes do it on the simulated clock:
//!
//! 1. the plant's registers of cycle k go to the sensor-reader, whose output goes to the
//!    estimator, then the controller, then the actuator-writer, each through its own
//!    `take_input` and `cycle` ([`backdrive_rt::stage::LockStep`], the same steps as the
//!    stage loop's simulated-clock path);
//! 2. the actuator-writer's command of cycle k goes to the plant and to the estimator's
//!    applied-command inbox (which the estimator drains before its cycle k + 1, as its
//!    subscriber does, since the plant can publish cycle k + 1 only after it took command k);
//! 3. the plant runs [`plant::process::sim_cycle`] (the plant process's code): the truth row of
//!    cycle k, written with the recorder's own [`TraceRow`] / [`TraceWriter`] (and its
//!    [`InputRow`] to `inputs.csv`), and the registers of cycle k + 1.
//!
//! The stages are built by the same constructors their processes use, from the same
//! configuration, so `trace.csv` is byte-identical to the multi-process run's. What differs:
//! no hot-swap (the launcher refuses `swap.swap_at_s` with this runner), and fault injection
//! that would end a process (`estimator.inject_fault`) is refused too.
//!
//! `run.mcap` goes through the recorder's own [`recorder::mcap_out::McapOut`] (its writer
//! thread, encoder and cycle order), fed what the recorder's taps would have seen: each
//! cycle's four stage outputs and the truth; after the last cycle, what the processes do
//! before they are stopped: the stages run on the plant's registers of cycle n (the plant
//! publishes them and stops; it never runs cycle n), the actuator-writer's final safe output
//! (cycle n + 1), and the controller's arbitration status in its final state. The file is
//! byte-identical to the processes' (`tests/inprocess.rs`).
//!
//! A stop request ([`backdrive_rt::signals`]: SIGTERM, SIGINT or SIGHUP, once the caller
//! installed the handlers) is polled at the start of every cycle (one atomic load) and ends the
//! run in order, as the launcher stops the processes: the cycles run so far are complete in
//! `trace.csv`, the actuator-writer's final (STOPPING) zero reaches the plant, and `run.mcap`
//! gets its summary and footer. [`InProcessRun::stop_signal`] says which signal stopped it.

use backdrive_config::{Backend, LaunchConfig, PlantModel};
use backdrive_hardware::JointBackend;
use backdrive_report::{InputRow, InputWriter, TraceRow, TraceWriter};
use backdrive_rt::clock::now_ns;
use backdrive_rt::stage::{LockStep, Stage, StageLifecycle};
use backdrive_rt::stats::StageStats;
use backdrive_types::{Estimate, SensorRegisters, StageId};
use recorder::mcap_out::{self, McapOut, Row};
use std::path::{Path, PathBuf};

pub mod replay;
mod rows;

/// Why an in-process run could not run or complete.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    /// The estimator could not be built from the configuration (a file it names, its
    /// parameters).
    #[error("estimator: {0}")]
    Estimator(String),
    /// The controller's gains are refused.
    #[error("controller: {0}")]
    Controller(String),
    /// `trace.csv` could not be created or written.
    #[error("{path}: {source}")]
    Trace { path: PathBuf, source: std::io::Error },
    /// The hardware back-end could not be started (the EtherCAT start-up against the emulator).
    #[error("hardware: {0}")]
    Hardware(String),
    /// A stage produced no output for a cycle (the multi-process lock-step would stall there).
    #[error("the lock-step stalled at cycle {cycle}: the {stage} published no output")]
    Stalled { cycle: u64, stage: &'static str },
}

/// The figures of a completed in-process run.
#[derive(Debug, Clone)]
pub struct InProcessRun {
    /// Cycles simulated (trace rows written).
    pub cycles: u64,
    /// Wall time of the loop (s) and simulated seconds per wall second.
    pub wall_s: f64,
    pub sim_s_per_s: f64,
    /// Each stage's stats, as its process would write them (`stats/<stage>.json`).
    pub stats: Vec<StageStats>,
    /// The run was stopped before its last cycle by a stop request: the signal's number
    /// ([`backdrive_rt::signals::last_signal`], 0 for a request from inside the process).
    pub stop_signal: Option<i32>,
}

/// Runs `cfg` (its `pipeline.duration_s`) in process, writing `run_dir/trace.csv`.
pub fn run(cfg: &LaunchConfig, run_dir: &Path) -> Result<InProcessRun, RunnerError> {
    let first = backdrive_rt::child::FIRST_GENERATION;
    if cfg.plant.model == PlantModel::JointB {
        let algo = estimator::JointBEstimator::from_config(cfg).map_err(|e| RunnerError::Estimator(e.to_string()))?;
        let est = estimator::stage_of(cfg, algo, first, false);
        let ctl = controller::joint_b_stage(cfg);
        return run_chain(cfg, run_dir, est, ctl);
    }
    let algo = estimator::JointAEstimator::from_config(cfg).map_err(|e| RunnerError::Estimator(e.to_string()))?;
    let est = estimator::stage_of(cfg, algo, first, false);
    let ctl = controller::joint_a_stage(cfg).map_err(|e| RunnerError::Controller(e.to_string()))?;
    run_chain(cfg, run_dir, est, ctl)
}

/// The chain with the hardware back-end of `[hardware] backend`: the loopback plant, or the
/// EtherCAT back-end on its simulated transport (ethercrab and the drive emulator, pumped on this
/// thread), both through `plant::process::sim_cycle`.
fn run_chain<E, C>(
    cfg: &LaunchConfig,
    run_dir: &Path,
    est: E,
    ctl: controller::Arbitrated<C>,
) -> Result<InProcessRun, RunnerError>
where
    E: StageLifecycle + Stage<In = SensorRegisters, Out = Estimate>,
    C: controller::ControlStep,
{
    match cfg.hardware.backend {
        Backend::Loopback => {
            let (plant, sup) = plant::process::sim_plant(cfg);
            run_loop(cfg, run_dir, est, ctl, plant, sup)
        }
        Backend::Ethercat => {
            let mut b = backdrive_ethercat::EthercatBackend::from_config(cfg)
                .map_err(|e| RunnerError::Hardware(e.to_string()))?;
            b.start().map_err(RunnerError::Hardware)?;
            let sup = plant::process::CommandSupervisor::new(cfg.plant.watchdog_cycles);
            run_loop(cfg, run_dir, est, ctl, b, sup)
        }
    }
}

fn run_loop<E, C, B>(
    cfg: &LaunchConfig,
    run_dir: &Path,
    est: E,
    ctl: controller::Arbitrated<C>,
    mut plant: B,
    mut sup: plant::process::CommandSupervisor,
) -> Result<InProcessRun, RunnerError>
where
    E: StageLifecycle + Stage<In = SensorRegisters, Out = Estimate>,
    C: controller::ControlStep,
    B: JointBackend,
{
    let period_ns = cfg.period_ns();
    let period_s = period_ns as f64 * 1e-9;
    let sr = sensor_reader::SensorReader::new(cfg.sensor.clone())
        .with_period_s(period_s)
        .with_rad_per_count(cfg.motor_rad_per_count());
    let mut sr = LockStep::new(sr);
    let mut est = LockStep::new(est);
    let mut ctl = LockStep::new(ctl);
    let mut act = LockStep::new(actuator_writer::ActuatorWriter::new(cfg.actuator.clone()));
    let n_cycles = plant::process::sim_cycles(cfg);

    let path = run_dir.join("trace.csv");
    let trace_err = |source| RunnerError::Trace { path: path.clone(), source };
    let file = std::fs::File::create(&path).map_err(trace_err)?;
    let w = TraceWriter::with_capacity(1 << 20, file).map_err(trace_err)?;
    let ipath = run_dir.join("inputs.csv");
    let inputs_err = |source| RunnerError::Trace { path: ipath.clone(), source };
    let iw = InputWriter::with_capacity(1 << 18, std::fs::File::create(&ipath).map_err(inputs_err)?);
    let mut rows = rows::RowThread::spawn(w, iw).map_err(trace_err)?;
    let mut mcap = McapOut::create_if(cfg.pipeline.mcap, &run_dir.join("run.mcap"), true);

    let started = std::time::Instant::now();
    let mut regs = plant.registers(0, plant::process::sim_release_ns(0, period_ns));
    regs.header.stamp(StageId::Plant, now_ns());
    let mut k = 0u64;
    let mut stop_signal = None;
    while k < n_cycles {
        if backdrive_rt::signals::stop_requested() {
            stop_signal = Some(backdrive_rt::signals::last_signal());
            break;
        }
        let stalled = |stage: StageId| RunnerError::Stalled { cycle: k, stage: stage.name() };
        sr.input.push(regs);
        let s = sr.step(now_ns()).ok_or_else(|| stalled(StageId::SensorReader))?;
        est.input.push(s);
        let e = est.step(now_ns()).ok_or_else(|| stalled(StageId::Estimator))?;
        ctl.input.push(e);
        let c = ctl.step(now_ns()).ok_or_else(|| stalled(StageId::Controller))?;
        act.input.push(c);
        let cmd = act.step(now_ns()).ok_or_else(|| stalled(StageId::ActuatorWriter))?;
        est.applied.push(cmd);
        let (truth, r) = plant::process::sim_cycle(&mut plant, &mut sup, k, period_ns, Some(cmd));
        if rows.push(TraceRow::from(&truth), InputRow::from(&truth)).is_err() {
            break; // the writer failed: its error comes from finish()
        }
        for row in [Row::Sensor(s), Row::Estimate(e), Row::Command(c), Row::Actuator(cmd), Row::Truth(truth)] {
            mcap.record(row);
        }
        mcap.release_through(k);
        regs = r;
        regs.header.stamp(StageId::Plant, now_ns());
        k += 1;
    }
    // What the processes do after the plant's last cycle, before the launcher stops them (the
    // recorder's taps see it): the stages run on the registers of cycle n the plant published;
    // the actuator-writer stops with its safe zero; the controller's status is final.
    sr.input.push(regs);
    if let Some(s) = sr.step(now_ns()) {
        mcap.record(Row::Sensor(s));
        est.input.push(s);
        if let Some(e) = est.step(now_ns()) {
            mcap.record(Row::Estimate(e));
            ctl.input.push(e);
            if let Some(c) = ctl.step(now_ns()) {
                mcap.record(Row::Command(c));
                act.input.push(c);
                if let Some(cmd) = act.step(now_ns()) {
                    mcap.record(Row::Actuator(cmd));
                }
            }
        }
    }
    if let Some(f) = act.final_output(now_ns()) {
        mcap.record(Row::Actuator(f));
        if stop_signal.is_some() {
            // Stopped: the plant takes the actuator-writer's final zero (STOPPING), as the
            // plant process does at a stop, so the motor ends undriven.
            sup.apply(k, Some(f));
        }
    }
    let status = *ctl.stage.arbiter.status();
    mcap.record_swap_status(&status, status.header.cycle * period_ns);
    match rows.finish() {
        Ok(()) => {}
        Err(rows::RowError::Trace(e)) => return Err(trace_err(e)),
        Err(rows::RowError::Inputs(e)) => return Err(inputs_err(e)),
    }
    mcap.finish();
    let wall_s = started.elapsed().as_secs_f64();
    sup.finish();
    plant.shutdown();

    let common = |name: &str, id: StageId| StageStats {
        stage: name.into(),
        pid: std::process::id(),
        exe: backdrive_rt::stats::own_exe(),
        core: cfg.stages.get(id).core,
        priority: None,
        trigger: Some(cfg.trigger_of(id)),
        clock: Some(cfg.pipeline.clock),
        ..Default::default()
    };
    fn of_stage<S: StageLifecycle>(mut s: StageStats, l: &LockStep<S>) -> StageStats {
        s.counters = l.counters;
        s.first_cycle = l.first_cycle;
        s.next_cycle = l.last_cycle.map(|c| c + 1);
        s.extra = l.stage.extra_stats();
        s
    }
    let plant_stats = StageStats {
        counters: sup.observed,
        first_cycle: (k > 0).then_some(0),
        next_cycle: (k > 0).then_some(k),
        extra: plant::process::plant_extra(&sup, &plant, cfg, k, 0, 0, None),
        ..common("plant", StageId::Plant)
    };
    let per_topic = |v: &[u64; mcap_out::CHANNELS]| {
        mcap_out::TOPICS.iter().zip(v).map(|(t, n)| (t.to_string(), *n)).collect::<std::collections::BTreeMap<_, _>>()
    };
    let recorder = StageStats {
        extra: backdrive_report::extra_json(&backdrive_report::RecorderExtra {
            rows: k,
            gaps: 0,
            last_cycle: k.checked_sub(1),
            write_error: None,
            mcap_messages: per_topic(&mcap.messages),
            mcap_drops: per_topic(&mcap.drops),
            mcap_error: mcap.error.clone(),
            mcap_cpu_ns: mcap.writer_cpu_ns,
            first_cycle: (k > 0).then_some(0),
            ..Default::default()
        }),
        ..common("recorder", StageId::Recorder)
    };
    let stats = vec![
        plant_stats,
        of_stage(common("sensor-reader", StageId::SensorReader), &sr),
        of_stage(common("estimator", StageId::Estimator), &est),
        of_stage(common("controller", StageId::Controller), &ctl),
        of_stage(common("actuator-writer", StageId::ActuatorWriter), &act),
        recorder,
    ];
    Ok(InProcessRun {
        cycles: k,
        wall_s,
        sim_s_per_s: if wall_s > 0.0 { k as f64 * period_s / wall_s } else { f64::INFINITY },
        stats,
        stop_signal,
    })
}
