//! Joint B (paper 001): feed-forward kinetic-friction compensation (Fig. 2, eq. 4), the
//! disturbance observer with an external-torque sensor (Fig. 3, eq. 6–9, read as in the reading
//! notes, items 2–5, 8, 9), the torque-sensor calibration (eq. 11) and the friction-model fit (eq. 4).
//!
//! Pure `std`. The per-cycle functions ([`FrictionFeedForward::update`],
//! [`FrictionFeedForward::voltage`], [`DisturbanceObserver::update`], [`applied_voltage`],
//! [`TorqueSensorCalibration::torque_nm`], snapshot/restore) are O(1), do not allocate and do not
//! panic. Fitting and the text files allocate and are meant for configuration time.
//!
//! # Signal flow and the exact sum expected on the controller side
//!
//! One cycle `k` (period `Ts`, 500 µs for joint B), with `θ_M[k]` the unwrapped motor angle
//! (rad, motor side) and `τ_s[k]` the calibrated sensor torque (Nm, [`TorqueSensorCalibration::torque_nm`]):
//!
//! ```text
//! ê_f[k]    = ff.update(θ_M[k])                                  (Fig. 2, eq. 4)
//! Δê_f[k]   = dob.update(θ_M[k], τ_s[k], e_app[k−1], ê_f[k−1])   (eq. 8 through Q)
//! e_app[k]  = clamp(e_c[k] + ê_f[k] + Δê_f[k], ±e_max)           (applied_voltage)
//! ```
//!
//! `e_app[k]` is the voltage actually applied over `[t_k, t_{k+1})` (after saturation), and the
//! caller passes it and the `ê_f[k]` it contained to the DOB at the next cycle. The DOB forms the
//! whole input of the FF-compensated plant `v[k−1] = e_app[k−1] − ê_f[k−1]` (notes item 3; this
//! equals `e_c + Δê_f` when unsaturated, and the saturated value otherwise, so saturation cannot
//! wind the observer up).
//!
//! # Sign conventions
//!
//! * `τ_e` is the external torque of eq. (2)/(6) on the arm side: `τ_e > 0` accelerates the
//!   motor in the positive `θ_M` direction (notes item 2).
//! * The DOB takes the *calibrated sensor reading* `τ_s` and uses `τ̂_e = sensor_sign · τ_s`
//!   ([`DobConfig::sensor_sign`], ±1). With the notes' reading the sensor reports the load torque
//!   on the gear output, which is `+τ_ext` at rest, so the default is `sensor_sign = +1`. A sensor
//!   mounted (or wired) the other way round needs `−1`; a wrong sign shows as a false
//!   disturbance `Δê_f ≈ −2·R/(Kt·γ)·τ_e` whenever an external torque acts.
//! * `Δe_f` (eq. 6/7) is positive when it opposes a positive input voltage (e.g. positive friction
//!   while turning forward); the compensation adds `+Δê_f` to the voltage.
//! * Voltages are motor-terminal volts; `ω = dθ_M/dt` in rad/s on the motor side.
//!
//! # Discretisation of the DOB (Tustin)
//!
//! `Q(s) = ω_L1·ω_L2/((s + ω_L1)(s + ω_L2))`, `s → c·(1 − z⁻¹)/(1 + z⁻¹)`, `c = 2/Ts`,
//! `p_i = c + ω_Li`, `m_i = c − ω_Li`:
//!
//! ```text
//! D(z)      = 1 + a1·z⁻¹ + a2·z⁻²,   a1 = −(p1·m2 + p2·m1)/(p1·p2),   a2 = m1·m2/(p1·p2)
//! Q(z)      = g·(1 + 2z⁻¹ + z⁻²)/D(z),        g = (1 + a1 + a2)/4   (= ω_L1·ω_L2/(p1·p2))
//! (Q·s²)(z) = h·(1 − 2z⁻¹ + z⁻²)/D(z),        h = (1 + a1 + a2)/Ts² (= ω_L1·ω_L2·c²/(p1·p2))
//! ```
//!
//! `g` and `h` are computed from the denominator so that the DC gain of `Q` is 1 by construction
//! and `Q·s²` maps a parabola `½·A·t²` to exactly `A` in steady state (no explicit double
//! differentiation; the angle enters only as the second difference `(θ_k − θ_{k−1}) − (θ_{k−1} − θ_{k−2})`,
//! which keeps the precision for large unwrapped angles). The observer output is
//!
//! ```text
//! Δê_f[k] = Q·v[k−1] − (R·J/Kt)·(Q·s²)·θ_M[k] + (R/(Kt·γ))·Q·τ̂_e[k]
//! ```
//!
//! with `J = Jn` (as printed) or `J = J_M` (`use_motor_side_inertia`, notes item 5). The three
//! filters run in direct form I; their 12 states are the snapshot ([`DisturbanceObserver::snapshot`]).
//!
//! Pairing: `v[k−1]` is the voltage held (ZOH) over `[t_{k−1}, t_k)`, whose effect is the
//! curvature seen in `θ_M[k]`. For an ideal motor under ZOH input the second difference is
//! `Ts²·(a_{k−1} + a_{k−2})/2`, so the acceleration path is `Q` with one factor `(1 + z⁻¹)/2`
//! replaced by `1` relative to the voltage path: exact at DC (and for constant disturbances),
//! with a DC-free transient when `v` steps (the inherent half-sample of the ZOH; the false
//! disturbance caused by a step of `v` integrates to `−½·Ts·Δv` V·s; the same holds for the sensed
//! torque, `−½·Ts·R/(Kt·γ)·Δτ̂_e`).

use std::fmt::Write as _;

/// Control period of joint B (s).
pub const TS_S: f64 = 500e-6;
/// Motor coil resistance (Ω).
pub const R_OHM: f64 = 2.36;
/// Motor torque constant (Nm/A).
pub const KT_NM_PER_A: f64 = 2.58e-2;
/// Nominal total inertia, motor side (kg·m²), as printed.
pub const JN_KGM2: f64 = 1.27e-5;
/// Motor-side inertia without the arm, `Jn − J_A/γ²` (kg·m², notes item 5).
pub const JM_KGM2: f64 = 1.1919e-5;
/// Gear reduction ratio.
pub const GAMMA: f64 = 80.0;
/// DOB low-pass corner frequencies (rad/s).
pub const OMEGA_L1: f64 = 600.0;
/// DOB low-pass corner frequencies (rad/s).
pub const OMEGA_L2: f64 = 600.0;
/// Supply / saturation voltage (V).
pub const E_MAX_V: f64 = 12.0;
/// FF model of the notes: Coulomb part (V).
pub const E_C_V: f64 = 1.8295;
/// FF model of the notes: viscous + back-EMF part (V·s/rad).
pub const E_V_VS_PER_RAD: f64 = 0.030374;

use backdrive_types::kinetic_friction::kinetic_friction_voltage;
/// Sign function with `sgn(0) = 0`, from the shared paper 001 eq. (4).
pub use backdrive_types::kinetic_friction::sgn;

#[inline]
fn clamp_sym(x: f64, lim: f64) -> f64 {
    if x.is_nan() {
        0.0
    } else if x > lim {
        lim
    } else if x < -lim {
        -lim
    } else {
        x
    }
}

/// The voltage to apply: `clamp(e_c + ê_f + Δê_f, ±e_max)`. A non-finite sum gives 0 V.
/// Pass the result (and the `ê_f` it contains) to the DOB at the next cycle.
#[inline]
pub fn applied_voltage(e_c_v: f64, ef_hat_v: f64, d_ef_hat_v: f64, e_max_v: f64) -> f64 {
    let e = e_c_v + ef_hat_v + d_ef_hat_v;
    if !e.is_finite() {
        return 0.0;
    }
    clamp_sym(e, e_max_v.abs())
}

fn check_pos(name: &str, x: f64) -> Result<(), String> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(format!("{name} must be finite and > 0, got {x}"))
    }
}

// ---------------------------------------------------------------------------------------------
// 1. Feed-forward kinetic friction compensation (Fig. 2, eq. 4)
// ---------------------------------------------------------------------------------------------

/// Feed-forward kinetic friction compensator, eq. (4) used as a static no-load relation
/// (notes item 9): `ê_f = E_c·sgn(ω) + E_v·ω`, `sgn(0) = 0`, with `ω` the encoder-difference
/// velocity `(θ_M[k] − θ_M[k−1])/Ts` (rad/s, motor side). The output is clamped to `±e_max`.
#[derive(Debug, Clone, PartialEq)]
pub struct FrictionFeedForward {
    e_c_v: f64,
    e_v_vs_per_rad: f64,
    ts_s: f64,
    e_max_v: f64,
    theta_prev: f64,
    primed: bool,
    omega: f64,
}

impl FrictionFeedForward {
    /// `e_c_v ≥ 0`, `e_v_vs_per_rad ≥ 0` (finite), `ts_s > 0`, `e_max_v > 0`.
    pub fn new(e_c_v: f64, e_v_vs_per_rad: f64, ts_s: f64, e_max_v: f64) -> Result<Self, String> {
        if !(e_c_v.is_finite() && e_c_v >= 0.0) {
            return Err(format!("E_c must be finite and >= 0, got {e_c_v}"));
        }
        if !(e_v_vs_per_rad.is_finite() && e_v_vs_per_rad >= 0.0) {
            return Err(format!("E_v must be finite and >= 0, got {e_v_vs_per_rad}"));
        }
        check_pos("Ts", ts_s)?;
        check_pos("e_max", e_max_v)?;
        Ok(Self { e_c_v, e_v_vs_per_rad, ts_s, e_max_v, theta_prev: 0.0, primed: false, omega: 0.0 })
    }

    /// From a fitted/parsed [`FrictionModel`].
    pub fn from_model(model: &FrictionModel, ts_s: f64, e_max_v: f64) -> Result<Self, String> {
        Self::new(model.e_c_v, model.e_v_vs_per_rad, ts_s, e_max_v)
    }

    /// Joint B with the notes' FF model (E_c = 1.8295 V, E_v = 0.030374 V·s/rad, Ts = 500 µs, 12 V).
    pub fn joint_b() -> Self {
        Self {
            e_c_v: E_C_V,
            e_v_vs_per_rad: E_V_VS_PER_RAD,
            ts_s: TS_S,
            e_max_v: E_MAX_V,
            theta_prev: 0.0,
            primed: false,
            omega: 0.0,
        }
    }

    /// The static relation of paper 001 eq. (4), `clamp(E_c·sgn(ω) + E_v·ω, ±e_max)`
    /// ([`kinetic_friction_voltage`]); non-finite `ω` gives 0.
    #[inline]
    pub fn voltage(&self, omega_rad_s: f64) -> f64 {
        if !omega_rad_s.is_finite() {
            return 0.0;
        }
        clamp_sym(kinetic_friction_voltage(self.e_c_v, self.e_v_vs_per_rad, omega_rad_s), self.e_max_v)
    }

    /// One cycle: `ω = (θ_M[k] − θ_M[k−1])/Ts`, returns `ê_f[k]`. The first call after
    /// construction/[`reset`](Self::reset) only seeds the angle (`ω = 0`, output 0). A non-finite
    /// angle gives `ω = 0`, output 0 and keeps the previous angle.
    #[inline]
    pub fn update(&mut self, theta_m_rad: f64) -> f64 {
        if !theta_m_rad.is_finite() {
            self.omega = 0.0;
            return 0.0;
        }
        if !self.primed {
            self.primed = true;
            self.theta_prev = theta_m_rad;
            self.omega = 0.0;
            return 0.0;
        }
        let w = (theta_m_rad - self.theta_prev) / self.ts_s;
        self.theta_prev = theta_m_rad;
        self.omega = if w.is_finite() { w } else { 0.0 };
        self.voltage(self.omega)
    }

    /// The last encoder-difference velocity (rad/s).
    pub fn omega(&self) -> f64 {
        self.omega
    }

    /// Forget the angle history (the next `update` only seeds).
    pub fn reset(&mut self) {
        self.primed = false;
        self.omega = 0.0;
    }

    /// State `[θ_{k−1} (rad), primed (1/0), ω (rad/s)]` (estimator hot-swap).
    pub fn snapshot(&self) -> [f64; 3] {
        [self.theta_prev, if self.primed { 1.0 } else { 0.0 }, self.omega]
    }

    /// Restores a [`Self::snapshot`]; a non-finite entry unprimes (the next update seeds).
    pub fn restore(&mut self, s: &[f64; 3]) {
        if s.iter().all(|x| x.is_finite()) {
            (self.theta_prev, self.primed, self.omega) = (s[0], s[1] != 0.0, s[2]);
        } else {
            self.reset();
        }
    }

    /// `(E_c, E_v)`.
    pub fn model(&self) -> (f64, f64) {
        (self.e_c_v, self.e_v_vs_per_rad)
    }
}

// ---------------------------------------------------------------------------------------------
// 2. Disturbance observer (Fig. 3, eq. 8)
// ---------------------------------------------------------------------------------------------

/// Configuration of [`DisturbanceObserver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DobConfig {
    /// Control period (s).
    pub ts_s: f64,
    /// Coil resistance (Ω).
    pub r_ohm: f64,
    /// Motor torque constant (Nm/A).
    pub kt_nm_per_a: f64,
    /// Nominal total inertia `Jn`, motor side (kg·m²), used as printed in eq. (8).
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
    /// Use `J_M` instead of `Jn` in eq. (8) (notes item 5: the sensor torque already contains the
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

    /// The inertia used in eq. (8).
    pub fn inertia_kgm2(&self) -> f64 {
        if self.use_motor_side_inertia {
            self.j_m_kgm2
        } else {
            self.jn_kgm2
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), String> {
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
            return Err(format!("sensor_sign must be +1 or -1, got {}", self.sensor_sign));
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

/// Disturbance observer of eq. (8) with the calibrated torque sensor, through `Q(s)` (Tustin);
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
    pub fn new(cfg: DobConfig) -> Result<Self, String> {
        cfg.validate()?;
        Ok(Self::build(cfg))
    }

    /// Joint B defaults ([`DobConfig::joint_b`], valid by construction).
    pub fn joint_b() -> Self {
        Self::build(DobConfig::joint_b())
    }

    fn build(cfg: DobConfig) -> Self {
        let (w1, w2, ts) = (cfg.omega_l1, cfg.omega_l2, cfg.ts_s);
        Self {
            cfg,
            k_acc: cfg.r_ohm * cfg.inertia_kgm2() / cfg.kt_nm_per_a,
            k_tau: cfg.r_ohm / (cfg.kt_nm_per_a * cfg.gamma),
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
        let d = yv - self.k_acc * ya + self.k_tau * yt;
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

// ---------------------------------------------------------------------------------------------
// Shared: fit statistics, text files
// ---------------------------------------------------------------------------------------------

/// Statistics of a least-squares fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitStats {
    /// Samples used in the fit.
    pub n_used: usize,
    /// RMS of the residuals (Nm for the calibration, V for the friction model).
    pub residual_rms: f64,
    /// Largest absolute residual (same unit).
    pub max_abs_residual: f64,
    /// Largest up/down difference at the same torque (Nm), calibration with direction only.
    pub max_hysteresis_nm: Option<f64>,
}

fn check_joint_id(joint: &str) -> Result<(), String> {
    if joint.is_empty() || joint.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(format!("invalid joint id '{joint}' (must be non-empty, without whitespace)"));
    }
    Ok(())
}

/// Parses `header_prefix<joint>` followed by `key=value` lines (blank lines and `#` comments
/// allowed after the header); every key of `keys` exactly once, values finite.
fn parse_kv<const N: usize>(
    text: &str,
    what: &str,
    header_prefix: &str,
    keys: [&str; N],
    expected_joint: &str,
) -> Result<[f64; N], String> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let (_, header) = lines.next().ok_or_else(|| format!("{what} file is empty"))?;
    let joint = header
        .strip_prefix(header_prefix)
        .ok_or_else(|| format!("{what} file: bad header, expected '{header_prefix}<id>'"))?
        .trim();
    check_joint_id(joint)?;
    if joint != expected_joint {
        return Err(format!("{what} file is for joint '{joint}', expected joint '{expected_joint}'"));
    }
    let mut vals: [Option<f64>; N] = [None; N];
    for (n, line) in lines {
        if line.starts_with('#') {
            continue;
        }
        let (k, v) = line.split_once('=').ok_or_else(|| format!("{what} file: line {n}: expected key=value"))?;
        let (k, v) = (k.trim(), v.trim());
        let i = keys.iter().position(|&kk| kk == k).ok_or_else(|| format!("{what} file: unknown key '{k}'"))?;
        if vals[i].is_some() {
            return Err(format!("{what} file: duplicate key '{k}'"));
        }
        let x: f64 = v.parse().map_err(|e| format!("{what} file: bad value for '{k}': '{v}' ({e})"))?;
        if !x.is_finite() {
            return Err(format!("{what} file: non-finite value for '{k}'"));
        }
        vals[i] = Some(x);
    }
    let mut out = [0.0; N];
    for i in 0..N {
        out[i] = vals[i].ok_or_else(|| format!("{what} file: missing key '{}'", keys[i]))?;
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// 3. Torque-sensor calibration (eq. 11)
// ---------------------------------------------------------------------------------------------

/// Linear torque-sensor calibration `τ = a·e_meas + b` (eq. 11: a = 6.53 Nm/V, b = 0.20 Nm).
#[derive(Debug, Clone, PartialEq)]
pub struct TorqueSensorCalibration {
    /// Slope (Nm/V).
    pub a_nm_per_v: f64,
    /// Offset (Nm).
    pub b_nm: f64,
    /// Joint id (no whitespace).
    pub joint: String,
}

impl TorqueSensorCalibration {
    /// Header prefix of the text format.
    pub const HEADER_PREFIX: &'static str = "# backdrive torque-sensor calibration v1 joint=";

    /// Builds a calibration, checking the values (`a` finite and non-zero, `b` finite, valid id).
    pub fn new(joint: &str, a_nm_per_v: f64, b_nm: f64) -> Result<Self, String> {
        check_joint_id(joint)?;
        if !(a_nm_per_v.is_finite() && a_nm_per_v != 0.0) {
            return Err(format!("calibration slope must be finite and non-zero, got {a_nm_per_v}"));
        }
        if !b_nm.is_finite() {
            return Err(format!("calibration offset must be finite, got {b_nm}"));
        }
        Ok(Self { a_nm_per_v, b_nm, joint: joint.to_string() })
    }

    /// Paper 001, eq. (11).
    pub fn paper_001(joint: &str) -> Result<Self, String> {
        Self::new(joint, 6.53, 0.20)
    }

    /// Least squares `τ = a·e + b` over `(e_meas V, known torque Nm)`; at least 2 samples with
    /// distinct voltages. Returns the calibration and the residual statistics (no hysteresis).
    pub fn fit(joint: &str, samples: &[(f64, f64)]) -> Result<(Self, FitStats), String> {
        let (a, b, rms, maxr) = line_fit(samples.iter().copied())?;
        Ok((
            Self::new(joint, a, b)?,
            FitStats { n_used: samples.len(), residual_rms: rms, max_abs_residual: maxr, max_hysteresis_nm: None },
        ))
    }

    /// As [`fit`](Self::fit) over `(e_meas, torque, direction)` with direction +1 (torque
    /// increasing, up branch), −1 (down branch) or 0 (unknown: used in the fit, not for hysteresis).
    /// `max_hysteresis_nm` is the largest `|a|·|mean e_up − mean e_down|` over the torque levels that
    /// occur on both branches (levels equal within `1e-9·max(1, max|τ|)` Nm); `None` if none does.
    pub fn fit_with_direction(joint: &str, samples: &[(f64, f64, i8)]) -> Result<(Self, FitStats), String> {
        if let Some(&(_, _, d)) = samples.iter().find(|s| !matches!(s.2, -1..=1)) {
            return Err(format!("direction must be -1, 0 or +1, got {d}"));
        }
        let (cal, mut stats) = Self::fit(joint, &samples.iter().map(|&(e, t, _)| (e, t)).collect::<Vec<_>>())?;
        let mut dirs: Vec<(f64, f64, i8)> = samples.iter().copied().filter(|s| s.2 != 0).collect();
        dirs.sort_by(|x, y| x.1.total_cmp(&y.1));
        let tol = 1e-9 * dirs.iter().fold(1.0_f64, |m, s| m.max(s.1.abs()));
        let mut best: Option<f64> = None;
        let mut i = 0;
        while i < dirs.len() {
            let t0 = dirs[i].1;
            let (mut su, mut nu, mut sd, mut nd) = (0.0, 0usize, 0.0, 0usize);
            let mut j = i;
            while j < dirs.len() && dirs[j].1 - t0 <= tol {
                if dirs[j].2 > 0 {
                    su += dirs[j].0;
                    nu += 1;
                } else {
                    sd += dirs[j].0;
                    nd += 1;
                }
                j += 1;
            }
            if nu > 0 && nd > 0 {
                let h = cal.a_nm_per_v.abs() * (su / nu as f64 - sd / nd as f64).abs();
                best = Some(best.map_or(h, |b: f64| b.max(h)));
            }
            i = j;
        }
        stats.max_hysteresis_nm = best;
        Ok((cal, stats))
    }

    /// `τ = a·e + b` (Nm). O(1), no allocation.
    #[inline]
    pub fn torque_nm(&self, e_meas_v: f64) -> f64 {
        self.a_nm_per_v * e_meas_v + self.b_nm
    }

    /// The text file (values printed with Rust's shortest round-trip formatting).
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{}{}", Self::HEADER_PREFIX, self.joint);
        let _ = writeln!(s, "a_nm_per_v={}", self.a_nm_per_v);
        let _ = writeln!(s, "b_nm={}", self.b_nm);
        s
    }

    /// Parses [`to_text`](Self::to_text) output; refuses a file for another joint (both ids in the
    /// message), unknown/duplicate/missing keys and non-finite values.
    /// Slopes a loaded calibration may have (Nm/V): positive, as eq. (11)'s 6.53 Nm/V (the
    /// sensor reports the load torque on the gear output as a positive voltage, so a flipped
    /// sign would turn the disturbance observer's compensation into positive feedback), and
    /// within a factor of 2 of it (the paper's sensor and amplifier; another gain needs a new
    /// bound). The ±5 V ADC then spans ±16…65 Nm, around joint B's 10.5 Nm peak
    /// (Kt·e_max/R·γ).
    pub const PLAUSIBLE_SLOPE_NM_PER_V: (f64, f64) = (6.53 / 2.0, 6.53 * 2.0);
    /// Largest |offset| of a loaded calibration (Nm): 10× eq. (11)'s 0.20 Nm, about the arm's
    /// 2.08 Nm backdrive torque.
    pub const MAX_ABS_OFFSET_NM: f64 = 2.0;

    /// Refuses a slope of the wrong sign or outside [`Self::PLAUSIBLE_SLOPE_NM_PER_V`], or an
    /// offset beyond [`Self::MAX_ABS_OFFSET_NM`]; names the value and the bound.
    pub fn check_plausible(&self) -> Result<(), String> {
        let (lo, hi) = Self::PLAUSIBLE_SLOPE_NM_PER_V;
        let a = self.a_nm_per_v;
        if a <= 0.0 {
            return Err(format!(
                "a_nm_per_v = {a}: the slope must be positive (paper 001 eq. 11: τ = 6.53·e + 0.20), the sign is flipped"
            ));
        }
        if !(lo..=hi).contains(&a) {
            return Err(format!("a_nm_per_v = {a} is implausible: expected {lo}..={hi} Nm/V (eq. 11: 6.53 Nm/V)"));
        }
        if self.b_nm.abs() > Self::MAX_ABS_OFFSET_NM {
            return Err(format!(
                "b_nm = {} is implausible: |b| must be at most {} Nm (eq. 11: 0.20 Nm)",
                self.b_nm,
                Self::MAX_ABS_OFFSET_NM
            ));
        }
        Ok(())
    }

    /// Parses [`to_text`](Self::to_text) output; refuses a file for another joint (both ids in the
    /// message), unknown/duplicate/missing keys, non-finite values and an implausible
    /// calibration ([`check_plausible`](Self::check_plausible)).
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, String> {
        let [a, b] =
            parse_kv(text, "torque-sensor calibration", Self::HEADER_PREFIX, ["a_nm_per_v", "b_nm"], expected_joint)?;
        let cal = Self::new(expected_joint, a, b)?;
        cal.check_plausible().map_err(|e| format!("torque-sensor calibration file: {e}"))?;
        Ok(cal)
    }
}

/// Least squares `y = a·x + b` (centred sums), returns `(a, b, rms, max |residual|)`.
fn line_fit(it: impl Iterator<Item = (f64, f64)> + Clone) -> Result<(f64, f64, f64, f64), String> {
    let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
    for (x, y) in it.clone() {
        if !(x.is_finite() && y.is_finite()) {
            return Err(format!("non-finite sample ({x}, {y})"));
        }
        n += 1;
        sx += x;
        sy += y;
    }
    if n < 2 {
        return Err(format!("need at least 2 samples, got {n}"));
    }
    let (mx, my) = (sx / n as f64, sy / n as f64);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (x, y) in it.clone() {
        sxx += (x - mx) * (x - mx);
        sxy += (x - mx) * (y - my);
    }
    if !sxx.is_finite() || sxx <= 1e-24 * (mx * mx + 1.0) * n as f64 {
        return Err("degenerate samples: the measured voltages do not vary".to_string());
    }
    let a = sxy / sxx;
    let b = my - a * mx;
    let (mut ss, mut mr) = (0.0_f64, 0.0_f64);
    for (x, y) in it {
        let r = y - (a * x + b);
        ss += r * r;
        mr = mr.max(r.abs());
    }
    Ok((a, b, (ss / n as f64).sqrt(), mr))
}

// ---------------------------------------------------------------------------------------------
// 4. Friction model (eq. 4)
// ---------------------------------------------------------------------------------------------

/// Kinetic friction model `e_M = E_c·sgn(ω) + E_v·ω` (eq. 4; `E_v` includes the back EMF).
#[derive(Debug, Clone, PartialEq)]
pub struct FrictionModel {
    /// Coulomb part (V).
    pub e_c_v: f64,
    /// Viscous + back-EMF part (V·s/rad).
    pub e_v_vs_per_rad: f64,
    /// Joint id (no whitespace).
    pub joint: String,
}

impl FrictionModel {
    /// Header prefix of the text format.
    pub const HEADER_PREFIX: &'static str = "# backdrive friction model v1 joint=";
    /// A moving threshold above the velocity quantum of one encoder count per 500 µs (6.14 rad/s at
    /// 2048 counts/rev); pass another to [`fit`](Self::fit) if the velocity is measured otherwise.
    pub const DEFAULT_MIN_ABS_OMEGA_RAD_S: f64 = 10.0;

    /// Builds a model, checking the values (finite, valid id).
    pub fn new(joint: &str, e_c_v: f64, e_v_vs_per_rad: f64) -> Result<Self, String> {
        check_joint_id(joint)?;
        if !(e_c_v.is_finite() && e_v_vs_per_rad.is_finite()) {
            return Err(format!("friction model values must be finite, got E_c={e_c_v}, E_v={e_v_vs_per_rad}"));
        }
        Ok(Self { e_c_v, e_v_vs_per_rad, joint: joint.to_string() })
    }

    /// Joint B model of the notes (E_c = 1.8295 V, E_v = 0.030374 V·s/rad).
    pub fn joint_b(joint: &str) -> Result<Self, String> {
        Self::new(joint, E_C_V, E_V_VS_PER_RAD)
    }

    /// Least squares of `e_M = E_c·sgn(ω) + E_v·ω` over `(ω rad/s, e_M V)` samples with
    /// `|ω| > min_abs_omega_rad_s` only (stalled samples carry static friction, not eq. 4).
    /// Needs at least 2 moving samples and a non-singular regression (e.g. both directions, or one
    /// direction at several speeds). Residual statistics in V.
    pub fn fit(joint: &str, samples: &[(f64, f64)], min_abs_omega_rad_s: f64) -> Result<(Self, FitStats), String> {
        if !(min_abs_omega_rad_s.is_finite() && min_abs_omega_rad_s >= 0.0) {
            return Err(format!("moving threshold must be finite and >= 0, got {min_abs_omega_rad_s}"));
        }
        if let Some(s) = samples.iter().find(|s| !(s.0.is_finite() && s.1.is_finite())) {
            return Err(format!("non-finite sample ({}, {})", s.0, s.1));
        }
        let moving = || samples.iter().copied().filter(|s| s.0.abs() > min_abs_omega_rad_s);
        // Normal equations with regressors s = sgn(ω), w = ω (scaled by the RMS speed for conditioning).
        let n = moving().count();
        if n < 2 {
            return Err(format!("need at least 2 moving samples (|omega| > {min_abs_omega_rad_s}), got {n}"));
        }
        let scale = (moving().map(|s| s.0 * s.0).sum::<f64>() / n as f64).sqrt();
        let (mut sss, mut ssw, mut sww, mut sse, mut swe) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (w, e) in moving() {
            let (s, w) = (sgn(w), w / scale);
            sss += s * s;
            ssw += s * w;
            sww += w * w;
            sse += s * e;
            swe += w * e;
        }
        let det = sss * sww - ssw * ssw;
        if !det.is_finite() || det <= 1e-9 * sss * sww {
            return Err("degenerate friction samples: E_c and E_v are not separable (single speed?)".to_string());
        }
        let e_c = (sse * sww - ssw * swe) / det;
        let e_v = (sss * swe - ssw * sse) / det / scale;
        let model = Self::new(joint, e_c, e_v)?;
        let (mut ss, mut mr) = (0.0_f64, 0.0_f64);
        for (w, e) in moving() {
            let r = e - model.voltage(w);
            ss += r * r;
            mr = mr.max(r.abs());
        }
        Ok((
            model,
            FitStats { n_used: n, residual_rms: (ss / n as f64).sqrt(), max_abs_residual: mr, max_hysteresis_nm: None },
        ))
    }

    /// Paper 001 eq. (4), `E_c·sgn(ω) + E_v·ω` (V), unclamped ([`kinetic_friction_voltage`]).
    #[inline]
    pub fn voltage(&self, omega_rad_s: f64) -> f64 {
        kinetic_friction_voltage(self.e_c_v, self.e_v_vs_per_rad, omega_rad_s)
    }

    /// The text file.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{}{}", Self::HEADER_PREFIX, self.joint);
        let _ = writeln!(s, "e_c_v={}", self.e_c_v);
        let _ = writeln!(s, "e_v_vs_per_rad={}", self.e_v_vs_per_rad);
        s
    }

    /// Parses [`to_text`](Self::to_text) output; refuses another joint (both ids in the message).
    /// Refuses a negative Coulomb part or a negative viscous + back-EMF part: eq. (4)'s
    /// feed-forward opposes friction, which dissipates, so both are ≥ 0 (E_v even includes the
    /// back-EMF constant Ke > 0); a negative one would push the motor along its motion.
    pub fn check_plausible(&self) -> Result<(), String> {
        if self.e_c_v < 0.0 {
            return Err(format!("e_c_v = {} V must not be negative (Coulomb friction dissipates)", self.e_c_v));
        }
        if self.e_v_vs_per_rad < 0.0 {
            return Err(format!(
                "e_v_vs_per_rad = {} V·s/rad must not be negative (viscous friction and back-EMF)",
                self.e_v_vs_per_rad
            ));
        }
        Ok(())
    }

    /// Parses [`to_text`](Self::to_text) output (values finite and
    /// [plausible](Self::check_plausible)).
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, String> {
        let [c, v] =
            parse_kv(text, "friction model", Self::HEADER_PREFIX, ["e_c_v", "e_v_vs_per_rad"], expected_joint)?;
        let m = Self::new(expected_joint, c, v)?;
        m.check_plausible().map_err(|e| format!("friction model file: {e}"))?;
        Ok(m)
    }
}

#[cfg(test)]
mod plausibility_tests {
    use super::*;

    fn cal(a: f64, b: f64) -> String {
        TorqueSensorCalibration { a_nm_per_v: a, b_nm: b, joint: "B".into() }.to_text()
    }

    /// Paper 001 eq. (11): τ = 6.53·e + 0.20. A flipped slope, a slope off by 10× and an
    /// offset of 5 Nm are refused, each naming the key, the value and the bound.
    #[test]
    fn a_calibration_with_a_flipped_or_implausible_slope_is_refused() {
        assert!(TorqueSensorCalibration::parse(&cal(6.53, 0.20), "B").is_ok());
        assert!(TorqueSensorCalibration::parse(&cal(6.0, -0.3), "B").is_ok());
        let e = TorqueSensorCalibration::parse(&cal(-6.53, 0.20), "B").unwrap_err();
        assert!(e.contains("a_nm_per_v = -6.53") && e.contains("positive"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(65.3, 0.20), "B").unwrap_err();
        assert!(e.contains("65.3") && e.contains("3.265..=13.06"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(0.653, 0.20), "B").unwrap_err();
        assert!(e.contains("0.653"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(6.53, 5.0), "B").unwrap_err();
        assert!(e.contains("b_nm = 5") && e.contains("2 Nm"), "{e}");
    }

    #[test]
    fn a_friction_model_with_a_negative_part_is_refused() {
        let text = |c: f64, v: f64| FrictionModel { e_c_v: c, e_v_vs_per_rad: v, joint: "B".into() }.to_text();
        assert!(FrictionModel::parse(&text(E_C_V, E_V_VS_PER_RAD), "B").is_ok());
        let e = FrictionModel::parse(&text(-1.83, E_V_VS_PER_RAD), "B").unwrap_err();
        assert!(e.contains("e_c_v = -1.83"), "{e}");
        let e = FrictionModel::parse(&text(E_C_V, -0.03), "B").unwrap_err();
        assert!(e.contains("e_v_vs_per_rad = -0.03"), "{e}");
        let bad = text(E_C_V, E_V_VS_PER_RAD).replace("e_c_v=1.8295", "e_c_v=inf");
        assert!(FrictionModel::parse(&bad, "B").is_err());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ideal FF-compensated motor of eq. (6): `J·θ̈ = (Kt/R)(e_u − Δe_f) + τ_e/γ`, integrated exactly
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

    /// Deterministic Gaussian noise (xorshift64* + Box–Muller).
    struct Noise(u64);

    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
            ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn gauss(&mut self, sigma: f64) -> f64 {
            let (u1, u2) = (self.uniform(), self.uniform());
            sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    fn k_tau() -> f64 {
        R_OHM / (KT_NM_PER_A * GAMMA)
    }

    #[test]
    fn ff_sign_standstill_and_encoder_difference() {
        let mut ff = FrictionFeedForward::joint_b();
        assert_eq!(ff.voltage(0.0), 0.0);
        assert_eq!(ff.voltage(100.0), E_C_V + E_V_VS_PER_RAD * 100.0);
        assert_eq!(ff.voltage(-100.0), -(E_C_V + E_V_VS_PER_RAD * 100.0));
        assert!(ff.voltage(1e-6) > E_C_V && ff.voltage(-1e-6) < -E_C_V);
        assert_eq!(ff.voltage(1e6), E_MAX_V);
        assert_eq!(ff.voltage(-1e6), -E_MAX_V);
        assert_eq!(ff.voltage(f64::NAN), 0.0);
        // First call seeds; standstill gives 0 V (no compensation of static friction, why (b) stalls).
        assert_eq!(ff.update(5.0), 0.0);
        assert_eq!(ff.update(5.0), 0.0);
        assert_eq!(ff.omega(), 0.0);
        // One encoder count (2048/rev) per period: 6.136 rad/s forward.
        let q = 2.0 * std::f64::consts::PI / 2048.0;
        let e = ff.update(5.0 + q);
        assert!((ff.omega() - q / TS_S).abs() < 1e-9);
        assert!((e - (E_C_V + E_V_VS_PER_RAD * q / TS_S)).abs() < 1e-12);
        let e = ff.update(5.0);
        assert!((e + (E_C_V + E_V_VS_PER_RAD * q / TS_S)).abs() < 1e-12);
        assert_eq!(ff.update(f64::NAN), 0.0);
        assert!(ff.update(5.0 + q) > 0.0, "NaN must not corrupt the previous angle");
        ff.reset();
        assert_eq!(ff.update(100.0), 0.0);
        assert!(FrictionFeedForward::new(-1.0, 0.03, TS_S, E_MAX_V).is_err());
        assert!(FrictionFeedForward::new(1.0, 0.03, 0.0, E_MAX_V).is_err());
        let m = FrictionModel::joint_b("B").unwrap();
        assert_eq!(FrictionFeedForward::from_model(&m, TS_S, E_MAX_V).unwrap().model(), (E_C_V, E_V_VS_PER_RAD));
    }

    #[test]
    fn applied_voltage_is_the_clamped_sum() {
        assert_eq!(applied_voltage(1.0, 2.0, 0.5, 12.0), 3.5);
        assert_eq!(applied_voltage(10.0, 2.0, 0.5, 12.0), 12.0);
        assert_eq!(applied_voltage(-10.0, -2.0, -0.5, 12.0), -12.0);
        assert_eq!(applied_voltage(f64::NAN, 2.0, 0.5, 12.0), 0.0);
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

    fn cal_samples() -> Vec<(f64, f64)> {
        (0..41).map(|i| -2.0 + 0.1 * i as f64).map(|t| ((t - 0.20) / 6.53, t)).collect()
    }

    #[test]
    fn calibration_fit_recovers_eq11_noiseless() {
        let (cal, st) = TorqueSensorCalibration::fit("B", &cal_samples()).unwrap();
        assert!((cal.a_nm_per_v - 6.53).abs() < 1e-9, "{}", cal.a_nm_per_v);
        assert!((cal.b_nm - 0.20).abs() < 1e-9, "{}", cal.b_nm);
        assert!(st.residual_rms < 1e-12 && st.n_used == 41 && st.max_hysteresis_nm.is_none());
        assert!((cal.torque_nm(0.1) - 0.853).abs() < 1e-9);
        assert!(TorqueSensorCalibration::fit("B", &[(0.1, 1.0)]).is_err());
        assert!(TorqueSensorCalibration::fit("B", &[(0.1, 1.0), (0.1, 2.0)]).is_err());
        assert!(TorqueSensorCalibration::fit("B", &[(0.1, 1.0), (f64::NAN, 2.0)]).is_err());
        assert!(TorqueSensorCalibration::fit("joint B", &cal_samples()).is_err());
    }

    #[test]
    fn calibration_fit_with_noise_within_one_percent() {
        // Voltage noise 1 mV (≈ 6.5 mNm) and torque noise 5 mNm on 201 samples over ±2 Nm.
        let mut nz = Noise(0x9E37_79B9_7F4A_7C15);
        let s: Vec<(f64, f64)> = (0..201)
            .map(|i| -2.0 + 0.02 * i as f64)
            .map(|t| ((t - 0.20) / 6.53 + nz.gauss(1e-3), t + nz.gauss(5e-3)))
            .collect();
        let (cal, st) = TorqueSensorCalibration::fit("B", &s).unwrap();
        assert!((cal.a_nm_per_v / 6.53 - 1.0).abs() < 0.01, "{}", cal.a_nm_per_v);
        assert!((cal.b_nm / 0.20 - 1.0).abs() < 0.01, "{}", cal.b_nm);
        assert!(st.residual_rms > 3e-3 && st.residual_rms < 2e-2, "{}", st.residual_rms);
    }

    #[test]
    fn calibration_hysteresis_from_branches() {
        // Up branch reads +δ, down branch −δ at the same torques: hysteresis a·2δ = 1e-3 Nm.
        let d = 0.5e-3 / 6.53;
        let mut s = Vec::new();
        for i in 0..21 {
            let t = -1.0 + 0.1 * i as f64;
            s.push(((t - 0.2) / 6.53 + d, t, 1i8));
        }
        for i in (0..21).rev() {
            let t = -1.0 + 0.1 * i as f64;
            s.push(((t - 0.2) / 6.53 - d, t, -1i8));
        }
        s.push((0.0, 0.2, 0));
        let (cal, st) = TorqueSensorCalibration::fit_with_direction("B", &s).unwrap();
        assert!((cal.a_nm_per_v - 6.53).abs() < 1e-4);
        let h = st.max_hysteresis_nm.unwrap();
        assert!((h - 1e-3).abs() < 1e-9, "{h}");
        // Only one branch: no hysteresis figure; bad direction refused.
        let up: Vec<_> = s.iter().copied().filter(|x| x.2 >= 0).collect();
        assert!(TorqueSensorCalibration::fit_with_direction("B", &up).unwrap().1.max_hysteresis_nm.is_none());
        assert!(TorqueSensorCalibration::fit_with_direction("B", &[(0.0, 0.0, 2), (1.0, 1.0, 1)]).is_err());
    }

    #[test]
    fn calibration_file_round_trip_and_joint_refusal() {
        let (cal, _) = TorqueSensorCalibration::fit("B2", &cal_samples()).unwrap();
        let text = cal.to_text();
        assert!(text.starts_with("# backdrive torque-sensor calibration v1 joint=B2\n"), "{text}");
        assert!(text.contains("\na_nm_per_v=") && text.contains("\nb_nm="));
        assert_eq!(TorqueSensorCalibration::parse(&text, "B2").unwrap(), cal);
        let e = TorqueSensorCalibration::parse(&text, "A1").unwrap_err();
        assert!(e.contains("'B2'") && e.contains("'A1'"), "{e}");
        let crlf =
            "# backdrive torque-sensor calibration v1 joint=B\r\n\r\n# comment\r\nb_nm = 0.2\r\na_nm_per_v=6.53\r\n";
        let p = TorqueSensorCalibration::parse(crlf, "B").unwrap();
        assert_eq!((p.a_nm_per_v, p.b_nm), (6.53, 0.2));
        let h = "# backdrive torque-sensor calibration v1 joint=B\n";
        for bad in
            ["", "a_nm_per_v=6.53\nb_nm=0.2\n", "# backdrive friction model v1 joint=B\ne_c_v=1\ne_v_vs_per_rad=0.03\n"]
        {
            assert!(TorqueSensorCalibration::parse(bad, "B").is_err(), "{bad}");
        }
        for body in [
            "a_nm_per_v=6.53\n",
            "a_nm_per_v=6.53\nb_nm=0.2\nb_nm=0.3\n",
            "a_nm_per_v=x\nb_nm=0.2\n",
            "a_nm_per_v=6.53\nb_nm=NaN\n",
            "a_nm_per_v=0\nb_nm=0.2\n",
            "a_nm_per_v=6.53\nb_nm=0.2\nc=1\n",
            "a_nm_per_v 6.53\n",
        ] {
            assert!(TorqueSensorCalibration::parse(&format!("{h}{body}"), "B").is_err(), "{body}");
        }
    }

    #[test]
    fn friction_fit_recovers_plant_model_with_noise() {
        // Plant-like relation: e_M = (R/Kt)(Fc·sgn ω + b·ω) + Ke·ω with the notes' Fc = 0.020 Nm,
        // b = 5e-5 Nm·s/rad, Ke = Kt → E_c = 1.8295 V, E_v = 0.030374 V·s/rad. Noise 50 mV on the
        // voltage, ω from a 2048-count encoder over 2 ms (quantum 1.53 rad/s) plus 1 rad/s noise,
        // and stalled samples (ω = 0, up to the 2.38 V breakaway) that the fit must ignore.
        let (fc, b, ke) = (0.020, 5e-5, KT_NM_PER_A);
        let mut nz = Noise(12345);
        let q = 2.0 * std::f64::consts::PI / 2048.0 / 2e-3;
        let mut s = Vec::new();
        for i in 0..=120 {
            let w_true = 3.0 * i as f64;
            for dir in [1.0, -1.0] {
                let w = dir * w_true;
                let e = (R_OHM / KT_NM_PER_A) * (fc * sgn(w) + b * w) + ke * w + nz.gauss(0.05);
                let w_meas = (w / q).round() * q + nz.gauss(1.0);
                s.push((w_meas, e));
            }
        }
        for i in 0..20 {
            s.push((0.0, dir_stall(i)));
        }
        let (m, st) = FrictionModel::fit("B", &s, FrictionModel::DEFAULT_MIN_ABS_OMEGA_RAD_S).unwrap();
        assert!((m.e_c_v / E_C_V - 1.0).abs() < 0.05, "E_c = {}", m.e_c_v);
        assert!((m.e_v_vs_per_rad / E_V_VS_PER_RAD - 1.0).abs() < 0.05, "E_v = {}", m.e_v_vs_per_rad);
        assert!(st.n_used < s.len() - 20 && st.residual_rms < 0.1, "{st:?}");
        // Noiseless: exact.
        let clean: Vec<_> = (1..50)
            .flat_map(|i| [(5.0 * i as f64, 0.0), (-5.0 * i as f64, 0.0)])
            .map(|(w, _)| (w, E_C_V * sgn(w) + E_V_VS_PER_RAD * w))
            .collect();
        let (m, st) = FrictionModel::fit("B", &clean, 1.0).unwrap();
        assert!((m.e_c_v - E_C_V).abs() < 1e-9 && (m.e_v_vs_per_rad - E_V_VS_PER_RAD).abs() < 1e-12);
        assert!(st.residual_rms < 1e-12);
    }

    fn dir_stall(i: usize) -> f64 {
        let e = 2.38 * i as f64 / 20.0;
        if i.is_multiple_of(2) {
            e
        } else {
            -e
        }
    }

    #[test]
    fn friction_fit_refuses_degenerate_samples() {
        assert!(FrictionModel::fit("B", &[(0.0, 1.0), (0.5, 2.0)], 1.0).is_err());
        // One direction at a single speed: E_c and E_v not separable.
        assert!(FrictionModel::fit("B", &[(50.0, 3.0), (50.0, 3.1)], 1.0).is_err());
        assert!(FrictionModel::fit("B", &[(50.0, 3.0), (f64::NAN, 3.1)], 1.0).is_err());
        assert!(FrictionModel::fit("B", &[(50.0, 3.0), (60.0, 3.3)], -1.0).is_err());
        // One direction at several speeds is identifiable.
        let (m, _) = FrictionModel::fit("B", &[(50.0, 3.0), (100.0, 4.0)], 1.0).unwrap();
        assert!((m.e_c_v - 2.0).abs() < 1e-12 && (m.e_v_vs_per_rad - 0.02).abs() < 1e-14);
    }

    #[test]
    fn friction_file_round_trip_and_joint_refusal() {
        let m = FrictionModel::new("B", 1.8295, 0.030374).unwrap();
        let text = m.to_text();
        assert_eq!(text, "# backdrive friction model v1 joint=B\ne_c_v=1.8295\ne_v_vs_per_rad=0.030374\n");
        assert_eq!(FrictionModel::parse(&text, "B").unwrap(), m);
        let odd = FrictionModel::new("B", 1.0 / 3.0, 1e-300).unwrap();
        assert_eq!(FrictionModel::parse(&odd.to_text(), "B").unwrap(), odd);
        let e = FrictionModel::parse(&text, "A").unwrap_err();
        assert!(e.contains("'B'") && e.contains("'A'"), "{e}");
        assert!(FrictionModel::parse(&TorqueSensorCalibration::paper_001("B").unwrap().to_text(), "B").is_err());
        assert!(FrictionModel::parse("# backdrive friction model v1 joint=B\ne_c_v=1\n", "B").is_err());
        assert!(
            FrictionModel::parse("# backdrive friction model v1 joint=\ne_c_v=1\ne_v_vs_per_rad=0.03\n", "").is_err()
        );
    }
}
