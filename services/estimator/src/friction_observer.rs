//! Friction observer of paper 000 (Kawakami et al.), eq. (6)–(8), discretised by forward Euler.
//!
//! # Model
//!
//! Observer (eq. 6, read as the observer's own model, reading notes item 1):
//! `J_m·dθ̂̇_m/dt = τ_m − τ_t/N − τ̂_f`, with the estimate (eq. 7 with the notes' sign, item 2)
//! `τ̂_f = L·J_m·(θ̂̇_m − θ̇_m)`. Against the true motor side (eq. 2)
//! `J_m·θ̈_m = τ_m − τ_t/N − τ_f` this gives eq. (8), `τ̂_f = L/(s + L)·τ_f` (unity DC gain).
//! All torques are motor side except `τ_t`, the measured joint (link-side) torque.
//!
//! # Discretisation
//!
//! One call of [`FrictionObserver::update`] per control sample `t_k`, with the torque `τ_m`
//! applied over the last period `[t_{k−1}, t_k)` (the saturated commands; with an actuation
//! delay φ its mean `(φ·u_{k−2} + (Ts − φ)·u_{k−1})/Ts`, as `JointAEstimator` passes it), the
//! current measured motor velocity `ω_k` and the current joint torque `τ_t(k)`. Forward Euler
//! over that period:
//!
//! ```text
//! ω̂_k    = ω̂_{k−1} + (dt/J_m)·(τ_m − τ_t(k)/N − τ̂_f(k−1))      (eq. 6)
//! τ̂_f(k) = L·J_m·(ω̂_k − ω_k)                                   (eq. 7)
//! ```
//!
//! Subtracting the same relation at `k−1` shows this is exactly
//!
//! ```text
//! d_k    = τ_m − τ_t(k)/N − J_m·(ω_k − ω_{k−1})/dt   (the friction "seen" over the period)
//! τ̂_f(k) = τ̂_f(k−1) + g·(d_k − τ̂_f(k−1)),   g = L·dt,   ω̂_k = ω_k + τ̂_f(k)/(L·J_m)
//! ```
//!
//! which is how it is implemented: the state is `τ̂_f` and `ω_{k−1}`, so a gain change
//! ([`FrictionObserver::set_gain`]) is bumpless (the literal form would scale `τ̂_f` by
//! `L_new/L_old` at the switch), and the step gain can be limited (below). With exact
//! velocities and a friction torque that is constant over each period this is the discrete
//! first-order filter `τ̂_f(k) = (1 − L·Ts)·τ̂_f(k−1) + L·Ts·τ_f`, the forward-Euler image of
//! eq. (8); for friction varying within the period `τ_f` is replaced by its period average.
//!
//! # Stability of the discretisation
//!
//! The filter pole is `1 − L·Ts`: forward Euler is stable only for `0 < L·Ts < 2` (for
//! `1 < L·Ts < 2` the estimate alternates in sign from sample to sample). For joint A
//! (Ts = 500 µs) that is `L < 4000 1/s`; the paper's L = 30 gives `L·Ts = 0.015`.
//! [`FrictionObserverParams::validate`] refuses `L·Ts ≥ 2` at configuration time. At run time,
//! a step whose `L·dt ≥ 2` (an unvalidated L, or a late sample with a long `dt`) is taken with
//! `g = 1` (deadbeat) instead of diverging; every step with `L·dt < 2` is plain forward Euler.
//!
//! # Real-time contract
//!
//! `update` is O(1), does not allocate and does not panic. A sample with any non-finite input
//! or a non-positive / non-finite `dt` leaves `τ̂_f` unchanged and re-seeds the velocity
//! history (a non-finite `ω` clears it, so the next valid sample only seeds). The first valid
//! sample after [`FrictionObserver::new`] only seeds `ω_{k−1}` (use
//! [`FrictionObserver::reset`] to seed explicitly). A result that would overflow is dropped.

/// Forward-Euler stability limit on `L·Ts` (exclusive); the step gain of paper 000 eq. (6)–(7),
/// shared with the controller's stability check.
pub use backdrive_types::observer_gain::{step_gain, MAX_L_TIMES_PERIOD};

/// Parameters of the friction observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrictionObserverParams {
    /// Observer gain L (1/s): the bandwidth of eq. (8). Paper 000 IV.B: 30.
    pub l_per_s: f64,
    /// Motor-side inertia J_m (kg·m²).
    pub j_m_kgm2: f64,
    /// Reduction ratio N.
    pub gear_ratio: f64,
}

/// A refused friction-observer parameter ([`FrictionObserverParams::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObserverParamError {
    /// The control period is not finite and > 0.
    Period { period_s: f64 },
    /// The gain L is not finite and > 0.
    Gain { l_per_s: f64 },
    /// The motor inertia J_m is not finite and > 0.
    Inertia { j_m_kgm2: f64 },
    /// The gear ratio N is not finite and > 0.
    GearRatio { gear_ratio: f64 },
    /// L·Ts ≥ 2: forward Euler is unstable; L must stay below 2/Ts.
    Unstable { l_per_s: f64, period_s: f64 },
}

impl std::fmt::Display for ObserverParamError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            ObserverParamError::Period { period_s } => {
                write!(f, "friction observer: period must be finite and > 0 s (got {period_s})")
            }
            ObserverParamError::Gain { l_per_s } => {
                write!(f, "friction observer: gain L must be finite and > 0 1/s (got {l_per_s})")
            }
            ObserverParamError::Inertia { j_m_kgm2 } => {
                write!(f, "friction observer: motor inertia J_m must be finite and > 0 kg·m² (got {j_m_kgm2})")
            }
            ObserverParamError::GearRatio { gear_ratio } => {
                write!(f, "friction observer: gear ratio N must be finite and > 0 (got {gear_ratio})")
            }
            ObserverParamError::Unstable { l_per_s, period_s } => write!(
                f,
                "friction observer: L = {} 1/s is unstable at Ts = {} µs (forward Euler needs \
                 L·Ts < 2, here L·Ts = {:.4}): use L < {:.1} 1/s",
                l_per_s,
                period_s * 1e6,
                l_per_s * period_s,
                MAX_L_TIMES_PERIOD / period_s
            ),
        }
    }
}

impl std::error::Error for ObserverParamError {}

impl FrictionObserverParams {
    /// Joint A of paper 000: L = 30 1/s, J_m = 2.94e-5 kg·m², N = 100.
    pub fn joint_a() -> Self {
        FrictionObserverParams { l_per_s: 30.0, j_m_kgm2: 2.94e-5, gear_ratio: 100.0 }
    }

    /// Checks the parameters for a control period `period_s`: L, J_m, N finite and > 0, and
    /// the forward-Euler stability condition `L·Ts < 2`.
    pub fn validate(&self, period_s: f64) -> Result<(), ObserverParamError> {
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(ObserverParamError::Period { period_s });
        }
        if !(self.l_per_s.is_finite() && self.l_per_s > 0.0) {
            return Err(ObserverParamError::Gain { l_per_s: self.l_per_s });
        }
        if !(self.j_m_kgm2.is_finite() && self.j_m_kgm2 > 0.0) {
            return Err(ObserverParamError::Inertia { j_m_kgm2: self.j_m_kgm2 });
        }
        if !(self.gear_ratio.is_finite() && self.gear_ratio > 0.0) {
            return Err(ObserverParamError::GearRatio { gear_ratio: self.gear_ratio });
        }
        if self.l_per_s * period_s >= MAX_L_TIMES_PERIOD {
            return Err(ObserverParamError::Unstable { l_per_s: self.l_per_s, period_s });
        }
        Ok(())
    }

    fn usable(&self) -> bool {
        self.l_per_s.is_finite()
            && self.l_per_s >= 0.0
            && self.j_m_kgm2.is_finite()
            && self.j_m_kgm2 > 0.0
            && self.gear_ratio.is_finite()
            && self.gear_ratio > 0.0
    }
}

/// Paper 000 eq. (6), the observer's model `τ_m = J_m·θ̂̈_m + τ_t/N + τ̂_f` (reading notes
/// item 1), over one period with the acceleration as the velocity difference: the friction
/// torque "seen" over `[t_{k−1}, t_k)`,
/// `d_k = τ_m − τ_t(k)/N − J_m·(ω_k − ω_{k−1})/dt` (Nm, motor side; τ_t link side).
#[inline]
pub fn friction_seen_over_period(
    tau_m_nm: f64,
    tau_t_nm: f64,
    gear_ratio: f64,
    j_m_kgm2: f64,
    omega_m_rad_s: f64,
    omega_prev_rad_s: f64,
    dt_s: f64,
) -> f64 {
    tau_m_nm - tau_t_nm / gear_ratio - j_m_kgm2 * (omega_m_rad_s - omega_prev_rad_s) / dt_s
}

/// Paper 000 eq. (7), `τ̂_f = L·J_m·(θ̂̇_m − θ̇_m)` (with the notes' sign, item 2), with
/// paper 000 eq. (6) integrated by forward Euler, in its recursive form (module docs):
/// `τ̂_f(k) = τ̂_f(k−1) + g·(d_k − τ̂_f(k−1))`, `g` = [`step_gain`], `d_k` =
/// [`friction_seen_over_period`]. This is the forward-Euler image of paper 000 eq. (8).
#[inline]
pub fn friction_estimate_step(tau_f_hat_prev_nm: f64, g: f64, d_nm: f64) -> f64 {
    tau_f_hat_prev_nm + g * (d_nm - tau_f_hat_prev_nm)
}

/// Paper 000 eq. (7) solved for the observer velocity: `θ̂̇_m = θ̇_m + τ̂_f/(L·J_m)`, with
/// `lj = L·J_m` (> 0).
#[inline]
pub fn observer_velocity(omega_m_rad_s: f64, tau_f_hat_nm: f64, lj: f64) -> f64 {
    omega_m_rad_s + tau_f_hat_nm / lj
}

/// Friction observer, paper 000 eq. (6)–(7) ([`friction_seen_over_period`],
/// [`friction_estimate_step`], [`observer_velocity`]); see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrictionObserver {
    p: FrictionObserverParams,
    tau_f_hat_nm: f64,
    omega_hat_rad_s: f64,
    omega_prev_rad_s: f64,
    seeded: bool,
}

impl FrictionObserver {
    /// Observer with `τ̂_f = 0` and no velocity history (the first valid sample seeds it).
    /// Parameters are not checked here: call [`FrictionObserverParams::validate`] first.
    /// With unusable parameters (non-finite, J_m ≤ 0, N ≤ 0, L < 0) `update` holds `τ̂_f`.
    pub fn new(p: FrictionObserverParams) -> Self {
        FrictionObserver { p, tau_f_hat_nm: 0.0, omega_hat_rad_s: 0.0, omega_prev_rad_s: 0.0, seeded: false }
    }

    /// Parameters in use (L reflects the latest [`Self::set_gain`]).
    pub fn params(&self) -> FrictionObserverParams {
        self.p
    }

    /// One step: τ_m applied over the last period (Nm, motor side), measured motor velocity
    /// ω_m (rad/s), joint torque τ_t (Nm, link side), dt (s). Returns τ̂_f (Nm, motor side).
    pub fn update(&mut self, tau_m_nm: f64, omega_m_rad_s: f64, tau_t_nm: f64, dt_s: f64) -> f64 {
        if !omega_m_rad_s.is_finite() {
            self.seeded = false;
            return self.tau_f_hat_nm;
        }
        let inputs_ok = tau_m_nm.is_finite() && tau_t_nm.is_finite() && dt_s.is_finite() && dt_s > 0.0;
        if self.seeded && inputs_ok && self.p.usable() {
            let g = step_gain(self.p.l_per_s, dt_s);
            let d = friction_seen_over_period(
                tau_m_nm,
                tau_t_nm,
                self.p.gear_ratio,
                self.p.j_m_kgm2,
                omega_m_rad_s,
                self.omega_prev_rad_s,
                dt_s,
            );
            let next = friction_estimate_step(self.tau_f_hat_nm, g, d);
            if next.is_finite() {
                self.tau_f_hat_nm = next;
            }
        }
        self.omega_prev_rad_s = omega_m_rad_s;
        self.seeded = true;
        self.omega_hat_rad_s = self.omega_hat_from(omega_m_rad_s);
        self.tau_f_hat_nm
    }

    /// Latest friction estimate τ̂_f (Nm, motor side).
    pub fn tau_f_hat_nm(&self) -> f64 {
        self.tau_f_hat_nm
    }

    /// Observer velocity θ̂̇_m (rad/s) consistent with paper 000 eq. (7): `ω_k + τ̂_f/(L·J_m)`
    /// (equal to the measured velocity when L·J_m is not finite and > 0: L = 0, or unusable
    /// parameters).
    pub fn omega_hat_rad_s(&self) -> f64 {
        self.omega_hat_rad_s
    }

    /// τ̂_f = 0, observer velocity and velocity history set to `omega_m_rad_s` (a non-finite
    /// value leaves the history empty, so the next valid sample only seeds).
    pub fn reset(&mut self, omega_m_rad_s: f64) {
        self.tau_f_hat_nm = 0.0;
        if omega_m_rad_s.is_finite() {
            self.omega_prev_rad_s = omega_m_rad_s;
            self.omega_hat_rad_s = omega_m_rad_s;
            self.seeded = true;
        } else {
            self.omega_prev_rad_s = 0.0;
            self.omega_hat_rad_s = 0.0;
            self.seeded = false;
        }
    }

    /// Hot-swap the gain L (1/s). Bumpless: τ̂_f is kept and only its future dynamics change
    /// (θ̂̇_m is re-based to `ω + τ̂_f/(L·J_m)` so that paper 000 eq. (7) holds with the new L).
    /// A non-finite or negative value is ignored. Validate the new L with
    /// [`FrictionObserverParams::validate`] first; `update` never takes an unstable step anyway.
    /// The observer gain L (1/s).
    pub fn gain_per_s(&self) -> f64 {
        self.p.l_per_s
    }

    pub fn set_gain(&mut self, l_per_s: f64) {
        if l_per_s.is_finite() && l_per_s >= 0.0 {
            self.p.l_per_s = l_per_s;
            if self.seeded {
                self.omega_hat_rad_s = self.omega_hat_from(self.omega_prev_rad_s);
            }
        }
    }

    /// State `[θ̂̇_m (rad/s), τ̂_f (Nm), ω_{k−1} (rad/s), seeded (1.0 or 0.0)]`.
    pub fn snapshot(&self) -> [f64; 4] {
        [self.omega_hat_rad_s, self.tau_f_hat_nm, self.omega_prev_rad_s, if self.seeded { 1.0 } else { 0.0 }]
    }

    /// Restores a [`Self::snapshot`]. Non-finite entries are sanitised: τ̂_f → 0, a non-finite
    /// ω_{k−1} clears the velocity history, a non-finite θ̂̇_m is recomputed.
    pub fn restore(&mut self, s: &[f64; 4]) {
        self.tau_f_hat_nm = if s[1].is_finite() { s[1] } else { 0.0 };
        self.seeded = s[3] != 0.0 && s[2].is_finite();
        self.omega_prev_rad_s = if s[2].is_finite() { s[2] } else { 0.0 };
        self.omega_hat_rad_s = if s[0].is_finite() { s[0] } else { self.omega_hat_from(self.omega_prev_rad_s) };
    }

    fn omega_hat_from(&self, omega_m_rad_s: f64) -> f64 {
        let lj = self.p.l_per_s * self.p.j_m_kgm2;
        let w = if lj > 0.0 && lj.is_finite() {
            observer_velocity(omega_m_rad_s, self.tau_f_hat_nm, lj)
        } else {
            omega_m_rad_s
        };
        if w.is_finite() {
            w
        } else {
            omega_m_rad_s
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const TS: f64 = 5.0e-4;
    const J_M: f64 = 2.94e-5;
    const N: f64 = 100.0;

    fn obs(l: f64) -> FrictionObserver {
        FrictionObserver::new(FrictionObserverParams { l_per_s: l, j_m_kgm2: J_M, gear_ratio: N })
    }

    /// Exact motor-side dynamics J_m·ω̇ = τ_m − τ_t/N − τ_f over one period with τ_m, τ_t held
    /// and `tau_f_integral` = ∫τ_f dt over the period.
    fn motor_step(omega: f64, tau_m: f64, tau_t: f64, tau_f_integral: f64) -> f64 {
        omega + (TS * (tau_m - tau_t / N) - tau_f_integral) / J_M
    }

    /// A motor torque command that keeps the motor moving (held over each period).
    fn command(k: usize, tau_t: f64) -> f64 {
        tau_t / N + 0.03 + 0.05 * (2.0 * PI * 3.0 * k as f64 * TS).sin()
    }

    /// Period k of the test motor under [`command`] with the joint torque `tau_t` held and a
    /// constant friction of 0.03 Nm: advances `omega` and returns the command applied.
    fn period_under_constant_friction(k: usize, tau_t: f64, omega: &mut f64) -> f64 {
        let tau_m = command(k, tau_t);
        *omega = motor_step(*omega, tau_m, tau_t, 0.03 * TS);
        tau_m
    }

    #[test]
    fn step_follows_first_order_response_l30_l60() {
        let tau_t = 30.0; // joint torque, link side (held constant: its sample is exact)
        let step = 0.03;
        let k0 = 200usize; // the friction step starts at t_{k0}
        for &l in &[30.0, 60.0] {
            let g = l * TS;
            let mut o = obs(l);
            let mut omega = 2.0;
            o.reset(omega);
            let mut y = 0.0; // exact discrete first-order response
            let mut max_dev_cont: f64 = 0.0;
            for k in 0..(k0 + 4000) {
                // Period [t_k, t_{k+1}): command and friction held.
                let tau_m = command(k, tau_t);
                let tau_f = if k >= k0 { step } else { 0.0 };
                omega = motor_step(omega, tau_m, tau_t, tau_f * TS);
                let est = o.update(tau_m, omega, tau_t, TS);
                y = (1.0 - g) * y + g * tau_f;
                assert!((est - y).abs() < 1e-12, "L={l} k={k}: {est} vs {y}");
                // Continuous eq. (8) at t_{k+1} for a step at t_{k0}.
                let t = (k + 1) as f64 * TS - k0 as f64 * TS;
                let cont = if t > 0.0 { step * (1.0 - (-l * t).exp()) } else { 0.0 };
                max_dev_cont = max_dev_cont.max((est - cont).abs());
                if k == k0 {
                    // After one sample: g·step against (1 − e^{−g})·step, a g²/2 difference.
                    assert!((est - cont).abs() < 0.01 * step);
                }
            }
            // Forward Euler (1−g)^n vs e^{−gn}: the largest gap is ≈ g/(2e) of the step
            // (0.28 % for L = 30, 0.55 % for L = 60); 1 % of the step bounds it.
            assert!(max_dev_cont < 0.01 * step, "L={l}: {max_dev_cont}");
            assert!(max_dev_cont < (g / (2.0 * std::f64::consts::E)) * 1.05 * step);
            // Steady state: unbiased.
            assert!((o.tau_f_hat_nm() - step).abs() < 1e-12);
        }
    }

    #[test]
    fn sinusoid_follows_first_order_filter_l30_l60() {
        let tau_t = -12.0;
        let a = 0.02;
        let w = 2.0 * PI * 5.0; // 5 Hz friction variation
        for &l in &[30.0, 60.0] {
            let g = l * TS;
            let mut o = obs(l);
            let mut omega = -1.0;
            o.reset(omega);
            let mut y = 0.0;
            let hc = num_h(l, w); // continuous L/(jω+L): (gain, phase)
            let mut max_dev: f64 = 0.0;
            let n = 8000usize;
            for k in 0..n {
                let (t0, t1) = (k as f64 * TS, (k + 1) as f64 * TS);
                let integral = a * ((w * t0).cos() - (w * t1).cos()) / w; // ∫ a·sin(ωt)
                let tau_m = command(k, tau_t);
                omega = motor_step(omega, tau_m, tau_t, integral);
                let est = o.update(tau_m, omega, tau_t, TS);
                y = (1.0 - g) * y + g * integral / TS; // discrete filter of the period average
                assert!((est - y).abs() < 1e-12, "L={l} k={k}");
                if k > n / 2 {
                    // Past the transient (e^{−L t} < 1e-25): continuous steady state of eq. (8).
                    let cont = a * hc.0 * (w * t1 + hc.1).sin();
                    max_dev = max_dev.max((est - cont).abs());
                }
            }
            // The discrete filter lags eq. (8) by ≈ Ts/2 (period average) + Ts·(1 − |H|²)/2
            // (forward Euler), i.e. a phase error below ω·Ts = 0.016 rad at 5 Hz: the
            // deviation is below a·ω·Ts ≈ 1.6 % of the amplitude; 2 % bounds it.
            assert!(max_dev < 0.02 * a, "L={l}: {max_dev}");
            assert!(max_dev < a * w * TS, "L={l}: {max_dev}");
        }
    }

    fn num_h(l: f64, w: f64) -> (f64, f64) {
        // L/(jω + L)
        let mag = l / (l * l + w * w).sqrt();
        (mag, -(w / l).atan())
    }

    #[test]
    fn unbiased_at_steady_state_coulomb_plus_viscous() {
        // Constant speed, friction Fc + b·ω: the estimate converges to it exactly.
        let (fc, b) = (0.03, 2.0e-4);
        let omega = 25.0;
        let tau_t = 0.765;
        for &l in &[30.0, 60.0] {
            let mut o = obs(l);
            o.reset(omega);
            let tau_f = fc + b * omega;
            for _ in 0..20000 {
                o.update(tau_t / N + tau_f, omega, tau_t, TS);
            }
            assert!((o.tau_f_hat_nm() - tau_f).abs() < 1e-12);
            // eq. (7): θ̂̇_m − θ̇_m = τ̂_f/(L·J_m).
            assert!((o.omega_hat_rad_s() - omega - tau_f / (l * J_M)).abs() < 1e-9);
        }
    }

    #[test]
    fn unbiased_with_quantised_encoder_difference_velocity() {
        // Constant speed 20 rad/s seen through a 1000-count encoder (velocity quantum 12.6 rad/s):
        // the velocity differences telescope, so the mean estimate is unbiased; the ripple is
        // about g·J_m·q_ω/Ts ≈ 0.01 Nm.
        let q = 2.0 * PI / 1000.0;
        let omega = 20.0;
        let tau_f = 0.035;
        let mut o = obs(30.0);
        let counts = |t: f64| (omega * t / q).floor() * q;
        let mut prev = counts(0.0);
        o.reset(0.0);
        let mut sum = 0.0;
        let mut n = 0;
        for k in 1..40000 {
            let th = counts(k as f64 * TS);
            let w_meas = (th - prev) / TS;
            prev = th;
            let est = o.update(tau_f, w_meas, 0.0, TS);
            if k > 20000 {
                sum += est;
                n += 1;
            }
        }
        let mean = sum / n as f64;
        assert!((mean - tau_f).abs() < 1e-3, "{mean}");
    }

    #[test]
    fn equals_literal_forward_euler_of_eq6_eq7() {
        // The literal observer, with θ̂̇_m as the integrated state.
        let l = 60.0;
        let mut o = obs(l);
        let mut w_hat = 0.7;
        o.reset(0.7);
        let mut f_lit = 0.0;
        for k in 0..5000 {
            let x = k as f64 * 0.37;
            let tau_m = 0.2 * x.sin();
            let tau_t = 40.0 * (0.3 * x).cos();
            let omega = 0.7 + 30.0 * (0.11 * x).sin() + 0.5 * (1.3 * x).cos();
            w_hat += TS / J_M * (tau_m - tau_t / N - f_lit);
            f_lit = l * J_M * (w_hat - omega);
            let f = o.update(tau_m, omega, tau_t, TS);
            assert!((f - f_lit).abs() < 1e-9, "k={k}: {f} vs {f_lit}");
            assert!((o.omega_hat_rad_s() - w_hat).abs() < 1e-6);
        }
    }

    #[test]
    fn validate_refuses_unstable_and_invalid_gains() {
        let p = FrictionObserverParams::joint_a();
        assert!(p.validate(TS).is_ok());
        let ok = FrictionObserverParams { l_per_s: 3999.0, ..p };
        assert!(ok.validate(TS).is_ok());
        let bad = FrictionObserverParams { l_per_s: 4000.0, ..p };
        let e = bad.validate(TS).unwrap_err();
        assert_eq!(e, ObserverParamError::Unstable { l_per_s: 4000.0, period_s: TS });
        let e = e.to_string();
        assert!(e.contains("L·Ts < 2") && e.contains("4000.0"), "{e}");
        for l in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(FrictionObserverParams { l_per_s: l, ..p }.validate(TS).is_err());
        }
        assert!(FrictionObserverParams { j_m_kgm2: 0.0, ..p }.validate(TS).is_err());
        assert!(FrictionObserverParams { gear_ratio: f64::NAN, ..p }.validate(TS).is_err());
        assert!(p.validate(0.0).is_err());
        assert!(p.validate(f64::NAN).is_err());
    }

    #[test]
    fn step_gain_never_diverges() {
        assert_eq!(step_gain(30.0, TS), 30.0 * TS);
        assert_eq!(step_gain(3999.0, TS), 3999.0 * TS);
        assert_eq!(step_gain(4000.0, TS), 1.0);
        assert_eq!(step_gain(30.0, 1.0), 1.0);
        assert_eq!(step_gain(f64::NAN, TS), 0.0);
        assert_eq!(step_gain(30.0, -TS), 0.0);
        // An unvalidated L far above 2/Ts still converges (deadbeat steps).
        let mut o = obs(1.0e6);
        o.reset(0.0);
        let mut omega = 0.0;
        for k in 0..100 {
            let tau_m = period_under_constant_friction(k, 0.0, &mut omega);
            let f = o.update(tau_m, omega, 0.0, TS);
            assert!((f - 0.03).abs() < 1e-9);
        }
    }

    #[test]
    fn non_finite_inputs_hold_the_estimate_and_never_panic() {
        let mut o = obs(30.0);
        o.reset(1.0);
        let mut omega = 1.0;
        for k in 0..3000 {
            let tau_m = period_under_constant_friction(k, 0.0, &mut omega);
            o.update(tau_m, omega, 0.0, TS);
        }
        let held = o.tau_f_hat_nm();
        let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
        for &b in &bad {
            assert_eq!(o.update(b, omega, 0.0, TS), held);
            assert_eq!(o.update(0.0, omega, b, TS), held);
            assert_eq!(o.update(0.0, omega, 0.0, b), held);
            assert_eq!(o.update(0.0, b, 0.0, TS), held);
            assert_eq!(o.update(0.0, omega, 0.0, 0.0), held);
            assert_eq!(o.update(0.0, omega, 0.0, -TS), held);
        }
        // After a non-finite velocity the next valid sample only seeds.
        o.update(0.0, f64::NAN, 0.0, TS);
        assert_eq!(o.update(0.0, 1e6, 0.0, TS), held);
        // Huge finite inputs: an overflowing result is dropped, the state stays finite.
        o.update(0.0, -1e308, 0.0, 1e-300);
        assert!(o.tau_f_hat_nm().is_finite() && o.omega_hat_rad_s().is_finite());
        // Unusable parameters hold the estimate.
        let mut z =
            FrictionObserver::new(FrictionObserverParams { l_per_s: 30.0, j_m_kgm2: f64::NAN, gear_ratio: 0.0 });
        z.reset(0.0);
        assert_eq!(z.update(1.0, 1.0, 1.0, TS), 0.0);
        // First sample after new() only seeds.
        let mut f = obs(30.0);
        assert_eq!(f.update(1.0, 100.0, 0.0, TS), 0.0);
        assert_eq!(f.omega_hat_rad_s(), 100.0);
    }

    #[test]
    fn set_gain_is_bumpless_and_takes_effect() {
        let mut o = obs(30.0);
        let mut omega = 0.0;
        o.reset(omega);
        let mut k = 0;
        let mut run = |o: &mut FrictionObserver, steps: usize, omega: &mut f64| {
            let mut last = 0.0;
            for _ in 0..steps {
                let tau_m = period_under_constant_friction(k, 0.0, omega);
                last = o.update(tau_m, *omega, 0.0, TS);
                k += 1;
            }
            last
        };
        run(&mut o, 20, &mut omega); // mid-transient
        let before = o.tau_f_hat_nm();
        o.set_gain(60.0);
        assert_eq!(o.tau_f_hat_nm(), before);
        assert!((o.omega_hat_rad_s() - omega - before / (60.0 * J_M)).abs() < 1e-9);
        assert_eq!(o.params().l_per_s, 60.0);
        let after = run(&mut o, 1, &mut omega);
        // One step with the new gain: exactly the first-order update with g = 60·Ts.
        assert!((after - (before + 60.0 * TS * (0.03 - before))).abs() < 1e-12);
        o.set_gain(f64::NAN);
        o.set_gain(-5.0);
        assert_eq!(o.params().l_per_s, 60.0);
    }

    #[test]
    fn snapshot_restore_round_trip() {
        let mut a = obs(30.0);
        let mut omega = 3.0;
        a.reset(omega);
        for k in 0..500 {
            let tau_m = period_under_constant_friction(k, 5.0, &mut omega);
            a.update(tau_m, omega, 5.0, TS);
        }
        let s = a.snapshot();
        let mut b = obs(30.0);
        b.restore(&s);
        assert_eq!(a.snapshot(), b.snapshot());
        for k in 500..1000 {
            let tau_m = period_under_constant_friction(k, 5.0, &mut omega);
            assert_eq!(a.update(tau_m, omega, 5.0, TS), b.update(tau_m, omega, 5.0, TS));
        }
        b.restore(&[f64::NAN, f64::INFINITY, f64::NAN, 1.0]);
        assert_eq!(b.tau_f_hat_nm(), 0.0);
        assert!(b.omega_hat_rad_s().is_finite());
        assert_eq!(b.snapshot()[3], 0.0);
    }

    /// Every parameter outside "finite and > 0" is refused with its own error, the smallest
    /// positive value is accepted, and the stability bound L·Ts < 2 is exclusive (module docs).
    #[test]
    fn validate_accepts_exactly_the_documented_domain() {
        let p = FrictionObserverParams::joint_a();
        let tiny = f64::MIN_POSITIVE;
        let outside = [0.0, -0.0, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
        for v in outside {
            let e = p.validate(v).unwrap_err();
            assert!(matches!(e, ObserverParamError::Period { .. }), "Ts = {v}: {e:?}");
            let e = FrictionObserverParams { l_per_s: v, ..p }.validate(TS).unwrap_err();
            assert!(matches!(e, ObserverParamError::Gain { .. }), "L = {v}: {e:?}");
            let e = FrictionObserverParams { j_m_kgm2: v, ..p }.validate(TS).unwrap_err();
            assert!(matches!(e, ObserverParamError::Inertia { .. }), "J_m = {v}: {e:?}");
            let e = FrictionObserverParams { gear_ratio: v, ..p }.validate(TS).unwrap_err();
            assert!(matches!(e, ObserverParamError::GearRatio { .. }), "N = {v}: {e:?}");
        }
        assert_eq!(p.validate(tiny), Ok(()));
        assert_eq!(FrictionObserverParams { l_per_s: tiny, ..p }.validate(TS), Ok(()));
        assert_eq!(FrictionObserverParams { j_m_kgm2: tiny, ..p }.validate(TS), Ok(()));
        assert_eq!(FrictionObserverParams { gear_ratio: tiny, ..p }.validate(TS), Ok(()));
        // Ts = 0.5 s and L = 4 1/s: L·Ts = 2 exactly (both are exact binary fractions).
        let at = FrictionObserverParams { l_per_s: 4.0, ..p };
        assert_eq!(at.validate(0.5), Err(ObserverParamError::Unstable { l_per_s: 4.0, period_s: 0.5 }));
        let below = FrictionObserverParams { l_per_s: 4.0 - 4.0 * f64::EPSILON / 2.0, ..p };
        assert!(below.l_per_s * 0.5 < 2.0);
        assert_eq!(below.validate(0.5), Ok(()));
    }

    /// One step from τ̂_f = 0 after `reset(1.0)`: τ_m = 0.05 Nm, τ_t = 2 Nm, ω 1 → 1.2 rad/s.
    fn one_step(p: FrictionObserverParams) -> FrictionObserver {
        let mut o = FrictionObserver::new(p);
        o.reset(1.0);
        o.update(0.05, 1.2, 2.0, TS);
        o
    }

    /// A usable parameter set moves the estimate by the forward-Euler step of eq. (6)–(7);
    /// an unusable one (non-finite, L < 0, J_m ≤ 0, N ≤ 0: `FrictionObserver::new`'s doc)
    /// holds τ̂_f and gives the measured velocity as θ̂̇_m.
    #[test]
    fn usable_parameters_move_the_estimate_unusable_ones_hold_it() {
        let p = FrictionObserverParams::joint_a();
        let o = one_step(p);
        let d = 0.05 - 2.0 / N - J_M * (1.2 - 1.0) / TS; // eq. (6) over the period
        let expected = 30.0 * TS * d; // eq. (7) after one Euler step from 0
        assert!((o.tau_f_hat_nm() - expected).abs() < 1e-15, "{} vs {expected}", o.tau_f_hat_nm());
        assert!((o.omega_hat_rad_s() - (1.2 + expected / (30.0 * J_M))).abs() < 1e-12);
        // L = 0 is usable (no correction: τ̂_f stays 0, θ̂̇_m is the measured velocity).
        let z = one_step(FrictionObserverParams { l_per_s: 0.0, ..p });
        assert_eq!((z.tau_f_hat_nm(), z.omega_hat_rad_s()), (0.0, 1.2));
        let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1.0];
        let mut sets = Vec::new();
        for v in bad {
            sets.push(FrictionObserverParams { l_per_s: v, ..p });
            sets.push(FrictionObserverParams { j_m_kgm2: v, ..p });
            sets.push(FrictionObserverParams { gear_ratio: v, ..p });
        }
        sets.push(FrictionObserverParams { j_m_kgm2: 0.0, ..p });
        sets.push(FrictionObserverParams { gear_ratio: 0.0, ..p });
        for q in sets {
            let o = one_step(q);
            assert_eq!(o.tau_f_hat_nm(), 0.0, "{q:?}");
            assert_eq!(o.omega_hat_rad_s(), 1.2, "{q:?}");
        }
    }

    /// With L·J_m ≤ 0 (unusable) a restored non-zero τ̂_f is held and θ̂̇_m is the measured
    /// velocity, not `ω + τ̂_f/(L·J_m)` with a negative L·J_m.
    #[test]
    fn unusable_parameters_give_the_measured_velocity_with_a_held_estimate() {
        let p = FrictionObserverParams::joint_a();
        for q in [FrictionObserverParams { l_per_s: -30.0, ..p }, FrictionObserverParams { j_m_kgm2: -J_M, ..p }] {
            let mut o = FrictionObserver::new(q);
            o.restore(&[f64::NAN, 0.5, 2.0, 1.0]);
            assert_eq!((o.tau_f_hat_nm(), o.omega_hat_rad_s()), (0.5, 2.0), "{q:?}");
            assert_eq!(o.update(0.05, 2.5, 2.0, TS), 0.5, "{q:?}");
            assert_eq!(o.omega_hat_rad_s(), 2.5, "{q:?}");
        }
        // The same restore with usable parameters: eq. (7), ω + τ̂_f/(L·J_m).
        let mut o = FrictionObserver::new(p);
        o.restore(&[f64::NAN, 0.5, 2.0, 1.0]);
        assert!((o.omega_hat_rad_s() - (2.0 + 0.5 / (30.0 * J_M))).abs() < 1e-9);
    }
}
