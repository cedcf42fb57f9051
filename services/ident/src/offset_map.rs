//! Paper 000 II.E, Exp. 2 (Fig. 7): the Torque Encoder's reproducible joint-angle-dependent
//! torque offset, its fit from a slow calibration sweep, and its TOML file.

use crate::file::{self, FileError, Locator, Problem};
use crate::lsq::{least_squares, FitError};
use serde::{Deserialize, Serialize};

/// Largest number of points of a map (bounds the estimator's lookup to ≤ 11 comparisons).
pub const MAX_MAP_POINTS: usize = 1024;

/// The torque-offset map file (`backdrive calibrate torque-offset`, `estimator.offset_map`):
/// points `[theta_l_rad, offset_nm]`, θ_L strictly increasing, 1..=[`MAX_MAP_POINTS`] of them.
///
/// ```toml
/// # backdrive torque-offset map (paper 000 II.E): points = [theta_l_rad, offset_nm], theta_l_rad increasing
/// version = 1
/// joint = "joint-a"
/// points = [
///     [-1.0, 0.5],
///     [0.25, 0.31],
///     [1.0, -0.5],
/// ]
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueOffsetMapFile {
    /// [`file::FORMAT_VERSION`].
    pub version: u32,
    /// The joint the map was calibrated on.
    pub joint: String,
    /// `[θ_L (rad), offset (Nm)]`.
    #[serde(deserialize_with = "exact_pairs")]
    pub points: Vec<[f64; 2]>,
}

/// A point of exactly two numbers (serde's `[f64; 2]` would ignore a third).
#[derive(Deserialize)]
#[serde(try_from = "Vec<f64>")]
struct Pair([f64; 2]);

impl TryFrom<Vec<f64>> for Pair {
    // String: serde turns a `try_from` error into the deserializer's own message (with the
    // key and line that `FileError` adds), so a typed error would only be formatted anyway.
    type Error = String;
    fn try_from(v: Vec<f64>) -> Result<Self, String> {
        match v[..] {
            [theta_l_rad, offset_nm] => Ok(Pair([theta_l_rad, offset_nm])),
            _ => Err(format!("a point is [theta_l_rad, offset_nm], got {} numbers", v.len())),
        }
    }
}

fn exact_pairs<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<[f64; 2]>, D::Error> {
    Ok(Vec::<Pair>::deserialize(d)?.into_iter().map(|p| p.0).collect())
}

impl TorqueOffsetMapFile {
    /// File kind named in errors.
    pub const WHAT: &'static str = "torque-offset map";
    const COMMENT: &'static str =
        "backdrive torque-offset map (paper 000 II.E): points = [theta_l_rad, offset_nm], theta_l_rad increasing";

    /// A file of the current version.
    pub fn new(joint: &str, points: Vec<[f64; 2]>) -> Self {
        Self { version: file::FORMAT_VERSION, joint: joint.to_string(), points }
    }

    /// The TOML text, one point a line.
    pub fn to_toml(&self) -> String {
        file::to_toml(Self::COMMENT, self)
    }

    /// The `launch.toml` key that names this file (its rules in [`backdrive_config::plausible`]).
    pub const CONFIG_KEY: &'static str = "estimator.offset_map";

    /// Parses [`to_toml`](Self::to_toml) output; refuses unknown, missing or mistyped keys,
    /// another `version` or joint, and points that are not finite, not strictly increasing in
    /// θ_L or not 1..=[`MAX_MAP_POINTS`], naming the key (`points[i]`) and its line.
    /// Plausibility is [`from_toml_plausible`](Self::from_toml_plausible)'s.
    pub fn from_toml(text: &str, expected_joint: &str) -> Result<Self, FileError> {
        let f: Self = file::from_toml(text, Self::WHAT)?;
        let at = Locator { text, what: Self::WHAT };
        at.check_header(f.version, &f.joint, expected_joint)?;
        if f.points.is_empty() || f.points.len() > MAX_MAP_POINTS {
            return Err(at.error("points", None, Problem::PointCount { count: f.points.len(), max: MAX_MAP_POINTS }));
        }
        for (i, &[th, off]) in f.points.iter().enumerate() {
            if !th.is_finite() {
                return Err(at.error("points", Some(i), Problem::NotFinite { value: th }));
            }
            if !off.is_finite() {
                return Err(at.error("points", Some(i), Problem::NotFinite { value: off }));
            }
            if i > 0 && th <= f.points[i - 1][0] {
                let previous_rad = f.points[i - 1][0];
                return Err(at.error("points", Some(i), Problem::NotIncreasing { previous_rad, theta_l_rad: th }));
            }
        }
        Ok(f)
    }

    /// As [`from_toml`](Self::from_toml) for `cfg`'s joint, and every point's θ_L and offset
    /// within their plausible ranges for `cfg` ([`backdrive_config::plausible`]), naming the
    /// point's line, its value and the bound (nothing else of the file): what a loader calls.
    pub fn from_toml_plausible(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, FileError> {
        let f = Self::from_toml(text, &cfg.joint.id)?;
        let at = Locator { text, what: Self::WHAT };
        for (i, &[th, off]) in f.points.iter().enumerate() {
            at.check_plausible(cfg, Self::CONFIG_KEY, "points[].theta_l_rad", ("points", Some(i)), th)?;
            at.check_plausible(cfg, Self::CONFIG_KEY, "points[].offset_nm", ("points", Some(i)), off)?;
        }
        Ok(f)
    }
}

/// Fits a map to a calibration sweep: samples `(θ_L rad, measured τ_t Nm, ideal gravity torque
/// at θ_L Nm)`, offset = measured − ideal. θ_L is cut into `bins` equal-width bins spanning the
/// samples; each point is the least-squares constant offset of its bin (its mean,
/// [`least_squares`] with the regressor `[1]`) at the bin's mean θ_L; empty bins are left out.
/// Sweep slowly and equally in both directions so the hysteresis averages out.
pub fn fit_torque_offset_map(
    joint: &str,
    samples: &[(f64, f64, f64)],
    bins: usize,
) -> Result<TorqueOffsetMapFile, FitError> {
    if !file::is_valid_joint_id(joint) {
        return Err(FitError::InvalidJointId { joint: joint.to_string() });
    }
    if samples.is_empty() {
        return Err(FitError::NoSamples);
    }
    if bins == 0 || bins > MAX_MAP_POINTS {
        return Err(FitError::Bins { bins, max: MAX_MAP_POINTS });
    }
    if let Some(index) = samples.iter().position(|s| !(s.0.is_finite() && s.1.is_finite() && s.2.is_finite())) {
        return Err(FitError::NonFiniteSample { index });
    }
    let lo = samples.iter().map(|s| s.0).fold(f64::INFINITY, f64::min);
    let hi = samples.iter().map(|s| s.0).fold(f64::NEG_INFINITY, f64::max);
    let width = (hi - lo) / bins as f64;
    // (Σθ, offsets) per bin.
    let mut acc: Vec<(f64, Vec<f64>)> = vec![(0.0, Vec::new()); bins];
    for &(th, meas, ideal) in samples {
        let k = if width > 0.0 { (((th - lo) / width) as usize).min(bins - 1) } else { 0 };
        acc[k].0 += th;
        acc[k].1.push(meas - ideal);
    }
    let mut points: Vec<[f64; 2]> = Vec::with_capacity(bins);
    for (s_th, offsets) in acc.iter().filter(|a| !a.1.is_empty()) {
        let th = s_th / offsets.len() as f64;
        // Means of disjoint bins increase; guard against rounding making two equal.
        if points.last().is_some_and(|p| th <= p[0]) {
            continue;
        }
        let ones = vec![[1.0]; offsets.len()];
        let [offset_nm] = least_squares(&ones, offsets)?.coefs;
        points.push([th, offset_nm]);
    }
    Ok(TorqueOffsetMapFile::new(joint, points))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_file_round_trips_one_point_a_line() {
        let m = TorqueOffsetMapFile::new("A", vec![[-1.0, 0.5], [0.0, -0.25], [0.1, 1.0 / 3.0], [2.0, 1e-7]]);
        let text = m.to_toml();
        assert!(text.starts_with("# backdrive torque-offset map"), "{text}");
        assert!(
            text.ends_with(
                "\nversion = 1\njoint = \"A\"\npoints = [\n    [-1.0, 0.5],\n    [0.0, -0.25],\n    \
                 [0.1, 0.3333333333333333],\n    [2.0, 1e-7],\n]\n"
            ),
            "{text}"
        );
        assert_eq!(TorqueOffsetMapFile::from_toml(&text, "A").unwrap(), m);
        let hand = "version = 1\r\njoint = \"J-1\"\r\n# c\r\npoints = [[0, 1], [1, 3]]\r\n";
        assert_eq!(TorqueOffsetMapFile::from_toml(hand, "J-1").unwrap().points, vec![[0.0, 1.0], [1.0, 3.0]]);
    }

    #[test]
    fn bad_maps_name_the_point_and_its_line() {
        let text = "version = 1\njoint = \"joint-a\"\npoints = [\n  [-1.0, 2.0],\n  [0.0, 1e6],\n  [1.0, -2.0],\n]\n";
        // the default configuration: 10 % of the 200 Nm range
        let mut cfg = backdrive_config::LaunchConfig::default();
        cfg.joint.id = "joint-a".into();
        let e = TorqueOffsetMapFile::from_toml_plausible(text, &cfg).unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("points[1]"), Some(5)), "{e}");
        assert!(matches!(&e.problem, Problem::Implausible(i) if i.name == "offset_nm" && i.value == 1e6), "{e}");
        let s = e.to_string();
        assert!(
            s.starts_with(
                "torque-offset map: line 5: `points[1]`: offset_nm = 1000000 Nm is implausible: allowed ±20 Nm = \
                 -0.1 × sensor.max_abs_tau_t_nm ..= 0.1 × sensor.max_abs_tau_t_nm"
            ),
            "{s}"
        );
        // a joint angle beyond the link angle the sensor-reader accepts (1e4 rad / 100)
        let far = text.replace("[1.0, -2.0]", "[1000.0, -2.0]").replace("1e6", "2.0");
        let e = TorqueOffsetMapFile::from_toml_plausible(&far, &cfg).unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("points[2]"), Some(6)), "{e}");
        assert!(e.to_string().contains("theta_l_rad = 1000 rad"), "{e}");
        assert!(TorqueOffsetMapFile::from_toml_plausible(&text.replace("1e6", "2.0"), &cfg).is_ok());
        assert!(TorqueOffsetMapFile::from_toml(text, "joint-a").is_ok());
        let e = TorqueOffsetMapFile::from_toml(text, "joint-b").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("joint"), Some(2)), "{e}");
        let decreasing = text.replace("[1.0, -2.0]", "[-2.0, -2.0]");
        let e = TorqueOffsetMapFile::from_toml(&decreasing, "joint-a").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("points[2]"), Some(6)), "{e}");
        let unknown = text.replace("version = 1\n", "version = 1\nbins = 3\n");
        let e = TorqueOffsetMapFile::from_toml(&unknown, "joint-a").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("bins"), Some(2)), "{e}");
        let triple = "version = 1\njoint = \"A\"\npoints = [\n  [0, 1],\n  [1, 1, 2],\n]\n";
        let e = TorqueOffsetMapFile::from_toml(triple, "A").unwrap_err();
        assert_eq!((e.key.as_deref(), e.line), (Some("points[1]"), Some(5)), "{e}");
        assert!(e.to_string().contains("got 3 numbers"), "{e}");
        for bad in [
            "",
            "# backdrive torque-offset map v1 joint=A points=1\n0,0\n",
            "version = 1\njoint = \"A\"\npoints = []\n",
            "version = 1\njoint = \"A\"\npoints = [[0, nan]]\n",
            "version = 2\njoint = \"A\"\npoints = [[0, 1]]\n",
        ] {
            assert!(TorqueOffsetMapFile::from_toml(bad, "A").is_err(), "accepted {bad:?}");
        }
    }

    /// Offsets 0.1·θ + 0.5 sampled at θ = 0, 0.1, …, 0.9 into 2 bins: means over θ ∈ [0, 0.4]
    /// and [0.5, 0.9] are θ̄ = 0.2 → 0.52 and θ̄ = 0.7 → 0.57.
    #[test]
    fn map_fit_is_the_mean_per_bin() {
        let s: Vec<(f64, f64, f64)> = (0..10).map(|i| 0.1 * i as f64).map(|th| (th, 0.1 * th + 1.5, 1.0)).collect();
        let m = fit_torque_offset_map("A", &s, 2).unwrap();
        assert_eq!(m.points.len(), 2);
        for (p, want) in m.points.iter().zip([[0.2, 0.52], [0.7, 0.57]]) {
            assert!((p[0] - want[0]).abs() < 1e-12 && (p[1] - want[1]).abs() < 1e-12, "{p:?}");
        }
        assert_eq!(fit_torque_offset_map("A", &[], 4).unwrap_err(), FitError::NoSamples);
        assert!(matches!(fit_torque_offset_map("A", &s, 0), Err(FitError::Bins { .. })));
        assert!(fit_torque_offset_map("A", &[(f64::NAN, 0.0, 0.0)], 4).is_err());
        assert!(fit_torque_offset_map("a b", &s, 2).is_err());
    }
}
