//! The calibrated joint-angle-dependent torque offset of the Torque Encoder (paper 000 II.E,
//! Exp. 2, Fig. 7). The fusion subtracts it from its output ([`super::TorqueEncoderFusion`]).
//! The map's fit and its TOML file are `backdrive-ident`'s
//! ([`backdrive_ident::fit_torque_offset_map`], [`TorqueOffsetMapFile`]); this is the map the
//! estimator loads once at start-up and looks up in the cycle.

use backdrive_ident::{FileError, TorqueOffsetMapFile};

pub use backdrive_ident::MAX_MAP_POINTS;

/// A calibrated joint-angle-dependent torque offset (paper 000 II.E, Exp. 2, Fig. 7): points
/// `(θ_L rad, offset Nm)`, θ_L strictly increasing, 1..=[`MAX_MAP_POINTS`] of them, for one
/// joint. Its file is [`TorqueOffsetMapFile`] (TOML).
#[derive(Debug, Clone, PartialEq)]
pub struct TorqueOffsetMap {
    joint: String,
    points: Vec<(f64, f64)>,
}

/// Why a torque-offset map was refused: built from points, or read from its file.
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
    /// The file is not a valid map for the joint (TOML, keys, version, joint, points, bound:
    /// the key and its line are named).
    File(Box<FileError>),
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
            E::File(e) => write!(f, "{e}"),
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
    if backdrive_ident::is_valid_joint_id(joint) {
        Ok(())
    } else {
        Err(OffsetMapError::InvalidJointId { joint: joint.to_string() })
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

    /// The map of a file (checked again as [`from_points`](Self::from_points) does).
    pub fn from_file(file: TorqueOffsetMapFile) -> Result<Self, OffsetMapError> {
        Self::from_points(&file.joint, file.points.into_iter().map(|[th, off]| (th, off)).collect())
    }

    /// The file of this map.
    pub fn to_file(&self) -> TorqueOffsetMapFile {
        TorqueOffsetMapFile::new(&self.joint, self.points.iter().map(|&(th, off)| [th, off]).collect())
    }

    /// Parses the TOML file ([`TorqueOffsetMapFile::from_toml`]); refuses a map made for another
    /// joint than `expected_joint`. No plausibility: a loader calls
    /// [`parse_plausible`](Self::parse_plausible).
    pub fn parse(text: &str, expected_joint: &str) -> Result<Self, OffsetMapError> {
        let file =
            TorqueOffsetMapFile::from_toml(text, expected_joint).map_err(|e| OffsetMapError::File(Box::new(e)))?;
        Self::from_file(file)
    }

    /// As [`parse`](Self::parse) for `cfg`'s joint, and refuses a point outside the plausible
    /// ranges of `backdrive_config::plausible` (an offset beyond 10 % of
    /// `sensor.max_abs_tau_t_nm`, a θ_L beyond the link angle the sensor-reader accepts), naming
    /// its key (`points[i]`), line, value and the bound (no other file content is echoed).
    pub fn parse_plausible(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, OffsetMapError> {
        let file =
            TorqueOffsetMapFile::from_toml_plausible(text, cfg).map_err(|e| OffsetMapError::File(Box::new(e)))?;
        Self::from_file(file)
    }

    /// Reads (a regular file only: [`backdrive_config::read_regular`]) and parses a map file for
    /// `cfg` (see [`parse_plausible`](Self::parse_plausible)); errors start with the file's path.
    pub fn load_file(path: &std::path::Path, cfg: &backdrive_config::LaunchConfig) -> Result<Self, LoadMapError> {
        let text = backdrive_config::read_regular(path)
            .map_err(|error| LoadMapError::Read { path: path.to_path_buf(), error })?;
        Self::parse_plausible(&text, cfg).map_err(|error| LoadMapError::Map { path: path.to_path_buf(), error })
    }

    /// The TOML file; parses back to an identical map.
    pub fn to_toml(&self) -> String {
        self.to_file().to_toml()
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use backdrive_ident::Problem;

    #[test]
    fn map_round_trips_interpolates_and_refuses_another_joint() {
        let pts = vec![(-1.0, 0.5), (0.0, -0.25), (0.1, 1.0 / 3.0), (2.0, 1e-7)];
        let m = TorqueOffsetMap::from_points("A", pts.clone()).unwrap();
        let text = m.to_toml();
        assert!(text.contains("\nversion = 1\njoint = \"A\"\npoints = [\n    [-1.0, 0.5],\n"), "{text}");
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
        assert!(
            matches!(&err, OffsetMapError::File(e) if e.problem
                == Problem::WrongJoint { file_joint: "A".into(), expected_joint: "B".into() }),
            "{err:?}"
        );
        let err = err.to_string();
        assert!(err.contains("'A'") && err.contains("'B'") && err.contains("`joint`"), "{err}");
        // Comments, CRLF, blank lines and integers are TOML.
        let t2 = "# c\r\nversion = 1\r\njoint = \"J-1\"\r\n\r\npoints = [[0, 1], [1, 3]]\r\n";
        let m2 = TorqueOffsetMap::parse(t2, "J-1").unwrap();
        assert_eq!(m2.offset_nm(0.5), 2.0);
        // Malformed maps are refused with a reason.
        for bad in [
            "",
            "# backdrive torque-offset map v1 joint=A points=1\n0,0\n",
            "version = 2\njoint = \"A\"\npoints = [[0, 0]]\n",
            "version = 1\npoints = [[0, 0]]\n",
            "version = 1\njoint = \"A\"\n",
            "version = 1\njoint = \"A\"\npoints = []\n",
            "version = 1\njoint = \"A\"\npoints = [[1, 0], [0, 1]]\n",
            "version = 1\njoint = \"A\"\npoints = [[0, nan]]\n",
            "version = 1\njoint = \"A\"\npoints = [[0; 0]]\n",
            "version = 1\njoint = \"A\"\npoints = [[0, 0]]\nextra = 1\n",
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
        let mut cfg = backdrive_config::LaunchConfig::default();
        cfg.joint.id = "joint-a".into();
        assert_eq!(cfg.sensor.max_abs_tau_t_nm, 200.0);
        let text = "version = 1\njoint = \"joint-a\"\npoints = [\n    [-1.0, 2.0],\n    [0.0, 1000000],\n    \
                    [1.0, -2.0],\n]\n";
        let e = TorqueOffsetMap::parse_plausible(text, &cfg).unwrap_err();
        let OffsetMapError::File(fe) = &e else { panic!("{e:?}") };
        assert_eq!((fe.key.as_deref(), fe.line), (Some("points[1]"), Some(5)), "{e}");
        assert!(matches!(&fe.problem, Problem::Implausible(i) if i.value == 1e6), "{e}");
        let e = e.to_string();
        assert!(e.contains("line 5") && e.contains("`points[1]`"), "{e}");
        assert!(e.contains("1000000") && e.contains("±20 Nm"), "{e}");
        assert!(!e.contains("[0.0,"), "echoes the line: {e}");
        let neg = text.replace("[0.0, 1000000]", "[0.0, -20.5]");
        assert!(TorqueOffsetMap::parse_plausible(&neg, &cfg).unwrap_err().to_string().contains("-20.5"));
        let ok = text.replace("[0.0, 1000000]", "[0.0, 2.0]");
        assert_eq!(TorqueOffsetMap::parse_plausible(&ok, &cfg).unwrap().points().len(), 3);
        // The file loader names the file.
        let dir = std::env::temp_dir().join(format!("backdrive-map-bound-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.map");
        std::fs::write(&p, text).unwrap();
        let e = TorqueOffsetMap::load_file(&p, &cfg).unwrap_err();
        assert!(matches!(&e, LoadMapError::Map { error: OffsetMapError::File(f), .. } if f.line == Some(5)), "{e:?}");
        let e = e.to_string();
        assert!(e.starts_with(&format!("{}: torque-offset map: line 5", p.display())), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
