//! Replay: a recorded run's estimator inputs through the current build's estimator and
//! controller (the same constructors and `take_input`/`cycle` code as the processes).
//!
//! Two recordings ([`Recording`]):
//! - **`run.mcap`** ([`McapRecording`], the default when it exists): the estimator's side.
//!   Every estimate says what it consumed (`Estimate::input_cycle`, the inputs taken from the
//!   queue, the applied commands drained: `taken_*`, `applied_*`), every command which
//!   estimate the controller ran with (`Command::input_cycle`). The replay feeds exactly that
//!   sequence, estimate by estimate, from the recorded sensor-reader outputs and actuator
//!   writes: a real-time run whose estimator stalled, missed or folded in a backlog replays
//!   exactly (the estimator is a pure function of what it consumed), as a simulated one does.
//! - **`inputs.csv`** ([`CsvRecording`], the fallback): the plant's side, one row per cycle
//!   (the raw registers, the applied command). The sensor-reader, estimator, controller and
//!   actuator-writer run in lock-step over it ([`LockStep`]): cycle k's registers after the
//!   command applied in cycle k − 1. Exact for runs without misses only (a stalled estimator
//!   consumed other inputs than the plant published).
//!
//! The controller makes its own references from the configuration and k, as it did in the run.

use backdrive_config::{ClockMode, LaunchConfig, PlantModel};
use backdrive_report::InputRow;
use backdrive_rt::histo::Counters;
use backdrive_rt::inbox::{Inbox, LocalInbox};
use backdrive_rt::stage::{stamp_output, LockStep, Stage, StageLifecycle};
use backdrive_types::{flags, marked_cycles, Command, CycleHeader, Estimate, SensorRegisters, NO_CYCLE};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What a recording holds.
#[derive(Debug, Clone)]
pub enum Recorded {
    /// The plant's side (`inputs.csv`): every cycle's raw registers and applied command.
    PlantSide(Vec<InputRow>),
    /// The estimator's side (`run.mcap`): its inputs and what each estimate consumed.
    EstimatorSide(EstimatorSide),
}

/// A run's recorded estimator inputs and the commands that came out of them.
pub trait Recording {
    /// The file it reads (for the report).
    fn source(&self) -> String;
    /// Reads it.
    fn read(&self) -> Result<Recorded, String>;
}

/// The estimator's side of a recorded run.
#[derive(Debug, Clone, Default)]
pub struct EstimatorSide {
    /// The sensor-reader's outputs (the estimator's inputs), by cycle.
    pub sensor: BTreeMap<u64, SensorRegisters>,
    /// The actuator-writer's outputs (the applied commands the estimator drains), by cycle.
    pub applied: BTreeMap<u64, Command>,
    /// The estimates of the first estimator generation, in the order it produced them.
    pub estimates: Vec<Estimate>,
    /// The controller's commands, in order.
    pub commands: Vec<Command>,
}

/// The recording in a run folder's `run.mcap` (the recorder's, or the in-process runner's).
pub struct McapRecording {
    pub path: PathBuf,
}

impl McapRecording {
    pub fn of_run(run_dir: &Path) -> Self {
        McapRecording { path: run_dir.join("run.mcap") }
    }
}

/// The field `k` of a JSON message: a number (null, the encoding of NaN and ±inf, as NaN).
fn num(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}
fn int(v: &serde_json::Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or(0)
}
fn sint(v: &serde_json::Value, k: &str) -> i64 {
    v[k].as_i64().unwrap_or(0)
}
fn nums(v: &serde_json::Value, k: &str) -> [f64; 4] {
    let mut a = [0.0; 4];
    for (i, x) in a.iter_mut().enumerate() {
        *x = v[k][i].as_f64().unwrap_or(f64::NAN);
    }
    a
}
fn ints(v: &serde_json::Value, k: &str) -> [i64; 4] {
    let mut a = [0; 4];
    for (i, x) in a.iter_mut().enumerate() {
        *x = v[k][i].as_i64().unwrap_or(0);
    }
    a
}
fn header_of(v: &serde_json::Value) -> CycleHeader {
    let h = &v["header"];
    let mut out = CycleHeader {
        cycle: int(h, "cycle"),
        release_ns: int(h, "release_ns"),
        generation: int(h, "generation") as u32,
        flags: int(h, "flags") as u32,
        ..Default::default()
    };
    for (i, x) in out.stamps_ns.iter_mut().enumerate() {
        *x = h["stamps_ns"][i].as_u64().unwrap_or(0);
    }
    out
}

/// A sensor sample from its `run.mcap` message (`recorder::mcap_out`'s encoding).
pub fn sensor_of(v: &serde_json::Value) -> SensorRegisters {
    SensorRegisters {
        header: header_of(v),
        sampled_ns: int(v, "sampled_ns"),
        motor_encoder_counts: sint(v, "motor_encoder_counts"),
        te_incremental_counts: sint(v, "te_incremental_counts"),
        te_absolute_counts: sint(v, "te_absolute_counts"),
        aux_counts: ints(v, "aux_counts"),
        theta_m_rad: num(v, "theta_m_rad"),
        tau_t_inc_nm: num(v, "tau_t_inc_nm"),
        tau_t_abs_nm: num(v, "tau_t_abs_nm"),
        aux_si: nums(v, "aux_si"),
    }
}

/// An estimate from its `run.mcap` message; None without the replay fields (a recording of
/// an older build).
pub fn estimate_of(v: &serde_json::Value) -> Option<Estimate> {
    Some(Estimate {
        header: header_of(v),
        theta_m_rad: num(v, "theta_m_rad"),
        omega_m_rad_s: num(v, "omega_m_rad_s"),
        tau_t_nm: num(v, "tau_t_nm"),
        tau_f_hat_nm: num(v, "tau_f_hat_nm"),
        theta_l_rad: num(v, "theta_l_rad"),
        diag: nums(v, "diag"),
        input_cycle: v["input_cycle"].as_u64()?,
        taken_cycle: v["taken_cycle"].as_u64()?,
        taken_mask: v["taken_mask"].as_u64()?,
        applied_cycle: v["applied_cycle"].as_u64()?,
        applied_mask: v["applied_mask"].as_u64()?,
    })
}

/// A command from its `run.mcap` message (`input_cycle` none in an older build's).
pub fn command_of(v: &serde_json::Value) -> Command {
    Command {
        header: header_of(v),
        tau_m_nm: num(v, "tau_m_nm"),
        ref_rad: num(v, "ref_rad"),
        u_m_nm: num(v, "u_m_nm"),
        tau_f_hat_nm: num(v, "tau_f_hat_nm"),
        tau_t_meas_nm: num(v, "tau_t_meas_nm"),
        e_v: num(v, "e_v"),
        diag: nums(v, "diag"),
        mode: int(v, "mode") as u32,
        est_flags: int(v, "est_flags") as u32,
        input_cycle: v["input_cycle"].as_u64().unwrap_or(NO_CYCLE),
    }
}

/// The recorded estimates, with a stand-in for each one the recorder lost (a real-time
/// recorder starved for longer than its taps' depth): a recorded sensor input that no recorded
/// estimate consumed, between two recorded estimates, was consumed by an estimate of its own
/// cycle that is missing; it is taken to have been an ordinary cycle (its own input, the
/// previous cycle's applied command not drained by a later one). Stand-ins carry
/// [`LOST_ESTIMATE`] in their flags: they are replayed, never compared.
fn with_lost_estimates(estimates: Vec<Estimate>, side: &EstimatorSide) -> Vec<Estimate> {
    let mut consumed = std::collections::BTreeSet::new();
    let mut drained = std::collections::BTreeSet::new();
    for e in &estimates {
        consumed.extend(marked_cycles(e.taken_cycle, e.taken_mask));
        drained.extend(marked_cycles(e.applied_cycle, e.applied_mask));
    }
    let mut out = Vec::with_capacity(estimates.len());
    let mut prev: Option<u64> = None;
    for e in estimates {
        if let Some(p) = prev {
            for c in p + 1..e.header.cycle {
                if side.sensor.contains_key(&c) && !consumed.contains(&c) {
                    let mut lost = Estimate { input_cycle: c, taken_cycle: c, taken_mask: 1, ..Default::default() };
                    lost.header.cycle = c;
                    lost.header.flags = LOST_ESTIMATE;
                    (lost.applied_cycle, lost.applied_mask) = (NO_CYCLE, 0);
                    let a = c.wrapping_sub(1);
                    if c > 0 && side.applied.contains_key(&a) && drained.insert(a) {
                        (lost.applied_cycle, lost.applied_mask) = (a, 1);
                    }
                    out.push(lost);
                }
            }
        }
        prev = Some(e.header.cycle);
        out.push(e);
    }
    out
}

/// The flags of a stand-in for an estimate the recorder lost (no flag an estimator sets).
pub const LOST_ESTIMATE: u32 = 1 << 31;

impl Recording for McapRecording {
    fn source(&self) -> String {
        self.path.display().to_string()
    }

    fn read(&self) -> Result<Recorded, String> {
        let at = |e: &dyn std::fmt::Display| format!("{}: {e}", self.path.display());
        // A regular file only (a FIFO as RUN/run.mcap would block the replay).
        let bytes = backdrive_config::open_regular(&self.path)
            .and_then(|mut f| {
                let mut b = Vec::new();
                std::io::Read::read_to_end(&mut f, &mut b).map(|_| b)
            })
            .map_err(|e| at(&e))?;
        let mut side = EstimatorSide::default();
        let mut truths = Vec::new();
        let first = backdrive_rt::child::FIRST_GENERATION;
        for m in mcap::MessageStream::new(&bytes).map_err(|e| at(&e))? {
            let m = m.map_err(|e| at(&e))?;
            let topic = m.channel.topic.as_str();
            let v: serde_json::Value = serde_json::from_slice(&m.data).map_err(|e| at(&format!("{topic}: {e}")))?;
            match topic {
                "/backdrive/joint/sensor" => {
                    let s = sensor_of(&v);
                    side.sensor.insert(s.header.cycle, s);
                }
                "/backdrive/plant/actuator" => {
                    let c = command_of(&v);
                    side.applied.entry(c.header.cycle).or_insert(c);
                }
                "/backdrive/joint/estimate" => {
                    let e = estimate_of(&v).ok_or_else(|| {
                        at(&"the estimates carry no replay fields (input_cycle, taken_cycle, …): a recording of an \
                             older build")
                    })?;
                    if e.header.generation == first {
                        side.estimates.push(e);
                    }
                }
                "/backdrive/joint/command" => side.commands.push(command_of(&v)),
                "/backdrive/plant/truth" => truths.push(v),
                _ => {}
            }
        }
        // An actuator write the recorder lost: the plant's truth of the cycle that applied it
        // carries it too (as the actuator-writer wrote it: its cycle, τ_m, e, flags).
        for t in &truths {
            let cycle = int(t, "cmd_cycle");
            if t["cmd_flags"].as_u64().unwrap_or(0) & flags::VALID as u64 != 0 {
                side.applied.entry(cycle).or_insert_with(|| Command {
                    header: CycleHeader {
                        cycle,
                        flags: int(t, "cmd_flags") as u32,
                        generation: int(t, "cmd_generation") as u32,
                        ..Default::default()
                    },
                    tau_m_nm: num(t, "cmd_tau_m_nm"),
                    e_v: num(t, "cmd_e_v"),
                    ..Default::default()
                });
            }
        }
        side.estimates = with_lost_estimates(std::mem::take(&mut side.estimates), &side);
        Ok(Recorded::EstimatorSide(side))
    }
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
    fn source(&self) -> String {
        self.path.display().to_string()
    }

    fn read(&self) -> Result<Recorded, String> {
        backdrive_report::read_inputs(&self.path).map(Recorded::PlantSide)
    }
}

/// The recording `backdrive replay` reads in a run folder: `run.mcap` when it is there and
/// carries the replay fields, else `inputs.csv`.
pub fn recording_of_run(run_dir: &Path) -> Box<dyn Recording> {
    let m = McapRecording::of_run(run_dir);
    if m.path.exists() {
        return Box::new(m);
    }
    Box::new(CsvRecording::of_run(run_dir))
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
    /// The compared cycles: from `inputs.csv`, those whose own command the plant applied (the
    /// others held an older one, a miss); from `run.mcap`, every controller cycle whose
    /// estimate was replayed.
    pub compared: Vec<ComparedCycle>,
    /// `run.mcap`: replayed estimates that differ from the recorded ones in any value or flag
    /// (the compared quantities aside: also θ, ω, θ_l and the diagnostics).
    pub estimates_differing: u64,
    /// `run.mcap`: estimates the recorder lost, replayed from a stand-in (an ordinary cycle:
    /// its own input, the previous cycle's applied command) and not compared.
    pub lost_estimates: u64,
    /// `run.mcap`: inputs or applied commands an estimate consumed that the recording lacks
    /// (the recorder dropped them), and commands whose estimate was not replayed (another
    /// generation's): where the replay cannot be exact.
    pub missing: u64,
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
    let rows = match rec.read().map_err(ReplayError::Recording)? {
        Recorded::PlantSide(rows) => rows,
        Recorded::EstimatorSide(side) => return replay_estimator_side(cfg, &side),
    };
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

/// Replays the estimator's side of a recording: the estimator built as the run built it (its
/// clock's input order), then the controller on the replayed estimates.
fn replay_estimator_side(cfg: &LaunchConfig, side: &EstimatorSide) -> Result<Replayed, ReplayError> {
    if side.estimates.is_empty() {
        return Err(ReplayError::Empty);
    }
    let first = backdrive_rt::child::FIRST_GENERATION;
    if cfg.plant.model == PlantModel::JointB {
        let algo =
            estimator::JointBEstimator::from_config(cfg).map_err(|e| crate::RunnerError::Estimator(e.to_string()))?;
        let est = estimator::stage_of(cfg, algo, first, false);
        return Ok(replay_side_chain(side, est, controller::joint_b_stage(cfg), true));
    }
    let algo =
        estimator::JointAEstimator::from_config(cfg).map_err(|e| crate::RunnerError::Estimator(e.to_string()))?;
    let est = estimator::stage_of(cfg, algo, first, false);
    let ctl = controller::joint_a_stage(cfg).map_err(|e| crate::RunnerError::Controller(e.to_string()))?;
    Ok(replay_side_chain(side, est, ctl, false))
}

/// Whether two estimates hold the same values and flags, bit for bit.
fn same_estimate(a: &Estimate, b: &Estimate) -> bool {
    let bits = |e: &Estimate| {
        [
            e.theta_m_rad,
            e.omega_m_rad_s,
            e.tau_t_nm,
            e.tau_f_hat_nm,
            e.theta_l_rad,
            e.diag[0],
            e.diag[1],
            e.diag[2],
            e.diag[3],
        ]
        .map(f64::to_bits)
    };
    // (NaN and ±inf are all null in run.mcap: read back as NaN, so compare them as such)
    let norm = |e: &Estimate| bits(e).map(|x| if f64::from_bits(x).is_finite() { x } else { f64::NAN.to_bits() });
    norm(a) == norm(b) && a.header.flags == b.header.flags
}

fn replay_side_chain<E, C>(side: &EstimatorSide, mut est: E, ctl: C, voltage: bool) -> Replayed
where
    E: StageLifecycle + Stage<In = SensorRegisters, Out = Estimate>,
    C: StageLifecycle + Stage<In = Estimate, Out = Command>,
{
    let mut out = Replayed::default();
    let inbox = LocalInbox::<SensorRegisters>::default();
    let mut counters = Counters::default();
    let mut replayed: BTreeMap<u64, (Estimate, Estimate)> = BTreeMap::new();
    for r in &side.estimates {
        // what the recorded estimator drained before this cycle, then what it took from its
        // queue, in cycle (= arrival) order
        for c in marked_cycles(r.applied_cycle, r.applied_mask) {
            match side.applied.get(&c) {
                Some(cmd) => est.on_applied_command(cmd),
                None => out.missing += 1,
            }
        }
        for c in marked_cycles(r.taken_cycle, r.taken_mask) {
            match side.sensor.get(&c) {
                Some(s) => inbox.push(*s),
                None => out.missing += 1,
            }
        }
        let got = est.take_input(&inbox, None);
        inbox.drain_each(|_| {});
        let input = if r.input_cycle == NO_CYCLE { None } else { got };
        if input.map_or(NO_CYCLE, |s| s.header.cycle) != r.input_cycle {
            out.missing += 1;
        }
        let k = r.header.cycle;
        let fresh = input.is_some_and(|s| s.header.cycle == k);
        let mut e = est.cycle(k, input.as_ref(), fresh, &mut counters);
        stamp_output::<E>(&mut e, k, input.as_ref(), backdrive_config::Trigger::Event, 0, 0);
        out.fed += 1;
        if r.header.flags == LOST_ESTIMATE {
            // a stand-in (see `with_lost_estimates`): nothing recorded to compare with
            out.lost_estimates += 1;
        } else if !same_estimate(&e, r) {
            out.estimates_differing += 1;
        }
        replayed.insert(k, (*r, e));
    }
    controller_pass(side, &replayed, ctl, voltage, &mut out);
    out
}

/// The controller on the replayed estimates (recorded, replayed by cycle), cycle by cycle as
/// the recorded controller ran: each command's recorded `input_cycle` names its estimate.
fn controller_pass<C>(
    side: &EstimatorSide,
    replayed: &BTreeMap<u64, (Estimate, Estimate)>,
    mut ctl: C,
    voltage: bool,
    out: &mut Replayed,
) where
    C: StageLifecycle + Stage<In = Estimate, Out = Command>,
{
    let mut counters = Counters::default();
    for c in &side.commands {
        let k = c.header.cycle;
        let pair = if c.input_cycle == NO_CYCLE { None } else { replayed.get(&c.input_cycle) };
        if c.input_cycle != NO_CYCLE && pair.is_none() {
            // an estimate the replay does not have (another generation's, or one the
            // candidate did not produce): from here on the controller's state is not the
            // recorded one's
            out.missing += 1;
            break;
        }
        let input = pair.map(|p| p.1);
        let fresh = input.is_some_and(|e| e.header.cycle == k);
        let cmd = ctl.cycle(k, input.as_ref(), fresh, &mut counters);
        let (rec_u, rep_u) = if voltage { (c.e_v, cmd.e_v) } else { (c.tau_m_nm, cmd.tau_m_nm) };
        // (a command computed from a stand-in for a lost estimate: no recorded estimate to
        // compare with, see `with_lost_estimates`)
        if let Some((rec_e, rep_e)) = pair.filter(|(rec_e, _)| rec_e.header.flags != LOST_ESTIMATE) {
            out.compared.push(ComparedCycle {
                cycle: k,
                recorded: [rec_e.tau_f_hat_nm, rec_e.tau_t_nm, rec_u],
                replayed: [rep_e.tau_f_hat_nm, rep_e.tau_t_nm, rep_u],
            });
        }
    }
}

/// `replay --bin`: the estimates another build's estimator produced from the recording (by
/// cycle; see the launcher), compared with the recorded ones and run through this build's
/// controller.
pub fn replay_candidate(
    cfg: &LaunchConfig,
    side: &EstimatorSide,
    candidate: &BTreeMap<u64, Estimate>,
) -> Result<Replayed, ReplayError> {
    let mut out = Replayed::default();
    let mut replayed = BTreeMap::new();
    for r in &side.estimates {
        match candidate.get(&r.header.cycle) {
            Some(e) => {
                out.fed += 1;
                if r.header.flags == LOST_ESTIMATE {
                    out.lost_estimates += 1;
                } else if !same_estimate(e, r) {
                    out.estimates_differing += 1;
                }
                replayed.insert(r.header.cycle, (*r, *e));
            }
            None => out.missing += 1,
        }
    }
    if cfg.plant.model == PlantModel::JointB {
        controller_pass(side, &replayed, controller::joint_b_stage(cfg), true, &mut out);
    } else {
        let ctl = controller::joint_a_stage(cfg).map_err(|e| crate::RunnerError::Controller(e.to_string()))?;
        controller_pass(side, &replayed, ctl, false, &mut out);
    }
    Ok(out)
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
        // (run.mcap: every estimate, not only the compared quantities, and nothing missing)
        let mut d = Differences { identical: self.estimates_differing == 0 && self.missing == 0, ..Default::default() };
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

#[cfg(test)]
#[path = "replay_tests.rs"]
mod tests;
