//! Replay: a recorded run's estimator inputs through the current build's sensor-reader,
//! estimator, controller and actuator-writer (the same constructors and `cycle` code as the
//! processes, through [`LockStep`]), in the order the recorded estimator consumed them: cycle
//! k's registers, after the command applied in cycle k − 1 (the estimator drains it before its
//! cycle k). The controller makes its own references from the configuration and k, as it did
//! in the run.
//!
//! The recording is read through [`Recording`], so its source can change (`inputs.csv` now;
//! `run.mcap` once it carries the same channels) without touching the replay.

use backdrive_config::{ClockMode, LaunchConfig, PlantModel};
use backdrive_report::InputRow;
use backdrive_rt::stage::{LockStep, Stage, StageLifecycle};
use backdrive_types::{flags, Command, CycleHeader, Estimate, SensorRegisters};
use std::path::{Path, PathBuf};

/// A run's recorded estimator inputs and the commands that came out of them, cycle by cycle.
pub trait Recording {
    /// Every recorded cycle, in the order the estimator consumed them.
    fn cycles(&self) -> Result<Vec<InputRow>, String>;
}

/// The recording in a run folder's `inputs.csv` (written by the recorder and the in-process
/// runner beside `trace.csv`).
pub struct CsvRecording {
    pub path: PathBuf,
}

impl CsvRecording {
    pub fn of_run(run_dir: &Path) -> Self {
        CsvRecording { path: run_dir.join("inputs.csv") }
    }
}

impl Recording for CsvRecording {
    fn cycles(&self) -> Result<Vec<InputRow>, String> {
        backdrive_report::read_inputs(&self.path)
    }
}

/// The compared quantities of one cycle: τ̂_f (Nm), the fused joint torque (Nm) and the
/// command (τ_m in Nm, or e in V for a voltage-driven joint).
pub const QUANTITIES: [&str; 3] = ["tau_f_hat_nm", "tau_t_nm", "command"];

/// One compared cycle: the recorded and the replayed values of [`QUANTITIES`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ComparedCycle {
    pub cycle: u64,
    pub recorded: [f64; 3],
    pub replayed: [f64; 3],
}

/// The outcome of a replay.
#[derive(Debug, Clone, Default)]
pub struct Replayed {
    /// Cycles fed through the estimator.
    pub fed: u64,
    /// Cycles whose own command the plant applied (the others held an older one, a miss):
    /// the ones compared.
    pub compared: Vec<ComparedCycle>,
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("the recording: {0}")]
    Recording(String),
    #[error("the recording has no cycles")]
    Empty,
    #[error(transparent)]
    Build(#[from] crate::RunnerError),
}

/// Replays `rec` through the stages of `cfg` (the run's configuration, with any changed
/// parameters).
pub fn replay(cfg: &LaunchConfig, rec: &dyn Recording) -> Result<Replayed, ReplayError> {
    let rows = rec.cycles().map_err(ReplayError::Recording)?;
    if rows.is_empty() {
        return Err(ReplayError::Empty);
    }
    // One input at a time, in order: the simulated clock's construction (the estimator takes
    // each queued input in order; the controller waits for no candidate).
    let mut cfg = cfg.clone();
    cfg.pipeline.clock = ClockMode::Sim;
    let first = backdrive_rt::child::FIRST_GENERATION;
    let cfg = &cfg;
    if cfg.plant.model == PlantModel::JointB {
        let algo =
            estimator::JointBEstimator::from_config(cfg).map_err(|e| crate::RunnerError::Estimator(e.to_string()))?;
        let est = estimator::stage_of(cfg, algo, first, false);
        return Ok(replay_chain(cfg, &rows, est, controller::joint_b_stage(cfg), true));
    }
    let algo =
        estimator::JointAEstimator::from_config(cfg).map_err(|e| crate::RunnerError::Estimator(e.to_string()))?;
    let est = estimator::stage_of(cfg, algo, first, false);
    let ctl = controller::joint_a_stage(cfg).map_err(|e| crate::RunnerError::Controller(e.to_string()))?;
    Ok(replay_chain(cfg, &rows, est, ctl, false))
}

/// The registers of a recorded cycle, as the plant published them (valid, released at k·P).
fn registers(r: &InputRow, period_ns: u64) -> SensorRegisters {
    let release_ns = r.cycle * period_ns;
    SensorRegisters {
        header: CycleHeader { cycle: r.cycle, release_ns, flags: flags::VALID, ..Default::default() },
        sampled_ns: release_ns,
        motor_encoder_counts: r.motor_encoder_counts,
        te_incremental_counts: r.te_incremental_counts,
        te_absolute_counts: r.te_absolute_counts,
        aux_counts: [r.aux0_counts, 0, 0, 0],
        ..Default::default()
    }
}

/// The command the plant held in a recorded cycle, as the actuator-writer wrote it.
fn applied(r: &InputRow) -> Command {
    Command {
        header: CycleHeader {
            cycle: r.cmd_cycle,
            flags: r.cmd_flags,
            generation: r.cmd_generation,
            ..Default::default()
        },
        tau_m_nm: r.cmd_tau_m_nm,
        e_v: r.cmd_e_v,
        tau_f_hat_nm: r.tau_f_hat_nm,
        tau_t_meas_nm: r.tau_t_meas_nm,
        ..Default::default()
    }
}

fn replay_chain<E, C>(cfg: &LaunchConfig, rows: &[InputRow], est: E, ctl: C, voltage: bool) -> Replayed
where
    E: StageLifecycle + Stage<In = SensorRegisters, Out = Estimate>,
    C: StageLifecycle + Stage<In = Estimate, Out = Command>,
{
    let period_ns = cfg.period_ns();
    let sr = sensor_reader::SensorReader::new(cfg.sensor.clone()).with_period_s(period_ns as f64 * 1e-9);
    let mut sr = LockStep::new(sr);
    let mut est = LockStep::new(est);
    let mut ctl = LockStep::new(ctl);
    let mut act = LockStep::new(actuator_writer::ActuatorWriter::new(cfg.actuator.clone()));
    let mut out = Replayed::default();
    let mut last_applied: Option<u64> = None;
    let mut prev: Option<&InputRow> = None;
    for r in rows {
        // The command applied in the cycle before: what the estimator had drained (a held
        // command of an earlier cycle was drained then, not again).
        if let Some(p) = prev {
            if p.cmd_flags & flags::VALID != 0 && last_applied.is_none_or(|c| p.cmd_cycle > c) {
                est.applied.push(applied(p));
                last_applied = Some(p.cmd_cycle);
            }
        }
        prev = Some(r);
        sr.input.push(registers(r, period_ns));
        let Some(s) = sr.step(0) else { continue };
        est.input.push(s);
        let Some(e) = est.step(0) else { continue };
        ctl.input.push(e);
        let Some(c) = ctl.step(0) else { continue };
        act.input.push(c);
        let Some(a) = act.step(0) else { continue };
        out.fed += 1;
        if r.cmd_cycle == r.cycle && r.flags & flags::MISSED == 0 {
            let (rec_u, rep_u) = if voltage { (r.cmd_e_v, a.e_v) } else { (r.cmd_tau_m_nm, a.tau_m_nm) };
            out.compared.push(ComparedCycle {
                cycle: r.cycle,
                recorded: [r.tau_f_hat_nm, r.tau_t_meas_nm, rec_u],
                replayed: [a.tau_f_hat_nm, a.tau_t_meas_nm, rep_u],
            });
        }
    }
    out
}

/// The differences of a replay per quantity: largest absolute and RMS, and whether every
/// compared value is the same bits.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Differences {
    pub identical: bool,
    pub max_abs: [f64; 3],
    pub rms: [f64; 3],
}

impl Replayed {
    pub fn differences(&self) -> Differences {
        let mut d = Differences { identical: true, ..Default::default() };
        let mut sq = [0.0; 3];
        for c in &self.compared {
            for i in 0..3 {
                let (a, b) = (c.recorded[i], c.replayed[i]);
                if a.to_bits() != b.to_bits() {
                    d.identical = false;
                }
                let x = if a.is_nan() && b.is_nan() { 0.0 } else { (a - b).abs() };
                d.max_abs[i] = d.max_abs[i].max(x);
                sq[i] += x * x;
            }
        }
        let n = self.compared.len().max(1) as f64;
        for i in 0..3 {
            d.rms[i] = (sq[i] / n).sqrt();
        }
        d
    }
}
