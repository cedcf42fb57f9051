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

// Paper 001 eq. (4): feed-forward compensator and friction model; eq. (8): the DOB;
// eq. (11): the torque-sensor calibration. Each module keeps its tests.
mod calibration;
mod dob;
mod friction;

pub use calibration::TorqueSensorCalibration;
pub use dob::{dob_coefficients, residual_friction_voltage, DisturbanceObserver, DobConfig};
pub use friction::{FrictionFeedForward, FrictionModel};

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

/// The voltage to apply: `clamp(e_c + ê_f + Δê_f, ±e_max)`, the input of paper 001 Fig. 3
/// whose loop gives paper 001 eq. (9), `Jn·θ̈_M = (Kt/R)(e_u − Δe_f + Δê_f) + τ_e/γ`: the control voltage
/// `e_c`, the feed-forward `ê_f` (paper 001 eq. 4) and the DOB's `Δê_f` (eq. 8). A non-finite sum gives 0 V.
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

/// Deterministic Gaussian noise for the fit tests (xorshift64* + Box–Muller).
#[cfg(test)]
mod test_noise {
    pub(crate) struct Noise(pub(crate) u64);

    impl Noise {
        pub(crate) fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
            ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        pub(crate) fn gauss(&mut self, sigma: f64) -> f64 {
            let (u1, u2) = (self.uniform(), self.uniform());
            sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn applied_voltage_is_the_clamped_sum() {
        assert_eq!(applied_voltage(1.0, 2.0, 0.5, 12.0), 3.5);
        assert_eq!(applied_voltage(10.0, 2.0, 0.5, 12.0), 12.0);
        assert_eq!(applied_voltage(-10.0, -2.0, -0.5, 12.0), -12.0);
        assert_eq!(applied_voltage(f64::NAN, 2.0, 0.5, 12.0), 0.0);
    }
}
