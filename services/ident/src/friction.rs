//! Paper 001 eq. (4): the kinetic friction model `e_M = E_c·sgn(ω) + E_v·ω` (E_v includes the
//! back EMF), its least-squares fit from the duty sweep of IV.A (Fig. 7), and its TOML file.

use crate::file::{self, FileError, Locator};
use crate::lsq::{least_squares, FitError, FitStats};
use backdrive_types::kinetic_friction::sgn;
use serde::{Deserialize, Serialize};

/// A moving threshold above the velocity quantum of one encoder count per 500 µs (6.14 rad/s
/// at 2048 counts/rev); pass another to [`fit_friction`] if the velocity is measured otherwise.
pub const DEFAULT_MIN_ABS_OMEGA_RAD_S: f64 = 10.0;

/// The friction model file (`backdrive identify friction`, `joint_b.friction_model`):
///
/// ```toml
/// # backdrive friction model (paper 001 eq. 4: e_m_v = e_c_v * sgn(omega) + e_v_vs_per_rad * omega_rad_s)
/// version = 1
/// joint = "joint-b"
/// e_c_v = 1.8295
/// e_v_vs_per_rad = 0.030374
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrictionModelFile {
    /// [`file::FORMAT_VERSION`].
    pub version: u32,
    /// The joint the model was identified on.
    pub joint: String,
    /// Coulomb part `E_c` (V).
    pub e_c_v: f64,
    /// Viscous + back-EMF part `E_v` (V·s/rad).
    pub e_v_vs_per_rad: f64,
}

impl FrictionModelFile {
    /// File kind named in errors.
    pub const WHAT: &'static str = "friction model";
    const COMMENT: &'static str =
        "backdrive friction model (paper 001 eq. 4: e_m_v = e_c_v * sgn(omega) + e_v_vs_per_rad * omega_rad_s)";

    /// A file of the current version.
    pub fn new(joint: &str, e_c_v: f64, e_v_vs_per_rad: f64) -> Self {
        Self { version: file::FORMAT_VERSION, joint: joint.to_string(), e_c_v, e_v_vs_per_rad }
    }

    /// The TOML text.
    pub fn to_toml(&self) -> String {
        file::to_toml(Self::COMMENT, self)
    }

    /// The `launch.toml` key that names this file (its rules in [`backdrive_config::plausible`]).
    pub const CONFIG_KEY: &'static str = "joint_b.friction_model";

    /// Parses [`to_toml`](Self::to_toml) output (as
    /// [`TorqueSensorCalibrationFile::from_toml`](crate::TorqueSensorCalibrationFile::from_toml)).
    pub fn from_toml(text: &str, expected_joint: &str) -> Result<Self, FileError> {
        let f: Self = file::from_toml(text, Self::WHAT)?;
        let at = Locator { text, what: Self::WHAT };
        at.check_header(f.version, &f.joint, expected_joint)?;
        at.check_finite("e_c_v", f.e_c_v)?;
        at.check_finite("e_v_vs_per_rad", f.e_v_vs_per_rad)?;
        Ok(f)
    }

    /// As [`from_toml`](Self::from_toml) for `cfg`'s joint, and both parts within their
    /// plausible ranges for `cfg` ([`backdrive_config::plausible`]: E_c at most half the
    /// supply, E_v at one encoder count per period likewise): what a loader calls.
    pub fn from_toml_plausible(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, FileError> {
        let f = Self::from_toml(text, &cfg.joint.id)?;
        let at = Locator { text, what: Self::WHAT };
        for (key, value) in [("e_c_v", f.e_c_v), ("e_v_vs_per_rad", f.e_v_vs_per_rad)] {
            at.check_plausible(cfg, Self::CONFIG_KEY, key, (key, None), value)?;
        }
        Ok(f)
    }
}

/// Least squares of paper 001 eq. (4) over `(ω rad/s, e_M V)` samples with
/// `|ω| > min_abs_omega_rad_s` only (stalled samples carry static friction, not eq. 4):
/// [`least_squares`] with regressors `[sgn ω, ω]`. Needs at least 2 moving samples and
/// separable regressors (both directions, or one direction at several speeds). Residuals in V.
pub fn fit_friction(
    joint: &str,
    samples: &[(f64, f64)],
    min_abs_omega_rad_s: f64,
) -> Result<(FrictionModelFile, FitStats), FitError> {
    if !file::is_valid_joint_id(joint) {
        return Err(FitError::InvalidJointId { joint: joint.to_string() });
    }
    if !(min_abs_omega_rad_s.is_finite() && min_abs_omega_rad_s >= 0.0) {
        return Err(FitError::MovingThreshold { value: min_abs_omega_rad_s });
    }
    if let Some(index) = samples.iter().position(|s| !(s.0.is_finite() && s.1.is_finite())) {
        return Err(FitError::NonFiniteSample { index });
    }
    let moving: Vec<(f64, f64)> = samples.iter().copied().filter(|s| s.0.abs() > min_abs_omega_rad_s).collect();
    if moving.len() < 2 {
        return Err(FitError::TooFewMoving { threshold_rad_s: min_abs_omega_rad_s, got: moving.len() });
    }
    let rows: Vec<[f64; 2]> = moving.iter().map(|&(w, _)| [sgn(w), w]).collect();
    let e: Vec<f64> = moving.iter().map(|&(_, e)| e).collect();
    let fit = least_squares(&rows, &e).map_err(|e| match e {
        FitError::Singular { .. } => FitError::DegenerateFriction,
        e => e,
    })?;
    let [e_c_v, e_v_vs_per_rad] = fit.coefs;
    Ok((FrictionModelFile::new(joint, e_c_v, e_v_vs_per_rad), fit.stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::file::Problem;
    use crate::test_noise::Noise;

    // Joint B's motor (paper 001 Table I) and the notes' FF model.
    const R_OHM: f64 = 2.36;
    const KT_NM_PER_A: f64 = 2.58e-2;
    const E_C_V: f64 = 1.8295;
    const E_V_VS_PER_RAD: f64 = 0.030374;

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
            let e = 2.38 * i as f64 / 20.0;
            s.push((0.0, if i % 2 == 0 { e } else { -e }));
        }
        let (m, st) = fit_friction("B", &s, DEFAULT_MIN_ABS_OMEGA_RAD_S).unwrap();
        assert!((m.e_c_v / E_C_V - 1.0).abs() < 0.05, "E_c = {}", m.e_c_v);
        assert!((m.e_v_vs_per_rad / E_V_VS_PER_RAD - 1.0).abs() < 0.05, "E_v = {}", m.e_v_vs_per_rad);
        assert!(st.n_used < s.len() - 20 && st.residual_rms < 0.1, "{st:?}");
        // Noiseless: exact.
        let clean: Vec<_> = (1..50)
            .flat_map(|i| [5.0 * i as f64, -5.0 * i as f64])
            .map(|w| (w, E_C_V * sgn(w) + E_V_VS_PER_RAD * w))
            .collect();
        let (m, st) = fit_friction("B", &clean, 1.0).unwrap();
        assert!((m.e_c_v - E_C_V).abs() < 1e-9 && (m.e_v_vs_per_rad - E_V_VS_PER_RAD).abs() < 1e-12);
        assert!(st.residual_rms < 1e-12);
    }

    #[test]
    fn friction_fit_refuses_degenerate_samples() {
        assert!(matches!(
            fit_friction("B", &[(0.0, 1.0), (0.5, 2.0)], 1.0),
            Err(FitError::TooFewMoving { got: 0, .. })
        ));
        // One direction at a single speed: E_c and E_v not separable.
        assert_eq!(fit_friction("B", &[(50.0, 3.0), (50.0, 3.1)], 1.0).unwrap_err(), FitError::DegenerateFriction);
        assert!(fit_friction("B", &[(50.0, 3.0), (f64::NAN, 3.1)], 1.0).is_err());
        assert!(fit_friction("B", &[(50.0, 3.0), (60.0, 3.3)], -1.0).is_err());
        // One direction at several speeds is identifiable: 3 = E_c + 50·E_v, 4 = E_c + 100·E_v.
        let (m, _) = fit_friction("B", &[(50.0, 3.0), (100.0, 4.0)], 1.0).unwrap();
        assert!((m.e_c_v - 2.0).abs() < 1e-12 && (m.e_v_vs_per_rad - 0.02).abs() < 1e-14, "{m:?}");
    }

    #[test]
    fn friction_file_round_trips_and_refuses_another_joint() {
        let m = FrictionModelFile::new("B", 1.8295, 0.030374);
        let text = m.to_toml();
        assert!(text.ends_with("version = 1\njoint = \"B\"\ne_c_v = 1.8295\ne_v_vs_per_rad = 0.030374\n"), "{text}");
        assert_eq!(FrictionModelFile::from_toml(&text, "B").unwrap(), m);
        let odd = FrictionModelFile::new("B", 1.0 / 3.0, 1e-300);
        assert!(odd.to_toml().ends_with("e_c_v = 0.3333333333333333\ne_v_vs_per_rad = 1e-300\n"), "{}", odd.to_toml());
        assert_eq!(FrictionModelFile::from_toml(&odd.to_toml(), "B").unwrap(), odd);
        let e = FrictionModelFile::from_toml(&text, "A").unwrap_err();
        assert!(
            matches!(&e.problem, Problem::WrongJoint { file_joint, expected_joint } if file_joint == "B" && expected_joint == "A")
        );
        assert!(e.to_string().contains("'B'") && e.to_string().contains("'A'"), "{e}");
        // A calibration file is not a friction model: its first unknown key is named.
        let cal = crate::TorqueSensorCalibrationFile::new("B", 6.53, 0.2).to_toml();
        let e = FrictionModelFile::from_toml(&cal, "B").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("a_nm_per_v"), Some(4)), "{e}");
        assert!(FrictionModelFile::from_toml("version = 1\njoint = \"B\"\ne_c_v = 1\n", "B").is_err());
        let e = FrictionModelFile::from_toml("version = 1\njoint = \"\"\ne_c_v = 1\ne_v_vs_per_rad = 0.03\n", "")
            .unwrap_err();
        assert!(matches!(e.problem, Problem::InvalidJointId { .. }), "{e}");
        let inf = text.replace("e_c_v = 1.8295", "e_c_v = inf");
        let e = FrictionModelFile::from_toml(&inf, "B").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("e_c_v"), Some(4)), "{e}");
    }
}
