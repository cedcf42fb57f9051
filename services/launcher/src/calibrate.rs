//! `backdrive calibrate torque-offset`: paper 000 II.E, Exp. 2 through the pipeline.
//!
//! The joint is swept slowly over its angle range under position control (one triangle
//! period, so both directions and the Torque Encoder's hysteresis average out), on the
//! simulated clock with the estimator's fusion on and no map. The measured joint torque minus
//! the ideal gravity torque m·g·l_c·sin θ_L is the reproducible angle-dependent offset; it is
//! binned against θ_L ([`backdrive_ident::fit_torque_offset_map`]) and written as the TOML map
//! the estimator loads (`estimator.offset_map`), stamped with the joint id so another joint's
//! estimator refuses it.

use crate::launch::{run_pipeline, RunOptions};
use crate::trace::{Trace, TraceError};
use backdrive_config::{ClockMode, ControllerMode, LaunchConfig, Reference, Violation};
use backdrive_ident::{FitError, TorqueOffsetMapFile};
use std::path::{Path, PathBuf};

/// Angle bins of the map.
pub const MAP_BINS: usize = 48;

/// The sweep's configuration.
pub fn sweep_config(base: &LaunchConfig, sweep_s: f64, amplitude_rad: f64) -> LaunchConfig {
    let mut c = base.clone();
    c.pipeline.clock = ClockMode::Sim;
    c.pipeline.duration_s = sweep_s;
    c.estimator.offset_map = None;
    c.estimator.fusion = true;
    c.controller.mode = ControllerMode::Position;
    c.controller.torque_feedback_gain = None;
    c.controller.inertia_ratio = None;
    c.controller.reference =
        Reference::Triangle { amplitude_rad: amplitude_rad * c.joint.gear_ratio, period_s: sweep_s };
    c
}

/// Why `backdrive calibrate torque-offset` failed ([`torque_offset`]); printed once by
/// `main.rs` as `backdrive: <message>`, exit [`CalibrateError::exit_code`].
#[derive(Debug)]
pub enum CalibrateError {
    /// The sweep's configuration is out of range.
    Sweep(Violation),
    /// The sweep's pipeline run failed with exit `code` (0: no run folder).
    Run { code: i32 },
    /// The sweep's trace could not be read.
    Trace(TraceError),
    /// The map could not be fitted.
    Fit(FitError),
    /// The map could not be written.
    Write { path: PathBuf, source: std::io::Error },
}

impl CalibrateError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CalibrateError::Sweep(_) => crate::exit::BAD_CONFIG,
            CalibrateError::Run { code } => crate::exit::of_failed_run(*code),
            CalibrateError::Trace(_) | CalibrateError::Fit(_) | CalibrateError::Write { .. } => {
                crate::exit::PIPELINE_FAILED
            }
        }
    }
}

impl std::fmt::Display for CalibrateError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibrateError::Sweep(v) => write!(f, "calibration sweep: {}: {}", v.key, v.message),
            CalibrateError::Run { code } => write!(f, "the calibration sweep failed (exit {code})"),
            CalibrateError::Trace(e) => write!(f, "torque-offset fit: {e}"),
            CalibrateError::Fit(e) => write!(f, "torque-offset fit: {e}"),
            CalibrateError::Write { path, source } => write!(f, "{}: {source}", path.display()),
        }
    }
}

impl std::error::Error for CalibrateError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CalibrateError::Trace(e) => Some(e),
            CalibrateError::Fit(e) => Some(e),
            CalibrateError::Write { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Fits the map from a sweep's trace (skipping the fusion's start-up).
pub fn fit_from_trace(t: &Trace, cfg: &LaunchConfig) -> Result<TorqueOffsetMapFile, CalibrateError> {
    let j = &cfg.joint;
    let (ts, th, tau) = (t.col(|r| r.t_s), t.col(|r| r.theta_m_rad), t.col(|r| r.tau_t_meas_nm));
    let samples: Vec<(f64, f64, f64)> = (0..ts.len())
        .filter(|&i| ts[i] > 0.5 && th[i].is_finite() && tau[i].is_finite())
        .map(|i| {
            let theta_l = th[i] / j.gear_ratio;
            (theta_l, tau[i], j.mgl_nm * theta_l.sin())
        })
        .collect();
    backdrive_ident::fit_torque_offset_map(&j.id, &samples, MAP_BINS).map_err(CalibrateError::Fit)
}

/// `backdrive calibrate torque-offset`: sweeps, fits and writes the map to `out`.
pub fn torque_offset(base: &LaunchConfig, out: &Path, sweep_s: f64, amplitude_rad: f64) -> Result<(), CalibrateError> {
    let cfg = sweep_config(base, sweep_s, amplitude_rad);
    if let Some(v) = cfg.validate().into_iter().next() {
        return Err(CalibrateError::Sweep(v));
    }
    backdrive_rt::elogln!(
        "backdrive: torque-offset sweep: ±{amplitude_rad} rad at the link over {sweep_s} s (simulated clock)"
    );
    let runs = out.parent().map(|p| p.join("runs")).unwrap_or_else(|| "runs".into());
    let r = run_pipeline(
        cfg.clone(),
        &RunOptions { out: runs, config_label: "calibrate torque-offset".into(), quiet: true, progress: false },
    );
    let Some(dir) = r.completed_dir().map(|d| d.to_path_buf()) else {
        return Err(CalibrateError::Run { code: r.failed_code() });
    };
    let t = Trace::load(&dir.join("trace.csv")).map_err(CalibrateError::Trace)?;
    let map = fit_from_trace(&t, &cfg)?;
    if let Some(p) = out.parent() {
        let _ = std::fs::create_dir_all(p);
    }
    let text = map.to_toml();
    crate::identify::warn_if_implausible(out, backdrive_ident::TorqueOffsetMapFile::from_toml_plausible(&text, &cfg));
    backdrive_rt::fsio::write_atomic(out, text.as_bytes())
        .map_err(|source| CalibrateError::Write { path: out.to_path_buf(), source })?;
    let pts = &map.points;
    let max = pts.iter().map(|p| p[1].abs()).fold(0.0, f64::max);
    backdrive_rt::outln!(
        "torque-offset map for joint `{}`: {} points over θ_L ∈ [{:.3}, {:.3}] rad, |offset| ≤ {max:.3} Nm → {}",
        map.joint,
        pts.len(),
        pts.first().map_or(0.0, |p| p[0]),
        pts.last().map_or(0.0, |p| p[0]),
        out.display()
    );
    backdrive_rt::outln!("use it with:  [estimator] offset_map = \"{}\"", out.display());
    Ok(())
}
