//! controller: the joint's motor torque command (paper 000).
//!
//! [`torque_control::TorqueController`] implements paper 000 eq. (4)–(5) in full and the modes
//! of paper 000 eq. (12) (position control, no torque feedback) and eq. (13) (torque feedback
//! only: the low-impedance joint), one function each ([`torque_control::full_control_law`],
//! [`torque_control::position_control_law`], [`torque_control::torque_only_control_law`],
//! [`torque_control::saturated_torque_command`]):
//! `τ_m = K_p(θ_m^ref − θ_m) − K_d θ̇_m + K_t(τ_g − τ_t) + τ_g/N + τ̂_f`,
//! τ_g = m·g·l_c·sin θ_L at θ_L = θ_m/N, saturated at τ_m max. Inertia scaling sets
//! K_t = (1/ratio − 1)/N (paper 000 eq. 10); a ratio (or K_t) outside the stable range of the
//! sampled-data loop is refused at start-up with the bound in the message.
//!
//! Safety: on an invalid or stale estimate the last command is held for `hold_cycles`
//! cycles, then the output drops to a safe zero (`SAFE_OUTPUT`). Until the Torque Encoder
//! fusion has found its zero (`TORQUE_NOT_READY`), the torque feedback term is left out.

pub mod arbiter;
pub mod joint_b;
pub mod servo_2dof;
pub mod torque_control;

use backdrive_config::{ControllerConfig, ControllerMode, LaunchConfig, Reference};
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::{Stage, StageLifecycle};
use backdrive_types::{flags, topic, Command, Estimate, StageId};
use torque_control::{ControlMode, InertiaScaling, LoopModel, TorqueControlParams, TorqueController};

/// Reference generator θ_m^ref(t).
#[derive(Debug, Clone, Copy)]
pub struct ReferenceGen(pub Reference);

impl ReferenceGen {
    pub fn at(&self, t_s: f64) -> f64 {
        match self.0 {
            Reference::Constant { value_rad } => value_rad,
            Reference::Step { initial_rad, final_rad, at_s } => {
                if t_s >= at_s {
                    final_rad
                } else {
                    initial_rad
                }
            }
            Reference::Triangle { amplitude_rad, period_s } => {
                // 0 → +A over P/4, +A → −A over P/2, −A → 0 over P/4.
                let ph = (t_s / period_s).rem_euclid(1.0);
                let x = if ph < 0.25 {
                    4.0 * ph
                } else if ph < 0.75 {
                    2.0 - 4.0 * ph
                } else {
                    4.0 * ph - 4.0
                };
                amplitude_rad * x
            }
        }
    }
}

/// Control law of the controller process (no IPC; one call per cycle).
pub trait JointController {
    /// Motor torque command before the stage's own saturation check, and the controller
    /// output u_m, for reference `ref_rad`.
    fn control(&mut self, e: &Estimate, ref_rad: f64) -> (f64, f64);
}

/// The sampled-data loop model of the configured plant and timing, for the stability check.
pub fn loop_model(cfg: &LaunchConfig) -> LoopModel {
    let j = &cfg.joint;
    let k = cfg.plant.stiffness_nm_per_rad.unwrap_or(1.246e4);
    let period_s = cfg.period_ns() as f64 * 1e-9;
    LoopModel {
        j_m_kgm2: j.j_m_kgm2,
        j_l_kgm2: j.j_l_kgm2,
        k_nm_per_rad: k,
        d_nms_per_rad: LoopModel::damping_for_zeta(k, j.j_m_kgm2, j.gear_ratio, j.j_l_kgm2, 0.05),
        gear_ratio: j.gear_ratio,
        period_s,
        delay_s: cfg.actuation_delay_s(),
        observer_l_per_s: cfg.estimator.friction_observer.then_some(cfg.estimator.observer_gain_per_s),
    }
}

/// A refused controller gain: the `launch.toml` key it came from and why (the stable bound).
#[derive(Debug, Clone, PartialEq)]
pub struct GainError {
    pub key: &'static str,
    /// Why (its `Display` is the message; the name is kept for the callers that print it).
    pub message: torque_control::RatioError,
}

impl std::fmt::Display for GainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}
impl std::error::Error for GainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.message)
    }
}

/// Paper 000 controller parameters from the configuration, with K_t from the inertia ratio
/// (paper 000 eq. 10) and the stability check of the sampled-data loop.
pub fn params_from_config(cfg: &LaunchConfig) -> Result<TorqueControlParams, GainError> {
    let c = &cfg.controller;
    let j = &cfg.joint;
    let mode = match c.mode {
        ControllerMode::Position => ControlMode::Position,
        ControllerMode::Torque => ControlMode::TorqueOnly,
        ControllerMode::Full => ControlMode::Full,
    };
    let mut p = TorqueControlParams {
        mode,
        kp_nm_per_rad: c.kp_nm_per_rad,
        kd_nms_per_rad: c.kd_nms_per_rad,
        kt: c.torque_feedback_gain.unwrap_or(0.0),
        gear_ratio: j.gear_ratio,
        mgl_nm: j.mgl_nm,
        gravity_compensation: c.gravity_compensation,
        friction_compensation: c.friction_compensation && cfg.estimator.friction_observer,
        tau_m_max_nm: c.tau_m_max_nm,
    };
    if mode != ControlMode::Position {
        let ratio = match c.inertia_ratio {
            Some(r) => r,
            None => InertiaScaling::ratio_for_kt(p.kt, j.gear_ratio),
        };
        let m = loop_model(cfg);
        p.kt = torque_control::validate_ratio(ratio, &m, &p).map_err(|message| GainError {
            key: if c.inertia_ratio.is_some() { "controller.inertia_ratio" } else { "controller.torque_feedback_gain" },
            message,
        })?;
    }
    Ok(p)
}

/// Limits a controller output to ±`max`: returns the value to send and the flags to add. A
/// non-finite output becomes a safe zero (`FAULT_NAN | SAFE_OUTPUT`), a clipped one is
/// `SATURATED`; both are counted.
pub fn limit_output(raw: f64, max: f64, c: &mut Counters) -> (f64, u32) {
    if !raw.is_finite() {
        c.faults += 1;
        (0.0, flags::FAULT_NAN | flags::SAFE_OUTPUT)
    } else if raw.abs() > max {
        c.saturations += 1;
        (raw.signum() * max, flags::SATURATED)
    } else {
        (raw, 0)
    }
}

/// The controller's fallback on a bad, stale or missing estimate: hold the last command for
/// `hold_cycles` cycles (`FALLBACK`), then a safe zero (`SAFE_OUTPUT`, torque and voltage 0).
#[derive(Debug, Clone, Copy, Default)]
pub struct HoldThenSafe {
    hold_cycles: u32,
    bad_cycles: u32,
    last: Command,
}

impl HoldThenSafe {
    pub fn new(hold_cycles: u32) -> Self {
        HoldThenSafe { hold_cycles, bad_cycles: 0, last: Command::default() }
    }

    /// A command computed from a good estimate: remembered and passed through.
    pub fn accept(&mut self, cmd: Command) -> Command {
        self.bad_cycles = 0;
        self.last = cmd;
        cmd
    }

    /// The command for a cycle without a good estimate.
    pub fn fallback(&mut self, ref_rad: f64, c: &mut Counters) -> Command {
        self.bad_cycles = self.bad_cycles.saturating_add(1);
        let mut cmd = self.last;
        cmd.ref_rad = ref_rad;
        if self.bad_cycles > self.hold_cycles || !self.last.header.is_valid() {
            cmd.tau_m_nm = 0.0;
            cmd.e_v = 0.0;
            cmd.header.flags = flags::SAFE_OUTPUT | flags::VALID;
            c.safe_outputs += 1;
        } else {
            cmd.header.flags = flags::FALLBACK | flags::VALID;
        }
        cmd
    }
}

/// [`TorqueController`] as the controller stage's law.
#[derive(Clone, Copy)]
pub struct PaperController {
    pub law: TorqueController,
    /// The same law without torque feedback, while the Torque Encoder is not ready.
    no_tfb: TorqueController,
}

impl PaperController {
    pub fn new(mut p: TorqueControlParams) -> Self {
        // The stage saturates (and counts saturations).
        p.tau_m_max_nm = f64::INFINITY;
        let mut q = p;
        q.kt = 0.0;
        PaperController { law: TorqueController::new(p), no_tfb: TorqueController::new(q) }
    }
}

impl JointController for PaperController {
    fn control(&mut self, e: &Estimate, ref_rad: f64) -> (f64, f64) {
        let law = if e.header.flags & flags::TORQUE_NOT_READY != 0 { &self.no_tfb } else { &self.law };
        let o = law.control(ref_rad, e.theta_m_rad, e.omega_m_rad_s, e.tau_t_nm, e.tau_f_hat_nm);
        (o.tau_m_nm, o.u_m_nm)
    }
}

/// Every field a control law reads is finite.
#[inline]
pub fn estimate_is_finite(e: &Estimate) -> bool {
    [e.theta_m_rad, e.omega_m_rad_s, e.tau_t_nm, e.tau_f_hat_nm, e.theta_l_rad].iter().all(|v| v.is_finite())
}

/// The controller stage: reference, saturation and the hold-then-safe fallback around a
/// [`JointController`].
#[derive(Clone, Copy)]
pub struct ControllerStage<C: JointController> {
    pub law: C,
    reference: ReferenceGen,
    period_s: f64,
    tau_m_max_nm: f64,
    fallback: HoldThenSafe,
}

impl<C: JointController> ControllerStage<C> {
    pub fn new(law: C, cfg: &ControllerConfig, period_s: f64) -> Self {
        ControllerStage {
            law,
            reference: ReferenceGen(cfg.reference),
            period_s,
            tau_m_max_nm: cfg.tau_m_max_nm,
            fallback: HoldThenSafe::new(cfg.hold_cycles),
        }
    }

    /// One cycle for cycle number `k` (t = k·P).
    pub fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        let ref_rad = self.reference.at(k as f64 * self.period_s);
        match input {
            Some(e) if fresh && e.header.is_valid() && estimate_is_finite(e) => {
                let (tau, u) = self.law.control(e, ref_rad);
                let mut cmd = Command {
                    ref_rad,
                    u_m_nm: u,
                    tau_f_hat_nm: e.tau_f_hat_nm,
                    tau_t_meas_nm: e.tau_t_nm,
                    est_flags: e.header.flags,
                    ..Default::default()
                };
                cmd.header.generation = e.header.generation;
                let (tau_m, f) = limit_output(tau, self.tau_m_max_nm, c);
                cmd.tau_m_nm = tau_m;
                cmd.header.flags = flags::VALID | f;
                self.fallback.accept(cmd)
            }
            _ => {
                // A faulted estimate, or one flagged valid that is not finite (a broken
                // estimator): counted as a fault, never given to the control law.
                if input.is_some_and(|e| e.header.flags & flags::ANY_FAULT != 0 || (fresh && !estimate_is_finite(e))) {
                    c.faults += 1;
                }
                let mut cmd = self.fallback.fallback(ref_rad, c);
                cmd.est_flags = input.map_or(0, |e| e.header.flags);
                cmd
            }
        }
    }
}

/// One cycle of a controller law with its fallback: what [`Arbitrated`] runs, once on the
/// active estimate and, during a trial, once more on a copy for the candidate's. `Copy`, not
/// `Clone`: the trial path copies the state every cycle, so it must hold no heap state (the
/// compiler, not a comment, keeps that free of allocation).
pub trait ControlStep: Copy {
    fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command;
}

impl<C: JointController + Copy> ControlStep for ControllerStage<C> {
    fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        ControllerStage::step(self, k, input, fresh, c)
    }
}

/// The command's output quantity: τ_m (Nm) for a torque-driven joint, the voltage e (V) for a
/// voltage-driven one (the other is 0).
pub fn command_output(cmd: &Command) -> f64 {
    cmd.tau_m_nm + cmd.e_v
}

/// Whether a command was computed from a good estimate (not a fallback, safe or NaN output).
fn computed(cmd: &Command) -> bool {
    cmd.header.flags & (flags::FALLBACK | flags::SAFE_OUTPUT | flags::ANY_FAULT) == 0 && cmd.header.is_valid()
}

/// The ports of the arbitration: control from the launcher, status to it.
struct ArbiterPorts {
    control: backdrive_rt::ipc::Sub<backdrive_types::SwapControl>,
    status: backdrive_rt::ipc::StatusWriter<backdrive_types::SwapStatus>,
}

/// The controller stage: a [`ControlStep`] behind the estimator-generation arbitration of
/// [`arbiter`] (hot-swap: shadow trial, switch at a cycle boundary, adoption after a loss).
pub struct Arbitrated<S: ControlStep> {
    pub inner: S,
    pub arbiter: arbiter::GenerationArbiter,
    ports: Option<ArbiterPorts>,
    /// Simulated clock: a candidate on trial is part of the lock-step (see `take_input`).
    sim: bool,
}

/// Longest wait (wall clock) for a candidate's sample on the simulated clock before the cycle
/// goes on without it (the launcher rolls a silent candidate back).
const SIM_CANDIDATE_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

impl<S: ControlStep> Arbitrated<S> {
    pub fn new(inner: S, p: arbiter::ArbiterParams) -> Self {
        Arbitrated {
            inner,
            arbiter: arbiter::GenerationArbiter::new(p, backdrive_rt::child::FIRST_GENERATION),
            ports: None,
            sim: false,
        }
    }

    /// On the simulated clock, wait for a candidate's sample of each cycle.
    pub fn simulated_clock(mut self, sim: bool) -> Self {
        self.sim = sim;
        self
    }

    fn poll_control(&mut self) {
        if let Some(p) = &self.ports {
            let mut newest: Option<backdrive_types::SwapControl> = None;
            p.control.drain_each(|m| {
                if newest.is_none_or(|n| m.header.cycle > n.header.cycle) {
                    newest = Some(*m);
                }
            });
            if let Some(m) = newest {
                self.arbiter.apply_control(&m);
            }
        }
    }

    /// Cycle k from the active generation's `input`, with the trial of a candidate.
    pub fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        let active_ok = fresh && input.is_some_and(|e| e.header.is_valid());
        // A candidate whose own input was late (STALE_INPUT) is not judged in that cycle: it is
        // neither evidence of agreement nor a fault (a host stall delays every process).
        // Likewise a pair whose estimates did not come from the same inputs (`same_inputs`).
        let candidate = if active_ok { self.arbiter.candidate_for(k) } else { None }
            .filter(|c| c.header.flags & flags::STALE_INPUT == 0)
            .filter(|c| input.is_some_and(|a| self.arbiter.same_inputs(a, c)));
        let cmd = match candidate {
            Some(ce) => {
                let mut probe = self.inner; // a copy: the trial path never clones heap state
                let cmd_c = probe.step(k, Some(&ce), true, &mut Counters::default());
                let cmd_a = self.inner.step(k, input, fresh, c);
                let finite =
                    [ce.theta_m_rad, ce.omega_m_rad_s, ce.tau_t_nm, ce.tau_f_hat_nm].iter().all(|x| x.is_finite())
                        && ce.diag.iter().all(|x| x.is_finite());
                let u_c = (ce.header.is_valid() && finite && computed(&cmd_c)).then(|| command_output(&cmd_c));
                match self.arbiter.judge(command_output(&cmd_a), u_c) {
                    arbiter::Trial::Switch => {
                        self.inner = probe;
                        self.arbiter.switch(k, &ce);
                        let mut cmd = cmd_c;
                        cmd.header.flags |= flags::SWITCHED;
                        cmd
                    }
                    _ => cmd_a,
                }
            }
            None => self.inner.step(k, input, fresh, c),
        };
        self.arbiter.end_cycle(k, fresh, computed(&cmd).then(|| command_output(&cmd)));
        cmd
    }
}

impl<S: ControlStep> Stage for Arbitrated<S> {
    type In = Estimate;
    type Out = Command;
    const ID: StageId = StageId::Controller;

    fn cycle(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        let mut cmd = self.step(k, input, fresh, c);
        // for an exact replay: the estimate this cycle ran with
        cmd.input_cycle = input.map_or(backdrive_types::NO_CYCLE, |e| e.header.cycle);
        if let Some(p) = &self.ports {
            p.status.update(*self.arbiter.status());
        }
        cmd
    }

    fn take_input<Q: backdrive_rt::inbox::Inbox<Estimate>>(&mut self, sub: &Q, k: Option<u64>) -> Option<Estimate> {
        self.poll_control();
        sub.drain_each(|e| self.arbiter.offer(e));
        let input = self.arbiter.select(k);
        if let (true, None, Some(a)) = (self.sim, k, input) {
            // Simulated clock only (never in real time): the cycle waits for the candidate.
            let deadline = std::time::Instant::now() + SIM_CANDIDATE_WAIT;
            while self.arbiter.candidate_missing(a.header.cycle) && std::time::Instant::now() < deadline {
                std::thread::sleep(std::time::Duration::from_micros(20));
                self.poll_control();
                sub.drain_each(|e| self.arbiter.offer(e));
            }
        }
        input
    }

    fn awaits_second_producer(&mut self, sub: &backdrive_rt::ipc::Sub<Estimate>, input: &Estimate) -> bool {
        sub.drain_each(|e| self.arbiter.offer(e));
        self.arbiter.candidate_due(input.header.cycle)
    }
}

impl<S: ControlStep> StageLifecycle for Arbitrated<S> {
    fn attach(
        &mut self,
        ipc: &backdrive_rt::ipc::Ipc,
        _ctx: &backdrive_rt::child::RunContext,
    ) -> Result<(), backdrive_rt::ipc::IpcError> {
        use backdrive_rt::ipc::Qos;
        let control = ipc.subscriber(topic::SWAP_CONTROL, Qos::Control)?;
        let status = ipc.status_writer(topic::SWAP_STATUS, *self.arbiter.status())?;
        self.ports = Some(ArbiterPorts { control, status });
        Ok(())
    }

    fn update_connections(&self) {
        if let Some(p) = &self.ports {
            p.control.update_connections();
        }
    }

    fn extra_stats(&self) -> serde_json::Value {
        let s = self.arbiter.status();
        backdrive_report::extra_json(&backdrive_report::ControllerExtra {
            active_generation: self.arbiter.active_generation(),
            switches: s.switches,
            adoptions: s.adoptions,
            cycles_without_fresh_estimate: s.cycles_without_fresh_estimate,
            p999_abs_dtau_nm: s.p999_abs_dtau_nm,
        })
    }
}

/// The joint-B controller stage as a process of `cfg` runs it (paper 001's 2-DOF servo
/// behind the generation arbitration); the in-process runner builds the same.
pub fn joint_b_stage(cfg: &LaunchConfig) -> Arbitrated<joint_b::ServoStage> {
    let sim = cfg.pipeline.clock == backdrive_config::ClockMode::Sim;
    Arbitrated::new(joint_b::ServoStage::new(cfg), arbiter::ArbiterParams::from_config(cfg)).simulated_clock(sim)
}

/// The joint-A controller stage as a process of `cfg` runs it (paper 000's torque control
/// behind the generation arbitration); the in-process runner builds the same.
pub fn joint_a_stage(cfg: &LaunchConfig) -> Result<Arbitrated<ControllerStage<PaperController>>, GainError> {
    let p = params_from_config(cfg)?;
    let stage = ControllerStage::new(PaperController::new(p), &cfg.controller, cfg.period_ns() as f64 * 1e-9);
    let sim = cfg.pipeline.clock == backdrive_config::ClockMode::Sim;
    Ok(Arbitrated::new(stage, arbiter::ArbiterParams::from_config(cfg)).simulated_clock(sim))
}

/// The controller process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    if ctx.config.plant.model == backdrive_config::PlantModel::JointB {
        backdrive_rt::elogln!("controller: paper 001 2-DOF servo, {}", joint_b::servo_params(&ctx.config).describe());
        let stage = joint_b_stage(&ctx.config);
        return backdrive_rt::stage::run(ctx, stage);
    }
    let stage = joint_a_stage(&ctx.config).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    backdrive_rt::stage::run(ctx, stage)
}

/// Test-binary global allocator: `std::alloc::System`, counting the allocations (and
/// reallocations) of each thread, so a test can prove a loop allocation-free while the other
/// tests of the binary allocate in their own threads. (`backdrive_rt::alloc::RtAllocator`
/// counts per thread too, but serves everything from a 16 MiB pool the whole test binary
/// would share; the stage binaries install it in `main.rs`.)
#[cfg(test)]
pub(crate) mod test_alloc {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        // `const` initialiser, no destructor: touching it from the allocator never allocates.
        static ALLOCS: Cell<u64> = const { Cell::new(0) };
    }

    fn count() {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    }

    /// Allocations made by the calling thread so far.
    pub(crate) fn thread_allocations() -> u64 {
        ALLOCS.with(|c| c.get())
    }

    pub(crate) struct Counting;

    // SAFETY: every call is forwarded unchanged to the system allocator.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            count();
            unsafe { System.alloc(layout) }
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            count();
            unsafe { System.alloc_zeroed(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            count();
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    #[global_allocator]
    static ALLOC: Counting = Counting;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(theta: f64, omega: f64) -> Estimate {
        let mut e = Estimate { theta_m_rad: theta, omega_m_rad_s: omega, ..Default::default() };
        e.header.flags = flags::VALID;
        e
    }

    fn stage() -> ControllerStage<PaperController> {
        let mut cfg = LaunchConfig::default();
        cfg.controller.reference = Reference::Constant { value_rad: 1.0 };
        let p = params_from_config(&cfg).unwrap();
        ControllerStage::new(PaperController::new(p), &cfg.controller, 5e-4)
    }

    #[test]
    fn position_mode_is_eq_12() {
        let mut s = stage();
        let mut c = Counters::default();
        let theta = 50.0; // link at 0.5 rad
        let mut e = est(theta, 2.0);
        e.tau_f_hat_nm = 0.01;
        let cmd = s.step(0, Some(&e), true, &mut c);
        let expect = 0.12 * (1.0 - theta) - 2.0e-3 * 2.0 + 0.765 * (0.5f64).sin() / 100.0 + 0.01;
        assert!((cmd.tau_m_nm - expect.clamp(-1.0, 1.0)).abs() < 1e-12);
        assert_ne!(cmd.header.flags & flags::SATURATED, 0);
        assert_eq!(c.saturations, 1);
    }

    #[test]
    fn inertia_ratio_sets_kt_by_eq_10_and_unstable_ratios_are_refused() {
        let mut cfg = LaunchConfig::default();
        cfg.controller.mode = ControllerMode::Torque;
        cfg.controller.inertia_ratio = Some(0.25);
        let p = params_from_config(&cfg).unwrap();
        assert!((p.kt - 0.03).abs() < 1e-12);
        cfg.controller.inertia_ratio = Some(0.005);
        let e = params_from_config(&cfg).unwrap_err();
        assert!(
            e.key == "controller.inertia_ratio" && e.message.to_string().contains("stable range is ratio ≥"),
            "{e}"
        );
        cfg.controller.inertia_ratio = None;
        cfg.controller.torque_feedback_gain = Some(5.0);
        let e = params_from_config(&cfg).unwrap_err();
        assert_eq!(e.key, "controller.torque_feedback_gain", "{e}");
    }

    /// Paper 000 Fig. 12 runs K_t = 0.01 … 0.09 (ratios down to 1/(1 + 100·0.09) = 0.1): at the
    /// default actuation delay every one of them is accepted, the refused case
    /// (ratio 0.1) included. The old time-triggered delay (400 µs) still refuses it, with the
    /// bound and the delay in the message.
    #[test]
    fn every_gain_of_fig_12_is_accepted_at_the_default_actuation_delay() {
        let mut cfg = LaunchConfig::default();
        assert_eq!(cfg.pipeline.actuation_delay_us, 50);
        cfg.controller.mode = ControllerMode::Torque;
        for kt in [0.01, 0.02, 0.03, 0.05, 0.09] {
            cfg.controller.torque_feedback_gain = Some(kt);
            assert!(params_from_config(&cfg).is_ok(), "K_t = {kt} refused");
        }
        cfg.controller.torque_feedback_gain = None;
        cfg.controller.inertia_ratio = Some(0.1);
        let p = params_from_config(&cfg).unwrap();
        assert!((p.kt - 0.09).abs() < 1e-12);
        cfg.pipeline.actuation_delay_us = 400;
        let e = params_from_config(&cfg).unwrap_err().message.to_string();
        assert!(e.contains("stable range is ratio ≥ 0.21") && e.contains("actuation delay 400 µs"), "{e}");
    }

    #[test]
    fn torque_feedback_waits_for_the_torque_encoder() {
        let mut cfg = LaunchConfig::default();
        cfg.controller.mode = ControllerMode::Torque;
        cfg.controller.torque_feedback_gain = Some(0.03);
        let mut law = PaperController::new(params_from_config(&cfg).unwrap());
        let mut e = est(0.0, 0.0);
        e.tau_t_nm = 10.0;
        let (with_tfb, _) = law.control(&e, 0.0);
        assert!((with_tfb + 0.3).abs() < 1e-12, "{with_tfb}");
        e.header.flags |= flags::TORQUE_NOT_READY;
        assert_eq!(law.control(&e, 0.0).0, 0.0);
    }

    #[test]
    fn invalid_estimate_holds_then_goes_safe() {
        let mut s = stage();
        let mut c = Counters::default();
        let good = s.step(0, Some(&est(0.9, 0.0)), true, &mut c);
        let mut bad = est(f64::NAN, 0.0);
        bad.header.flags = flags::FAULT_NAN;
        for k in 1..=3 {
            let cmd = s.step(k, Some(&bad), true, &mut c);
            assert_eq!(cmd.tau_m_nm, good.tau_m_nm, "held at cycle {k}");
            assert_ne!(cmd.header.flags & flags::FALLBACK, 0);
        }
        let cmd = s.step(4, Some(&bad), true, &mut c);
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_ne!(cmd.header.flags & flags::SAFE_OUTPUT, 0);
        assert!(cmd.tau_m_nm.is_finite());
    }

    /// A broken estimator publishes NaN flagged VALID: before, the control law turned it into
    /// a "valid" command (0 Nm, no fault counted) and the run read OK. It is a fault: held,
    /// then the safe zero, counted every cycle.
    #[test]
    fn a_nan_estimate_flagged_valid_is_a_fault_not_a_command() {
        let mut s = stage();
        let mut c = Counters::default();
        let good = s.step(0, Some(&est(0.9, 0.0)), true, &mut c);
        let mut bad = est(0.9, 0.0);
        bad.tau_f_hat_nm = f64::NAN;
        assert!(bad.header.is_valid());
        let held = s.step(1, Some(&bad), true, &mut c);
        assert_eq!(held.tau_m_nm, good.tau_m_nm);
        assert_ne!(held.header.flags & flags::FALLBACK, 0);
        for k in 2..=4 {
            s.step(k, Some(&bad), true, &mut c);
        }
        let cmd = s.step(5, Some(&bad), true, &mut c);
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_ne!(cmd.header.flags & flags::SAFE_OUTPUT, 0);
        assert_eq!(c.faults, 5);
    }

    #[test]
    fn no_estimate_yet_is_a_safe_zero() {
        let mut s = stage();
        let cmd = s.step(0, None, false, &mut Counters::default());
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_ne!(cmd.header.flags & flags::SAFE_OUTPUT, 0);
    }

    #[test]
    fn triangle_reference() {
        let r = ReferenceGen(Reference::Triangle { amplitude_rad: 20.0, period_s: 2.0 });
        assert_eq!(r.at(0.0), 0.0);
        assert!((r.at(0.5) - 20.0).abs() < 1e-12);
        assert!((r.at(1.5) + 20.0).abs() < 1e-12);
        assert!((r.at(2.0)).abs() < 1e-12);
    }
}
