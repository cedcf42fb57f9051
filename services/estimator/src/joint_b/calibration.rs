//! Paper 001 eq. (11): the linear torque-sensor calibration `τ = a·e_meas + b`, its fit with
//! hysteresis (IV.B, Fig. 8) and its text file.

use super::*;
use std::fmt::Write as _;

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
    /// Header prefix of the text format.
    pub const HEADER_PREFIX: &'static str = "# backdrive torque-sensor calibration v1 joint=";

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

    /// Least squares `τ = a·e + b` over `(e_meas V, known torque Nm)`; at least 2 samples with
    /// distinct voltages. Returns the calibration and the residual statistics (no hysteresis).
    pub fn fit(joint: &str, samples: &[(f64, f64)]) -> Result<(Self, FitStats), JointBError> {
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
    pub fn fit_with_direction(joint: &str, samples: &[(f64, f64, i8)]) -> Result<(Self, FitStats), JointBError> {
        if let Some(&(_, _, d)) = samples.iter().find(|s| !matches!(s.2, -1..=1)) {
            return Err(JointBError::Direction { value: d });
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

    /// Paper 001 eq. (11), `τ_est = h⁻¹(e_meas) = a·e_meas + b` (Nm; the paper's a = 6.53,
    /// b = 0.20), the shared [`backdrive_types::torque_sensor::calibrated_torque_nm`]. O(1), no
    /// allocation.
    #[inline]
    pub fn torque_nm(&self, e_meas_v: f64) -> f64 {
        backdrive_types::torque_sensor::calibrated_torque_nm(self.a_nm_per_v, self.b_nm, e_meas_v)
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
    /// Slopes a loaded calibration may have (Nm/V): positive, as paper 001 eq. (11)'s 6.53 Nm/V (the
    /// sensor reports the load torque on the gear output as a positive voltage, so a flipped
    /// sign would turn the disturbance observer's compensation into positive feedback), and
    /// within a factor of 2 of it (the paper's sensor and amplifier; another gain needs a new
    /// bound). The ±5 V ADC then spans ±16…65 Nm, around joint B's 10.5 Nm peak
    /// (Kt·e_max/R·γ).
    pub const PLAUSIBLE_SLOPE_NM_PER_V: (f64, f64) = (6.53 / 2.0, 6.53 * 2.0);
    /// Largest |offset| of a loaded calibration (Nm): 10× paper 001 eq. (11)'s 0.20 Nm, about the arm's
    /// 2.08 Nm backdrive torque.
    pub const MAX_ABS_OFFSET_NM: f64 = 2.0;

    /// Refuses a slope of the wrong sign or outside [`Self::PLAUSIBLE_SLOPE_NM_PER_V`], or an
    /// offset beyond [`Self::MAX_ABS_OFFSET_NM`]; names the value and the bound.
    pub fn check_plausible(&self) -> Result<(), JointBError> {
        let (lo, hi) = Self::PLAUSIBLE_SLOPE_NM_PER_V;
        let a = self.a_nm_per_v;
        if a <= 0.0 {
            return Err(JointBError::SlopeSign { a_nm_per_v: a });
        }
        if !(lo..=hi).contains(&a) {
            return Err(JointBError::SlopeRange { a_nm_per_v: a, lo, hi });
        }
        if self.b_nm.abs() > Self::MAX_ABS_OFFSET_NM {
            return Err(JointBError::OffsetRange { b_nm: self.b_nm, max: Self::MAX_ABS_OFFSET_NM });
        }
        Ok(())
    }

    /// Parses [`to_text`](Self::to_text) output; refuses a file for another joint (both ids in the
    /// message), unknown/duplicate/missing keys, non-finite values and an implausible
    /// calibration ([`check_plausible`](Self::check_plausible)).
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, JointBError> {
        const WHAT: &str = "torque-sensor calibration";
        let [a, b] = parse_kv(text, WHAT, Self::HEADER_PREFIX, ["a_nm_per_v", "b_nm"], expected_joint)?;
        let cal = Self::new(expected_joint, a, b)?;
        cal.check_plausible().map_err(|e| JointBError::ImplausibleFile { what: WHAT, error: Box::new(e) })?;
        Ok(cal)
    }
}

/// Least squares `y = a·x + b` (centred sums), returns `(a, b, rms, max |residual|)`.
fn line_fit(it: impl Iterator<Item = (f64, f64)> + Clone) -> Result<(f64, f64, f64, f64), JointBError> {
    let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
    for (x, y) in it.clone() {
        if !(x.is_finite() && y.is_finite()) {
            return Err(JointBError::NonFiniteSample { x, y });
        }
        n += 1;
        sx += x;
        sy += y;
    }
    if n < 2 {
        return Err(JointBError::TooFewSamples { got: n });
    }
    let (mx, my) = (sx / n as f64, sy / n as f64);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (x, y) in it.clone() {
        sxx += (x - mx) * (x - mx);
        sxy += (x - mx) * (y - my);
    }
    if !sxx.is_finite() || sxx <= 1e-24 * (mx * mx + 1.0) * n as f64 {
        return Err(JointBError::DegenerateVoltages);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::joint_b::test_noise::Noise;

    fn cal(a: f64, b: f64) -> String {
        TorqueSensorCalibration { a_nm_per_v: a, b_nm: b, joint: "B".into() }.to_text()
    }

    /// Paper 001 eq. (11): τ = 6.53·e + 0.20. A flipped slope, a slope off by 10× and an
    /// offset of 5 Nm are refused, each naming the key, the value and the bound.
    #[test]
    fn a_calibration_with_a_flipped_or_implausible_slope_is_refused() {
        assert!(TorqueSensorCalibration::parse(&cal(6.53, 0.20), "B").is_ok());
        assert!(TorqueSensorCalibration::parse(&cal(6.0, -0.3), "B").is_ok());
        assert_eq!(
            TorqueSensorCalibration::parse(&cal(-6.53, 0.20), "B").unwrap_err(),
            JointBError::ImplausibleFile {
                what: "torque-sensor calibration",
                error: Box::new(JointBError::SlopeSign { a_nm_per_v: -6.53 })
            }
        );
        let e = TorqueSensorCalibration::parse(&cal(-6.53, 0.20), "B").unwrap_err().to_string();
        assert!(e.contains("a_nm_per_v = -6.53") && e.contains("positive"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(65.3, 0.20), "B").unwrap_err().to_string();
        assert!(e.contains("65.3") && e.contains("3.265..=13.06"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(0.653, 0.20), "B").unwrap_err().to_string();
        assert!(e.contains("0.653"), "{e}");
        let e = TorqueSensorCalibration::parse(&cal(6.53, 5.0), "B").unwrap_err().to_string();
        assert!(e.contains("b_nm = 5") && e.contains("2 Nm"), "{e}");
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
        assert!(matches!(
            TorqueSensorCalibration::parse(&text, "A1").unwrap_err(),
            JointBError::WrongJoint { file_joint, expected_joint, .. } if file_joint == "B2" && expected_joint == "A1"
        ));
        let e = TorqueSensorCalibration::parse(&text, "A1").unwrap_err().to_string();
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
}
