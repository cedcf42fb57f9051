//! Paper 001 eq. (11): the linear torque-sensor calibration `τ = a·e_meas + b` the estimator
//! applies; its plausible ranges are the one table of `backdrive_config::plausible`. Its fit (IV.B, Fig. 8) and its TOML file are
//! `backdrive-ident`'s ([`backdrive_ident::fit_torque_sensor_with_direction`],
//! [`TorqueSensorCalibrationFile`]).

use super::*;
use backdrive_ident::TorqueSensorCalibrationFile;

/// Linear torque-sensor calibration `τ = a·e_meas + b` (paper 001 eq. 11: a = 6.53 Nm/V, b = 0.20 Nm).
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
    /// Builds a calibration, checking the values (`a` finite and non-zero, `b` finite, valid id).
    pub fn new(joint: &str, a_nm_per_v: f64, b_nm: f64) -> Result<Self, JointBError> {
        check_joint_id(joint)?;
        if !(a_nm_per_v.is_finite() && a_nm_per_v != 0.0) {
            return Err(JointBError::CalibrationSlope { value: a_nm_per_v });
        }
        if !b_nm.is_finite() {
            return Err(JointBError::CalibrationOffset { value: b_nm });
        }
        Ok(Self { a_nm_per_v, b_nm, joint: joint.to_string() })
    }

    /// Paper 001, eq. (11).
    pub fn paper_001(joint: &str) -> Result<Self, JointBError> {
        Self::new(joint, 6.53, 0.20)
    }

    /// Paper 001 eq. (11), `τ_est = h⁻¹(e_meas) = a·e_meas + b` (Nm; the paper's a = 6.53,
    /// b = 0.20), the shared [`backdrive_types::torque_sensor::calibrated_torque_nm`]. O(1), no
    /// allocation.
    #[inline]
    pub fn torque_nm(&self, e_meas_v: f64) -> f64 {
        backdrive_types::torque_sensor::calibrated_torque_nm(self.a_nm_per_v, self.b_nm, e_meas_v)
    }

    /// The calibration of a file (checked as [`new`](Self::new) does, not for plausibility).
    pub fn from_file(file: &TorqueSensorCalibrationFile) -> Result<Self, JointBError> {
        Self::new(&file.joint, file.a_nm_per_v, file.b_nm)
    }

    /// The file of this calibration.
    pub fn to_file(&self) -> TorqueSensorCalibrationFile {
        TorqueSensorCalibrationFile::new(&self.joint, self.a_nm_per_v, self.b_nm)
    }

    /// The TOML file ([`TorqueSensorCalibrationFile::to_toml`]).
    pub fn to_toml(&self) -> String {
        self.to_file().to_toml()
    }

    /// Parses the TOML file for `cfg`'s joint
    /// ([`TorqueSensorCalibrationFile::from_toml_plausible`]: unknown, missing or mistyped
    /// keys, another version or joint, non-finite values and a coefficient outside its
    /// plausible range of `backdrive_config::plausible` (a flipped slope, one off by more than
    /// 2× eq. (11)'s, a larger offset) are refused naming the key, its line, the value and the
    /// bound).
    pub fn parse(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, JointBError> {
        let file =
            TorqueSensorCalibrationFile::from_toml_plausible(text, cfg).map_err(|e| JointBError::File(Box::new(e)))?;
        Self::from_file(&file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use backdrive_ident::Problem;

    fn cal(a: f64, b: f64) -> String {
        TorqueSensorCalibration { a_nm_per_v: a, b_nm: b, joint: "B".into() }.to_toml()
    }

    /// The configuration of a joint `joint` (the plausible ranges are the defaults').
    fn cfg(joint: &str) -> backdrive_config::LaunchConfig {
        let mut c = backdrive_config::LaunchConfig::default();
        c.joint.id = joint.into();
        c
    }

    /// Paper 001 eq. (11): τ = 6.53·e + 0.20. A flipped slope, a slope off by 10× and an
    /// offset of 5 Nm are refused, each naming the key, the value and the bound.
    #[test]
    fn a_calibration_with_a_flipped_or_implausible_slope_is_refused() {
        let b = cfg("B");
        assert!(TorqueSensorCalibration::parse(&cal(6.53, 0.20), &b).is_ok());
        assert!(TorqueSensorCalibration::parse(&cal(6.0, -0.3), &b).is_ok());
        let e = TorqueSensorCalibration::parse(&cal(-6.53, 0.20), &b).unwrap_err();
        assert!(
            matches!(&e, JointBError::File(f) if f.key.as_deref() == Some("a_nm_per_v") && f.line == Some(4)
                && matches!(&f.problem, Problem::Implausible(i) if i.value == -6.53)),
            "{e:?}"
        );
        let e = e.to_string();
        assert!(e.contains("a_nm_per_v = -6.53") && e.contains("positive"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(65.3, 0.20), &b).unwrap_err().to_string();
        assert!(e.contains("65.3") && e.contains("3.265 ..= 13.06"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(0.653, 0.20), &b).unwrap_err().to_string();
        assert!(e.contains("0.653"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(6.53, 5.0), &b).unwrap_err().to_string();
        assert!(e.contains("b_nm = 5") && e.contains("±2 Nm"), "{e}");
    }

    #[test]
    fn the_nominal_calibration_is_eq11() {
        let c = TorqueSensorCalibration::paper_001("B").unwrap();
        // 6.53·0.1 + 0.20 = 0.853 Nm.
        assert!((c.torque_nm(0.1) - 0.853).abs() < 1e-12);
        assert!(TorqueSensorCalibration::new("B", 0.0, 0.2).is_err());
        assert!(TorqueSensorCalibration::new("joint B", 6.53, 0.2).is_err());
    }

    #[test]
    fn calibration_file_round_trip_and_joint_refusal() {
        let c = TorqueSensorCalibration::new("B2", 6.53 + 1e-9, 0.2 - 1.0 / 3.0 * 1e-3).unwrap();
        let text = c.to_toml();
        assert!(text.contains("\nversion = 1\njoint = \"B2\"\na_nm_per_v = "), "{text}");
        assert_eq!(TorqueSensorCalibration::parse(&text, &cfg("B2")).unwrap(), c);
        let e = TorqueSensorCalibration::parse(&text, &cfg("A1")).unwrap_err();
        assert!(
            matches!(&e, JointBError::File(f) if f.line == Some(3) && matches!(&f.problem,
                Problem::WrongJoint { file_joint, expected_joint } if file_joint == "B2" && expected_joint == "A1")),
            "{e:?}"
        );
        let e = e.to_string();
        assert!(e.contains("'B2'") && e.contains("'A1'") && e.contains("line 3"), "{e}");
        let crlf = "# comment\r\nversion = 1\r\njoint = \"B\"\r\n\r\nb_nm = 0.2\r\na_nm_per_v = 6.53\r\n";
        let p = TorqueSensorCalibration::parse(crlf, &cfg("B")).unwrap();
        assert_eq!((p.a_nm_per_v, p.b_nm), (6.53, 0.2));
        let h = "version = 1\njoint = \"B\"\n";
        let friction = "version = 1\njoint = \"B\"\ne_c_v = 1\ne_v_vs_per_rad = 0.03\n";
        for bad in ["", "a_nm_per_v = 6.53\nb_nm = 0.2\n", friction] {
            assert!(TorqueSensorCalibration::parse(bad, &cfg("B")).is_err(), "{bad}");
        }
        for body in [
            "a_nm_per_v = 6.53\n",
            "a_nm_per_v = 6.53\nb_nm = 0.2\nb_nm = 0.3\n",
            "a_nm_per_v = x\nb_nm = 0.2\n",
            "a_nm_per_v = 6.53\nb_nm = nan\n",
            "a_nm_per_v = 0\nb_nm = 0.2\n",
            "a_nm_per_v = 6.53\nb_nm = 0.2\nc = 1\n",
            "a_nm_per_v 6.53\n",
        ] {
            assert!(TorqueSensorCalibration::parse(&format!("{h}{body}"), &cfg("B")).is_err(), "{body}");
        }
        // An unknown key is named with its line.
        let e = TorqueSensorCalibration::parse(&format!("{h}a_nm_per_v = 6.53\nb_nm = 0.2\nc = 1\n"), &cfg("B"))
            .unwrap_err();
        let e = e.to_string();
        assert!(e.contains("line 5") && e.contains("`c`"), "{e}");
    }
}
