//! estimator: the joint state estimate from the validated sensor sample (paper 000).
//!
//! - motor velocity by encoder difference (IV.A);
//! - joint torque from the Torque Encoder: [`fusion::TorqueEncoderFusion`] finds the
//!   incremental channel's zero from the absolute one at start-up, runs at the incremental
//!   resolution, corrects drift at a bounded rate, flags disagreement, and subtracts the
//!   calibrated angle-dependent offset map (II.D–II.E);
//! - friction estimate τ̂_f by [`friction_observer::FrictionObserver`], eq. (6)–(7), from the
//!   torque applied to the motor over the last period;
//! - the motor-side check of the joint torque ([`motor_side_check::MotorSideCheck`], eq. 2):
//!   a measured torque the drive and the motor do not imply beyond a derived bound for
//!   `estimator.motor_check_persist_s` is untrusted (`TORQUE_UNTRUSTED`, latched), as a
//!   channel disagreement is; `TORQUE_INCONSISTENT` while beyond.
//!
//! Hot-swap ([`swap`]): every estimator answers a newer generation's snapshot request with
//! its complete state; a new one started with `--shadow` waits for that state, restores it and
//! runs in shadow under its own generation until the controller switches to it.

pub mod friction_observer;
pub mod fusion;
pub mod joint_b;
pub mod motor_side_check;
pub mod swap;

use backdrive_config::InjectFault;
use backdrive_config::LaunchConfig;
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::{Stage, StageLifecycle};
use backdrive_types::{
    flags, mark_cycle, Command, Estimate, EstimatorSnapshot, SensorRegisters, SnapshotRequest, StageId, NO_CYCLE,
    SNAPSHOT_SLOTS,
};
use friction_observer::{FrictionObserver, FrictionObserverParams};
use fusion::{FusionParams, TorqueEncoderFusion, TorqueOffsetMap};
use motor_side_check::{MotorSideCheck, MotorSideInputs, MotorSideParams};

/// Estimation algorithm of the estimator process (no IPC; one call per cycle).
pub trait JointEstimator {
    /// Updates from a valid, fresh sensor sample; `dt_s` is the time since the previous one.
    /// Returns extra flag bits for the estimate (e.g. `TORQUE_NOT_READY`).
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32;
    /// The command applied by the actuator in its cycle.
    fn on_applied_command(&mut self, _cmd: &Command) {}

    /// Which estimator this is in a snapshot (0 = cannot be hot-swapped with its state).
    const SNAPSHOT_KIND: u32 = 0;
    /// Content version of the snapshot for that kind.
    const SNAPSHOT_VERSION: u32 = 1;
    /// Writes the complete state into `state`; returns the slots used.
    fn snapshot(&self, _state: &mut [f64; SNAPSHOT_SLOTS]) -> u32 {
        0
    }
    /// Restores a [`JointEstimator::snapshot`] of the same kind and version; keeps this
    /// estimator's own parameters (a swap may change them, e.g. the observer gain L).
    fn restore(&mut self, _state: &[f64; SNAPSHOT_SLOTS], _len: u32) -> Result<(), &'static str> {
        Err("this estimator cannot take over another's state")
    }
}

/// The last commands applied by the actuator, by cycle: the estimator of input cycle k needs
/// u(k−1) and u(k−2) whatever order and moment they arrived in (a lagging or shadow estimator
/// must see the same ones as the active estimator did).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AppliedHistory {
    entries: [(u64, f64); APPLIED_SLOTS],
    len: usize,
}

/// Enough for an input folded in from a full [`Backlog`] (its u(k−1), u(k−2)).
const APPLIED_SLOTS: usize = BACKLOG_SLOTS + 4;
/// The newest entries a snapshot carries (what the next cycle's input needs).
const APPLIED_SNAPSHOT_SLOTS: usize = 4;

impl AppliedHistory {
    /// Records the command applied in `cycle` (a non-finite value counts as 0, as the
    /// actuator writes it). A cycle already held keeps its first value.
    pub fn push(&mut self, cycle: u64, value: f64) {
        let v = if value.is_finite() { value } else { 0.0 };
        if self.entries[..self.len].iter().any(|e| e.0 == cycle) {
            return;
        }
        if self.len < APPLIED_SLOTS {
            self.entries[self.len] = (cycle, v);
            self.len += 1;
        } else {
            // replace the oldest, if this one is newer
            let (i, oldest) =
                self.entries.iter().enumerate().min_by_key(|(_, e)| e.0).map(|(i, e)| (i, *e)).unwrap_or((0, (0, 0.0)));
            if cycle > oldest.0 {
                self.entries[i] = (cycle, v);
            }
        }
    }

    /// The command in effect for `cycle`: the newest recorded at or before it (ZOH), 0 if none.
    pub fn at(&self, cycle: u64) -> f64 {
        self.entries[..self.len].iter().filter(|e| e.0 <= cycle).max_by_key(|e| e.0).map_or(0.0, |e| e.1)
    }

    /// The [`APPLIED_SNAPSHOT_SLOTS`] newest entries, newest first (−1: none).
    fn snapshot(&self, s: &mut [f64]) {
        let mut taken_below = u64::MAX;
        for i in 0..APPLIED_SNAPSHOT_SLOTS {
            let next = self.entries[..self.len].iter().filter(|e| e.0 < taken_below).max_by_key(|e| e.0).copied();
            let (c, v) = next.map_or((-1.0, 0.0), |(c, v)| (c as f64, v));
            if let Some((c, _)) = next {
                taken_below = c;
            }
            s[2 * i] = c;
            s[2 * i + 1] = v;
        }
    }

    /// Adds a snapshot's entries to the ones this estimator received itself (a command that
    /// arrived after the snapshot was taken must not be lost).
    fn merge_snapshot(&mut self, s: &[f64]) {
        for i in 0..APPLIED_SNAPSHOT_SLOTS {
            if s[2 * i] >= 0.0 && s[2 * i].is_finite() {
                self.push(s[2 * i] as u64, s[2 * i + 1]);
            }
        }
    }
}

/// `Option<u64>` in two snapshot slots (present flag, value).
fn put_opt(s: &mut [f64], i: usize, v: Option<f64>) {
    s[i] = if v.is_some() { 1.0 } else { 0.0 };
    s[i + 1] = v.unwrap_or(0.0);
}
fn get_opt(s: &[f64], i: usize) -> Option<f64> {
    (s[i] != 0.0 && s[i + 1].is_finite()).then_some(s[i + 1])
}

/// Velocity by encoder difference, joint torque from the incremental Torque Encoder channel.
#[derive(Debug, Clone, Default)]
pub struct DifferenceEstimator {
    gear_ratio: f64,
    last_theta_m_rad: Option<f64>,
}

impl DifferenceEstimator {
    pub fn new(gear_ratio: f64) -> Self {
        DifferenceEstimator { gear_ratio, last_theta_m_rad: None }
    }
}

impl JointEstimator for DifferenceEstimator {
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        out.theta_m_rad = s.theta_m_rad;
        out.omega_m_rad_s = match self.last_theta_m_rad {
            Some(prev) if dt_s > 0.0 => (s.theta_m_rad - prev) / dt_s,
            _ => 0.0,
        };
        self.last_theta_m_rad = Some(s.theta_m_rad);
        out.tau_t_nm = s.tau_t_inc_nm;
        out.tau_f_hat_nm = 0.0;
        out.theta_l_rad = s.theta_m_rad / self.gear_ratio;
        0
    }
}

/// The paper 000 estimator: encoder difference + Torque Encoder fusion + friction observer.
pub struct JointAEstimator {
    diff: DifferenceEstimator,
    pub fusion: Option<TorqueEncoderFusion>,
    pub observer: Option<FrictionObserver>,
    /// The motor-side check of the joint torque (`estimator.motor_check`).
    pub check: Option<MotorSideCheck>,
    /// Fraction of a period before a new command takes effect (the actuation phase / P).
    delay_fraction: f64,
    /// Applied commands by cycle.
    applied: AppliedHistory,
}

/// Why [`JointAEstimator::from_config`] cannot build the estimator.
#[derive(Debug)]
pub enum JointAConfigError {
    /// `estimator.offset_map` could not be loaded.
    OffsetMap(fusion::LoadMapError),
    /// The friction observer's parameters are invalid or unstable at the period.
    Observer(friction_observer::ObserverParamError),
}

impl std::fmt::Display for JointAConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JointAConfigError::OffsetMap(e) => write!(f, "{e}"),
            JointAConfigError::Observer(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for JointAConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            JointAConfigError::OffsetMap(e) => Some(e),
            JointAConfigError::Observer(e) => Some(e),
        }
    }
}

/// The motor-side check's parameters from the estimator's nominal model (`[joint]`), the sensor
/// data sheet (`[sensor]`) and its `estimator.motor_check_*` keys; never from `[plant]`.
pub fn motor_side_params(cfg: &LaunchConfig) -> MotorSideParams {
    let e = &cfg.estimator;
    MotorSideParams {
        gear_ratio: cfg.joint.gear_ratio,
        j_m_kgm2: cfg.joint.j_m_kgm2,
        inertia_uncertainty: e.motor_check_inertia_uncertainty,
        static_friction_nm: e.motor_check_static_friction_nm,
        viscous_friction_nms_per_rad: e.motor_check_viscous_friction_nms_per_rad,
        drive_torque_accuracy_nm: e.motor_check_drive_torque_accuracy_nm,
        torque_accuracy_nm: e.motor_check_torque_accuracy_nm,
        torque_resolution_nm: cfg.sensor.te_incremental_resolution_nm,
        encoder_resolution_rad: std::f64::consts::TAU / f64::from(cfg.sensor.encoder_counts_per_rev.max(1)),
        period_s: cfg.period_ns() as f64 * 1e-9,
        persist_s: e.motor_check_persist_s,
    }
}

impl JointAEstimator {
    pub fn from_config(cfg: &LaunchConfig) -> Result<Self, JointAConfigError> {
        let e = &cfg.estimator;
        let j = &cfg.joint;
        let fusion = if e.fusion {
            let map = match &e.offset_map {
                Some(path) => Some(
                    TorqueOffsetMap::load_file(std::path::Path::new(path), cfg)
                        .map_err(JointAConfigError::OffsetMap)?,
                ),
                None => None,
            };
            let p = FusionParams {
                inc_resolution_nm: cfg.sensor.te_incremental_resolution_nm,
                abs_resolution_nm: cfg.sensor.te_absolute_resolution_nm,
                max_correction_nm_per_s: e.max_correction_nm_per_s,
                disagreement_nm: e.disagreement_nm,
                untrusted_after_cycles: e.disagree_cycles,
                ..Default::default()
            };
            Some(TorqueEncoderFusion::new(p, map))
        } else {
            None
        };
        let observer = if e.friction_observer {
            let p = FrictionObserverParams {
                l_per_s: e.observer_gain_per_s,
                j_m_kgm2: j.j_m_kgm2,
                gear_ratio: j.gear_ratio,
            };
            p.validate(cfg.period_ns() as f64 * 1e-9).map_err(JointAConfigError::Observer)?;
            Some(FrictionObserver::new(p))
        } else {
            None
        };
        let delay_fraction = cfg.pipeline.actuation_delay_us as f64 / cfg.pipeline.period_us as f64;
        let check = e.motor_check.then(|| {
            let own_l = (!e.friction_observer).then_some(e.observer_gain_per_s);
            MotorSideCheck::new(motor_side_params(cfg), own_l)
        });
        Ok(JointAEstimator {
            diff: DifferenceEstimator::new(j.gear_ratio),
            fusion,
            observer,
            check,
            delay_fraction,
            applied: AppliedHistory::default(),
        })
    }

    /// Mean motor torque over the last period: u(k−2) until the actuation delay, then u(k−1).
    /// (for the input of cycle `k`: u(k−2) and u(k−1)).
    pub fn applied_torque_nm(&self, k: u64) -> f64 {
        let (u1, u2) = (self.applied.at(k.wrapping_sub(1)), self.applied.at(k.wrapping_sub(2)));
        if k < 2 {
            return if k == 1 { (1.0 - self.delay_fraction) * u1 } else { 0.0 };
        }
        self.delay_fraction * u2 + (1.0 - self.delay_fraction) * u1
    }
}

impl JointEstimator for JointAEstimator {
    const SNAPSHOT_KIND: u32 = 1;

    /// Slots: 0–1 θ_{k−1}; 2–9 fusion, 10 fusion present; 11–14 observer, 15 observer present,
    /// 16 its gain L; 17–24 applied commands by cycle; 25–31 the motor-side check (its latch
    /// included; a snapshot of 25 slots, from a build without it, restarts the check clean).
    fn snapshot(&self, s: &mut [f64; SNAPSHOT_SLOTS]) -> u32 {
        put_opt(s, 0, self.diff.last_theta_m_rad);
        if let Some(f) = &self.fusion {
            s[2..10].copy_from_slice(&f.snapshot());
            s[10] = 1.0;
        }
        if let Some(o) = &self.observer {
            s[11..15].copy_from_slice(&o.snapshot());
            s[15] = 1.0;
            s[16] = o.gain_per_s();
        }
        self.applied.snapshot(&mut s[17..25]);
        if let Some(c) = &self.check {
            s[25..32].copy_from_slice(&c.snapshot());
        }
        32
    }

    fn restore(&mut self, s: &[f64; SNAPSHOT_SLOTS], len: u32) -> Result<(), &'static str> {
        if len < 25 {
            return Err("snapshot too short");
        }
        self.diff.last_theta_m_rad = get_opt(s, 0);
        if let (Some(f), true) = (&mut self.fusion, s[10] != 0.0) {
            f.restore(&[s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9]]);
        }
        if let (Some(o), true) = (&mut self.observer, s[15] != 0.0) {
            let own_l = o.gain_per_s();
            if s[16].is_finite() && s[16] > 0.0 {
                o.set_gain(s[16]);
            }
            o.restore(&[s[11], s[12], s[13], s[14]]);
            if own_l != o.gain_per_s() {
                o.set_gain(own_l); // a changed L: bumpless (τ̂_f continues)
            }
        }
        self.applied.merge_snapshot(&s[17..25]);
        if let (Some(c), true) = (&mut self.check, len >= 32) {
            c.restore(&[s[25], s[26], s[27], s[28], s[29], s[30], s[31]]);
        }
        Ok(())
    }

    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        self.diff.update(s, dt_s, out);
        let mut f = 0;
        let mut torque_ready = true;
        if let Some(fu) = &mut self.fusion {
            let (tau, st) = fu.update(s.tau_t_inc_nm, s.tau_t_abs_nm, out.theta_l_rad, dt_s);
            out.tau_t_nm = tau;
            torque_ready = st.ready;
            if !st.ready {
                f |= flags::TORQUE_NOT_READY;
            }
            if st.disagree {
                f |= flags::TORQUE_DISAGREE;
            }
            if st.untrusted {
                // In ANY_FAULT: the estimate is invalid, the controller holds, then stops.
                f |= flags::TORQUE_UNTRUSTED;
            }
            if st.correcting {
                f |= flags::TORQUE_CORRECTING;
            }
            out.diag[1] = fu.zero_nm();
            out.diag[2] = fu.correction_total_nm();
        }
        let tau_m = self.applied_torque_nm(s.header.cycle);
        if let Some(ob) = &mut self.observer {
            if torque_ready {
                out.tau_f_hat_nm = ob.update(tau_m, out.omega_m_rad_s, out.tau_t_nm, dt_s);
            } else {
                ob.reset(out.omega_m_rad_s);
                out.tau_f_hat_nm = 0.0;
            }
            out.diag[0] = ob.omega_hat_rad_s();
        }
        if let Some(c) = &mut self.check {
            if torque_ready {
                let x =
                    MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: out.omega_m_rad_s, tau_t_nm: out.tau_t_nm, dt_s };
                let st = c.update(&x, self.observer.as_ref());
                out.diag[3] = st.residual_nm;
                if st.beyond {
                    f |= flags::TORQUE_INCONSISTENT;
                }
            } else {
                c.reset(out.omega_m_rad_s);
            }
            if c.untrusted() {
                // The channel disagreement's reaction: an invalid estimate, hold, then stop.
                f |= flags::TORQUE_UNTRUSTED;
            }
        }
        f
    }

    fn on_applied_command(&mut self, cmd: &Command) {
        self.applied.push(cmd.header.cycle, cmd.tau_m_nm);
    }
}

/// Inputs of a real-time estimator taken from its queue but not processed yet, oldest first:
/// after a stall of this estimator alone (its queue held several inputs, or its cycle's input
/// came late, `STALE_INPUT`), they are folded into the state in order before the cycle's own
/// input, as if it had run every cycle. Holds as many as the queue ([`CONTROL_DEPTH`]); a
/// longer stall loses the oldest, and the update that spans them carries `flags::INPUT_GAP`.
///
/// [`CONTROL_DEPTH`]: backdrive_rt::ipc::CONTROL_DEPTH
#[derive(Debug, Clone, Copy, Default)]
pub struct Backlog {
    inputs: [SensorRegisters; BACKLOG_SLOTS],
    len: usize,
}

const BACKLOG_SLOTS: usize = backdrive_rt::ipc::CONTROL_DEPTH;

impl Backlog {
    /// Adds an input (kept sorted by cycle; a cycle already held is ignored; when full, the
    /// oldest is dropped).
    pub fn insert(&mut self, s: SensorRegisters) {
        let c = s.header.cycle;
        if self.inputs[..self.len].iter().any(|b| b.header.cycle == c) {
            return;
        }
        if self.len == BACKLOG_SLOTS {
            if c < self.inputs[0].header.cycle {
                return;
            }
            self.inputs.copy_within(1.., 0);
            self.len -= 1;
        }
        let at = self.inputs[..self.len].iter().position(|b| b.header.cycle > c).unwrap_or(self.len);
        self.inputs.copy_within(at..self.len, at + 1);
        self.inputs[at] = s;
        self.len += 1;
    }

    /// The held inputs of cycles before `cycle`, oldest first.
    pub fn before(&self, cycle: u64) -> impl Iterator<Item = SensorRegisters> + '_ {
        self.inputs[..self.len].iter().copied().filter(move |b| b.header.cycle < cycle)
    }

    /// Forgets every input up to and including `cycle`.
    pub fn processed_up_to(&mut self, cycle: u64) {
        let n = self.inputs[..self.len].iter().take_while(|b| b.header.cycle <= cycle).count();
        self.inputs.copy_within(n..self.len, 0);
        self.len -= n;
    }
}

/// The estimator stage: validity handling around a [`JointEstimator`], and its side of the
/// hot-swap (see [`swap`]).
pub struct EstimatorStage<E: JointEstimator> {
    pub algo: E,
    period_s: f64,
    last_cycle: Option<u64>,
    last: Estimate,
    generation: u32,
    /// Started by a hot-swap and still without the active estimator's state.
    awaiting_snapshot: bool,
    pending_snapshot: Option<EstimatorSnapshot>,
    ports: Option<swap::SwapPorts>,
    fault: InjectFault,
    fault_after_cycles: u64,
    cycles_run: u64,
    silent: bool,
    /// Event trigger on the simulated clock: process every queued input in order (a filter's
    /// state depends on every sample), not just the newest.
    in_order: bool,
    last_input: Option<u64>,
    /// Real time: inputs taken from the queue but not processed yet, oldest first (see
    /// [`EstimatorStage::take_input`]).
    backlog: Backlog,
    /// Its part in hot-swaps (the report's type: updated in the loop without allocating).
    pub swap_stats: backdrive_report::EstimatorSwap,
    /// The inputs taken from the queue and the applied commands drained since the last
    /// cycle (newest cycle, mask: see [`backdrive_types::mark_cycle`]), written into the
    /// cycle's estimate for replay.
    taken: (u64, u64),
    applied_seen: (u64, u64),
}

impl<E: JointEstimator> EstimatorStage<E> {
    pub fn new(algo: E, period_s: f64, generation: u32) -> Self {
        EstimatorStage {
            algo,
            period_s,
            last_cycle: None,
            last: Estimate::default(),
            generation,
            awaiting_snapshot: false,
            pending_snapshot: None,
            ports: None,
            fault: InjectFault::None,
            fault_after_cycles: 0,
            cycles_run: 0,
            silent: false,
            in_order: false,
            last_input: None,
            backlog: Backlog::default(),
            swap_stats: backdrive_report::EstimatorSwap { generation, ..Default::default() },
            taken: (NO_CYCLE, 0),
            applied_seen: (NO_CYCLE, 0),
        }
    }

    fn mark_taken(&mut self, s: &SensorRegisters) {
        let (n, m) = &mut self.taken;
        mark_cycle(n, m, s.header.cycle);
    }

    /// Writes what cycle's estimate `e` consumed (its input, the inputs taken and the applied
    /// commands drained since the last cycle) and starts the next cycle's record.
    fn mark_consumed(&mut self, e: &mut Estimate, input: Option<&SensorRegisters>) {
        e.input_cycle = input.map_or(NO_CYCLE, |s| s.header.cycle);
        (e.taken_cycle, e.taken_mask) = std::mem::replace(&mut self.taken, (NO_CYCLE, 0));
        (e.applied_cycle, e.applied_mask) = std::mem::replace(&mut self.applied_seen, (NO_CYCLE, 0));
    }

    /// A new generation started by a hot-swap: it waits for the active one's state.
    pub fn shadow(mut self) -> Self {
        self.awaiting_snapshot = true;
        self.swap_stats.shadow = true;
        self
    }

    /// Process every input in order in event-triggered mode (the simulated clock).
    pub fn in_order(mut self, yes: bool) -> Self {
        self.in_order = yes;
        self
    }

    /// Fault injection (tests of the swap's rollback).
    pub fn inject(mut self, fault: InjectFault, after_cycles: u64) -> Self {
        (self.fault, self.fault_after_cycles) = (fault, after_cycles);
        self
    }

    /// The state after the last processed cycle, for generation `for_generation`.
    pub fn snapshot(&self, cycle: u64, for_generation: u32) -> EstimatorSnapshot {
        let mut s = EstimatorSnapshot {
            for_generation,
            kind: E::SNAPSHOT_KIND,
            version: E::SNAPSHOT_VERSION,
            last_input_cycle: self.last_cycle.unwrap_or(u64::MAX),
            last: self.last,
            ..Default::default()
        };
        s.len = self.algo.snapshot(&mut s.state);
        s.header.cycle = cycle;
        s.header.generation = self.generation;
        s
    }

    /// Takes over a snapshot's state (keeping this estimator's parameters).
    pub fn restore(&mut self, s: &EstimatorSnapshot) -> Result<(), &'static str> {
        if s.kind != E::SNAPSHOT_KIND || E::SNAPSHOT_KIND == 0 {
            return Err("the snapshot is of another estimator kind");
        }
        // (the fault hook stands for a build of another layout: it expects the next version)
        let own_version = E::SNAPSHOT_VERSION + (self.fault == InjectFault::ForeignSnapshot) as u32;
        if s.version != own_version {
            return Err("the snapshot's content version differs");
        }
        self.algo.restore(&s.state, s.len)?;
        self.last_cycle = (s.last_input_cycle != u64::MAX).then_some(s.last_input_cycle);
        self.last = s.last;
        self.last.header.generation = self.generation;
        Ok(())
    }

    /// While awaiting the snapshot: `Some(output)` for this cycle, or `None` when the state
    /// was restored and the input is to be processed normally.
    fn await_snapshot(&mut self, input: Option<&SensorRegisters>, fresh: bool) -> Option<Estimate> {
        if let Some(p) = &self.ports {
            if let Some(s) = p.snapshot_for(self.generation) {
                self.pending_snapshot = Some(s);
            }
        }
        let input_cycle = input.filter(|_| fresh).map(|s| s.header.cycle);
        if let (Some(snap), Some(k)) = (self.pending_snapshot, input_cycle) {
            let at = swap::restore_at(snap.header.cycle, k);
            if matches!(at, swap::RestoreAt::SameCycle | swap::RestoreAt::NextCycle) {
                self.pending_snapshot = None;
                match self.restore(&snap) {
                    Ok(()) => {
                        self.awaiting_snapshot = false;
                        self.swap_stats.restored_from = Some((snap.header.generation, snap.header.cycle));
                        if at == swap::RestoreAt::SameCycle {
                            let mut out = snap.last;
                            out.header.generation = self.generation;
                            return Some(out);
                        }
                        return None;
                    }
                    Err(e) => {
                        self.swap_stats.restore_error = Some(e.into());
                    }
                }
            } else if at == swap::RestoreAt::TooOld {
                self.pending_snapshot = None;
                self.swap_stats.snapshots_too_old += 1;
            }
        }
        if self.pending_snapshot.is_none() {
            if let Some(p) = &mut self.ports {
                let mut r = SnapshotRequest::default();
                r.header.cycle = input_cycle.unwrap_or(0);
                r.header.generation = self.generation;
                p.req_pub.publish(&r);
                self.swap_stats.requests_sent += 1;
            }
        }
        let mut out = Estimate::default();
        out.header.generation = self.generation;
        out.header.flags = flags::AWAITING_SNAPSHOT | flags::STALE_INPUT;
        if self.swap_stats.restore_error.is_some() {
            out.header.flags |= flags::SNAPSHOT_REFUSED;
        }
        Some(out)
    }

    /// Answers a newer generation's snapshot request with the state after cycle `k`.
    fn answer_requests(&mut self, k: u64) {
        let own = self.generation;
        let Some(g) = self.ports.as_ref().and_then(|p| p.pending_request(own)) else { return };
        let snap = self.snapshot(k, g);
        if let Some(p) = &mut self.ports {
            p.snap_pub.publish(&snap);
            self.swap_stats.snapshots_answered += 1;
        }
    }

    /// The cycle without its replay record (see [`Stage::cycle`]).
    fn cycle_inner(&mut self, _k: u64, input: Option<&SensorRegisters>, fresh: bool, c: &mut Counters) -> Estimate {
        if self.awaiting_snapshot {
            if let Some(out) = self.await_snapshot(input, fresh) {
                return out;
            }
        }
        let mut e = self.step(input, fresh);
        self.cycles_run += 1;
        self.apply_fault(&mut e);
        if e.header.flags & flags::ANY_FAULT != 0 {
            c.faults += 1;
        }
        e
    }

    fn apply_fault(&mut self, e: &mut Estimate) {
        if self.fault == InjectFault::None || self.cycles_run < self.fault_after_cycles {
            return;
        }
        match self.fault {
            InjectFault::Abort => std::process::abort(),
            InjectFault::Nan => {
                e.theta_m_rad = f64::NAN;
                e.tau_f_hat_nm = f64::NAN;
            }
            InjectFault::Silent => self.silent = true,
            InjectFault::Offset => e.tau_f_hat_nm += 0.05,
            InjectFault::None | InjectFault::ForeignSnapshot => {}
        }
    }

    /// One cycle. An invalid input yields an invalid estimate carrying the fault bits; a stale
    /// input repeats the last estimate flagged `STALE_INPUT`.
    pub fn step(&mut self, input: Option<&SensorRegisters>, fresh: bool) -> Estimate {
        let mut out = self.last;
        out.header.generation = self.generation;
        match input {
            Some(s) if fresh && s.header.is_valid() => {
                // Real time: the inputs this estimator was too late for, still queued, first
                // (in order, each over its own period), so its state path does not depend on
                // when it was scheduled; none on the simulated clock (every input in order).
                let mut widest_gap = 1;
                for b in self.backlog.before(s.header.cycle) {
                    if b.header.is_valid() && self.last_cycle.is_none_or(|c| b.header.cycle > c) {
                        let gap = self.last_cycle.map_or(1, |c| b.header.cycle - c);
                        self.algo.update(&b, gap as f64 * self.period_s, &mut out);
                        self.last_cycle = Some(b.header.cycle);
                        widest_gap = widest_gap.max(gap);
                    }
                }
                let gap = self.last_cycle.map_or(1, |c| s.header.cycle.saturating_sub(c).max(1));
                let extra = self.algo.update(s, gap as f64 * self.period_s, &mut out);
                self.last_cycle = Some(s.header.cycle);
                self.backlog.processed_up_to(s.header.cycle);
                let gap_flag = if gap.max(widest_gap) > 1 { flags::INPUT_GAP } else { 0 };
                out.header.flags = flags::VALID | extra | gap_flag;
                self.last = out;
            }
            Some(s) if fresh => {
                out.header.flags = s.header.flags & !flags::VALID;
            }
            _ => out.header.flags = (self.last.header.flags & !flags::VALID) | flags::STALE_INPUT,
        }
        out
    }
}

impl<E: JointEstimator> Stage for EstimatorStage<E> {
    type In = SensorRegisters;
    type Out = Estimate;
    const ID: StageId = StageId::Estimator;
    const READS_APPLIED_COMMAND: bool = true;

    fn on_applied_command(&mut self, cmd: &Command) {
        let (n, m) = &mut self.applied_seen;
        mark_cycle(n, m, cmd.header.cycle);
        self.algo.on_applied_command(cmd);
    }

    fn cycle(&mut self, k: u64, input: Option<&SensorRegisters>, fresh: bool, c: &mut Counters) -> Estimate {
        let mut e = self.cycle_inner(k, input, fresh, c);
        self.mark_consumed(&mut e, input);
        e
    }

    fn publish_output(&self) -> bool {
        !self.silent
    }

    /// A newer generation's snapshot request is answered after this cycle's estimate is out:
    /// the state after the last input processed, as before, off the estimate's path.
    fn after_output(&mut self, k: u64) {
        if !self.awaiting_snapshot {
            self.answer_requests(self.last_cycle.unwrap_or(k));
        }
    }

    /// Finite, and valid or invalid for a stated reason (a fault bit the estimator raised on
    /// purpose, e.g. `TORQUE_UNTRUSTED`: it is working, and reporting its sensor). A NaN
    /// estimate, or an invalid one with no reason, is unsound: supervision restarts it.
    fn output_sound(&self, e: &Estimate) -> bool {
        [e.theta_m_rad, e.omega_m_rad_s, e.tau_t_nm, e.tau_f_hat_nm].iter().all(|v| v.is_finite())
            && (e.header.is_valid() || e.header.flags & flags::ANY_FAULT != 0)
    }

    fn take_input<Q: backdrive_rt::inbox::Inbox<SensorRegisters>>(
        &mut self,
        sub: &Q,
        k: Option<u64>,
    ) -> Option<SensorRegisters> {
        if !self.in_order {
            // Real time: the newest new input is the cycle's; the older ones it skips stay in
            // the backlog and are folded in first (`step`).
            let mut newest: Option<SensorRegisters> = None;
            let last = self.last_cycle;
            sub.drain_each(|s| {
                let (n, m) = &mut self.taken;
                mark_cycle(n, m, s.header.cycle);
                if last.is_none_or(|c| s.header.cycle > c) {
                    self.backlog.insert(*s);
                }
                if newest.is_none_or(|n| s.header.cycle >= n.header.cycle) {
                    newest = Some(*s);
                }
            });
            return newest;
        }
        if k.is_some() {
            let s = sub.latest();
            if let Some(s) = &s {
                self.mark_taken(s);
            }
            return s;
        }
        // the oldest input not processed yet
        while let Some(s) = sub.next() {
            self.mark_taken(&s);
            if self.last_input.is_none_or(|l| s.header.cycle > l) {
                self.last_input = Some(s.header.cycle);
                return Some(s);
            }
        }
        None
    }
}

impl<E: JointEstimator> StageLifecycle for EstimatorStage<E> {
    fn attach(
        &mut self,
        ipc: &backdrive_rt::ipc::Ipc,
        _ctx: &backdrive_rt::child::RunContext,
    ) -> Result<(), backdrive_rt::ipc::IpcError> {
        self.ports = Some(swap::SwapPorts::create(ipc)?);
        Ok(())
    }

    fn update_connections(&self) {
        if let Some(p) = &self.ports {
            p.update_connections();
        }
    }

    fn failed_publishes(&self) -> u64 {
        self.ports.as_ref().map_or(0, |p| p.req_pub.failed + p.snap_pub.failed)
    }

    fn extra_stats(&self) -> serde_json::Value {
        backdrive_report::extra_json(&backdrive_report::EstimatorExtra { swap: self.swap_stats.clone() })
    }
}

/// The paper 001 estimator: encoder-difference velocity, the calibrated optical torque
/// sensor (paper 001 eq. 11), the feed-forward kinetic friction ê_f (Fig. 2, eq. 4) and the
/// disturbance observer Δê_f (eq. 8). Outputs: `tau_t_nm` = τ̂_e, `diag` = [ê_f, Δê_f, τ̂_e, ω].
pub struct JointBEstimator {
    diff: DifferenceEstimator,
    calibration: joint_b::TorqueSensorCalibration,
    ff: joint_b::FrictionFeedForward,
    dob: joint_b::DisturbanceObserver,
    /// The controller adds ê_f (conditions b, d): then the DOB's plant input is e − ê_f.
    ff_applied: bool,
    applied: AppliedHistory,
    last_ef_v: f64,
}

/// Why [`JointBEstimator::from_config`] cannot build the estimator.
#[derive(Debug)]
pub enum JointBConfigError {
    /// A file the configuration names (`joint_b.torque_calibration`, `joint_b.friction_model`)
    /// could not be read.
    Read { path: String, error: std::io::Error },
    /// That file is not a valid, plausible calibration or friction model for the joint.
    File { path: String, error: joint_b::JointBError },
    /// A component refused its parameters (the built-in models, the feed-forward, the DOB).
    Params(joint_b::JointBError),
}

impl std::fmt::Display for JointBConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JointBConfigError::Read { path, error } => write!(f, "{path}: {error}"),
            JointBConfigError::File { path, error } => write!(f, "{path}: {error}"),
            JointBConfigError::Params(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for JointBConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            JointBConfigError::Read { error, .. } => Some(error),
            JointBConfigError::File { error, .. } => Some(error),
            JointBConfigError::Params(e) => Some(e),
        }
    }
}

impl From<joint_b::JointBError> for JointBConfigError {
    fn from(e: joint_b::JointBError) -> Self {
        JointBConfigError::Params(e)
    }
}

impl JointBEstimator {
    pub fn from_config(cfg: &LaunchConfig) -> Result<Self, JointBConfigError> {
        use backdrive_config::Condition;
        let jb = &cfg.joint_b;
        let id = &cfg.joint.id;
        let ts = cfg.period_ns() as f64 * 1e-9;
        let read = |p: &String| {
            backdrive_config::read_regular(p).map_err(|error| JointBConfigError::Read { path: p.clone(), error })
        };
        fn in_file(p: &str) -> impl FnOnce(joint_b::JointBError) -> JointBConfigError + '_ {
            move |error| JointBConfigError::File { path: p.to_string(), error }
        }
        let calibration = match &jb.torque_calibration {
            Some(p) => joint_b::TorqueSensorCalibration::parse(&read(p)?, cfg).map_err(in_file(p))?,
            None => joint_b::TorqueSensorCalibration::paper_001(id)?,
        };
        let model = match &jb.friction_model {
            Some(p) => joint_b::FrictionModel::parse(&read(p)?, cfg).map_err(in_file(p))?,
            None => joint_b::FrictionModel::joint_b(id)?,
        };
        let ff = joint_b::FrictionFeedForward::from_model(&model, ts, jb.e_max_v)?;
        let dob = joint_b::DisturbanceObserver::new(joint_b::DobConfig {
            ts_s: ts,
            r_ohm: jb.r_ohm,
            kt_nm_per_a: jb.kt_nm_per_a,
            jn_kgm2: jb.jn_kgm2,
            gamma: jb.gamma,
            omega_l1: jb.omega_l_rad_s,
            omega_l2: jb.omega_l_rad_s,
            e_max_v: jb.e_max_v,
            ..joint_b::DobConfig::joint_b()
        })?;
        Ok(JointBEstimator {
            diff: DifferenceEstimator::new(jb.gamma),
            calibration,
            ff,
            dob,
            ff_applied: matches!(jb.condition, Condition::B | Condition::D),
            applied: AppliedHistory::default(),
            last_ef_v: 0.0,
        })
    }
}

fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

impl JointEstimator for JointBEstimator {
    const SNAPSHOT_KIND: u32 = 2;

    /// Slots: 0–1 θ_{k−1}; 2–13 DOB filters, 14 DOB primed; 15–17 feed-forward; 18 ê_f(k−1);
    /// 19–26 applied voltages by cycle.
    fn snapshot(&self, s: &mut [f64; SNAPSHOT_SLOTS]) -> u32 {
        put_opt(s, 0, self.diff.last_theta_m_rad);
        s[2..14].copy_from_slice(&self.dob.snapshot());
        s[14] = if self.dob.is_primed() { 1.0 } else { 0.0 };
        s[15..18].copy_from_slice(&self.ff.snapshot());
        s[18] = self.last_ef_v;
        self.applied.snapshot(&mut s[19..27]);
        27
    }

    fn restore(&mut self, s: &[f64; SNAPSHOT_SLOTS], len: u32) -> Result<(), &'static str> {
        if len < 27 {
            return Err("snapshot too short");
        }
        self.diff.last_theta_m_rad = get_opt(s, 0);
        if s[14] != 0.0 {
            let mut d = [0.0; 12];
            d.copy_from_slice(&s[2..14]);
            self.dob.restore(&d)?;
        } else {
            self.dob.reset();
        }
        self.ff.restore(&[s[15], s[16], s[17]]);
        self.last_ef_v = finite_or_zero(s[18]);
        self.applied.merge_snapshot(&s[19..27]);
        Ok(())
    }

    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        self.diff.update(s, dt_s, out);
        let tau_e = self.calibration.torque_nm(s.aux_si[0]);
        let ef = self.ff.update(s.theta_m_rad);
        let ef_prev = if self.ff_applied { self.last_ef_v } else { 0.0 };
        let e_prev = self.applied.at(s.header.cycle.wrapping_sub(1));
        let d_ef = self.dob.update(s.theta_m_rad, tau_e, if s.header.cycle == 0 { 0.0 } else { e_prev }, ef_prev);
        self.last_ef_v = ef;
        out.tau_t_nm = tau_e;
        out.tau_f_hat_nm = 0.0;
        out.diag = [ef, d_ef, tau_e, out.omega_m_rad_s];
        0
    }

    fn on_applied_command(&mut self, cmd: &Command) {
        self.applied.push(cmd.header.cycle, cmd.e_v);
    }
}

/// The estimator process, generation `ctx.generation` (shadow when started by a hot-swap).
/// The files the configuration names that the estimator would load, checked before a launch
/// (the launcher registers this with [`backdrive_config::set_file_check`], so a bad file is a
/// bad configuration: exit 2, with the key and its line). Every coefficient of every file
/// must be within its plausible range for `cfg` (the one table, `backdrive_config::plausible`);
/// the message names the file, the coefficient, its line, the value and the bound.
pub fn check_files(cfg: &LaunchConfig) -> Vec<backdrive_config::Violation> {
    use backdrive_config::{PlantModel, Violation};
    let mut v = Vec::new();
    let mut bad = |key: &str, message: String| v.push(Violation { key: key.into(), message });
    let read = |p: &str| backdrive_config::read_regular(p).map_err(|e| format!("{p}: {e}"));
    if cfg.plant.model == PlantModel::JointB {
        let jb = &cfg.joint_b;
        if let Some(p) = &jb.torque_calibration {
            if let Err(e) =
                read(p).and_then(|t| joint_b::TorqueSensorCalibration::parse(&t, cfg).map_err(|e| format!("{p}: {e}")))
            {
                bad("joint_b.torque_calibration", e);
            }
        }
        if let Some(p) = &jb.friction_model {
            if let Err(e) =
                read(p).and_then(|t| joint_b::FrictionModel::parse(&t, cfg).map_err(|e| format!("{p}: {e}")))
            {
                bad("joint_b.friction_model", e);
            }
        }
    } else if let (true, Some(p)) = (cfg.estimator.fusion, &cfg.estimator.offset_map) {
        if let Err(e) = TorqueOffsetMap::load_file(std::path::Path::new(p), cfg) {
            bad("estimator.offset_map", e.to_string());
        }
    }
    v
}

/// The estimator stage around `algo` as a process of `cfg` runs it (generation
/// `generation`, a shadow when started by a hot-swap); the in-process runner and the replay
/// build the same.
pub fn stage_of<E: JointEstimator>(cfg: &LaunchConfig, algo: E, generation: u32, shadow: bool) -> EstimatorStage<E> {
    let e = &cfg.estimator;
    let s = EstimatorStage::new(algo, cfg.period_ns() as f64 * 1e-9, generation)
        .inject(e.inject_fault, e.inject_after_cycles)
        .in_order(cfg.pipeline.clock == backdrive_config::ClockMode::Sim);
    if shadow {
        s.shadow()
    } else {
        s
    }
}

pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    fn stage<E: JointEstimator>(ctx: &backdrive_rt::child::RunContext, algo: E) -> EstimatorStage<E> {
        stage_of(&ctx.config, algo, ctx.generation, ctx.shadow)
    }
    if ctx.config.plant.model == backdrive_config::PlantModel::JointB {
        let algo = JointBEstimator::from_config(&ctx.config).unwrap_or_else(|e| ctx.fail(&e.to_string()));
        let s = stage(&ctx, algo);
        return backdrive_rt::stage::run(ctx, s);
    }
    let algo = JointAEstimator::from_config(&ctx.config).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let s = stage(&ctx, algo);
    backdrive_rt::stage::run(ctx, s)
}

#[cfg(test)]
mod tests;
