//! controller: the joint's motor torque command.
//!
//! This stage of the project implements paper 000 eq. (12) without the friction term: PD on
//! the motor angle plus gravity feed-forward,
//! `τ_m = K_p(θ_m^ref − θ_m) − K_d θ̇_m + τ_g(θ_L)/N`, with `τ_g = m·g·l_c·sin θ_L` (eq. 1) and
//! θ_L ≈ θ_m/N, saturated at τ_m max. Torque feedback, friction compensation and inertia
//! scaling (eq. 4–5, 10, 13) plug in behind [`JointController`].
//!
//! Safety: on an invalid or stale estimate the last command is held for `hold_cycles`
//! cycles, then the output drops to a safe zero (`SAFE_OUTPUT`).

use backdrive_rt::config::{ControllerConfig, Reference};
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, topic, Command, Estimate, StageId};

/// Reference generator θ_m^ref(t).
#[derive(Debug, Clone, Copy)]
pub struct ReferenceGen(pub Reference);

impl ReferenceGen {
    pub fn at(&self, t_s: f64) -> f64 {
        match self.0 {
            Reference::Constant { value_rad } => value_rad,
            Reference::Step {
                initial_rad,
                final_rad,
                at_s,
            } => {
                if t_s >= at_s {
                    final_rad
                } else {
                    initial_rad
                }
            }
            Reference::Triangle {
                amplitude_rad,
                period_s,
            } => {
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
    /// Motor torque command before saturation, and the PD part u_m, for reference `ref_rad`.
    fn control(&mut self, e: &Estimate, ref_rad: f64) -> (f64, f64);
}

/// Paper 000 eq. (12) without friction compensation.
#[derive(Debug, Clone)]
pub struct PdGravity {
    pub kp_nm_per_rad: f64,
    pub kd_nms_per_rad: f64,
    pub gear_ratio: f64,
    pub mgl_nm: f64,
    pub gravity_compensation: bool,
}

impl PdGravity {
    pub fn from_config(c: &ControllerConfig, j: &backdrive_rt::config::JointConfig) -> Self {
        PdGravity {
            kp_nm_per_rad: c.kp_nm_per_rad,
            kd_nms_per_rad: c.kd_nms_per_rad,
            gear_ratio: j.gear_ratio,
            mgl_nm: j.mgl_nm,
            gravity_compensation: c.gravity_compensation,
        }
    }

    /// Link-side gravity torque τ_g(θ_L) = m·g·l_c·sin θ_L (eq. 1, θ_L = 0 hanging down).
    pub fn tau_g_nm(&self, theta_l_rad: f64) -> f64 {
        self.mgl_nm * theta_l_rad.sin()
    }
}

impl JointController for PdGravity {
    fn control(&mut self, e: &Estimate, ref_rad: f64) -> (f64, f64) {
        let pd =
            self.kp_nm_per_rad * (ref_rad - e.theta_m_rad) - self.kd_nms_per_rad * e.omega_m_rad_s;
        let g = if self.gravity_compensation {
            self.tau_g_nm(e.theta_m_rad / self.gear_ratio) / self.gear_ratio
        } else {
            0.0
        };
        (pd + g, pd)
    }
}

/// The controller stage: reference, saturation and the hold-then-safe fallback around a
/// [`JointController`].
pub struct ControllerStage<C: JointController> {
    pub law: C,
    reference: ReferenceGen,
    period_s: f64,
    tau_m_max_nm: f64,
    hold_cycles: u32,
    bad_cycles: u32,
    last: Command,
}

impl<C: JointController> ControllerStage<C> {
    pub fn new(law: C, cfg: &ControllerConfig, period_s: f64) -> Self {
        ControllerStage {
            law,
            reference: ReferenceGen(cfg.reference),
            period_s,
            tau_m_max_nm: cfg.tau_m_max_nm,
            hold_cycles: cfg.hold_cycles,
            bad_cycles: 0,
            last: Command::default(),
        }
    }

    /// One cycle for cycle number `k` (t = k·P).
    pub fn step(
        &mut self,
        k: u64,
        input: Option<&Estimate>,
        fresh: bool,
        c: &mut Counters,
    ) -> Command {
        let ref_rad = self.reference.at(k as f64 * self.period_s);
        match input {
            Some(e) if fresh && e.header.is_valid() => {
                self.bad_cycles = 0;
                let (tau, u) = self.law.control(e, ref_rad);
                let mut cmd = Command {
                    ref_rad,
                    u_m_nm: u,
                    tau_f_hat_nm: e.tau_f_hat_nm,
                    tau_t_meas_nm: e.tau_t_nm,
                    ..Default::default()
                };
                cmd.header.generation = e.header.generation;
                cmd.header.flags = flags::VALID;
                if !tau.is_finite() {
                    cmd.header.flags = flags::FAULT_NAN | flags::SAFE_OUTPUT;
                    cmd.tau_m_nm = 0.0;
                    c.faults += 1;
                } else if tau.abs() > self.tau_m_max_nm {
                    cmd.tau_m_nm = tau.signum() * self.tau_m_max_nm;
                    cmd.header.flags |= flags::SATURATED;
                    c.saturations += 1;
                } else {
                    cmd.tau_m_nm = tau;
                }
                self.last = cmd;
                cmd
            }
            _ => {
                self.bad_cycles = self.bad_cycles.saturating_add(1);
                let mut cmd = self.last;
                cmd.ref_rad = ref_rad;
                if self.bad_cycles > self.hold_cycles || !self.last.header.is_valid() {
                    cmd.tau_m_nm = 0.0;
                    cmd.header.flags = flags::SAFE_OUTPUT | flags::VALID;
                    c.safe_outputs += 1;
                } else {
                    cmd.header.flags = flags::FALLBACK | flags::VALID;
                }
                if input.is_some_and(|e| e.header.flags & flags::ANY_FAULT != 0) {
                    c.faults += 1;
                }
                cmd
            }
        }
    }
}

impl<C: JointController> Stage for ControllerStage<C> {
    type In = Estimate;
    type Out = Command;
    const ID: StageId = StageId::Controller;
    const UPSTREAM: StageId = StageId::Estimator;
    const IN_TOPIC: &'static str = topic::ESTIMATE;
    const OUT_TOPIC: &'static str = topic::COMMAND;

    fn cycle(
        &mut self,
        k: u64,
        input: Option<&Estimate>,
        fresh: bool,
        c: &mut Counters,
    ) -> Command {
        self.step(k, input, fresh, c)
    }
}

/// The controller process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let c = &ctx.config.controller;
    let stage = ControllerStage::new(
        PdGravity::from_config(c, &ctx.config.joint),
        c,
        ctx.config.period_ns() as f64 * 1e-9,
    );
    backdrive_rt::stage::run(ctx, stage)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(theta: f64, omega: f64) -> Estimate {
        let mut e = Estimate {
            theta_m_rad: theta,
            omega_m_rad_s: omega,
            ..Default::default()
        };
        e.header.flags = flags::VALID;
        e
    }

    fn stage() -> ControllerStage<PdGravity> {
        let cfg = ControllerConfig {
            reference: Reference::Constant { value_rad: 1.0 },
            ..Default::default()
        };
        ControllerStage::new(
            PdGravity::from_config(&cfg, &Default::default()),
            &cfg,
            5e-4,
        )
    }

    #[test]
    fn pd_plus_gravity_is_eq_12_without_friction() {
        let mut s = stage();
        let mut c = Counters::default();
        let theta = 50.0; // link at 0.5 rad
        let cmd = s.step(0, Some(&est(theta, 2.0)), true, &mut c);
        let expect = 0.12 * (1.0 - theta) - 2.0e-3 * 2.0 + 0.765 * (0.5f64).sin() / 100.0;
        assert!((cmd.tau_m_nm - expect.clamp(-1.0, 1.0)).abs() < 1e-12);
        assert_ne!(cmd.header.flags & flags::SATURATED, 0);
        assert_eq!(c.saturations, 1);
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
        // never a non-finite torque
        assert!(cmd.tau_m_nm.is_finite());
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
        let r = ReferenceGen(Reference::Triangle {
            amplitude_rad: 20.0,
            period_s: 2.0,
        });
        assert_eq!(r.at(0.0), 0.0);
        assert!((r.at(0.5) - 20.0).abs() < 1e-12);
        assert!((r.at(1.5) + 20.0).abs() < 1e-12);
        assert!((r.at(2.0)).abs() < 1e-12);
    }
}
