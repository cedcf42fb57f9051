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

/// Why a torque-offset map was refused: built from points, parsed from its text, or fitted.
#[derive(Debug, Clone, PartialEq)]
pub enum OffsetMapError {
    /// The joint id is not 1–64 of `[A-Za-z0-9_.-]`.
    InvalidJointId { joint: String },
    /// Not 1..=[`MAX_MAP_POINTS`] points.
    PointCount { joint: String, count: usize },
    /// Point `index` is not finite.
    PointNotFinite { joint: String, index: usize, theta_l_rad: f64, offset_nm: f64 },
    /// θ_L of point `index` is not above the previous one's.
    NotIncreasing { joint: String, index: usize, previous_rad: f64, theta_l_rad: f64 },
    /// The text has no non-blank line.
    Empty,
    /// The first line does not start with [`MAP_HEADER_PREFIX`].
    NoHeader,
    /// The header's format version is not [`MAP_FORMAT_VERSION`] (`None`: missing).
    Version { found: Option<String> },
    /// The header's `points=` is not a number.
    PointsField { value: String },
    /// A header field other than one `joint=` and one `points=`.
    HeaderField { field: String },
    /// The header has no `joint=<id>`.
    NoJoint,
    /// The map was made for `file_joint`, not for this estimator's `expected_joint`.
    WrongJoint { file_joint: String, expected_joint: String },
    /// The header has no `points=<n>`.
    NoPoints,
    /// The header's `points=` is not 1..=[`MAX_MAP_POINTS`].
    HeaderPoints { points: usize },
    /// Data line `line` (1-based) is not `<theta_l_rad>,<offset_nm>`.
    Line { line: usize },
    /// Data line `line` has |offset_nm| above the plausibility bound.
    OutOfBounds { line: usize, value: f64, bound: f64 },
    /// More data lines than the header's `points=`; `line` is the first one too many.
    TooManyLines { points: usize, line: usize },
    /// Fewer data lines than the header's `points=`.
    TooFewLines { points: usize, found: usize },
    /// A fit was given no samples.
    FitNoSamples { joint: String },
    /// A fit was asked for a bin count outside 1..=[`MAX_MAP_POINTS`].
    FitBins { joint: String, bins: usize },
    /// Sample `index` of a fit is not finite.
    FitNotFinite { joint: String, index: usize, theta_l_rad: f64, measured_nm: f64, ideal_nm: f64 },
}

impl std::fmt::Display for OffsetMapError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use OffsetMapError as E;
        match self {
            E::InvalidJointId { joint } => {
                write!(f, "torque-offset map: invalid joint id {joint:?} (1-64 of [A-Za-z0-9_.-])")
            }
            E::PointCount { joint, count } => {
                write!(f, "torque-offset map for joint '{joint}': {count} points, expected 1..={MAX_MAP_POINTS}")
            }
            E::PointNotFinite { joint, index, theta_l_rad, offset_nm } => write!(
                f,
                "torque-offset map for joint '{joint}': point {index} is not finite ({theta_l_rad}, {offset_nm})"
            ),
            E::NotIncreasing { joint, index, previous_rad, theta_l_rad } => write!(
                f,
                "torque-offset map for joint '{joint}': theta_l_rad not strictly increasing \
                 at point {index} ({previous_rad} then {theta_l_rad})"
            ),
            E::Empty => write!(f, "torque-offset map: empty text"),
            E::NoHeader => write!(f, "torque-offset map: first line must start with '{MAP_HEADER_PREFIX}'"),
            E::Version { found } => {
                write!(f, "torque-offset map: unsupported format version {found:?}, expected '{MAP_FORMAT_VERSION}'")
            }
            E::PointsField { value } => write!(f, "torque-offset map: invalid points count {value:?} in header"),
            E::HeaderField { field } => write!(f, "torque-offset map: unexpected header field {field:?}"),
            E::NoJoint => write!(f, "torque-offset map: header has no joint=<id>"),
            E::WrongJoint { file_joint, expected_joint } => write!(
                f,
                "torque-offset map is for joint '{file_joint}', but this estimator is for joint '{expected_joint}'"
            ),
            E::NoPoints => write!(f, "torque-offset map: header has no points=<n>"),
            E::HeaderPoints { points } => {
                write!(f, "torque-offset map: points={points} in header, expected 1..={MAX_MAP_POINTS}")
            }
            E::Line { line } => write!(f, "torque-offset map: line {line}: expected '<theta_l_rad>,<offset_nm>'"),
            E::OutOfBounds { line, value, bound } => write!(
                f,
                "torque-offset map: line {line}: offset_nm {value} is beyond the plausibility bound ±{bound} Nm"
            ),
            E::TooManyLines { points, line } => {
                write!(f, "torque-offset map: more data lines than points={points} (line {line})")
            }
            E::TooFewLines { points, found } => {
                write!(f, "torque-offset map: header says points={points}, found {found} data lines")
            }
            E::FitNoSamples { joint } => write!(f, "torque-offset map fit for joint '{joint}': no samples"),
            E::FitBins { joint, bins } => {
                write!(f, "torque-offset map fit for joint '{joint}': bins={bins}, expected 1..={MAX_MAP_POINTS}")
            }
            E::FitNotFinite { joint, index, theta_l_rad, measured_nm, ideal_nm } => write!(
                f,
                "torque-offset map fit for joint '{joint}': sample {index} is not finite \
                 ({theta_l_rad}, {measured_nm}, {ideal_nm})"
            ),
        }
    }
}

impl std::error::Error for OffsetMapError {}

/// Why [`TorqueOffsetMap::load_file`] refused a map file; the text starts with its path.
#[derive(Debug)]
pub enum LoadMapError {
    /// The file could not be read.
    Read { path: std::path::PathBuf, error: std::io::Error },
    /// The file is not a valid, plausible map for the joint.
    Map { path: std::path::PathBuf, error: OffsetMapError },
}

impl std::fmt::Display for LoadMapError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LoadMapError::Read { path, error } => write!(f, "torque-offset map {}: {error}", path.display()),
            LoadMapError::Map { path, error } => write!(f, "{}: {error}", path.display()),
        }
    }
}

impl std::error::Error for LoadMapError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LoadMapError::Read { error, .. } => Some(error),
            LoadMapError::Map { error, .. } => Some(error),
        }
    }
}

fn check_joint_id(joint: &str) -> Result<(), OffsetMapError> {
    let ok = !joint.is_empty()
        && joint.len() <= 64
        && joint.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'));
    if ok {
        Ok(())
    } else {
        Err(OffsetMapError::InvalidJointId { joint: joint.to_string() })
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
    pub fn from_points(joint: &str, points: Vec<(f64, f64)>) -> Result<Self, OffsetMapError> {
        check_joint_id(joint)?;
        if points.is_empty() || points.len() > MAX_MAP_POINTS {
            return Err(OffsetMapError::PointCount { joint: joint.to_string(), count: points.len() });
        }
        for (i, &(th, off)) in points.iter().enumerate() {
            if !th.is_finite() || !off.is_finite() {
                return Err(OffsetMapError::PointNotFinite {
                    joint: joint.to_string(),
                    index: i,
                    theta_l_rad: th,
                    offset_nm: off,
                });
            }
            if i > 0 && th <= points[i - 1].0 {
                return Err(OffsetMapError::NotIncreasing {
                    joint: joint.to_string(),
                    index: i,
                    previous_rad: points[i - 1].0,
                    theta_l_rad: th,
                });
            }
        }
        Ok(TorqueOffsetMap { joint: joint.to_string(), points })
    }

    /// Parses the text format; refuses a map made for another joint than `expected_joint`.
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, OffsetMapError> {
        Self::parse_bounded(text, expected_joint, f64::INFINITY)
    }

    /// As [`parse`](Self::parse), and refuses an entry with |offset_nm| > `max_abs_offset_nm`,
    /// naming its line, its value and the bound (no other file content is echoed).
    pub fn parse_bounded(text: &str, expected_joint: &str, max_abs_offset_nm: f64) -> Result<Self, OffsetMapError> {
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines.next().ok_or(OffsetMapError::Empty)?;
        let header = header.trim();
        let rest = header.strip_prefix(MAP_HEADER_PREFIX).ok_or(OffsetMapError::NoHeader)?;
        let mut tokens = rest.split_whitespace();
        match tokens.next() {
            Some(MAP_FORMAT_VERSION) => {}
            other => return Err(OffsetMapError::Version { found: other.map(str::to_string) }),
        }
        let (mut joint, mut n_points) = (None, None);
        for tok in tokens {
            match tok.split_once('=') {
                Some(("joint", v)) if joint.is_none() => joint = Some(v),
                Some(("points", v)) if n_points.is_none() => {
                    n_points =
                        Some(v.parse::<usize>().map_err(|_| OffsetMapError::PointsField { value: v.to_string() })?)
                }
                _ => return Err(OffsetMapError::HeaderField { field: tok.to_string() }),
            }
        }
        let joint = joint.ok_or(OffsetMapError::NoJoint)?;
        check_joint_id(joint)?;
        if joint != expected_joint {
            return Err(OffsetMapError::WrongJoint {
                file_joint: joint.to_string(),
                expected_joint: expected_joint.to_string(),
            });
        }
        let n_points = n_points.ok_or(OffsetMapError::NoPoints)?;
        if n_points == 0 || n_points > MAX_MAP_POINTS {
            return Err(OffsetMapError::HeaderPoints { points: n_points });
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
                return Err(OffsetMapError::Line { line: i + 1 });
            };
            if pt.1.is_finite() && pt.1.abs() > max_abs_offset_nm {
                return Err(OffsetMapError::OutOfBounds { line: i + 1, value: pt.1, bound: max_abs_offset_nm });
            }
            if points.len() == n_points {
                return Err(OffsetMapError::TooManyLines { points: n_points, line: i + 1 });
            }
            points.push(pt);
        }
        if points.len() != n_points {
            return Err(OffsetMapError::TooFewLines { points: n_points, found: points.len() });
        }
        Self::from_points(joint, points)
    }

    /// Reads and parses a map file (see [`parse_bounded`](Self::parse_bounded)); errors start
    /// with the file's path.
    pub fn load_file(
        path: &std::path::Path,
        expected_joint: &str,
        max_abs_offset_nm: f64,
    ) -> Result<Self, LoadMapError> {
        let text =
            std::fs::read_to_string(path).map_err(|error| LoadMapError::Read { path: path.to_path_buf(), error })?;
        Self::parse_bounded(&text, expected_joint, max_abs_offset_nm)
            .map_err(|error| LoadMapError::Map { path: path.to_path_buf(), error })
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
    pub fn fit(joint: &str, samples: &[(f64, f64, f64)], bins: usize) -> Result<Self, OffsetMapError> {
        check_joint_id(joint)?;
        if samples.is_empty() {
            return Err(OffsetMapError::FitNoSamples { joint: joint.to_string() });
        }
        if bins == 0 || bins > MAX_MAP_POINTS {
            return Err(OffsetMapError::FitBins { joint: joint.to_string(), bins });
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, &(th, meas, ideal)) in samples.iter().enumerate() {
            if !th.is_finite() || !meas.is_finite() || !ideal.is_finite() {
                return Err(OffsetMapError::FitNotFinite {
                    joint: joint.to_string(),
                    index: i,
                    theta_l_rad: th,
                    measured_nm: meas,
                    ideal_nm: ideal,
                });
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
        assert_eq!(err, OffsetMapError::WrongJoint { file_joint: "A".into(), expected_joint: "B".into() });
        let err = err.to_string();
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
        assert_eq!(e, OffsetMapError::OutOfBounds { line: 4, value: 1e6, bound });
        let e = e.to_string();
        assert!(e.contains("line 4"), "{e}");
        assert!(e.contains("1000000") && e.contains("±20 Nm"), "{e}");
        assert!(!e.contains("0.0,"), "echoes the line: {e}");
        let neg = text.replace("0.0,1000000", "0.0,-20.5");
        assert!(TorqueOffsetMap::parse_bounded(&neg, "joint-a", bound).unwrap_err().to_string().contains("-20.5"));
        let ok = text.replace("0.0,1000000", "0.0,2.0");
        assert_eq!(TorqueOffsetMap::parse_bounded(&ok, "joint-a", bound).unwrap().points().len(), 3);
        // The file loader names the file.
        let dir = std::env::temp_dir().join(format!("backdrive-map-bound-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.map");
        std::fs::write(&p, text).unwrap();
        let e = TorqueOffsetMap::load_file(&p, "joint-a", bound).unwrap_err();
        assert!(matches!(&e, LoadMapError::Map { error: OffsetMapError::OutOfBounds { line: 4, .. }, .. }), "{e:?}");
        let e = e.to_string();
        assert!(e.starts_with(&p.display().to_string()) && e.contains("line 4"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
