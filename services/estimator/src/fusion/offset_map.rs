//! The calibrated joint-angle-dependent torque offset of the Torque Encoder (paper 000 II.E,
//! Exp. 2, Fig. 7), its fit from a calibration sweep and its text file. The fusion subtracts
//! it from its output ([`super::TorqueEncoderFusion`]).

/// Largest number of points of a [`TorqueOffsetMap`] (bounds the lookup to ≤ 11 comparisons).
pub const MAX_MAP_POINTS: usize = 1024;
/// First words of the header line of the map file format.
pub const MAP_HEADER_PREFIX: &str = "# backdrive torque-offset map";
/// Version of the map file format written by [`TorqueOffsetMap::to_text`].
pub const MAP_FORMAT_VERSION: &str = "v1";
/// Optional column-name line of the map format.
const MAP_COLUMNS: &str = "theta_l_rad,offset_nm";
/// A loaded map's entries may reach at most this fraction of the Torque Encoder's range
/// (`sensor.max_abs_tau_t_nm`): 10 % = 20 Nm of 200 Nm, ten times the ±2 Nm joint-angle offset
/// the paper measured (paper 000 II.E, Exp. 2). A larger entry is a broken calibration, and
/// subtracting it would saturate the motor through the torque loop.
pub const MAX_MAP_OFFSET_FRACTION_OF_RANGE: f64 = 0.1;

/// A calibrated joint-angle-dependent torque offset (paper 000 II.E, Exp. 2, Fig. 7).
///
/// Text format (v1), one record per line, `#` lines after the header are comments:
///
/// ```text
/// # backdrive torque-offset map v1 joint=<id> points=<n>
/// theta_l_rad,offset_nm            (optional column-name line)
/// <theta_l_rad>,<offset_nm>        (n lines, θ_L strictly increasing, finite)
/// ```
///
/// `<id>` is 1–64 characters of `[A-Za-z0-9_.-]`; `1 ≤ n ≤` [`MAX_MAP_POINTS`].
#[derive(Debug, Clone, PartialEq)]
pub struct TorqueOffsetMap {
    joint: String,
    points: Vec<(f64, f64)>,
}

fn check_joint_id(joint: &str) -> Result<(), String> {
    let ok = !joint.is_empty()
        && joint.len() <= 64
        && joint.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'));
    if ok {
        Ok(())
    } else {
        Err(format!("torque-offset map: invalid joint id {joint:?} (1-64 of [A-Za-z0-9_.-])"))
    }
}

/// Shortest text that parses back to exactly `x`.
fn fmt_f64(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-4..1e6).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

impl TorqueOffsetMap {
    /// A map from points (θ_L strictly increasing, all finite, 1..=MAX_MAP_POINTS).
    pub fn from_points(joint: &str, points: Vec<(f64, f64)>) -> Result<Self, String> {
        check_joint_id(joint)?;
        if points.is_empty() || points.len() > MAX_MAP_POINTS {
            return Err(format!(
                "torque-offset map for joint '{joint}': {} points, expected 1..={MAX_MAP_POINTS}",
                points.len()
            ));
        }
        for (i, &(th, off)) in points.iter().enumerate() {
            if !th.is_finite() || !off.is_finite() {
                return Err(format!("torque-offset map for joint '{joint}': point {i} is not finite ({th}, {off})"));
            }
            if i > 0 && th <= points[i - 1].0 {
                return Err(format!(
                    "torque-offset map for joint '{joint}': theta_l_rad not strictly increasing \
                     at point {i} ({} then {th})",
                    points[i - 1].0
                ));
            }
        }
        Ok(TorqueOffsetMap { joint: joint.to_string(), points })
    }

    /// Parses the text format; refuses a map made for another joint than `expected_joint`.
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, String> {
        Self::parse_bounded(text, expected_joint, f64::INFINITY)
    }

    /// As [`parse`](Self::parse), and refuses an entry with |offset_nm| > `max_abs_offset_nm`,
    /// naming its line, its value and the bound (no other file content is echoed).
    pub fn parse_bounded(text: &str, expected_joint: &str, max_abs_offset_nm: f64) -> Result<Self, String> {
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines.next().ok_or("torque-offset map: empty text")?;
        let header = header.trim();
        let rest = header
            .strip_prefix(MAP_HEADER_PREFIX)
            .ok_or_else(|| format!("torque-offset map: first line must start with '{MAP_HEADER_PREFIX}'"))?;
        let mut tokens = rest.split_whitespace();
        match tokens.next() {
            Some(MAP_FORMAT_VERSION) => {}
            other => {
                return Err(format!(
                    "torque-offset map: unsupported format version {other:?}, expected \
                     '{MAP_FORMAT_VERSION}'"
                ))
            }
        }
        let (mut joint, mut n_points) = (None, None);
        for tok in tokens {
            match tok.split_once('=') {
                Some(("joint", v)) if joint.is_none() => joint = Some(v),
                Some(("points", v)) if n_points.is_none() => {
                    n_points = Some(
                        v.parse::<usize>()
                            .map_err(|_| format!("torque-offset map: invalid points count {v:?} in header"))?,
                    )
                }
                _ => return Err(format!("torque-offset map: unexpected header field {tok:?}")),
            }
        }
        let joint = joint.ok_or("torque-offset map: header has no joint=<id>")?;
        check_joint_id(joint)?;
        if joint != expected_joint {
            return Err(format!(
                "torque-offset map is for joint '{joint}', but this estimator is for joint \
                 '{expected_joint}'"
            ));
        }
        let n_points = n_points.ok_or("torque-offset map: header has no points=<n>")?;
        if n_points == 0 || n_points > MAX_MAP_POINTS {
            return Err(format!("torque-offset map: points={n_points} in header, expected 1..={MAX_MAP_POINTS}"));
        }
        let mut points = Vec::with_capacity(n_points);
        for (i, line) in lines {
            let line = line.trim();
            if line.starts_with('#') || (points.is_empty() && line == MAP_COLUMNS) {
                continue;
            }
            let parsed = line
                .split_once(',')
                .and_then(|(a, b)| Some((a.trim().parse::<f64>().ok()?, b.trim().parse::<f64>().ok()?)));
            let Some(pt) = parsed else {
                return Err(format!("torque-offset map: line {}: expected '<theta_l_rad>,<offset_nm>'", i + 1));
            };
            if pt.1.is_finite() && pt.1.abs() > max_abs_offset_nm {
                return Err(format!(
                    "torque-offset map: line {}: offset_nm {} is beyond the plausibility bound ±{max_abs_offset_nm} Nm",
                    i + 1,
                    pt.1
                ));
            }
            if points.len() == n_points {
                return Err(format!("torque-offset map: more data lines than points={n_points} (line {})", i + 1));
            }
            points.push(pt);
        }
        if points.len() != n_points {
            return Err(format!("torque-offset map: header says points={n_points}, found {} data lines", points.len()));
        }
        Self::from_points(joint, points)
    }

    /// Reads and parses a map file (see [`parse_bounded`](Self::parse_bounded)); errors start
    /// with the file's path.
    pub fn load_file(path: &std::path::Path, expected_joint: &str, max_abs_offset_nm: f64) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("torque-offset map {}: {e}", path.display()))?;
        Self::parse_bounded(&text, expected_joint, max_abs_offset_nm).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// The plausibility bound of a loaded map's entries for a Torque Encoder of range
    /// `max_abs_tau_t_nm` (Nm): [`MAX_MAP_OFFSET_FRACTION_OF_RANGE`] of it.
    pub fn plausible_bound_nm(max_abs_tau_t_nm: f64) -> f64 {
        MAX_MAP_OFFSET_FRACTION_OF_RANGE * max_abs_tau_t_nm
    }

    /// The text format; parses back to an identical map.
    pub fn to_text(&self) -> String {
        let mut s =
            format!("{MAP_HEADER_PREFIX} {MAP_FORMAT_VERSION} joint={} points={}\n", self.joint, self.points.len());
        for &(th, off) in &self.points {
            s.push_str(&fmt_f64(th));
            s.push(',');
            s.push_str(&fmt_f64(off));
            s.push('\n');
        }
        s
    }

    /// Offset at `theta_l_rad`, Nm: linear interpolation, clamped to the end values outside
    /// the calibrated range, 0 for NaN. Allocation-free, ≤ 11 comparisons.
    pub fn offset_nm(&self, theta_l_rad: f64) -> f64 {
        let pts = &self.points[..];
        let (Some(first), Some(last)) = (pts.first(), pts.last()) else {
            return 0.0;
        };
        if theta_l_rad.is_nan() {
            return 0.0;
        }
        if theta_l_rad <= first.0 {
            return first.1;
        }
        if theta_l_rad >= last.0 {
            return last.1;
        }
        // first.0 < θ < last.0, so 1 ≤ i ≤ len − 1.
        let i = pts.partition_point(|p| p.0 <= theta_l_rad);
        let (a, b) = (pts[i - 1], pts[i]);
        let w = (theta_l_rad - a.0) / (b.0 - a.0);
        a.1 + w * (b.1 - a.1)
    }

    /// The joint this map was calibrated for.
    pub fn joint(&self) -> &str {
        &self.joint
    }

    /// The map's points `(theta_l_rad, offset_nm)`.
    pub fn points(&self) -> &[(f64, f64)] {
        &self.points
    }

    /// Fits a map to a calibration sweep: samples `(θ_L, measured τ_t, ideal gravity torque at
    /// θ_L)`, offset = measured − ideal, averaged over `bins` equal-width bins of θ_L spanning
    /// the samples; each point sits at the mean θ_L of its bin's samples; empty bins are left
    /// out. Sweep slowly and equally in both directions so the hysteresis averages out.
    pub fn fit(joint: &str, samples: &[(f64, f64, f64)], bins: usize) -> Result<Self, String> {
        check_joint_id(joint)?;
        if samples.is_empty() {
            return Err(format!("torque-offset map fit for joint '{joint}': no samples"));
        }
        if bins == 0 || bins > MAX_MAP_POINTS {
            return Err(format!(
                "torque-offset map fit for joint '{joint}': bins={bins}, expected 1..={MAX_MAP_POINTS}"
            ));
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, &(th, meas, ideal)) in samples.iter().enumerate() {
            if !th.is_finite() || !meas.is_finite() || !ideal.is_finite() {
                return Err(format!(
                    "torque-offset map fit for joint '{joint}': sample {i} is not finite \
                     ({th}, {meas}, {ideal})"
                ));
            }
            lo = lo.min(th);
            hi = hi.max(th);
        }
        let width = (hi - lo) / bins as f64;
        // (Σθ, Σoffset, n) per bin.
        let mut acc = vec![(0.0f64, 0.0f64, 0u64); bins];
        for &(th, meas, ideal) in samples {
            let k = if width > 0.0 { (((th - lo) / width) as usize).min(bins - 1) } else { 0 };
            acc[k].0 += th;
            acc[k].1 += meas - ideal;
            acc[k].2 += 1;
        }
        let mut points: Vec<(f64, f64)> = Vec::with_capacity(bins);
        for &(s_th, s_off, n) in acc.iter().filter(|a| a.2 > 0) {
            let th = s_th / n as f64;
            // Means of disjoint bins increase; guard against rounding making two equal.
            if points.last().is_some_and(|p| th <= p.0) {
                continue;
            }
            points.push((th, s_off / n as f64));
        }
        Self::from_points(joint, points)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_round_trips_interpolates_and_refuses_another_joint() {
        let pts = vec![(-1.0, 0.5), (0.0, -0.25), (0.1, 1.0 / 3.0), (2.0, 1e-7)];
        let m = TorqueOffsetMap::from_points("A", pts.clone()).unwrap();
        let text = m.to_text();
        assert!(text.starts_with("# backdrive torque-offset map v1 joint=A points=4\n"), "{text}");
        let back = TorqueOffsetMap::parse(&text, "A").unwrap();
        assert_eq!(back, m);
        assert_eq!(back.points(), &pts[..]);
        assert_eq!(m.offset_nm(-5.0), 0.5);
        assert_eq!(m.offset_nm(9.0), 1e-7);
        assert_eq!(m.offset_nm(f64::NEG_INFINITY), 0.5);
        assert_eq!(m.offset_nm(f64::NAN), 0.0);
        assert!((m.offset_nm(-0.5) - 0.125).abs() < 1e-12);
        assert!((m.offset_nm(0.0) + 0.25).abs() < 1e-12);
        assert!((m.offset_nm(0.05) - (-0.25 + 0.5 * (1.0 / 3.0 + 0.25))).abs() < 1e-12);
        let err = TorqueOffsetMap::parse(&text, "B").unwrap_err();
        assert!(err.contains("'A'") && err.contains("'B'"), "{err}");
        // Column line, comments, CRLF and blank lines are accepted.
        let t2 = "# backdrive torque-offset map v1 joint=J-1 points=2\r\ntheta_l_rad,offset_nm\r\n# c\n\n0,1\n1, 3\n";
        let m2 = TorqueOffsetMap::parse(t2, "J-1").unwrap();
        assert_eq!(m2.offset_nm(0.5), 2.0);
        // Malformed maps are refused with a reason.
        for bad in [
            "",
            "joint=A points=1\n0,0\n",
            "# backdrive torque-offset map v2 joint=A points=1\n0,0\n",
            "# backdrive torque-offset map v1 points=1\n0,0\n",
            "# backdrive torque-offset map v1 joint=A\n0,0\n",
            "# backdrive torque-offset map v1 joint=A points=2\n0,0\n",
            "# backdrive torque-offset map v1 joint=A points=1\n0,0\n1,1\n",
            "# backdrive torque-offset map v1 joint=A points=2\n1,0\n0,1\n",
            "# backdrive torque-offset map v1 joint=A points=1\n0,NaN\n",
            "# backdrive torque-offset map v1 joint=A points=1\n0;0\n",
            "# backdrive torque-offset map v1 joint=A points=0\n",
            "# backdrive torque-offset map v1 joint=A points=1 extra=1\n0,0\n",
        ] {
            assert!(TorqueOffsetMap::parse(bad, "A").is_err(), "accepted {bad:?}");
        }
        assert!(TorqueOffsetMap::from_points("a b", vec![(0.0, 0.0)]).is_err());
    }

    /// A map entry of 1e6 Nm (5000× the sensor's range) is refused with the line, the value
    /// and the bound 10 % × 200 Nm = 20 Nm; no other content of the file is echoed. 2 Nm (the
    /// paper's offset, II.E) is accepted.
    #[test]
    fn a_loaded_map_refuses_implausible_offsets_naming_line_and_bound() {
        let bound = TorqueOffsetMap::plausible_bound_nm(200.0);
        assert!((bound - 20.0).abs() < 1e-12, "{bound}");
        let text = "# backdrive torque-offset map v1 joint=joint-a points=3\ntheta_l_rad,offset_nm\n\
                    -1.0,2.0\n0.0,1000000\n1.0,-2.0\n";
        let e = TorqueOffsetMap::parse_bounded(text, "joint-a", bound).unwrap_err();
        assert!(e.contains("line 4"), "{e}");
        assert!(e.contains("1000000") && e.contains("±20 Nm"), "{e}");
        assert!(!e.contains("0.0,"), "echoes the line: {e}");
        let neg = text.replace("0.0,1000000", "0.0,-20.5");
        assert!(TorqueOffsetMap::parse_bounded(&neg, "joint-a", bound).unwrap_err().contains("-20.5"));
        let ok = text.replace("0.0,1000000", "0.0,2.0");
        assert_eq!(TorqueOffsetMap::parse_bounded(&ok, "joint-a", bound).unwrap().points().len(), 3);
        // The file loader names the file.
        let dir = std::env::temp_dir().join(format!("backdrive-map-bound-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.map");
        std::fs::write(&p, text).unwrap();
        let e = TorqueOffsetMap::load_file(&p, "joint-a", bound).unwrap_err();
        assert!(e.starts_with(&p.display().to_string()) && e.contains("line 4"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
