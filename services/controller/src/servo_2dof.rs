//! 2-DOF servo of paper 001 (IV.C, eq. 12–15, Fig. 11): PID feedback plus a reference
//! prefilter, for the friction-compensated joint B.
//!
//! # Control law (per cycle)
//!
//! ```text
//! P(s)    = Kt/(J·R·s²)                                                   (eq. 12)
//! C_FB(s) = K_P + K_I/s + K_D·s                                           (eq. 13)
//! C_FF(s) = 1/((2ζ+α)ω_n) · (s²+2ζω_n s+ω_n²)/(s²+(2αζ+1)/(2ζ+α)·ω_n s+α/(2ζ+α)·ω_n²)
//!           · αω'_n³(s+αω_n)/((s+αω'_n)(s²+2ζω'_n s+ω'_n²))               (eq. 14)
//! (2ζ+α)ω_n = Kt/(JR)·K_D, (2αζ+1)ω_n² = Kt/(JR)·K_P, αω_n³ = Kt/(JR)·K_I  (eq. 15)
//! e_u     = sat_{±e_max}( C_FB( C_FF·r − θ ) )
//! ```
//!
//! One function per equation of paper 001: eq. (12) [`ServoParams::plant_gain`], eq. (13)
//! [`pid_voltage`] (in [`Pid::step`]), eq. (14) [`prefilter_frequency_response`] (discretised by
//! [`ReferencePrefilter`]), eq. (15) [`ServoParams::pid_gains`].
//!
//! Paper 001 eq. (14) is read as a **reference prefilter** (reading notes, paper 001 item 6): with
//! eq. (15) the feedback loop is `T = P·C_FB/(1+P·C_FB) = N_T(s)/((s+αω_n)(s²+2ζω_n s+ω_n²))`
//! and C_FF cancels T, so that θ/r = G_ref(s) = αω'_n³/((s+αω'_n)(s²+2ζω'_n s+ω'_n²)).
//! r and θ are **motor** angles (γ·θ_arm, item 7), the gains are in V per motor rad
//! ([`ServoParams::arm_to_motor_rad`] converts). Paper values: [`ServoParams::default`].
//!
//! # Discretisation (Ts = 500 µs)
//!
//! **C_FF** (paper 001 eq. 14) is split into three Tustin sections with DC gain 1 each; see
//! [`prefilter`] for the design and the discretisation.
//!
//! **PID** (eq. 13): `e[k] = r_f[k] − θ[k]`,
//! * P: `K_P·e[k]`;
//! * I: trapezoidal, `I[k] = I[k−1] + Ts·(e[k] + e[k−1])/2`, term `K_I·I[k]` (no half-sample
//!   lead/lag, unlike forward/backward Euler);
//! * D: backward difference `K_D·(e[k] − e[k−1])/Ts` (reading notes item 10: a Tustin
//!   derivative has a pole at z = −1 and rings), optionally low-passed by
//!   `D[k] = β·D[k−1] + (1−β)·K_D·(e[k]−e[k−1])/Ts`, `β = exp(−ω_f·Ts)` (matched pole on the
//!   positive real axis: no alternation) when `derivative_filter_rad_s = Some(ω_f)`. The
//!   paper has no filter, so the default is `None`;
//! * output saturated at ±e_max. **No anti-windup by default** (the paper reports windup);
//!   [`Pid::anti_windup`] = true enables conditional integration: the integral is not
//!   updated in a cycle where the unsaturated output exceeds ±e_max and the increment would
//!   drive it further out.
//!
//! The plant's ZOH: the voltage computed from θ[k] is applied over [k·Ts, (k+1)·Ts).
//!
//! # Real-time properties
//!
//! [`Servo2Dof::step`], [`ReferencePrefilter::step`], [`Pid::step`] and the
//! `reset`/`snapshot`/`restore` functions are O(1), do not allocate and do not panic.
//! Non-finite inputs leave all state unchanged (a hold): [`Pid::step`] returns 0 V with
//! `saturated() = true`, [`ReferencePrefilter::step`] returns NaN, and [`Servo2Dof::step`]
//! returns `e_u_v = 0`, `saturated = true`, `r_filtered_rad = NaN` (the fault marker).
//! Only [`ServoParams::describe`] (start-up) allocates.

pub mod prefilter;
pub use prefilter::{prefilter_frequency_response, ReferencePrefilter};

use std::fmt::Write as _;

/// Parameters of the 2-DOF servo, SI units, motor side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoParams {
    /// ω_n: natural frequency of the disturbance response (feedback loop), rad/s.
    pub omega_n: f64,
    /// ω'_n: natural frequency of the reference response (target model G_ref), rad/s.
    pub omega_n_ref: f64,
    /// ζ: damping coefficient (both responses).
    pub zeta: f64,
    /// α: ratio of the real pole to the natural frequency (αω_n, αω'_n).
    pub alpha: f64,
    /// Kt: motor torque constant, Nm/A.
    pub kt_nm_per_a: f64,
    /// J: total inertia on the motor side (the paper's nominal Jn), kg·m².
    pub j_kgm2: f64,
    /// R: coil resistance, Ω.
    pub r_ohm: f64,
    /// γ: reduction ratio (motor rad per arm rad). Only used for unit conversion.
    pub gear_ratio: f64,
    /// Ts: control period, s.
    pub period_s: f64,
    /// Voltage saturation ±e_max, V.
    pub e_max_v: f64,
    /// Optional first-order low-pass on the derivative term, rad/s (`None`: the paper's pure
    /// backward difference).
    pub derivative_filter_rad_s: Option<f64>,
}

impl Default for ServoParams {
    /// Paper 001, IV.C (e_max = 12 V is assumed, reading notes Joint B).
    fn default() -> Self {
        ServoParams {
            omega_n: 4.50,
            omega_n_ref: 50.0,
            zeta: 1.20,
            alpha: 0.60,
            kt_nm_per_a: 2.58e-2,
            j_kgm2: 1.27e-5,
            r_ohm: 2.36,
            gear_ratio: 80.0,
            period_s: 500e-6,
            e_max_v: 12.0,
            derivative_filter_rad_s: None,
        }
    }
}

impl ServoParams {
    /// Paper 001 eq. (12), `P(s) = Kt/(J·R·s²)`, the transfer function of the ideal motor of
    /// paper 001 eq. (5) (friction compensated, τ_e = 0): the plant gain b = Kt/(J·R), rad/s² per V.
    pub fn plant_gain(&self) -> f64 {
        self.kt_nm_per_a / (self.j_kgm2 * self.r_ohm)
    }

    /// Paper 001 eq. (15) solved for the gains: (K_P, K_I, K_D) =
    /// ((2αζ+1)ω_n², αω_n³, (2ζ+α)ω_n)·J·R/Kt, in V/rad, V/(rad·s), V·s/rad (motor rad).
    pub fn pid_gains(&self) -> (f64, f64, f64) {
        let (w, z, a) = (self.omega_n, self.zeta, self.alpha);
        let inv_b = self.j_kgm2 * self.r_ohm / self.kt_nm_per_a;
        let kp = (2.0 * a * z + 1.0) * w * w * inv_b;
        let ki = a * w * w * w * inv_b;
        let kd = (2.0 * z + a) * w * inv_b;
        (kp, ki, kd)
    }

    /// Motor angle γ·θ_arm for an arm angle, rad.
    pub fn arm_to_motor_rad(&self, arm_rad: f64) -> f64 {
        self.gear_ratio * arm_rad
    }

    /// One-line summary of the parameters and the paper 001 eq. (15) gains, for the start-up log.
    pub fn describe(&self) -> String {
        let (kp, ki, kd) = self.pid_gains();
        let mut s = String::with_capacity(400);
        let _ = write!(
            s,
            "servo_2dof (paper 001 eq. 12-15): omega_n = {} rad/s, omega'_n = {} rad/s, alpha = {}, zeta = {}, \
             Kt = {:e} Nm/A, J = {:e} kg*m^2, R = {} Ohm, gamma = {}, Ts = {} us, e_max = {} V, ",
            self.omega_n,
            self.omega_n_ref,
            self.alpha,
            self.zeta,
            self.kt_nm_per_a,
            self.j_kgm2,
            self.r_ohm,
            self.gear_ratio,
            self.period_s * 1e6,
            self.e_max_v,
        );
        match self.derivative_filter_rad_s {
            Some(w) => {
                let _ = write!(s, "D filter = {w} rad/s; ");
            }
            None => s.push_str("D filter = none; "),
        }
        let _ = write!(s, "K_P = {kp:.6e} V/rad, K_I = {ki:.6e} V/(rad*s), K_D = {kd:.6e} V*s/rad (motor side)");
        s
    }
}

/// Paper 001 eq. (13) in the time domain, `C_FB(s) = K_P + K_I/s + K_D·s`: the unsaturated
/// PID voltage `u = K_P·e + K_I·∫e + D` from the proportional term `K_P·e`, the integral
/// `∫e` and the (possibly low-passed) derivative term `D` (module docs, "PID").
#[inline]
pub fn pid_voltage(p_term: f64, ki: f64, integral: f64, d_term: f64) -> f64 {
    p_term + ki * integral + d_term
}

/// The last PID terms (V), for logging and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PidTerms {
    pub p: f64,
    pub i: f64,
    pub d: f64,
    /// K_P·e + K_I·∫e + D before saturation.
    pub unsaturated: f64,
}

/// PID of paper 001 eq. (13) ([`pid_voltage`]) on the motor angle error (V per motor rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pid {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    /// Conditional integration while saturated (off by default, as in the paper).
    pub anti_windup: bool,
    ts: f64,
    e_max: f64,
    /// Derivative low-pass pole β (0: unfiltered backward difference).
    d_beta: f64,
    integral: f64,
    e_prev: f64,
    d_state: f64,
    saturated: bool,
    terms: PidTerms,
}

impl Pid {
    /// Gains from paper 001 eq. (15) ([`ServoParams::pid_gains`]), `anti_windup = false`.
    pub fn new(p: &ServoParams) -> Self {
        let (kp, ki, kd) = p.pid_gains();
        let d_beta = match p.derivative_filter_rad_s {
            Some(w) if w.is_finite() && w > 0.0 => (-w * p.period_s).exp(),
            _ => 0.0,
        };
        let e_max = if p.e_max_v.is_nan() { f64::INFINITY } else { p.e_max_v.abs() };
        Pid {
            kp,
            ki,
            kd,
            anti_windup: false,
            ts: p.period_s,
            e_max,
            d_beta,
            integral: 0.0,
            e_prev: 0.0,
            d_state: 0.0,
            saturated: false,
            terms: PidTerms::default(),
        }
    }

    /// Builder: enable/disable conditional integration.
    pub fn with_anti_windup(mut self, on: bool) -> Self {
        self.anti_windup = on;
        self
    }

    /// One sample: e = r_f − θ (motor rad) → voltage in [−e_max, e_max].
    #[inline]
    pub fn step(&mut self, e: f64) -> f64 {
        if !e.is_finite() {
            self.saturated = true;
            return 0.0;
        }
        let d_raw = self.kd * (e - self.e_prev) / self.ts;
        let d = self.d_beta * self.d_state + (1.0 - self.d_beta) * d_raw;
        let inc = 0.5 * self.ts * (e + self.e_prev);
        let p = self.kp * e;
        let mut integral = self.integral + inc;
        let mut u = pid_voltage(p, self.ki, integral, d);
        if self.anti_windup && ((u > self.e_max && inc > 0.0) || (u < -self.e_max && inc < 0.0)) {
            integral = self.integral;
            u = pid_voltage(p, self.ki, integral, d);
        }
        self.integral = integral;
        self.e_prev = e;
        self.d_state = d;
        self.terms = PidTerms { p, i: self.ki * integral, d, unsaturated: u };
        self.saturated = u > self.e_max || u < -self.e_max;
        if u > self.e_max {
            self.e_max
        } else if u < -self.e_max {
            -self.e_max
        } else {
            u
        }
    }

    /// Zero integral, previous error and derivative state.
    pub fn reset(&mut self) {
        self.reset_to(0.0);
    }

    /// Zero integral and derivative state, previous error = `e` (no derivative kick when the
    /// loop is started with a non-zero error).
    pub fn reset_to(&mut self, e: f64) {
        self.integral = 0.0;
        self.e_prev = if e.is_finite() { e } else { 0.0 };
        self.d_state = 0.0;
        self.saturated = false;
        self.terms = PidTerms::default();
    }

    /// Whether the last output was clamped at ±e_max (or the last input was non-finite).
    pub fn saturated(&self) -> bool {
        self.saturated
    }

    /// The terms of the last step.
    pub fn terms(&self) -> PidTerms {
        self.terms
    }

    /// ∫e (rad·s).
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// State, layout `[∫e, e[k−1], D[k−1]]`.
    pub fn snapshot(&self) -> [f64; 3] {
        [self.integral, self.e_prev, self.d_state]
    }

    /// Restores a [`snapshot`](Self::snapshot).
    pub fn restore(&mut self, s: &[f64; 3]) {
        [self.integral, self.e_prev, self.d_state] = *s;
    }
}

/// Output of one servo cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoOutput {
    /// Voltage command e_u, V (saturated at ±e_max).
    pub e_u_v: f64,
    /// C_FF·r, motor rad.
    pub r_filtered_rad: f64,
    /// The PID output was clamped (or an input was non-finite).
    pub saturated: bool,
}

/// State of a [`Servo2Dof`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoSnapshot {
    pub prefilter: [f64; 8],
    pub pid: [f64; 3],
}

/// The 2-DOF servo of Fig. 11: `e_u = C_FB(C_FF·r − θ)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Servo2Dof {
    pub prefilter: ReferencePrefilter,
    pub pid: Pid,
}

impl Servo2Dof {
    pub fn new(p: &ServoParams) -> Self {
        Servo2Dof { prefilter: ReferencePrefilter::new(p), pid: Pid::new(p) }
    }

    /// One cycle: reference and measured angle, both motor rad.
    #[inline]
    pub fn step(&mut self, r_motor_rad: f64, theta_motor_rad: f64) -> ServoOutput {
        if !(r_motor_rad.is_finite() && theta_motor_rad.is_finite()) {
            return ServoOutput { e_u_v: 0.0, r_filtered_rad: f64::NAN, saturated: true };
        }
        let r_f = self.prefilter.step(r_motor_rad);
        let e_u = self.pid.step(r_f - theta_motor_rad);
        ServoOutput { e_u_v: e_u, r_filtered_rad: r_f, saturated: self.pid.saturated() }
    }

    /// Prefilter at steady state `r`, PID with zero integral and previous error `r − θ`.
    pub fn reset(&mut self, r_motor_rad: f64, theta_motor_rad: f64) {
        self.prefilter.reset(r_motor_rad);
        self.pid.reset_to(r_motor_rad - theta_motor_rad);
    }

    pub fn snapshot(&self) -> ServoSnapshot {
        ServoSnapshot { prefilter: self.prefilter.snapshot(), pid: self.pid.snapshot() }
    }

    pub fn restore(&mut self, s: &ServoSnapshot) {
        self.prefilter.restore(&s.prefilter);
        self.pid.restore(&s.pid);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact ZOH double integrator θ'' = b·u.
    struct Plant {
        b: f64,
        ts: f64,
        theta: f64,
        omega: f64,
    }

    impl Plant {
        fn new(p: &ServoParams) -> Self {
            Plant { b: p.plant_gain(), ts: p.period_s, theta: 0.0, omega: 0.0 }
        }
        fn hold(&mut self, u: f64) {
            let acc = self.b * u;
            self.theta += self.omega * self.ts + 0.5 * acc * self.ts * self.ts;
            self.omega += acc * self.ts;
        }
    }

    /// Step response of G_ref(s) (RK4, h = 10 µs) at t = k·Ts, k = 0..n.
    fn g_ref_step(p: &ServoParams, n: usize) -> Vec<f64> {
        let (w, z, a) = (p.omega_n_ref, p.zeta, p.alpha);
        let c2 = (2.0 * z + a) * w;
        let c1 = (2.0 * a * z + 1.0) * w * w;
        let c0 = a * w * w * w;
        let f = |x: [f64; 3]| [x[1], x[2], c0 * (1.0 - x[0]) - c1 * x[1] - c2 * x[2]];
        let sub = 50;
        let h = p.period_s / sub as f64;
        let mut x = [0.0; 3];
        let mut out = vec![0.0];
        for _ in 0..n {
            for _ in 0..sub {
                let k1 = f(x);
                let k2 = f([x[0] + 0.5 * h * k1[0], x[1] + 0.5 * h * k1[1], x[2] + 0.5 * h * k1[2]]);
                let k3 = f([x[0] + 0.5 * h * k2[0], x[1] + 0.5 * h * k2[1], x[2] + 0.5 * h * k2[2]]);
                let k4 = f([x[0] + h * k3[0], x[1] + h * k3[1], x[2] + h * k3[2]]);
                for i in 0..3 {
                    x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
                }
            }
            out.push(x[0]);
        }
        out
    }

    /// Closed loop on the ideal plant for a step of `r` at k = 0: (θ[k], D term, output).
    fn closed_loop(p: &ServoParams, r: f64, n: usize) -> (Vec<f64>, Vec<f64>, Vec<ServoOutput>) {
        let mut s = Servo2Dof::new(p);
        let mut plant = Plant::new(p);
        let (mut th, mut d, mut o) = (vec![0.0], Vec::new(), Vec::new());
        for _ in 0..n {
            let out = s.step(r, plant.theta);
            plant.hold(out.e_u_v);
            th.push(plant.theta);
            d.push(s.pid.terms().d);
            o.push(out);
        }
        (th, d, o)
    }

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn gains_match_eq_15() {
        let p = ServoParams::default();
        let (kp, ki, kd) = p.pid_gains();
        let b = 2.58e-2 / (1.27e-5 * 2.36);
        assert!(rel(b * kd, (2.0 * 1.2 + 0.6) * 4.5) < 1e-9);
        assert!(rel(b * kp, (2.0 * 0.6 * 1.2 + 1.0) * 4.5 * 4.5) < 1e-9);
        assert!(rel(b * ki, 0.6 * 4.5 * 4.5 * 4.5) < 1e-9);
        // Numbers for the log: K_P ≈ 5.74e-2 V/rad, K_I ≈ 6.35e-2, K_D ≈ 1.57e-2.
        assert!(rel(kp, 5.7399e-2) < 1e-3 && rel(ki, 6.3516e-2) < 1e-3 && rel(kd, 1.5683e-2) < 1e-3, "{kp} {ki} {kd}");
    }

    #[test]
    fn feedback_loop_denominator_is_the_eq_15_polynomial() {
        // s³ + b·K_D s² + b·K_P s + b·K_I = (s+αω_n)(s²+2ζω_n s+ω_n²).
        let p = ServoParams { omega_n: 7.0, zeta: 0.8, alpha: 1.3, ..Default::default() };
        let (kp, ki, kd) = p.pid_gains();
        let b = p.plant_gain();
        let (w, z, a) = (7.0, 0.8, 1.3);
        assert!(rel(b * kd, 2.0 * z * w + a * w) < 1e-12);
        assert!(rel(b * kp, w * w + 2.0 * a * z * w * w) < 1e-12);
        assert!(rel(b * ki, a * w * w * w) < 1e-12);
    }

    /// Tolerance: max|dθ_ref/dt|·Ts (≈ 4.9e-3 of the step), the error a whole-sample delay
    /// of G_ref's step response would give. The continuous design gives θ = G_ref·r exactly;
    /// the discrete loop differs only by the sampling: the ZOH (≈ Ts/2 lag), the
    /// backward-difference derivative (≈ Ts/2 lag where the D term dominates the loop gain),
    /// Tustin's half-sample advance on the step and O((ω·Ts)²) warping, together less than one
    /// sample. Measured: 2.49e-3 (printed with `--nocapture`).
    #[test]
    fn closed_loop_follows_g_ref() {
        let p = ServoParams::default();
        let n = (2.0 / p.period_s) as usize;
        let (th, _, out) = closed_loop(&p, 1.0, n);
        let yref = g_ref_step(&p, n);
        let mut max_err: f64 = 0.0;
        let mut max_slope: f64 = 0.0;
        for k in 0..=n {
            max_err = max_err.max((th[k] - yref[k]).abs());
            if k > 0 {
                max_slope = max_slope.max((yref[k] - yref[k - 1]).abs() / p.period_s);
            }
        }
        backdrive_rt::outln!(
            "max |θ − θ_ref| over 2 s, unit step: {max_err:.3e} (max |dθ_ref/dt| = {max_slope:.2} 1/s)"
        );
        assert!(max_err < max_slope * p.period_s && max_err < 5e-3, "{max_err}");
        assert!((th[n] - 1.0).abs() < 1e-4);
        assert!(out.iter().all(|o| !o.saturated));
    }

    #[test]
    fn paper_step_5_deg_at_the_arm_tracks_without_saturation() {
        let p = ServoParams::default();
        let r = p.arm_to_motor_rad(5f64.to_radians());
        let n = (2.0 / p.period_s) as usize;
        let (th, _, out) = closed_loop(&p, r, n);
        let yref = g_ref_step(&p, n);
        let max_err = (0..=n).map(|k| (th[k] - r * yref[k]).abs()).fold(0.0, f64::max) / r;
        let u_max = out.iter().map(|o| o.e_u_v.abs()).fold(0.0, f64::max);
        backdrive_rt::outln!("5° arm step ({r:.3} motor rad): max rel error {max_err:.3e}, max |e_u| = {u_max:.3} V");
        assert!(max_err < 5e-3);
        assert!(u_max < p.e_max_v && out.iter().all(|o| !o.saturated));
    }

    #[test]
    fn derivative_does_not_ring() {
        let p = ServoParams::default();
        let n = (2.0 / p.period_s) as usize;
        let (_, d, _) = closed_loop(&p, 1.0, n);
        // No two successive sign changes after the first few samples, and only the slow
        // rise/fall sign changes overall.
        let sg: Vec<i8> = d
            .iter()
            .map(|&x| {
                if x > 1e-15 {
                    1
                } else if x < -1e-15 {
                    -1
                } else {
                    0
                }
            })
            .collect();
        let flips: Vec<usize> = (1..sg.len()).filter(|&k| sg[k] * sg[k - 1] < 0).collect();
        backdrive_rt::outln!("D-term sign changes at samples {flips:?}");
        assert!(flips.len() <= 4, "{flips:?}");
        assert!(flips.windows(2).all(|w| w[1] - w[0] > 10 || w[0] < 5), "{flips:?}");
        // Pid alone, error step: unfiltered D is a single kick then exactly 0; filtered D is
        // positive and monotonically decaying.
        let mut pid = Pid::new(&p);
        pid.step(1.0);
        assert!(pid.terms().d > 0.0);
        for _ in 0..50 {
            pid.step(1.0);
            assert_eq!(pid.terms().d, 0.0);
        }
        let pf = ServoParams { derivative_filter_rad_s: Some(2000.0), ..p };
        let mut pid = Pid::new(&pf);
        let mut last = f64::INFINITY;
        for _ in 0..200 {
            pid.step(1.0);
            let d = pid.terms().d;
            assert!(d >= 0.0 && d < last, "{d} {last}");
            last = d;
        }
        // Filtered D in the loop still tracks G_ref.
        let (th, _, _) = closed_loop(&pf, 1.0, n);
        let yref = g_ref_step(&pf, n);
        let e = (0..=n).map(|k| (th[k] - yref[k]).abs()).fold(0.0, f64::max);
        backdrive_rt::outln!("with D filter 2000 rad/s: max |θ − θ_ref| = {e:.3e}");
        assert!(e < 1e-2, "{e}");
    }

    #[test]
    fn output_saturates_at_e_max() {
        let p = ServoParams::default();
        let mut pid = Pid::new(&p);
        assert_eq!(pid.step(1e4), 12.0);
        assert!(pid.saturated());
        assert!(pid.terms().unsaturated > 12.0);
        assert_eq!(pid.step(-1e4), -12.0);
        assert!(pid.saturated());
        let mut s = Servo2Dof::new(&p);
        s.reset(0.0, 0.0);
        let o = s.step(0.0, 1e3);
        assert_eq!(o.e_u_v, -12.0);
        assert!(o.saturated);
        pid.reset();
        assert_eq!(pid.step(0.1), pid.terms().unsaturated);
        assert!(!pid.saturated());
    }

    #[test]
    fn no_anti_windup_by_default_conditional_integration_when_enabled() {
        let p = ServoParams::default();
        let e = 300.0; // K_P·e ≈ 17 V > e_max
        let mut plain = Pid::new(&p);
        let mut aw = Pid::new(&p).with_anti_windup(true);
        for _ in 0..1000 {
            assert_eq!(plain.step(e), 12.0);
            assert_eq!(aw.step(e), 12.0);
        }
        assert!((plain.integral() - (1000.0 - 0.5) * p.period_s * e).abs() < 1e-9);
        assert_eq!(aw.integral(), 0.0);
        // Saturated high by the integral with a small negative error: the integral unwinds.
        aw.restore(&[1000.0, -0.1, 0.0]);
        assert_eq!(aw.step(-0.1), 12.0);
        assert!(aw.integral() < 1000.0);
        // Saturated low with a negative increment: held.
        aw.restore(&[0.0, -1e4, 0.0]);
        assert_eq!(aw.step(-1e4), -12.0);
        assert_eq!(aw.integral(), 0.0);
    }

    #[test]
    fn snapshot_restore_reproduces_the_trajectory() {
        let p = ServoParams::default();
        let mut s = Servo2Dof::new(&p);
        let mut plant = Plant::new(&p);
        let run = |s: &mut Servo2Dof, plant: &mut Plant, n: usize| {
            let mut v = Vec::new();
            for _ in 0..n {
                let o = s.step(1.0, plant.theta);
                plant.hold(o.e_u_v);
                v.push(o);
            }
            v
        };
        run(&mut s, &mut plant, 300);
        let snap = s.snapshot();
        let (t0, w0) = (plant.theta, plant.omega);
        let a = run(&mut s, &mut plant, 300);
        let mut s2 = Servo2Dof::new(&p);
        s2.restore(&snap);
        assert_eq!(s2.snapshot(), snap);
        let mut plant2 = Plant { theta: t0, omega: w0, ..Plant::new(&p) };
        let b = run(&mut s2, &mut plant2, 300);
        assert_eq!(a, b);
        let mut f = ReferencePrefilter::new(&p);
        let arr = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        f.restore(&arr);
        assert_eq!(f.snapshot(), arr);
    }

    #[test]
    fn reset_starts_without_kick() {
        let p = ServoParams::default();
        let mut s = Servo2Dof::new(&p);
        s.reset(2.0, 1.5);
        let o = s.step(2.0, 1.5);
        assert_eq!(o.r_filtered_rad, 2.0);
        let (kp, ki, _) = p.pid_gains();
        assert!((o.e_u_v - (kp * 0.5 + ki * 0.5 * p.period_s)).abs() < 1e-15);
        assert_eq!(s.pid.terms().d, 0.0);
    }

    #[test]
    fn non_finite_input_holds_state() {
        let p = ServoParams::default();
        let mut s = Servo2Dof::new(&p);
        s.step(1.0, 0.0);
        let snap = s.snapshot();
        for (r, th) in [(f64::NAN, 0.0), (1.0, f64::INFINITY), (f64::NEG_INFINITY, f64::NAN)] {
            let o = s.step(r, th);
            assert_eq!(o.e_u_v, 0.0);
            assert!(o.saturated && o.r_filtered_rad.is_nan());
            assert_eq!(s.snapshot(), snap);
        }
        assert_eq!(s.pid.step(f64::NAN), 0.0);
        assert!(s.pid.saturated());
        assert!(s.prefilter.step(f64::NAN).is_nan());
        assert_eq!(s.snapshot(), snap);
    }

    /// 10k cycles stay finite and bounded and allocate nothing: the test binary's counting
    /// allocator (`crate::test_alloc`, per thread, so the other tests running in parallel do
    /// not count) sees zero allocations on this thread across the 10 000 `step` calls.
    #[test]
    fn ten_thousand_steps_without_allocation() {
        use crate::test_alloc::thread_allocations;
        // The counter is live: one Box on this thread counts as exactly one allocation.
        let before = thread_allocations();
        drop(std::hint::black_box(Box::new(1u64)));
        assert_eq!(thread_allocations() - before, 1, "counting allocator not installed");

        // Set-up (allocations allowed) and one warm-up step.
        let p = ServoParams::default();
        let mut s = Servo2Dof::new(&p);
        let mut plant = Plant::new(&p);
        plant.hold(s.step(1.0, plant.theta).e_u_v);

        let before = thread_allocations();
        for k in 0..10_000 {
            let r = if (k / 2000) % 2 == 0 { 1.0 } else { -1.0 };
            let o = s.step(r, plant.theta);
            assert!(o.e_u_v.is_finite() && o.e_u_v.abs() <= 12.0);
            plant.hold(o.e_u_v);
        }
        let allocs = thread_allocations() - before;
        assert!(plant.theta.is_finite());
        assert_eq!(allocs, 0, "{allocs} allocations in 10 000 steps");
    }

    #[test]
    fn describe_lists_parameters_and_gains() {
        let p = ServoParams::default();
        let d = p.describe();
        backdrive_rt::outln!("{d}");
        for s in ["omega_n = 4.5", "omega'_n = 50", "alpha = 0.6", "zeta = 1.2", "Kt = 2.58e-2", "J = 1.27e-5"] {
            assert!(d.contains(s), "{s} missing in {d}");
        }
        for s in ["R = 2.36", "K_P = 5.7", "K_I = 6.3", "K_D = 1.56", "Ts = 500"] {
            assert!(d.contains(s), "{s} missing in {d}");
        }
    }
}
