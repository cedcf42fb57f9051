//! The one least-squares helper behind every fit of this crate (and the launcher's): the
//! linear model `y ≈ Σ_j c_j·x_j` over rows `x` of `N` regressors, solved by nalgebra's SVD.

use nalgebra::{DMatrix, DVector};

/// Smallest accepted reciprocal condition number `σ_min/σ_max` of the column-equilibrated
/// regressor matrix. Below it the regressors are taken as linearly dependent (e.g. every
/// calibration voltage equal, or the friction sweep at one speed in one direction): the
/// solution's relative error would reach `ε/rcond ≈ 2e-8`.
pub const RCOND_MIN: f64 = 1e-8;

/// Residual statistics of a least-squares fit, in the unit of the targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitStats {
    /// Rows used in the fit.
    pub n_used: usize,
    /// RMS of the residuals `y − Σ c_j·x_j`.
    pub residual_rms: f64,
    /// Largest absolute residual.
    pub max_abs_residual: f64,
}

/// Why a fit refused its samples. The helper's own reasons come first; the model fits add
/// theirs, named in the papers' terms.
#[derive(Debug, Clone, PartialEq)]
pub enum FitError {
    /// Rows and targets differ in number.
    LengthMismatch { rows: usize, targets: usize },
    /// Sample `index` has a non-finite regressor or target.
    NonFiniteSample { index: usize },
    /// Fewer rows than coefficients.
    TooFewSamples { got: usize, need: usize },
    /// The regressors are linearly dependent (`rcond` = σ_min/σ_max below [`RCOND_MIN`]).
    Singular { rcond: f64 },
    /// The joint id is not 1–64 of `[A-Za-z0-9_.-]`.
    InvalidJointId { joint: String },
    /// Paper 001 eq. (11) calibration: all measured voltages are (nearly) equal.
    DegenerateVoltages,
    /// A calibration sample's direction is not −1, 0 or +1 (index, value).
    Direction { index: usize, value: i8 },
    /// The calibration slope came out zero or non-finite.
    CalibrationSlope { a_nm_per_v: f64 },
    /// Paper 001 eq. (4) friction: the moving threshold is not finite and ≥ 0.
    MovingThreshold { value: f64 },
    /// Paper 001 eq. (4) friction: fewer than 2 samples above the moving threshold.
    TooFewMoving { threshold_rad_s: f64, got: usize },
    /// Paper 001 eq. (4) friction: E_c and E_v cannot be told apart (one speed, one direction).
    DegenerateFriction,
    /// Paper 000 offset map: no samples.
    NoSamples,
    /// Paper 000 offset map: a bin count outside `1..=max`.
    Bins { bins: usize, max: usize },
}

impl std::fmt::Display for FitError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use FitError as E;
        match self {
            E::LengthMismatch { rows, targets } => write!(f, "{rows} regressor rows but {targets} targets"),
            E::NonFiniteSample { index } => write!(f, "sample {index} is not finite"),
            E::TooFewSamples { got, need } => write!(f, "need at least {need} samples, got {got}"),
            E::Singular { rcond } => {
                write!(f, "the regressors are linearly dependent (rcond {rcond:.3e} < {RCOND_MIN:e})")
            }
            E::InvalidJointId { joint } => write!(f, "invalid joint id {joint:?} (1-64 of [A-Za-z0-9_.-])"),
            E::DegenerateVoltages => write!(f, "degenerate samples: the measured voltages do not vary"),
            E::Direction { index, value } => {
                write!(f, "sample {index}: direction must be -1, 0 or +1, got {value}")
            }
            E::CalibrationSlope { a_nm_per_v } => {
                write!(f, "the fitted slope a_nm_per_v = {a_nm_per_v} is zero or not finite")
            }
            E::MovingThreshold { value } => write!(f, "moving threshold must be finite and >= 0, got {value}"),
            E::TooFewMoving { threshold_rad_s, got } => {
                write!(f, "need at least 2 moving samples (|omega| > {threshold_rad_s} rad/s), got {got}")
            }
            E::DegenerateFriction => {
                write!(f, "degenerate friction samples: E_c and E_v are not separable (single speed?)")
            }
            E::NoSamples => write!(f, "no samples"),
            E::Bins { bins, max } => write!(f, "bins={bins}, expected 1..={max}"),
        }
    }
}

impl std::error::Error for FitError {}

/// A solved least-squares problem: the coefficients and the residual statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeastSquares<const N: usize> {
    /// `c` minimising `Σ_i (y_i − Σ_j c_j·x_ij)²`.
    pub coefs: [f64; N],
    pub stats: FitStats,
}

/// Least squares of `targets[i] ≈ Σ_j c_j·rows[i][j]` (an intercept is a column of ones).
///
/// The columns are scaled to unit norm (so the singularity test does not depend on the units,
/// e.g. rad/s against a sign), then solved by nalgebra's SVD. Refuses non-finite samples,
/// fewer rows than coefficients, an all-zero column and a rank-deficient system
/// (σ_min/σ_max < [`RCOND_MIN`]). Offline: allocates an `n×N` matrix.
pub fn least_squares<const N: usize>(rows: &[[f64; N]], targets: &[f64]) -> Result<LeastSquares<N>, FitError> {
    let n = rows.len();
    if targets.len() != n {
        return Err(FitError::LengthMismatch { rows: n, targets: targets.len() });
    }
    if let Some(index) = (0..n).find(|&i| !(targets[i].is_finite() && rows[i].iter().all(|x| x.is_finite()))) {
        return Err(FitError::NonFiniteSample { index });
    }
    if n < N.max(1) {
        return Err(FitError::TooFewSamples { got: n, need: N.max(1) });
    }
    let mut scale = [0.0; N];
    for (j, s) in scale.iter_mut().enumerate() {
        *s = rows.iter().map(|r| r[j] * r[j]).sum::<f64>().sqrt();
        if !(s.is_finite() && *s > 0.0) {
            return Err(FitError::Singular { rcond: 0.0 });
        }
    }
    let a = DMatrix::from_fn(n, N, |i, j| rows[i][j] / scale[j]);
    let b = DVector::from_column_slice(targets);
    let svd = a.svd(true, true);
    let s_max = svd.singular_values.max();
    let s_min = svd.singular_values.min();
    let rcond = if s_max > 0.0 { s_min / s_max } else { 0.0 };
    if rcond.is_nan() || rcond < RCOND_MIN {
        return Err(FitError::Singular { rcond });
    }
    let x = svd.solve(&b, 0.0).map_err(|_| FitError::Singular { rcond })?;
    let mut coefs = [0.0; N];
    for j in 0..N {
        coefs[j] = x[j] / scale[j];
    }
    let (mut ss, mut max_abs) = (0.0_f64, 0.0_f64);
    for (r, y) in rows.iter().zip(targets) {
        let e = y - r.iter().zip(&coefs).map(|(x, c)| x * c).sum::<f64>();
        ss += e * e;
        max_abs = max_abs.max(e.abs());
    }
    Ok(LeastSquares {
        coefs,
        stats: FitStats { n_used: n, residual_rms: (ss / n as f64).sqrt(), max_abs_residual: max_abs },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A noise-free line y = 6.53·x + 0.20 (paper 001 eq. 11's numbers) is recovered to
    /// rounding, with zero residuals.
    #[test]
    fn recovers_a_noise_free_line() {
        let rows: Vec<[f64; 2]> = (0..41).map(|i| [-0.3 + 0.015 * i as f64, 1.0]).collect();
        let y: Vec<f64> = rows.iter().map(|r| 6.53 * r[0] + 0.20).collect();
        let f = least_squares(&rows, &y).unwrap();
        assert!((f.coefs[0] - 6.53).abs() < 1e-12 && (f.coefs[1] - 0.20).abs() < 1e-12, "{:?}", f.coefs);
        assert_eq!(f.stats.n_used, 41);
        assert!(f.stats.residual_rms < 1e-14 && f.stats.max_abs_residual < 1e-14, "{:?}", f.stats);
    }

    /// A noise-free plane z = 2·x − 3·y + 0.5 over regressors of very different scale (x in
    /// rad/s up to 300, y a sign) is recovered to rounding.
    #[test]
    fn recovers_a_noise_free_plane() {
        let mut rows = Vec::new();
        for i in 0..20 {
            for s in [-1.0, 1.0] {
                rows.push([s * 15.0 * i as f64, s, 1.0]);
            }
        }
        // Make the intercept column independent of the sign column.
        rows.push([7.0, 1.0, 1.0]);
        let z: Vec<f64> = rows.iter().map(|r| 2.0 * r[0] - 3.0 * r[1] + 0.5 * r[2]).collect();
        let f = least_squares(&rows, &z).unwrap();
        let want = [2.0, -3.0, 0.5];
        for (c, w) in f.coefs.iter().zip(want) {
            assert!((c - w).abs() < 1e-11, "{:?}", f.coefs);
        }
        // The least-squares constant is the mean: (1 + 2 + 6)/3 = 3.
        let m = least_squares(&[[1.0], [1.0], [1.0]], &[1.0, 2.0, 6.0]).unwrap();
        assert!((m.coefs[0] - 3.0).abs() < 1e-15);
        // Residuals −2, −1, 3: RMS √(14/3), max 3.
        assert!(
            (m.stats.residual_rms - (14.0_f64 / 3.0).sqrt()).abs() < 1e-12
                && (m.stats.max_abs_residual - 3.0).abs() < 1e-12
        );
    }

    #[test]
    fn a_singular_system_is_an_error() {
        // Every x equal: x and the intercept are the same column up to scale.
        let e = least_squares(&[[0.1, 1.0], [0.1, 1.0], [0.1, 1.0]], &[1.0, 2.0, 3.0]).unwrap_err();
        assert!(matches!(e, FitError::Singular { rcond } if rcond < RCOND_MIN), "{e:?}");
        assert!(e.to_string().contains("linearly dependent"), "{e}");
        // An all-zero column.
        assert!(matches!(least_squares(&[[0.0, 1.0], [0.0, 1.0]], &[1.0, 2.0]), Err(FitError::Singular { .. })));
        // Third column the sum of the first two.
        let rows: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, (i * i) as f64, (i + i * i) as f64]).collect();
        assert!(matches!(least_squares(&rows, &[0.0; 10]), Err(FitError::Singular { .. })));
        assert_eq!(least_squares(&[[1.0, 2.0]], &[1.0]).unwrap_err(), FitError::TooFewSamples { got: 1, need: 2 });
        assert_eq!(
            least_squares(&[[1.0], [f64::NAN]], &[1.0, 2.0]).unwrap_err(),
            FitError::NonFiniteSample { index: 1 }
        );
        assert_eq!(
            least_squares(&[[1.0], [2.0]], &[1.0]).unwrap_err(),
            FitError::LengthMismatch { rows: 2, targets: 1 }
        );
    }
}
