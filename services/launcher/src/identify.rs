//! Paper 001 procedures through the pipeline (simulated clock): `backdrive identify friction`
//! (IV.A, Fig. 7) and `backdrive calibrate torque-sensor` (IV.B, Fig. 8, eq. 11).

use crate::launch::{run_pipeline, RunOptions};
use crate::plot::{render_png, Figure, Panel, Series, SeriesStyle};
use crate::scenario::joint_b_base;
use crate::trace::{Trace, TraceError};
use backdrive_config::{ClockMode, Condition, IdentifyConfig, LaunchConfig, PlantModel, TorqueSegment};
use backdrive_ident::FitError;
use estimator::joint_b::TorqueSensorCalibration;
use std::path::{Path, PathBuf};

fn base_b(base: &LaunchConfig) -> LaunchConfig {
    let mut c = if base.plant.model == PlantModel::JointB { base.clone() } else { joint_b_base(base) };
    c.pipeline.clock = ClockMode::Sim;
    c
}

/// Why `backdrive identify friction` or `backdrive calibrate torque-sensor` failed; printed
/// once by `main.rs` as `backdrive: <message>`, exit [`IdentifyError::exit_code`].
#[derive(Debug)]
pub enum IdentifyError {
    /// The procedure's pipeline run (`label`) failed with exit `code` (0: no run folder).
    Run { label: String, code: i32 },
    /// Its trace could not be read.
    Trace(TraceError),
    /// The friction model (paper 001 eq. 4) could not be fitted.
    FrictionFit(FitError),
    /// The sensor calibration (paper 001 eq. 11) could not be fitted.
    CalibrationFit(FitError),
    /// The result could not be written.
    Write { path: PathBuf, source: std::io::Error },
}

impl IdentifyError {
    pub fn exit_code(&self) -> i32 {
        match self {
            IdentifyError::Run { code, .. } => crate::exit::of_failed_run(*code),
            _ => crate::exit::PIPELINE_FAILED,
        }
    }
}

impl std::fmt::Display for IdentifyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IdentifyError::Run { label, code } => write!(f, "{label}: the pipeline run failed (exit {code})"),
            IdentifyError::Trace(e) => write!(f, "{e}"),
            IdentifyError::FrictionFit(e) => write!(f, "friction fit: {e}"),
            IdentifyError::CalibrationFit(e) => write!(f, "calibration fit: {e}"),
            IdentifyError::Write { path, source } => write!(f, "{}: {source}", path.display()),
        }
    }
}

impl std::error::Error for IdentifyError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            IdentifyError::Trace(e) => Some(e),
            IdentifyError::FrictionFit(e) | IdentifyError::CalibrationFit(e) => Some(e),
            IdentifyError::Write { source, .. } => Some(source),
            _ => None,
        }
    }
}

fn run_sim(cfg: LaunchConfig, out: &Path, label: &str) -> Result<Trace, IdentifyError> {
    let runs = out.parent().map(|p| p.join("runs")).unwrap_or_else(|| "runs".into());
    let progress = std::io::IsTerminal::is_terminal(&std::io::stderr()) || label == "identify friction";
    let r = run_pipeline(cfg, &RunOptions { out: runs, config_label: label.into(), quiet: true, progress });
    match r.completed_dir() {
        Some(d) => Trace::load(&d.join("trace.csv")).map_err(IdentifyError::Trace),
        None => Err(IdentifyError::Run { label: label.into(), code: r.failed_code() }),
    }
}

fn write(out: &Path, text: String) -> Result<(), IdentifyError> {
    if let Some(p) = out.parent() {
        let _ = std::fs::create_dir_all(p);
    }
    backdrive_rt::fsio::write_atomic(out, text.as_bytes())
        .map_err(|source| IdentifyError::Write { path: out.to_path_buf(), source })
}

/// A fitted file the launch would refuse (`backdrive_config::plausible`): written anyway, for
/// inspection, with the reason on stderr.
pub(crate) fn warn_if_implausible<T>(out: &Path, checked: Result<T, backdrive_ident::FileError>) {
    if let Err(e) = checked {
        backdrive_rt::elogln!("backdrive: warning: {}: {e}; a launch naming this file is refused", out.display());
    }
}

/// Simulated length of the whole sweep (both directions), with a margin.
pub fn sweep_duration_s(i: &IdentifyConfig, breakaway_pct: f64) -> f64 {
    let stalled = (breakaway_pct / i.stall_step_pct).ceil();
    let up = stalled + ((i.max_duty_pct - breakaway_pct).max(0.0) / i.move_step_pct).ceil();
    let down = (i.max_duty_pct / i.move_step_pct).ceil();
    2.0 * (up + down + 2.0) * i.dwell_s * 1.02
}

/// `backdrive identify friction`.
pub fn friction(base: &LaunchConfig, out: &Path, ident: IdentifyConfig) -> Result<(), IdentifyError> {
    let mut cfg = base_b(base);
    cfg.joint_b.identify = Some(ident);
    cfg.joint_b.condition = Condition::A;
    // The breakaway of the plant's default friction is ~20 % duty (2.38 V of 12 V).
    cfg.pipeline.duration_s = sweep_duration_s(&ident, 25.0);
    backdrive_rt::elogln!(
        "backdrive: friction identification: duty sweep to ±{} % ({} % steps stalled, {} % moving, {} s per step): {:.0} s simulated",
        ident.max_duty_pct, ident.stall_step_pct, ident.move_step_pct, ident.dwell_s, cfg.pipeline.duration_s
    );
    let t = run_sim(cfg.clone(), out, "identify friction")?;
    // Samples: (measured ω, applied e) in the settled last quarter of each step, until done.
    let (w, e, settled, done) =
        (t.col(|r| r.cmd_diag1), t.col(|r| r.e_v), t.col(|r| r.cmd_diag2), t.col(|r| r.cmd_diag3));
    let samples: Vec<(f64, f64)> =
        (0..w.len()).filter(|&i| settled[i] > 0.5 && done[i] < 0.5).map(|i| (w[i], e[i])).collect();
    let (model, stats) =
        backdrive_ident::fit_friction(&cfg.joint.id, &samples, backdrive_ident::DEFAULT_MIN_ABS_OMEGA_RAD_S)
            .map_err(IdentifyError::FrictionFit)?;
    let text = model.to_toml();
    warn_if_implausible(out, backdrive_ident::FrictionModelFile::from_toml_plausible(&text, &cfg));
    write(out, text)?;
    let fit_w: Vec<f64> = (-200..=200).map(|x| x as f64).collect();
    // The fitted curve: paper 001 eq. (4), e = E_c·sgn(ω) + E_v·ω.
    let fit_e: Vec<f64> = fit_w
        .iter()
        .map(|&x| backdrive_types::kinetic_friction::kinetic_friction_voltage(model.e_c_v, model.e_v_vs_per_rad, x))
        .collect();
    let (sw, se): (Vec<f64>, Vec<f64>) = samples.iter().copied().unzip();
    let fig = Figure {
        title: format!(
            "friction identification (paper 001 Fig. 7): E_c = {:.4} V, E_v = {:.6} V s/rad",
            model.e_c_v, model.e_v_vs_per_rad
        ),
        panels: vec![Panel {
            x_ticks: Vec::new(),
            title: "applied voltage against motor velocity".into(),
            x_label: "omega_M [rad/s]".into(),
            y_label: "e_M [V]".into(),
            series: vec![
                Series { name: "measured".into(), xs: sw, ys: se, style: SeriesStyle::Points },
                Series { name: "e = E_c sgn(w) + E_v w".into(), xs: fit_w, ys: fit_e, style: SeriesStyle::Line },
            ],
        }],
        grid: (1, 1),
        size_px: (900, 600),
    };
    let png = out.with_extension("png");
    let _ = render_png(&fig, &png);
    backdrive_rt::outln!(
        "friction model for `{}`: E_c = {:.5} V, E_v = {:.6} V·s/rad from {} samples (residual RMS {:.4} V) → {} (plot {})",
        model.joint, model.e_c_v, model.e_v_vs_per_rad, stats.n_used, stats.residual_rms, out.display(), png.display()
    );
    backdrive_rt::outln!("use it with:  [joint_b] friction_model = \"{}\"", out.display());
    Ok(())
}

/// Known torques of the calibration rig: a staircase up to ±`max_nm` and back, both
/// directions, each level held `dwell_s`.
pub fn rig_profile(max_nm: f64, levels: usize, dwell_s: f64) -> (Vec<TorqueSegment>, Vec<(f64, f64, f64, i8)>) {
    let mut seq = Vec::new();
    let n = levels as i64;
    let lv = |i: i64| max_nm * i as f64 / n as f64;
    for i in 0..=n {
        seq.push((lv(i), 1i8));
    }
    for i in (-n..n).rev() {
        seq.push((lv(i), -1));
    }
    for i in (-n + 1)..=0 {
        seq.push((lv(i), 1));
    }
    let t0 = 0.5;
    let mut segs = Vec::new();
    let mut windows = Vec::new();
    for (j, (tau, dir)) in seq.into_iter().enumerate() {
        let from = t0 + j as f64 * dwell_s;
        segs.push(TorqueSegment { from_s: from, to_s: from + dwell_s, start_nm: tau, end_nm: None, half_sine: false });
        windows.push((from + 0.6 * dwell_s, from + dwell_s, tau, dir));
    }
    (segs, windows)
}

/// `backdrive calibrate torque-sensor`.
pub fn torque_sensor(base: &LaunchConfig, out: &Path, max_nm: f64, dwell_s: f64) -> Result<(), IdentifyError> {
    let mut cfg = base_b(base);
    cfg.joint_b.condition = Condition::A;
    cfg.joint_b.step_deg = 0.0;
    cfg.joint_b.torque_calibration = None;
    let (segs, windows) = rig_profile(max_nm, 8, dwell_s);
    cfg.pipeline.duration_s = windows.last().map_or(1.0, |w| w.1) + 0.1;
    cfg.plant.external_profile = segs;
    backdrive_rt::elogln!(
        "backdrive: torque-sensor calibration rig: known torques up to ±{max_nm} Nm in both directions, {dwell_s} s per level ({:.1} s simulated)",
        cfg.pipeline.duration_s
    );
    let t = run_sim(cfg.clone(), out, "calibrate torque-sensor")?;
    // The pipeline's torque column is the estimator's reading through the nominal eq. (11)
    // line; invert it to the sensor voltage e_meas.
    let nominal = TorqueSensorCalibration::paper_001(&cfg.joint.id).expect("valid");
    let (ts, tau) = (t.col(|r| r.t_s), t.col(|r| r.tau_t_meas_nm));
    let mut samples = Vec::new();
    for (from, to, known, dir) in &windows {
        for i in 0..ts.len() {
            if ts[i] >= *from && ts[i] < *to && tau[i].is_finite() {
                samples.push(((tau[i] - nominal.b_nm) / nominal.a_nm_per_v, *known, *dir));
            }
        }
    }
    let fit = backdrive_ident::fit_torque_sensor_with_direction(&cfg.joint.id, &samples)
        .map_err(IdentifyError::CalibrationFit)?;
    let (cal, stats) = (&fit.calibration, &fit.stats);
    let text = cal.to_toml();
    warn_if_implausible(out, backdrive_ident::TorqueSensorCalibrationFile::from_toml_plausible(&text, &cfg));
    write(out, text)?;
    backdrive_rt::outln!(
        "torque-sensor calibration for `{}`: τ = {:.4}·e + {:.4} Nm (paper: 6.53·e + 0.20) from {} samples; residual RMS {:.2e} Nm, max {:.2e} Nm; hysteresis {} → {}",
        cal.joint,
        cal.a_nm_per_v,
        cal.b_nm,
        stats.n_used,
        stats.residual_rms,
        stats.max_abs_residual,
        fit.max_hysteresis_nm.map_or("n/a".to_string(), |h| format!("{h:.2e} Nm")),
        out.display()
    );
    backdrive_rt::outln!("use it with:  [joint_b] torque_calibration = \"{}\"", out.display());
    Ok(())
}
