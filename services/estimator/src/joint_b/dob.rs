//! Paper 001 eq. (8): joint B's disturbance observer on the calibrated torque sensor (Fig. 3),
//! through the second-order low-pass `Q(s)`, Tustin (the parent module's docs give the
//! discretisation and the signs). [`residual_friction_voltage`] is eq. (8) itself.

use super::*;

/// Paper 001 eq. (8), `Δê_f = e_u − (R/Kt)·(Jn·θ̈_M − τ̂_e/γ)` (reading notes items 2, 3, 5):
/// the estimate of the disturbance `Δe_f = e_f − ê_f` of paper 001 eq. (6)–(7) against the ideal motor
/// of paper 001 eq. (5),
/// each signal through `Q` (the sum is linear, so filtering the terms is filtering the sum):
/// `Δê_f = Q·v − (R·J/Kt)·(Q·θ̈_M) + (R/(Kt·γ))·(Q·τ̂_e)`, with `k_acc = R·J/Kt` and
/// `k_tau = R/(Kt·γ)` from [`dob_coefficients`] (V; unclamped).
#[inline]
pub fn residual_friction_voltage(q_v: f64, k_acc: f64, q_acc: f64, k_tau: f64, q_tau_e: f64) -> f64 {
    q_v - k_acc * q_acc + k_tau * q_tau_e
}

/// The coefficients of paper 001 eq. (8): `(k_acc, k_tau) = (R·J/Kt, R/(Kt·γ))`, V per rad/s²
/// and V per Nm of arm-side torque.
#[inline]
pub fn dob_coefficients(r_ohm: f64, kt_nm_per_a: f64, j_kgm2: f64, gamma: f64) -> (f64, f64) {
    (r_ohm * j_kgm2 / kt_nm_per_a, r_ohm / (kt_nm_per_a * gamma))
}

/// Configuration of [`DisturbanceObserver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DobConfig {
    /// Control period (s).
    pub ts_s: f64,
    /// Coil resistance (Ω).
    pub r_ohm: f64,
    /// Motor torque constant (Nm/A).
    pub kt_nm_per_a: f64,
    /// Nominal total inertia `Jn`, motor side (kg·m²), used as printed in paper 001 eq. (8).
    pub jn_kgm2: f64,
    /// Motor-side inertia without the arm `J_M` (kg·m²), used when `use_motor_side_inertia`.
    pub j_m_kgm2: f64,
    /// Reduction ratio γ.
    pub gamma: f64,
    /// Low-pass corners (rad/s).
    pub omega_l1: f64,
    /// Low-pass corners (rad/s).
    pub omega_l2: f64,
    /// Output limit on `Δê_f` (V).
    pub e_max_v: f64,
    /// `τ̂_e = sensor_sign · τ_sensor`; exactly +1.0 or −1.0 (see the module docs).
    pub sensor_sign: f64,
    /// Use `J_M` instead of `Jn` in paper 001 eq. (8) (notes item 5: the sensor torque already contains the
    /// arm's inertial torque, so `Jn` counts `J_A/γ²` twice).
    pub use_motor_side_inertia: bool,
}

impl DobConfig {
    /// Joint B values of paper 001 (`Jn` as printed, `sensor_sign = +1`).
    pub const fn joint_b() -> Self {
        Self {
            ts_s: TS_S,
            r_ohm: R_OHM,
            kt_nm_per_a: KT_NM_PER_A,
            jn_kgm2: JN_KGM2,
            j_m_kgm2: JM_KGM2,
            gamma: GAMMA,
            omega_l1: OMEGA_L1,
            omega_l2: OMEGA_L2,
            e_max_v: E_MAX_V,
            sensor_sign: 1.0,
            use_motor_side_inertia: false,
        }
    }

    /// The inertia used in paper 001 eq. (8).
    pub fn inertia_kgm2(&self) -> f64 {
        if self.use_motor_side_inertia {
            self.j_m_kgm2
        } else {
            self.jn_kgm2
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), JointBError> {
        check_pos("Ts", self.ts_s)?;
        check_pos("R", self.r_ohm)?;
        check_pos("Kt", self.kt_nm_per_a)?;
        check_pos("Jn", self.jn_kgm2)?;
        check_pos("J_M", self.j_m_kgm2)?;
        check_pos("gamma", self.gamma)?;
        check_pos("omega_L1", self.omega_l1)?;
        check_pos("omega_L2", self.omega_l2)?;
        check_pos("e_max", self.e_max_v)?;
        if self.sensor_sign != 1.0 && self.sensor_sign != -1.0 {
            return Err(JointBError::SensorSign { value: self.sensor_sign });
        }
        Ok(())
    }
}

impl Default for DobConfig {
    fn default() -> Self {
        Self::joint_b()
    }
}

/// Second-order Tustin section in direct form I: states `[x1, x2, y1, y2]`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Biquad {
    /// Numerator gain: `g` (low-pass, taps 1, 2, 1) or `h` (`Q·s²`, taps 1, −2, 1).
    k: f64,
    a1: f64,
    a2: f64,
    st: [f64; 4],
}

impl Biquad {
    /// Denominator `(p1 − m1 z⁻¹)(p2 − m2 z⁻¹)/(p1 p2)` of the Tustin image of `1/((s+ω1)(s+ω2))`.
    fn denominator(w1: f64, w2: f64, ts: f64) -> (f64, f64) {
        let c = 2.0 / ts;
        let (p1, m1, p2, m2) = (c + w1, c - w1, c + w2, c - w2);
        let d0 = p1 * p2;
        (-(p1 * m2 + p2 * m1) / d0, (m1 * m2) / d0)
    }

    fn low_pass(w1: f64, w2: f64, ts: f64) -> Self {
        let (a1, a2) = Self::denominator(w1, w2, ts);
        Self { k: (1.0 + a1 + a2) / 4.0, a1, a2, st: [0.0; 4] }
    }

    fn low_pass_s2(w1: f64, w2: f64, ts: f64) -> Self {
        let (a1, a2) = Self::denominator(w1, w2, ts);
        Self { k: (1.0 + a1 + a2) / (ts * ts), a1, a2, st: [0.0; 4] }
    }

    /// Numerator taps `[b0, b1, b2]` of the low-pass form.
    #[cfg(test)]
    fn lp_taps(&self) -> [f64; 3] {
        [self.k, 2.0 * self.k, self.k]
    }

    #[inline]
    fn step_lp(&mut self, x: f64) -> f64 {
        let [x1, x2, y1, y2] = self.st;
        let y = self.k * ((x + x2) + 2.0 * x1) - self.a1 * y1 - self.a2 * y2;
        self.st = [x, x1, y, y1];
        y
    }

    #[inline]
    fn step_s2(&mut self, x: f64) -> f64 {
        let [x1, x2, y1, y2] = self.st;
        let y = self.k * ((x - x1) - (x1 - x2)) - self.a1 * y1 - self.a2 * y2;
        self.st = [x, x1, y, y1];
        y
    }

    /// Steady state for a constant input `x` (low-pass: output `x`; `Q·s²`: output 0).
    fn seed(&mut self, x: f64, y: f64) {
        self.st = [x, x, y, y];
    }

    fn y(&self) -> f64 {
        self.st[2]
    }
}

/// Disturbance observer of paper 001 eq. (8) ([`residual_friction_voltage`]) with the calibrated
/// torque sensor, through `Q(s)` (Tustin);
/// output `Δê_f` (V), to be added as `e_c + ê_f + Δê_f` ([`applied_voltage`]). See the module docs
/// for the equation, the discretisation and the signs.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceObserver {
    cfg: DobConfig,
    /// `R·J/Kt` (V per rad/s²).
    k_acc: f64,
    /// `R/(Kt·γ)` (V per Nm of arm-side torque).
    k_tau: f64,
    q_v: Biquad,
    q_tau: Biquad,
    qs2_theta: Biquad,
    primed: bool,
    out: f64,
    rejected: u32,
}

impl DisturbanceObserver {
    /// Builds the observer (states zero, unprimed).
    pub fn new(cfg: DobConfig) -> Result<Self, JointBError> {
        cfg.validate()?;
        Ok(Self::build(cfg))
    }

    /// Joint B defaults ([`DobConfig::joint_b`], valid by construction).
    pub fn joint_b() -> Self {
        Self::build(DobConfig::joint_b())
    }

    fn build(cfg: DobConfig) -> Self {
        let (w1, w2, ts) = (cfg.omega_l1, cfg.omega_l2, cfg.ts_s);
        let (k_acc, k_tau) = dob_coefficients(cfg.r_ohm, cfg.kt_nm_per_a, cfg.inertia_kgm2(), cfg.gamma);
        Self {
            cfg,
            k_acc,
            k_tau,
            q_v: Biquad::low_pass(w1, w2, ts),
            q_tau: Biquad::low_pass(w1, w2, ts),
            qs2_theta: Biquad::low_pass_s2(w1, w2, ts),
            primed: false,
            out: 0.0,
            rejected: 0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &DobConfig {
        &self.cfg
    }

    /// One cycle. `theta_m_rad`: unwrapped motor angle `θ_M[k]`; `tau_sensor_nm`: calibrated sensor
    /// torque `τ_s[k]` (Nm, before `sensor_sign`); `e_applied_prev_v`, `ef_hat_prev_v`: the voltage
    /// applied over the last period and the FF voltage it contained. Returns `Δê_f[k]`, clamped to
    /// `±e_max` (the filters themselves are linear and unclamped).
    ///
    /// The first call after [`new`](Self::new)/[`reset`](Self::reset) seeds all filters at the
    /// steady state of the current inputs (acceleration 0). A call with any non-finite input
    /// changes no state and returns the previous output (counted in [`rejected_samples`](Self::rejected_samples)).
    #[inline]
    pub fn update(&mut self, theta_m_rad: f64, tau_sensor_nm: f64, e_applied_prev_v: f64, ef_hat_prev_v: f64) -> f64 {
        let v = e_applied_prev_v - ef_hat_prev_v;
        let tau_e = self.cfg.sensor_sign * tau_sensor_nm;
        if !(theta_m_rad.is_finite() && tau_e.is_finite() && v.is_finite()) {
            self.rejected = self.rejected.saturating_add(1);
            return self.out;
        }
        if !self.primed {
            self.q_v.seed(v, v);
            self.q_tau.seed(tau_e, tau_e);
            self.qs2_theta.seed(theta_m_rad, 0.0);
            self.primed = true;
        }
        let yv = self.q_v.step_lp(v);
        let yt = self.q_tau.step_lp(tau_e);
        let ya = self.qs2_theta.step_s2(theta_m_rad);
        self.out = self.combine(yv, yt, ya);
        self.out
    }

    #[inline]
    fn combine(&self, yv: f64, yt: f64, ya: f64) -> f64 {
        let d = residual_friction_voltage(yv, self.k_acc, ya, self.k_tau, yt);
        clamp_sym(d, self.cfg.e_max_v)
    }

    /// The last output `Δê_f` (V).
    pub fn output(&self) -> f64 {
        self.out
    }

    /// `Q·θ̈_M` (rad/s²), the filtered acceleration.
    pub fn filtered_acceleration(&self) -> f64 {
        self.qs2_theta.y()
    }

    /// `Q·τ̂_e` (Nm, arm side, after `sensor_sign`).
    pub fn filtered_tau_e(&self) -> f64 {
        self.q_tau.y()
    }

    /// `Q·v` (V).
    pub fn filtered_input(&self) -> f64 {
        self.q_v.y()
    }

    /// Number of samples refused for non-finite inputs.
    pub fn rejected_samples(&self) -> u32 {
        self.rejected
    }

    /// Whether the filters carry a history (a snapshot of an unprimed observer is empty).
    pub fn is_primed(&self) -> bool {
        self.primed
    }

    /// Unprimes the observer: the next `update` re-seeds every filter; output 0.
    pub fn reset(&mut self) {
        self.primed = false;
        self.out = 0.0;
        self.q_v.st = [0.0; 4];
        self.q_tau.st = [0.0; 4];
        self.qs2_theta.st = [0.0; 4];
    }

    /// All filter states, in this order (each `[x1, x2, y1, y2]` = input and output one and two
    /// samples back, direct form I):
    /// `[0..4]` `Q·v` (V, V); `[4..8]` `Q·τ̂_e` (Nm, Nm); `[8..12]` `Q·s²·θ_M` (rad, rad/s²).
    /// The states are signals only (no R, Kt, J, γ in them), so a snapshot can be restored into an
    /// observer with other plant constants; the filter corners must match for a bumpless swap.
    pub fn snapshot(&self) -> [f64; 12] {
        let mut s = [0.0; 12];
        s[0..4].copy_from_slice(&self.q_v.st);
        s[4..8].copy_from_slice(&self.q_tau.st);
        s[8..12].copy_from_slice(&self.qs2_theta.st);
        s
    }

    /// Restores a [`snapshot`](Self::snapshot) and marks the observer primed (so the next update
    /// continues from that history). Refuses non-finite values, leaving the state unchanged.
    pub fn restore(&mut self, s: &[f64; 12]) -> Result<(), &'static str> {
        if s.iter().any(|x| !x.is_finite()) {
            return Err("DOB snapshot contains a non-finite value");
        }
        self.q_v.st = [s[0], s[1], s[2], s[3]];
        self.q_tau.st = [s[4], s[5], s[6], s[7]];
        self.qs2_theta.st = [s[8], s[9], s[10], s[11]];
        self.primed = true;
        self.out = self.combine(s[2], s[6], s[10]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ideal FF-compensated motor of paper 001 eq. (6): `J·θ̈ = (Kt/R)(e_u − Δe_f) + τ_e/γ`, integrated exactly
    /// over each period with the input held (ZOH).
    struct Motor {
        j: f64,
        theta: f64,
        omega: f64,
    }

    impl Motor {
        fn new(j: f64) -> Self {
            Self { j, theta: 0.0, omega: 0.0 }
        }
        fn step(&mut self, e_u: f64, d_ef: f64, tau_e: f64) {
            let a = (KT_NM_PER_A / (R_OHM * self.j)) * (e_u - d_ef) + tau_e / (GAMMA * self.j);
            self.theta += self.omega * TS_S + 0.5 * a * TS_S * TS_S;
            self.omega += a * TS_S;
        }
    }

    /// Continuous step response of Q with ω_L1 = ω_L2 = ω.
    fn q_step(w: f64, t: f64) -> f64 {
        if t <= 0.0 {
            0.0
        } else {
            1.0 - (1.0 + w * t) * (-w * t).exp()
        }
    }

    fn k_tau() -> f64 {
        R_OHM / (KT_NM_PER_A * GAMMA)
    }

    #[test]
    fn tustin_low_pass_dc_gain_is_exactly_one() {
        let f = Biquad::low_pass(OMEGA_L1, OMEGA_L2, TS_S);
        let [b0, b1, b2] = f.lp_taps();
        // By construction: 4·g equals the denominator sum bit for bit (power-of-two scaling).
        assert_eq!(4.0 * f.k, 1.0 + f.a1 + f.a2);
        assert!(((b0 + b1 + b2) / (1.0 + f.a1 + f.a2) - 1.0).abs() <= 4.0 * f64::EPSILON);
        // Analytic coefficients: g = ω1ω2/((c+ω1)(c+ω2)).
        let c = 2.0 / TS_S;
        assert!((f.k - 600.0 * 600.0 / ((c + 600.0) * (c + 600.0))).abs() < 1e-15);
        // Poles inside the unit circle (double real pole (c−ω)/(c+ω)).
        let p = (c - 600.0) / (c + 600.0);
        assert!((f.a1 + 2.0 * p).abs() < 1e-15 && (f.a2 - p * p).abs() < 1e-15);
        // Step response settles at 1 (float fixed point within a few ulp).
        let mut g = f;
        let mut y = 0.0;
        for _ in 0..2000 {
            y = g.step_lp(1.0);
        }
        assert!((y - 1.0).abs() < 1e-13, "{y}");
        // Unequal corners too.
        let mut h = Biquad::low_pass(300.0, 900.0, TS_S);
        assert_eq!(4.0 * h.k, 1.0 + h.a1 + h.a2);
        for _ in 0..4000 {
            y = h.step_lp(-2.5);
        }
        assert!((y + 2.5).abs() < 1e-12, "{y}");
    }

    #[test]
    fn tustin_q_s2_gives_acceleration_without_differentiating_twice() {
        // A parabola ½·A·t² (offset by a large unwrapped angle) gives exactly A in steady state,
        // a constant or a ramp gives 0.
        let mut f = Biquad::low_pass_s2(OMEGA_L1, OMEGA_L2, TS_S);
        f.seed(1.0e4, 0.0);
        let (acc, w0) = (-321.0, 40.0);
        let mut y = 0.0;
        for k in 0..3000 {
            let t = k as f64 * TS_S;
            y = f.step_s2(1.0e4 + w0 * t + 0.5 * acc * t * t);
        }
        assert!((y - acc).abs() < 1e-6, "{y}");
        let mut r = Biquad::low_pass_s2(OMEGA_L1, OMEGA_L2, TS_S);
        r.seed(3.0, 0.0);
        for k in 0..100 {
            y = r.step_s2(3.0 + 7.0 * k as f64 * TS_S);
        }
        // The ramp starts from rest: a transient, then 0.
        assert!(y.abs() < 1e-6, "{y}");
    }

    /// Runs the open-loop ideal motor with the DOB; returns (k, Δê_f) per sample.
    fn run_open_loop(
        cfg: DobConfig,
        j_plant: f64,
        n: usize,
        e_u: impl Fn(usize) -> f64,
        d_ef: impl Fn(usize) -> f64,
        tau_e: impl Fn(usize) -> f64,
        sensor_reading: impl Fn(f64) -> f64,
    ) -> Vec<f64> {
        let mut dob = DisturbanceObserver::new(cfg).unwrap();
        let mut m = Motor::new(j_plant);
        let mut e_prev = 0.0;
        let mut tau_prev = 0.0;
        let mut out = Vec::with_capacity(n);
        for k in 0..n {
            // The sensor at t_k reports the torque that acted over the last period.
            out.push(dob.update(m.theta, sensor_reading(tau_prev), e_prev, 0.0));
            let (e, t) = (e_u(k), tau_e(k));
            m.step(e, d_ef(k), t);
            e_prev = e;
            tau_prev = t;
        }
        out
    }

    #[test]
    fn dob_converges_to_constant_disturbance_with_q_dynamics() {
        // Constant drive 0.5 V, disturbance step 0.3 V at sample k0 (acts from t_k0), no torque.
        // The estimate at sample k0 + i follows the continuous Q step response at t = i·Ts.
        // Tolerance 1 % of the step: the Tustin image of Q at ω_L·Ts = 0.3 differs from the
        // continuous response by O((ω_L·Ts)²/12) ≈ 0.75 % of the step (observed max ≈ 0.3 %).
        let (k0, d) = (100, 0.3);
        let out = run_open_loop(
            DobConfig::joint_b(),
            JN_KGM2,
            400,
            |_| 0.5,
            |k| if k >= k0 { d } else { 0.0 },
            |_| 0.0,
            |t| t,
        );
        for (k, &y) in out.iter().enumerate().skip(k0) {
            let t = (k as f64 - k0 as f64) * TS_S;
            let err = (y - d * q_step(OMEGA_L1, t)).abs();
            assert!(err <= 0.01 * d, "k={k} y={y} err={err}");
        }
        // DC gain 1: after 150 ms (90 time constants) exact to rounding.
        assert!((out[399] - d).abs() < 1e-9 * d, "{}", out[399]);
        // Before the step: the 0.5 V drive switched on at k = 0 gives only the DC-free half-sample
        // ZOH transient (module docs): it integrates to −½·Ts·Δv and has decayed well before k0.
        let integral: f64 = out[..k0].iter().sum::<f64>() * TS_S;
        assert!((integral + 0.5 * TS_S * 0.5).abs() < 1e-9 * TS_S, "{integral}");
        assert!(out[..k0].iter().all(|y| y.abs() <= 0.5 * 0.5), "{:?}", &out[..5]);
        assert!(out[90..k0].iter().all(|y| y.abs() < 1e-9), "{:?}", &out[90..95]);
    }

    #[test]
    fn dob_removes_the_sensed_external_torque() {
        // No disturbance; the drive is 0.2 V from k = 0 (its switch-on transient has decayed by
        // k = 90, see the test above); an external torque ramps 0 → 0.3 Nm over 50 ms from t = 50 ms,
        // holds, then a half sine of 1 Nm over 50 ms at t = 200 ms. The sensor reports it (sign +1).
        let tau = |k: usize| {
            let t = k as f64 * TS_S;
            let ramp = 0.3 * ((t - 0.05) / 0.05).clamp(0.0, 1.0);
            let pulse = if (0.2..0.25).contains(&t) { (std::f64::consts::PI * (t - 0.2) / 0.05).sin() } else { 0.0 };
            ramp + pulse
        };
        let out = run_open_loop(DobConfig::joint_b(), JN_KGM2, 800, |_| 0.2, |_| 0.0, tau, |t| t);
        let worst = out[90..].iter().fold(0.0_f64, |m, y| m.max(y.abs()));
        let max_dtau = (1..800).fold(0.0_f64, |m, k| m.max((tau(k) - tau(k - 1)).abs()));
        // The τ term alone is R/(Kt·γ)·τ ≈ 1.14 V/Nm · up to 1.3 Nm ≈ 1.5 V. What is left is only the
        // half-sample ZOH difference between the two paths (module docs): the leak is
        // −k_τ·[G(1+z⁻¹)/D]·Δτ, whose impulse response is ≥ 0 and sums to ½, so
        // |leak| ≤ ½·k_τ·max|Δτ per sample| (≈ 18 mV for the 1 Nm / 50 ms half sine, ≈ 1.7 mV on the ramp).
        assert!(worst <= 0.5 * k_tau() * max_dtau * (1.0 + 1e-9), "false disturbance {worst} V");
        let ramp_worst = out[90..350].iter().fold(0.0_f64, |m, y| m.max(y.abs()));
        assert!(ramp_worst <= 0.5 * k_tau() * 0.3 / 100.0 * (1.0 + 1e-9), "{ramp_worst}");
        assert!(out[799].abs() < 1e-9);
        // Same with the sign convention wrong: the false disturbance is −2·R/(Kt·γ)·τ_e.
        let mut cfg = DobConfig::joint_b();
        cfg.sensor_sign = -1.0;
        let wrong = run_open_loop(cfg, JN_KGM2, 160, |_| 0.2, |_| 0.0, |_| 0.3, |t| t);
        assert!((wrong[159] + 2.0 * k_tau() * 0.3).abs() < 1e-6, "{}", wrong[159]);
        // A sensor wired the other way round plus sensor_sign = −1 is correct again.
        let inv = run_open_loop(cfg, JN_KGM2, 160, |_| 0.2, |_| 0.0, |_| 0.3, |t| -t);
        assert!(inv[159].abs() < 1e-9, "{}", inv[159]);
    }

    #[test]
    fn dob_estimates_disturbance_under_external_torque() {
        // Disturbance 0.4 V and a constant external torque of −0.25 Nm at the same time.
        let out = run_open_loop(DobConfig::joint_b(), JN_KGM2, 400, |_| 1.0, |_| 0.4, |_| -0.25, |t| t);
        assert!((out[399] - 0.4).abs() < 1e-9, "{}", out[399]);
    }

    #[test]
    fn dob_in_the_loop_realises_the_ideal_motor() {
        // e_app = e_c + ê_f + Δê_f with ê_f = 0 (ideal compensated plant), e_c = 0, Δe_f = 0.5 V,
        // τ_e = 0.1 Nm: eq. (9) → the acceleration settles at τ_e/(γ·J) (eq. 5 with e_u = 0).
        let mut dob = DisturbanceObserver::joint_b();
        let mut m = Motor::new(JN_KGM2);
        let (mut e_prev, tau) = (0.0, 0.1);
        let mut omega_prev = 0.0;
        let mut acc = 0.0;
        for _ in 0..600 {
            let d = dob.update(m.theta, tau, e_prev, 0.0);
            let e = applied_voltage(0.0, 0.0, d, E_MAX_V);
            m.step(e, 0.5, tau);
            acc = (m.omega - omega_prev) / TS_S;
            omega_prev = m.omega;
            e_prev = e;
        }
        assert!((dob.output() - 0.5).abs() < 1e-9);
        assert!((acc - tau / (GAMMA * JN_KGM2)).abs() < 1e-6 * tau / (GAMMA * JN_KGM2), "{acc}");
    }

    #[test]
    fn dob_motor_side_inertia_option() {
        let mut cfg = DobConfig::joint_b();
        assert_eq!(cfg.inertia_kgm2(), JN_KGM2);
        cfg.use_motor_side_inertia = true;
        assert_eq!(cfg.inertia_kgm2(), JM_KGM2);
        // Plant with J_M and the option on: exact; with Jn (as printed) a bias (R/Kt)(Jn − J_M)·θ̈.
        let on = run_open_loop(cfg, JM_KGM2, 400, |_| 1.0, |_| 0.3, |_| 0.0, |t| t);
        assert!((on[399] - 0.3).abs() < 1e-9);
        let off = run_open_loop(DobConfig::joint_b(), JM_KGM2, 400, |_| 1.0, |_| 0.3, |_| 0.0, |t| t);
        let a = KT_NM_PER_A / (R_OHM * JM_KGM2) * 0.7;
        let bias = -(R_OHM / KT_NM_PER_A) * (JN_KGM2 - JM_KGM2) * a;
        assert!((off[399] - 0.3 - bias).abs() < 1e-6, "{} vs {}", off[399], 0.3 + bias);
    }

    #[test]
    fn dob_config_validation() {
        let mut cfg = DobConfig::joint_b();
        assert!(cfg.validate().is_ok());
        cfg.sensor_sign = 0.5;
        assert!(DisturbanceObserver::new(cfg).is_err());
        cfg = DobConfig::joint_b();
        cfg.ts_s = f64::NAN;
        assert!(DisturbanceObserver::new(cfg).is_err());
        cfg = DobConfig::joint_b();
        cfg.omega_l2 = -1.0;
        assert!(DisturbanceObserver::new(cfg).is_err());
    }

    #[test]
    fn dob_snapshot_restore_is_bumpless() {
        let mut a = DisturbanceObserver::joint_b();
        let mut m = Motor::new(JN_KGM2);
        let mut e_prev = 0.0;
        for k in 0..150 {
            a.update(m.theta, 0.05, e_prev, 0.0);
            e_prev = 0.3 * (k as f64 * 0.01).sin();
            m.step(e_prev, 0.2, 0.05);
        }
        let snap = a.snapshot();
        let mut b = DisturbanceObserver::joint_b();
        b.restore(&snap).unwrap();
        assert_eq!(b.output(), a.output());
        assert_eq!(b.snapshot(), snap);
        for k in 150..300 {
            let ya = a.update(m.theta, 0.05, e_prev, 0.0);
            let yb = b.update(m.theta, 0.05, e_prev, 0.0);
            assert_eq!(ya.to_bits(), yb.to_bits());
            e_prev = 0.3 * (k as f64 * 0.01).sin();
            m.step(e_prev, 0.2, 0.05);
        }
        let mut bad = snap;
        bad[7] = f64::INFINITY;
        assert!(b.restore(&bad).is_err());
        assert_eq!(b.snapshot(), a.snapshot());
    }

    #[test]
    fn dob_non_finite_input_is_held_and_counted() {
        let mut dob = DisturbanceObserver::joint_b();
        let y0 = dob.update(1.0, 0.1, 0.5, 0.0);
        let s = dob.snapshot();
        assert_eq!(dob.update(f64::NAN, 0.1, 0.5, 0.0), y0);
        assert_eq!(dob.update(1.0, f64::INFINITY, 0.5, 0.0), y0);
        assert_eq!(dob.update(1.0, 0.1, 0.5, f64::NAN), y0);
        assert_eq!(dob.rejected_samples(), 3);
        assert_eq!(dob.snapshot(), s);
        // Priming at rest with a held external torque: Δê_f = v + R/(Kt·γ)·τ_e (static friction).
        assert!((y0 - (0.5 + k_tau() * 0.1)).abs() < 1e-12);
        // Output clamp.
        let mut c = DisturbanceObserver::joint_b();
        assert_eq!(c.update(0.0, 100.0, 0.0, 0.0), E_MAX_V);
        c.reset();
        assert_eq!(c.output(), 0.0);
    }
}
