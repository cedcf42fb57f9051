//! The paper 001 controller stage: the 2-DOF servo (eq. 13–15) on the motor angle, plus the
//! compensation of the chosen condition (IV.C): (a) none, (b) feed-forward kinetic friction
//! ê_f, (c) disturbance observer Δê_f, (d) both. The applied voltage is
//! `e = e_u + ê_f (b, d) + Δê_f (c, d)`, saturated at ±e_max; ê_f and Δê_f come from the
//! estimator (`Estimate::diag[0]`, `diag[1]`).

use crate::servo_2dof::{Servo2Dof, ServoParams};
use backdrive_config::{Condition, LaunchConfig};
use backdrive_rt::histo::Counters;
use backdrive_types::{flags, Command, Estimate};

/// Servo parameters from `[joint_b]`.
pub fn servo_params(cfg: &LaunchConfig) -> ServoParams {
    let j = &cfg.joint_b;
    ServoParams {
        omega_n: j.omega_n_rad_s,
        omega_n_ref: j.omega_n_ref_rad_s,
        zeta: j.zeta,
        alpha: j.alpha,
        kt_nm_per_a: j.kt_nm_per_a,
        j_kgm2: j.jn_kgm2,
        r_ohm: j.r_ohm,
        gear_ratio: j.gamma,
        period_s: cfg.period_ns() as f64 * 1e-9,
        e_max_v: j.e_max_v,
        ..ServoParams::default()
    }
}

/// Paper 001 eq. (10), `e_M = e_M^max·d`: the (PWM-averaged) motor voltage of the duty `d`,
/// here in %.
#[inline]
pub fn pwm_voltage(e_max_v: f64, duty_pct: f64) -> f64 {
    e_max_v * duty_pct / 100.0
}

/// The open-loop duty sweep of paper 001 IV.A (friction identification).
#[derive(Debug, Clone, Copy)]
pub struct DutySweep {
    cfg: backdrive_config::IdentifyConfig,
    dwell_cycles: u64,
    /// Current duty (%), signed by the direction.
    duty_pct: f64,
    /// +1 / −1: the sweep's direction; `rising` while going up to the maximum.
    direction: f64,
    rising: bool,
    cycles_in_step: u64,
    pub finished: bool,
}

impl DutySweep {
    pub fn new(cfg: backdrive_config::IdentifyConfig, period_s: f64) -> Self {
        DutySweep {
            dwell_cycles: ((cfg.dwell_s / period_s).round() as u64).max(1),
            cfg,
            duty_pct: 0.0,
            direction: 1.0,
            rising: true,
            cycles_in_step: 0,
            finished: false,
        }
    }

    /// The duty (%) for this cycle given the measured motor velocity; also returns the step
    /// index parity and whether this cycle is in the last quarter of its dwell (settled).
    pub fn step(&mut self, omega_rad_s: f64) -> (f64, bool) {
        let settled = self.cycles_in_step >= self.dwell_cycles * 3 / 4;
        self.cycles_in_step += 1;
        if self.cycles_in_step >= self.dwell_cycles && !self.finished {
            self.cycles_in_step = 0;
            let moving = omega_rad_s.abs() > self.cfg.moving_rad_s;
            let mag = self.duty_pct.abs();
            let inc = if moving { self.cfg.move_step_pct } else { self.cfg.stall_step_pct };
            let next = if self.rising {
                let n = (mag + inc).min(self.cfg.max_duty_pct);
                if n >= self.cfg.max_duty_pct {
                    self.rising = false;
                }
                n
            } else {
                (mag - self.cfg.move_step_pct).max(0.0)
            };
            if !self.rising && next <= 0.0 {
                if self.direction > 0.0 {
                    self.direction = -1.0;
                    self.rising = true;
                } else {
                    self.finished = true;
                }
            }
            self.duty_pct = self.direction * next;
        }
        (if self.finished { 0.0 } else { self.duty_pct }, settled)
    }
}

#[derive(Clone, Copy)]
pub struct ServoStage {
    sweep: Option<DutySweep>,
    servo: Servo2Dof,
    condition: Condition,
    gamma: f64,
    step_rad: f64,
    step_at_s: f64,
    e_max_v: f64,
    period_s: f64,
    fallback: crate::HoldThenSafe,
}

/// A non-finite estimate (θ, ω, τ̂_e or a diag term the servo adds: ê_f, Δê_f) is no
/// estimate: the servo holds, then outputs its safe zero, as the joint-A controller does.
fn finite(e: &Estimate) -> bool {
    crate::estimate_is_finite(e) && e.diag.iter().all(|v| v.is_finite())
}

impl ServoStage {
    pub fn new(cfg: &LaunchConfig) -> Self {
        let j = &cfg.joint_b;
        ServoStage {
            sweep: j.identify.map(|i| DutySweep::new(i, cfg.period_ns() as f64 * 1e-9)),
            servo: Servo2Dof::new(&servo_params(cfg)),
            condition: j.condition,
            gamma: j.gamma,
            step_rad: j.step_deg.to_radians(),
            step_at_s: j.step_at_s,
            e_max_v: j.e_max_v,
            period_s: cfg.period_ns() as f64 * 1e-9,
            fallback: crate::HoldThenSafe::new(cfg.controller.hold_cycles),
        }
    }

    /// The arm reference (rad): the 5° step of IV.C op. (1).
    pub fn reference_arm_rad(&self, t_s: f64) -> f64 {
        if t_s >= self.step_at_s {
            self.step_rad
        } else {
            0.0
        }
    }

    pub fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        let ref_arm = self.reference_arm_rad(k as f64 * self.period_s);
        match input {
            Some(e) if fresh && e.header.is_valid() && finite(e) && self.sweep.is_some() => {
                let sweep = self.sweep.as_mut().expect("checked");
                let (duty, settled) = sweep.step(e.diag[3]);
                let mut cmd = Command {
                    e_v: pwm_voltage(self.e_max_v, duty),
                    diag: [duty, e.diag[3], if settled { 1.0 } else { 0.0 }, if sweep.finished { 1.0 } else { 0.0 }],
                    tau_t_meas_nm: e.tau_t_nm,
                    est_flags: e.header.flags,
                    ..Default::default()
                };
                cmd.header.flags = flags::VALID;
                self.fallback.accept(cmd)
            }
            Some(e) if fresh && e.header.is_valid() && finite(e) => {
                let o = self.servo.step(self.gamma * ref_arm, e.theta_m_rad);
                let ff = if matches!(self.condition, Condition::B | Condition::D) { e.diag[0] } else { 0.0 };
                let dob = if matches!(self.condition, Condition::C | Condition::D) { e.diag[1] } else { 0.0 };
                let raw = o.e_u_v + ff + dob;
                let mut cmd = Command {
                    ref_rad: ref_arm,
                    tau_t_meas_nm: e.tau_t_nm,
                    diag: [o.r_filtered_rad, o.e_u_v, ff, dob],
                    est_flags: e.header.flags,
                    ..Default::default()
                };
                cmd.header.generation = e.header.generation;
                let (e_v, f) = crate::limit_output(raw, self.e_max_v, c);
                cmd.e_v = e_v;
                cmd.header.flags = flags::VALID | f;
                self.fallback.accept(cmd)
            }
            _ => {
                // As joint A: a faulted estimate, or a fresh one that is not finite, is a fault.
                if input.is_some_and(|e| e.header.flags & flags::ANY_FAULT != 0 || (fresh && !finite(e))) {
                    c.faults += 1;
                }
                let mut cmd = self.fallback.fallback(ref_arm, c);
                cmd.est_flags = input.map_or(0, |e| e.header.flags);
                cmd
            }
        }
    }
}

impl crate::ControlStep for ServoStage {
    fn step(&mut self, k: u64, input: Option<&Estimate>, fresh: bool, c: &mut Counters) -> Command {
        ServoStage::step(self, k, input, fresh, c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(theta: f64, ff: f64, dob: f64) -> Estimate {
        let mut e = Estimate { theta_m_rad: theta, diag: [ff, dob, 0.0, 0.0], ..Default::default() };
        e.header.flags = flags::VALID;
        e
    }

    #[test]
    fn conditions_add_the_right_compensation() {
        for (cond, ff_on, dob_on) in [
            (Condition::A, false, false),
            (Condition::B, true, false),
            (Condition::C, false, true),
            (Condition::D, true, true),
        ] {
            let mut cfg = LaunchConfig::default();
            cfg.joint_b.condition = cond;
            let mut s = ServoStage::new(&cfg);
            let cmd = s.step(0, Some(&est(0.0, 1.0, 0.5)), true, &mut Counters::default());
            let expect = cmd.diag[1] + if ff_on { 1.0 } else { 0.0 } + if dob_on { 0.5 } else { 0.0 };
            assert!((cmd.e_v - expect).abs() < 1e-12, "{cond:?}");
        }
    }

    #[test]
    fn output_saturates_and_bad_input_goes_safe() {
        let cfg = LaunchConfig::default();
        let mut s = ServoStage::new(&cfg);
        let mut c = Counters::default();
        let cmd = s.step(0, Some(&est(0.0, 50.0, 0.0)), true, &mut c);
        assert_eq!(cmd.e_v, 12.0);
        for k in 1..10 {
            s.step(k, None, false, &mut c);
        }
        assert_eq!(s.step(10, None, false, &mut c).e_v, 0.0);
    }
}
