//! Joint B (paper 001): feed-forward kinetic-friction compensation (Fig. 2, eq. 4), the
//! disturbance observer with an external-torque sensor (Fig. 3, eq. 6–9, read as in the reading
//! notes, items 2–5, 8, 9), the torque-sensor calibration (eq. 11) and the identified friction
//! model (eq. 4). Their fits and TOML files are the offline `backdrive-ident`'s.
//!
//! The per-cycle functions ([`FrictionFeedForward::update`],
//! [`FrictionFeedForward::voltage`], [`DisturbanceObserver::update`], [`applied_voltage`],
//! [`TorqueSensorCalibration::torque_nm`], snapshot/restore) are O(1), do not allocate and do not
//! panic. Reading the files allocates and is done once at start-up.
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

/// Why a paper 001 component refused its parameters, or a file (calibration, friction model)
/// its content. `what` names the file kind ("torque-sensor calibration", "friction model").
#[derive(Debug, Clone, PartialEq)]
pub enum JointBError {
    /// A parameter that must be finite and > 0.
    NotPositive { name: &'static str, value: f64 },
    /// A friction feed-forward coefficient that must be finite and ≥ 0 (`E_c`, `E_v`).
    Negative { name: &'static str, value: f64 },
    /// The DOB's sensor sign is not ±1.
    SensorSign { value: f64 },
    /// The joint id is empty or has whitespace.
    InvalidJointId { joint: String },
    /// The calibration slope is not finite and non-zero.
    CalibrationSlope { value: f64 },
    /// The calibration offset is not finite.
    CalibrationOffset { value: f64 },
    /// The friction model's values are not finite.
    FrictionNotFinite { e_c_v: f64, e_v_vs_per_rad: f64 },
    /// A file that is not a valid, plausible calibration or model for the joint (TOML, keys,
    /// version, joint, finite values, the plausible ranges of `backdrive_config::plausible`:
    /// the key, its line, the value and the bound are named).
    File(Box<backdrive_ident::FileError>),
}

impl std::fmt::Display for JointBError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use JointBError as E;
        match self {
            E::NotPositive { name, value } => write!(f, "{name} must be finite and > 0, got {value}"),
            E::Negative { name, value } => write!(f, "{name} must be finite and >= 0, got {value}"),
            E::SensorSign { value } => write!(f, "sensor_sign must be +1 or -1, got {value}"),
            E::InvalidJointId { joint } => {
                write!(f, "invalid joint id '{joint}' (must be non-empty, without whitespace)")
            }
            E::CalibrationSlope { value } => write!(f, "calibration slope must be finite and non-zero, got {value}"),
            E::CalibrationOffset { value } => write!(f, "calibration offset must be finite, got {value}"),
            E::FrictionNotFinite { e_c_v, e_v_vs_per_rad } => {
                write!(f, "friction model values must be finite, got E_c={e_c_v}, E_v={e_v_vs_per_rad}")
            }
            E::File(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for JointBError {}

fn check_pos(name: &'static str, x: f64) -> Result<(), JointBError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(JointBError::NotPositive { name, value: x })
    }
}

fn check_joint_id(joint: &str) -> Result<(), JointBError> {
    if joint.is_empty() || joint.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(JointBError::InvalidJointId { joint: joint.to_string() });
    }
    Ok(())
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
