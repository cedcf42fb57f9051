//! Paper 001 eq. (11): the optical torque sensor's linear calibration `τ = a·e_meas + b`, its
//! least-squares fit with the hysteresis of IV.B (Fig. 8), and its TOML file.

use crate::file::{self, FileError, Locator};
use crate::lsq::{least_squares, FitError, FitStats};
use serde::{Deserialize, Serialize};

/// The torque-sensor calibration file (`backdrive calibrate torque-sensor`,
/// `joint_b.torque_calibration`):
///
/// ```toml
/// # backdrive torque-sensor calibration (paper 001 eq. 11: tau_nm = a_nm_per_v * e_meas_v + b_nm)
/// version = 1
/// joint = "joint-b"
/// a_nm_per_v = 6.53
/// b_nm = 0.2
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueSensorCalibrationFile {
    /// [`file::FORMAT_VERSION`].
    pub version: u32,
    /// The joint the calibration was made for.
    pub joint: String,
    /// Slope `a` of eq. (11) (Nm/V; the paper's 6.53).
    pub a_nm_per_v: f64,
    /// Offset `b` of eq. (11) (Nm; the paper's 0.20).
    pub b_nm: f64,
}

impl TorqueSensorCalibrationFile {
    /// File kind named in errors.
    pub const WHAT: &'static str = "torque-sensor calibration";
    const COMMENT: &'static str =
        "backdrive torque-sensor calibration (paper 001 eq. 11: tau_nm = a_nm_per_v * e_meas_v + b_nm)";

    /// A file of the current version.
    pub fn new(joint: &str, a_nm_per_v: f64, b_nm: f64) -> Self {
        Self { version: file::FORMAT_VERSION, joint: joint.to_string(), a_nm_per_v, b_nm }
    }

    /// The TOML text (values in Rust's shortest round-trip form).
    pub fn to_toml(&self) -> String {
        file::to_toml(Self::COMMENT, self)
    }

    /// The `launch.toml` key that names this file (its rules in [`backdrive_config::plausible`]).
    pub const CONFIG_KEY: &'static str = "joint_b.torque_calibration";

    /// Parses [`to_toml`](Self::to_toml) output: refuses unknown, missing or mistyped keys,
    /// another `version`, a file for another joint than `expected_joint` and non-finite
    /// values, naming the key and its line. Plausibility is
    /// [`from_toml_plausible`](Self::from_toml_plausible)'s.
    pub fn from_toml(text: &str, expected_joint: &str) -> Result<Self, FileError> {
        let f: Self = file::from_toml(text, Self::WHAT)?;
        let at = Locator { text, what: Self::WHAT };
        at.check_header(f.version, &f.joint, expected_joint)?;
        at.check_finite("a_nm_per_v", f.a_nm_per_v)?;
        at.check_finite("b_nm", f.b_nm)?;
        Ok(f)
    }

    /// As [`from_toml`](Self::from_toml) for `cfg`'s joint, and every coefficient within its
    /// plausible range for `cfg` ([`backdrive_config::plausible`]): what a loader calls.
    pub fn from_toml_plausible(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, FileError> {
        let f = Self::from_toml(text, &cfg.joint.id)?;
        let at = Locator { text, what: Self::WHAT };
        for (key, value) in [("a_nm_per_v", f.a_nm_per_v), ("b_nm", f.b_nm)] {
            at.check_plausible(cfg, Self::CONFIG_KEY, key, (key, None), value)?;
        }
        Ok(f)
    }
}

/// A calibration fit: the file to write, the residuals (Nm) and, with directions, the
/// hysteresis.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFit {
    pub calibration: TorqueSensorCalibrationFile,
    pub stats: FitStats,
    /// Largest `|a|·|mean e_up − mean e_down|` over the torque levels met on both branches
    /// (Nm, paper 001 IV.B Fig. 8); `None` without directions or without a level on both.
    pub max_hysteresis_nm: Option<f64>,
}

/// Least squares of paper 001 eq. (11), `τ = a·e_meas + b`, over `(e_meas V, known τ Nm)`
/// samples ([`least_squares`] with regressors `[e_meas, 1]`); at least 2 samples with distinct
/// voltages.
pub fn fit_torque_sensor(joint: &str, samples: &[(f64, f64)]) -> Result<CalibrationFit, FitError> {
    if !file::is_valid_joint_id(joint) {
        return Err(FitError::InvalidJointId { joint: joint.to_string() });
    }
    let rows: Vec<[f64; 2]> = samples.iter().map(|&(e, _)| [e, 1.0]).collect();
    let tau: Vec<f64> = samples.iter().map(|&(_, t)| t).collect();
    let fit = least_squares(&rows, &tau).map_err(|e| match e {
        FitError::Singular { .. } => FitError::DegenerateVoltages,
        e => e,
    })?;
    let [a, b] = fit.coefs;
    if !(a.is_finite() && a != 0.0) {
        return Err(FitError::CalibrationSlope { a_nm_per_v: a });
    }
    Ok(CalibrationFit {
        calibration: TorqueSensorCalibrationFile::new(joint, a, b),
        stats: fit.stats,
        max_hysteresis_nm: None,
    })
}

/// As [`fit_torque_sensor`] over `(e_meas, τ, direction)` with direction +1 (torque
/// increasing, up branch), −1 (down branch) or 0 (unknown: used in the fit, not for
/// hysteresis). Torque levels are equal within `1e-9·max(1, max|τ|)` Nm.
pub fn fit_torque_sensor_with_direction(joint: &str, samples: &[(f64, f64, i8)]) -> Result<CalibrationFit, FitError> {
    if let Some((index, s)) = samples.iter().enumerate().find(|(_, s)| !matches!(s.2, -1..=1)) {
        return Err(FitError::Direction { index, value: s.2 });
    }
    let plain: Vec<(f64, f64)> = samples.iter().map(|&(e, t, _)| (e, t)).collect();
    let mut fit = fit_torque_sensor(joint, &plain)?;
    let mut dirs: Vec<(f64, f64, i8)> = samples.iter().copied().filter(|s| s.2 != 0).collect();
    dirs.sort_by(|x, y| x.1.total_cmp(&y.1));
    let tol = 1e-9 * dirs.iter().fold(1.0_f64, |m, s| m.max(s.1.abs()));
    let a = fit.calibration.a_nm_per_v;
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
            let h = a.abs() * (su / nu as f64 - sd / nd as f64).abs();
            best = Some(best.map_or(h, |b: f64| b.max(h)));
        }
        i = j;
    }
    fit.max_hysteresis_nm = best;
    Ok(fit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::file::Problem;
    use crate::test_noise::Noise;

    fn cal_samples() -> Vec<(f64, f64)> {
        (0..41).map(|i| -2.0 + 0.1 * i as f64).map(|t| ((t - 0.20) / 6.53, t)).collect()
    }

    /// Paper 001 eq. (11): samples on τ = 6.53·e + 0.20 give back a = 6.53, b = 0.20.
    #[test]
    fn calibration_fit_recovers_eq11_noiseless() {
        let f = fit_torque_sensor("B", &cal_samples()).unwrap();
        let c = &f.calibration;
        assert!((c.a_nm_per_v - 6.53).abs() < 1e-9, "{}", c.a_nm_per_v);
        assert!((c.b_nm - 0.20).abs() < 1e-9, "{}", c.b_nm);
        assert!(f.stats.residual_rms < 1e-12 && f.stats.n_used == 41 && f.max_hysteresis_nm.is_none());
        assert!(fit_torque_sensor("B", &[(0.1, 1.0)]).is_err());
        assert_eq!(fit_torque_sensor("B", &[(0.1, 1.0), (0.1, 2.0)]).unwrap_err(), FitError::DegenerateVoltages);
        assert!(fit_torque_sensor("B", &[(0.1, 1.0), (f64::NAN, 2.0)]).is_err());
        assert!(fit_torque_sensor("joint B", &cal_samples()).is_err());
    }

    #[test]
    fn calibration_fit_with_noise_within_one_percent() {
        // Voltage noise 1 mV (≈ 6.5 mNm) and torque noise 5 mNm on 201 samples over ±2 Nm.
        let mut nz = Noise(0x9E37_79B9_7F4A_7C15);
        let s: Vec<(f64, f64)> = (0..201)
            .map(|i| -2.0 + 0.02 * i as f64)
            .map(|t| ((t - 0.20) / 6.53 + nz.gauss(1e-3), t + nz.gauss(5e-3)))
            .collect();
        let f = fit_torque_sensor("B", &s).unwrap();
        assert!((f.calibration.a_nm_per_v / 6.53 - 1.0).abs() < 0.01, "{}", f.calibration.a_nm_per_v);
        assert!((f.calibration.b_nm / 0.20 - 1.0).abs() < 0.01, "{}", f.calibration.b_nm);
        assert!(f.stats.residual_rms > 3e-3 && f.stats.residual_rms < 2e-2, "{}", f.stats.residual_rms);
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
        let f = fit_torque_sensor_with_direction("B", &s).unwrap();
        assert!((f.calibration.a_nm_per_v - 6.53).abs() < 1e-4);
        let h = f.max_hysteresis_nm.unwrap();
        assert!((h - 1e-3).abs() < 1e-9, "{h}");
        // Only one branch: no hysteresis figure; bad direction refused.
        let up: Vec<_> = s.iter().copied().filter(|x| x.2 >= 0).collect();
        assert!(fit_torque_sensor_with_direction("B", &up).unwrap().max_hysteresis_nm.is_none());
        assert_eq!(
            fit_torque_sensor_with_direction("B", &[(0.0, 0.0, 2), (1.0, 1.0, 1)]).unwrap_err(),
            FitError::Direction { index: 0, value: 2 }
        );
    }

    #[test]
    fn calibration_file_round_trips() {
        let f = TorqueSensorCalibrationFile::new("B2", 6.53, 1.0 / 3.0);
        let text = f.to_toml();
        assert_eq!(
            text,
            "# backdrive torque-sensor calibration (paper 001 eq. 11: tau_nm = a_nm_per_v * e_meas_v + b_nm)\n\
             version = 1\njoint = \"B2\"\na_nm_per_v = 6.53\nb_nm = 0.3333333333333333\n"
        );
        assert_eq!(TorqueSensorCalibrationFile::from_toml(&text, "B2").unwrap(), f);
        let tiny = TorqueSensorCalibrationFile::new("B", 1e-300, -1e300);
        assert_eq!(TorqueSensorCalibrationFile::from_toml(&tiny.to_toml(), "B").unwrap(), tiny);
        // Integers are numbers too; CRLF and comments are TOML.
        let hand = "# c\r\nversion = 1\r\njoint = \"B\"\r\n\r\nb_nm = 0  # none\r\na_nm_per_v = 6\r\n";
        assert_eq!(
            TorqueSensorCalibrationFile::from_toml(hand, "B").unwrap(),
            TorqueSensorCalibrationFile::new("B", 6.0, 0.0)
        );
    }

    #[test]
    fn a_wrong_joint_an_unknown_key_or_a_bad_value_names_key_and_line() {
        let text = TorqueSensorCalibrationFile::new("B2", 6.53, 0.2).to_toml();
        let e = TorqueSensorCalibrationFile::from_toml(&text, "A1").unwrap_err();
        assert_eq!(
            e,
            FileError {
                what: "torque-sensor calibration",
                key: Some("joint".into()),
                line: Some(3),
                problem: Problem::WrongJoint { file_joint: "B2".into(), expected_joint: "A1".into() },
            }
        );
        let s = e.to_string();
        assert!(
            s.starts_with("torque-sensor calibration: line 3: `joint`:") && s.contains("'B2'") && s.contains("'A1'"),
            "{s}"
        );

        let unknown = format!("{text}c_nm = 1\n");
        let e = TorqueSensorCalibrationFile::from_toml(&unknown, "B2").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("c_nm"), Some(6)), "{e}");
        assert!(e.to_string().contains("unknown field `c_nm`"), "{e}");

        let mistyped = text.replace("a_nm_per_v = 6.53", "a_nm_per_v = \"six\"");
        let e = TorqueSensorCalibrationFile::from_toml(&mistyped, "B2").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("a_nm_per_v"), Some(4)), "{e}");
        assert!(!e.to_string().contains('\n'), "one line, no file text: {e}");

        let nan = text.replace("b_nm = 0.2", "b_nm = nan");
        let e = TorqueSensorCalibrationFile::from_toml(&nan, "B2").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("b_nm"), Some(5)), "{e}");
        assert!(matches!(e.problem, Problem::NotFinite { value } if value.is_nan()), "{e}");

        let missing = text.replace("b_nm = 0.2\n", "");
        let e = TorqueSensorCalibrationFile::from_toml(&missing, "B2").unwrap_err();
        assert!(e.to_string().contains("missing field `b_nm`") && e.key.as_deref() == Some("b_nm"), "{e}");
        let v2 = text.replace("version = 1", "version = 2");
        let e = TorqueSensorCalibrationFile::from_toml(&v2, "B2").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line, e.problem), (Some("version"), Some(2), Problem::Version { found: 2 }));
        for bad in
            ["", "a_nm_per_v=6.53\nb_nm=0.2\n", "version = 1\njoint = \"B2\"\ne_c_v = 1\ne_v_vs_per_rad = 0.03\n"]
        {
            assert!(TorqueSensorCalibrationFile::from_toml(bad, "B2").is_err(), "{bad}");
        }
    }
}
