//! `backdrive scenario <name>`: the paper's experiments through the real five-process
//! pipeline on the simulated clock, one run per variant, with a summary and a plot.
//!
//! Writes `DIR/<name>/<variant>.csv` (one row per control cycle; the first columns are
//! `t_s, ref_rad, theta_m_rad, theta_l_rad, omega_m_rad_s, tau_m_nm, tau_t_nm, tau_f_hat_nm,
//! tau_ext_nm`), `DIR/<name>/summary.json` and `DIR/<name>/<name>.png`.

use crate::calibrate::CalibrateError;
use crate::launch::{run_pipeline, RunOptions};
use crate::plot::{render_png, Figure, Panel, Series, SeriesStyle};
use crate::trace::{Trace, TraceError};
use backdrive_config::{
    ClockMode, ConfigError, ControllerMode, LaunchConfig, Reference, TorqueEncoderConfig, Violation,
};
use backdrive_report::TraceRow;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The scenarios, with a one-line description each.
pub const SCENARIOS: [(&str, &str); 5] = [
    ("a1-step", "paper 000 Exp. 1 (Fig. 10): eq. (12) step 0 → 20π rad, low gains, with/without friction compensation"),
    ("a2-triangle", "paper 000 Exp. 2 (Fig. 11): eq. (12) triangle ±20 rad, period 2 s, with/without friction compensation"),
    ("a3-inertia", "paper 000 Fig. 12: eq. (13) inertia scaling, K_t ∈ {0 … 0.09}, 0.2 Nm on the link for 1 s"),
    ("a4-blow", "paper 000 Fig. 13 / eq. (14): eq. (13) K_t = 0.03, a 0.3 Nm puff for 0.4 s; the link moves like a passive joint"),
    ("b-conditions", "paper 001 Fig. 12: 2-DOF servo under conditions (a)-(d): 5° step, soft torque, removal, impulse"),
];

/// Paper 001 Fig. 12 operations: (1) 5° arm step at 0.5 s; (2) a soft external torque ramped
/// 0 → 0.3 Nm over 1 s from 6.5 s and held to 10.5 s; (3) removed over 0.05 s; (4) a 1 Nm
/// half-sine impulse of 50 ms at 14.5 s; end at 18.5 s.
pub fn b_conditions_profile() -> Vec<backdrive_config::TorqueSegment> {
    use backdrive_config::TorqueSegment as S;
    vec![
        S { from_s: 6.5, to_s: 7.5, start_nm: 0.0, end_nm: Some(0.3), half_sine: false },
        S { from_s: 7.5, to_s: 10.5, start_nm: 0.3, end_nm: None, half_sine: false },
        S { from_s: 10.5, to_s: 10.55, start_nm: 0.3, end_nm: Some(0.0), half_sine: false },
        S { from_s: 14.5, to_s: 14.55, start_nm: 1.0, end_nm: None, half_sine: true },
    ]
}

/// The paper 001 configuration (configs/joint-b.toml's values) on top of any base.
pub fn joint_b_base(base: &LaunchConfig) -> LaunchConfig {
    let mut c = base.clone();
    c.plant.model = backdrive_config::PlantModel::JointB;
    c.plant.initial_link_rad = 0.0;
    c.plant.torque_encoder = TorqueEncoderConfig::ideal();
    c.plant.external_torque_nm = 0.0;
    c.sensor.encoder_counts_per_rev = 2048;
    c.sensor.max_abs_tau_t_nm = 10.0;
    c.joint.id = "joint-b".into();
    c.joint.gear_ratio = 80.0;
    c.controller.mode = ControllerMode::Position;
    c.controller.torque_feedback_gain = None;
    c.controller.inertia_ratio = None;
    c
}

/// One run of a scenario.
pub struct Variant {
    pub name: String,
    pub cfg: LaunchConfig,
    /// K_t of the variant (a3, a4).
    pub kt: Option<f64>,
}

/// a3's torque-feedback gains.
pub const A3_KT: [f64; 6] = [0.0, 0.01, 0.02, 0.03, 0.05, 0.09];
/// a3's external torque window (s).
pub const A3_PUSH: (f64, f64) = (0.5, 1.0);
/// a4's puff window (s).
pub const A4_PUFF: (f64, f64) = (1.0, 0.4);
/// Length of the torque-offset calibration sweep a scenario runs first when no map is
/// configured (s).
pub const CALIBRATION_SWEEP_S: f64 = 20.0;

/// Turns off friction, noise, quantisation and sensor imperfections: the case where eq. (10)
/// and (14) hold exactly.
pub fn make_ideal(cfg: &mut LaunchConfig) {
    cfg.plant.friction = false;
    cfg.plant.torque_encoder = TorqueEncoderConfig::ideal();
    cfg.sensor.encoder_counts_per_rev = i32::MAX as u32; // the largest `sensor.encoder_counts_per_rev` the ranges table accepts
    cfg.sensor.te_incremental_resolution_nm = 1e-9;
    cfg.sensor.te_absolute_resolution_nm = 1e-9;
}

/// Why `backdrive scenario` failed ([`run`]); printed once by `main.rs` as
/// `backdrive: <message>`, exit [`ScenarioError::exit_code`].
#[derive(Debug)]
pub enum ScenarioError {
    /// No scenario of that name.
    Unknown { name: String },
    /// The scenario's output folder could not be created.
    CreateDir { dir: PathBuf, source: std::io::Error },
    /// The torque-offset calibration it runs first failed.
    Calibration(CalibrateError),
    /// A variant's configuration is out of range.
    Invalid { scenario: String, variant: String, violation: Violation },
    /// A variant's controller gains make the sampled-data loop unstable.
    Controller(ConfigError),
    /// A variant's pipeline run failed with exit `code` (0: no run folder).
    Run { scenario: String, variant: String, code: i32 },
    /// A variant's trace could not be copied to `csv`.
    Copy { csv: PathBuf, source: std::io::Error },
    /// A variant's paper 001 columns could not be written to `csv`.
    BCsv { csv: PathBuf, source: BCsvError },
    /// A variant's trace could not be read.
    Trace(TraceError),
}

impl ScenarioError {
    pub fn exit_code(&self) -> i32 {
        use ScenarioError as E;
        match self {
            E::Unknown { .. } | E::Invalid { .. } | E::Controller(_) => crate::exit::BAD_CONFIG,
            E::CreateDir { .. } => crate::exit::REFUSED,
            E::Calibration(e) => e.exit_code(),
            E::Run { code, .. } => crate::exit::of_failed_run(*code),
            E::Copy { .. } | E::BCsv { .. } | E::Trace(_) => crate::exit::PIPELINE_FAILED,
        }
    }
}

impl std::fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use ScenarioError as E;
        match self {
            E::Unknown { name } => {
                let names: Vec<&str> = SCENARIOS.iter().map(|s| s.0).collect();
                write!(f, "unknown scenario `{name}`; known: {}", names.join(", "))
            }
            E::CreateDir { dir, source } => write!(f, "{}: {source}", dir.display()),
            E::Calibration(e) => write!(f, "{e}"),
            E::Invalid { scenario, variant, violation } => {
                write!(f, "scenario {scenario}/{variant}: {}: {}", violation.key, violation.message)
            }
            E::Controller(e) => write!(f, "{e}"),
            E::Run { scenario, variant, code } => {
                write!(f, "scenario {scenario}: variant {variant} failed (exit {code})")
            }
            E::Copy { csv, source } => write!(f, "{}: {source}", csv.display()),
            E::BCsv { csv, source } => write!(f, "{}: {source}", csv.display()),
            E::Trace(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ScenarioError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        use ScenarioError as E;
        match self {
            E::CreateDir { source, .. } | E::Copy { source, .. } => Some(source),
            E::Calibration(e) => Some(e),
            E::Controller(e) => Some(e),
            E::BCsv { source, .. } => Some(source),
            E::Trace(e) => Some(e),
            E::Unknown { .. } | E::Invalid { .. } | E::Run { .. } => None,
        }
    }
}

/// Why [`write_b_csv`] failed.
#[derive(Debug)]
pub enum BCsvError {
    Trace(TraceError),
    Write { path: PathBuf, source: std::io::Error },
}

impl std::fmt::Display for BCsvError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BCsvError::Trace(e) => write!(f, "{e}"),
            BCsvError::Write { path, source } => write!(f, "{}: {source}", path.display()),
        }
    }
}

impl std::error::Error for BCsvError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            BCsvError::Trace(e) => Some(e),
            BCsvError::Write { source, .. } => Some(source),
        }
    }
}

/// The variants of scenario `name` on top of `base` ([`ScenarioError::Unknown`] for an
/// unknown name).
pub fn variants(name: &str, base: &LaunchConfig, ideal: bool) -> Result<Vec<Variant>, ScenarioError> {
    let mut b = base.clone();
    b.pipeline.clock = ClockMode::Sim;
    b.estimator.observer_gain_per_s = 30.0;
    b.controller.torque_feedback_gain = None;
    b.controller.inertia_ratio = None;
    if ideal {
        make_ideal(&mut b);
    }
    let mut v = Vec::new();
    let with = |mut c: LaunchConfig, f: &dyn Fn(&mut LaunchConfig)| {
        f(&mut c);
        c
    };
    match name {
        "a1-step" => {
            let step = Reference::Step { initial_rad: 0.0, final_rad: 20.0 * std::f64::consts::PI, at_s: 0.1 };
            v = position_variants_with_and_without_compensation(&b, 4.0, 2.9e-3, 6.1e-4, step);
        }
        "a2-triangle" => {
            let triangle = Reference::Triangle { amplitude_rad: 20.0, period_s: 2.0 };
            v = position_variants_with_and_without_compensation(&b, 6.0, 1.2e-1, 1.5e-4, triangle);
        }
        "a3-inertia" => {
            for kt in A3_KT {
                let cfg = with(b.clone(), &|c| {
                    c.pipeline.duration_s = A3_PUSH.0 + A3_PUSH.1 + 0.25;
                    c.controller.mode = ControllerMode::Torque;
                    c.controller.torque_feedback_gain = Some(kt);
                    c.controller.reference = Reference::Constant { value_rad: 0.0 };
                    c.plant.external_torque_nm = 0.2;
                    c.plant.external_from_s = A3_PUSH.0;
                    c.plant.external_for_s = A3_PUSH.1;
                });
                v.push(Variant { name: format!("kt{kt}"), cfg, kt: Some(kt) });
            }
        }
        "a4-blow" => {
            for (vn, kt, comp) in [("kt0.03", 0.03, true), ("kt0", 0.0, true), ("nocomp", 0.03, false)] {
                let cfg = with(b.clone(), &|c| {
                    c.pipeline.duration_s = 3.0;
                    c.controller.mode = ControllerMode::Torque;
                    c.controller.torque_feedback_gain = Some(kt);
                    c.controller.friction_compensation = comp;
                    c.controller.reference = Reference::Constant { value_rad: 50.0 };
                    c.plant.initial_link_rad = 0.5;
                    c.plant.external_torque_nm = 0.3;
                    c.plant.external_from_s = A4_PUFF.0;
                    c.plant.external_for_s = A4_PUFF.1;
                });
                v.push(Variant { name: vn.into(), cfg, kt: Some(kt) });
            }
        }
        "b-conditions" => {
            use backdrive_config::Condition;
            for (vn, cond) in [("a", Condition::A), ("b", Condition::B), ("c", Condition::C), ("d", Condition::D)] {
                let mut c =
                    if base.plant.model == backdrive_config::PlantModel::JointB { b.clone() } else { joint_b_base(&b) };
                c.pipeline.duration_s = 18.5;
                c.joint_b.condition = cond;
                c.plant.external_profile = b_conditions_profile();
                if ideal {
                    c.plant.optical_sensor_imperfections = false;
                    c.plant.friction = false;
                    c.sensor.encoder_counts_per_rev = i32::MAX as u32; // the largest `sensor.encoder_counts_per_rev` the ranges table accepts
                }
                v.push(Variant { name: vn.into(), cfg: c, kt: None });
            }
        }
        other => return Err(ScenarioError::Unknown { name: other.into() }),
    }
    Ok(v)
}

/// The two variants of a position-loop scenario of paper 000 on top of `b`, friction
/// compensation on (`comp`) and off (`nocomp`): a run of `duration_s` with PD gains
/// `kp_nm_per_rad`, `kd_nms_per_rad` following `reference`.
fn position_variants_with_and_without_compensation(
    b: &LaunchConfig,
    duration_s: f64,
    kp_nm_per_rad: f64,
    kd_nms_per_rad: f64,
    reference: Reference,
) -> Vec<Variant> {
    [("comp", true), ("nocomp", false)]
        .into_iter()
        .map(|(vn, comp)| {
            let mut c = b.clone();
            c.pipeline.duration_s = duration_s;
            c.controller.mode = ControllerMode::Position;
            c.controller.kp_nm_per_rad = kp_nm_per_rad;
            c.controller.kd_nms_per_rad = kd_nms_per_rad;
            c.controller.friction_compensation = comp;
            c.controller.reference = reference;
            Variant { name: vn.into(), cfg: c, kt: None }
        })
        .collect()
}

/// Paper 001's columns from a trace: `t_s, ref_arm_rad, filtered_ref_motor_rad,
/// theta_motor_rad, theta_arm_rad, e_u_v, e_f_hat_v, delta_e_f_hat_v, e_applied_v,
/// tau_sensor_nm, tau_ext_nm`.
pub fn write_b_csv(trace: &Path, out: &Path) -> Result<(), BCsvError> {
    use std::fmt::Write as _;
    let t = Trace::load(trace).map_err(BCsvError::Trace)?;
    let cols: [fn(&TraceRow) -> f64; 11] = [
        |r| r.t_s,
        |r| r.ref_rad,
        |r| r.cmd_diag0,
        |r| r.theta_m_rad,
        |r| r.theta_l_rad,
        |r| r.cmd_diag1,
        |r| r.cmd_diag2,
        |r| r.cmd_diag3,
        |r| r.e_v,
        |r| r.tau_t_meas_nm,
        |r| r.tau_ext_nm,
    ];
    let data: Vec<Vec<f64>> = cols.iter().map(|c| t.col(c)).collect();
    let mut s = String::from(
        "t_s,ref_arm_rad,filtered_ref_motor_rad,theta_motor_rad,theta_arm_rad,e_u_v,e_f_hat_v,delta_e_f_hat_v,e_applied_v,tau_sensor_nm,tau_ext_nm\n",
    );
    for i in 0..t.rows.len() {
        let row: Vec<String> = data.iter().map(|c| c[i].to_string()).collect();
        let _ = writeln!(s, "{}", row.join(","));
    }
    std::fs::write(out, s).map_err(|source| BCsvError::Write { path: out.to_path_buf(), source })
}

/// Mean |ref − θ_m| over the last 0.1 s (motor rad).
pub fn final_error_rad(t: &Trace) -> f64 {
    let (r, th, ts) = (t.col(|r| r.ref_rad), t.col(|r| r.theta_m_rad), t.col(|r| r.t_s));
    let end = ts.last().copied().unwrap_or(0.0);
    let e: Vec<f64> = (0..ts.len()).filter(|&i| ts[i] >= end - 0.1).map(|i| (r[i] - th[i]).abs()).collect();
    e.iter().sum::<f64>() / e.len().max(1) as f64
}

/// RMS of ref − θ_m over [from, to] s (motor rad).
pub fn rms_error_rad(t: &Trace, from: f64, to: f64) -> f64 {
    let (r, th, ts) = (t.col(|r| r.ref_rad), t.col(|r| r.theta_m_rad), t.col(|r| r.t_s));
    let e: Vec<f64> = (0..ts.len()).filter(|&i| ts[i] >= from && ts[i] <= to).map(|i| r[i] - th[i]).collect();
    (e.iter().map(|x| x * x).sum::<f64>() / e.len().max(1) as f64).sqrt()
}

/// Least-squares J in `J·a = f` ([`backdrive_ident::least_squares`], one regressor) over the
/// rows where `window` holds, with `a` the central difference of `w` (the acceleration).
/// Returns NaN without excitation.
fn fit_inertia(ts: &[f64], w: &[f64], f: &[f64], window: (f64, f64)) -> f64 {
    let (mut rows, mut targets) = (Vec::new(), Vec::new());
    for i in 1..ts.len().saturating_sub(1) {
        if ts[i] < window.0 || ts[i] > window.1 {
            continue;
        }
        rows.push([(w[i + 1] - w[i - 1]) / (ts[i + 1] - ts[i - 1])]);
        targets.push(f[i]);
    }
    backdrive_ident::least_squares(&rows, &targets).map_or(f64::NAN, |fit| fit.coefs[0])
}

/// Apparent motor inertia by eq. (9), `J̃_m θ̈_m = ũ_m − τ_t/N` with ũ_m = τ_g/N (eq. 11 with
/// no PD): fitted over the push, skipping its first 50 ms transient.
pub fn apparent_motor_inertia(t: &Trace, n: f64, window: (f64, f64)) -> f64 {
    let (ts, w, tg, tt) =
        (t.col(|r| r.t_s), t.col(|r| r.omega_m_rad_s), t.col(|r| r.tau_g_nm), t.col(|r| r.tau_t_meas_nm));
    let f: Vec<f64> = tg.iter().zip(&tt).map(|(g, t)| (g - t) / n).collect();
    fit_inertia(&ts, &w, &f, window)
}

/// Apparent link-side inertia by eq. (14), `(J̃_m N² + J_L) θ̈_L = τ_ext`, from the momentum
/// balance over the puff: the impulse ∫τ_ext dt over the change of the link velocity, each
/// velocity averaged over `avg_s` before the puff and after it, so the joint's own
/// oscillation (spring and observer modes, excited by the puff's edges) averages out.
pub fn apparent_link_inertia(t: &Trace, puff: (f64, f64), avg_s: f64) -> f64 {
    let (ts, w, e) = (t.col(|r| r.t_s), t.col(|r| r.omega_l_rad_s), t.col(|r| r.tau_ext_nm));
    let mean = |from: f64, to: f64| {
        let v: Vec<f64> = (0..ts.len()).filter(|&i| ts[i] >= from && ts[i] < to).map(|i| w[i]).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let end = puff.0 + puff.1;
    let dt = if ts.len() > 1 { ts[1] - ts[0] } else { 0.0 };
    let impulse: f64 = (0..ts.len()).filter(|&i| ts[i] >= puff.0 - dt && ts[i] < end + dt).map(|i| e[i] * dt).sum();
    // The velocity right before and right after: extrapolate the averages to the edges, the
    // joint coasts (eq. 14 with τ_ext = 0) on both sides.
    let before = mean(puff.0 - avg_s, puff.0);
    let after = mean(end, end + avg_s);
    impulse / (after - before)
}

fn series(name: &str, xs: &[f64], ys: &[f64], style: SeriesStyle) -> Series {
    Series { name: name.into(), xs: xs.to_vec(), ys: ys.to_vec(), style }
}

fn panel(title: &str, y: &str, series: Vec<Series>) -> Panel {
    Panel { title: title.into(), x_label: "t [s]".into(), y_label: y.into(), series, x_ticks: Vec::new() }
}

/// Summary and plot of a finished scenario.
fn summarise(name: &str, runs: &[(Variant, Trace)], ideal: bool) -> (Value, Figure) {
    let j = &runs[0].0.cfg.joint;
    let n = j.gear_ratio;
    let mut s = serde_json::Map::new();
    let mut panels = Vec::new();
    match name {
        "a1-step" | "a2-triangle" => {
            let mut pos = Vec::new();
            let mut err = Vec::new();
            for (v, t) in runs {
                let ts = t.col(|r| r.t_s);
                let e: Vec<f64> =
                    t.col(|r| r.ref_rad).iter().zip(t.col(|r| r.theta_m_rad)).map(|(r, th)| r - th).collect();
                let fig = if name == "a1-step" {
                    json!({"final_error_rad": final_error_rad(t)})
                } else {
                    json!({"rms_error_2_6s_rad": rms_error_rad(t, 2.0, 6.0)})
                };
                s.insert(v.name.clone(), fig);
                pos.push(series(&v.name, &ts, &t.col(|r| r.theta_m_rad), SeriesStyle::Line));
                err.push(series(&v.name, &ts, &e, SeriesStyle::Line));
            }
            let t0 = &runs[0].1;
            pos.push(series("reference", &t0.col(|r| r.t_s), &t0.col(|r| r.ref_rad), SeriesStyle::Dashed));
            let key = if name == "a1-step" { "final_error_rad" } else { "rms_error_2_6s_rad" };
            let c = s["comp"][key].as_f64().unwrap_or(f64::NAN);
            let nc = s["nocomp"][key].as_f64().unwrap_or(f64::NAN);
            s.insert("nocomp_over_comp".into(), json!(nc / c));
            panels.push(panel("motor angle", "theta_m [rad]", pos));
            panels.push(panel("position error", "ref - theta_m [rad]", err));
        }
        "a3-inertia" => {
            let mut rows = Vec::new();
            let (mut des, mut act) = (Vec::new(), Vec::new());
            let mut pos = Vec::new();
            for (v, t) in runs {
                let kt = v.kt.unwrap_or(0.0);
                let jt = apparent_motor_inertia(t, n, (A3_PUSH.0 + 0.05, A3_PUSH.0 + A3_PUSH.1));
                let ratio = jt / j.j_m_kgm2;
                let desired = 1.0 / (1.0 + n * kt);
                rows.push(json!({"kt": kt, "desired_ratio": desired, "identified_ratio": ratio,
                                 "identified_j_m_kgm2": jt, "rel_error": (ratio - desired) / desired}));
                des.push(desired);
                act.push(ratio);
                pos.push(series(&v.name, &t.col(|r| r.t_s), &t.col(|r| r.theta_l_rad), SeriesStyle::Line));
            }
            s.insert("variants".into(), Value::Array(rows));
            panels.push(Panel {
                x_ticks: Vec::new(),
                title: "inertia scaling (eq. 9/10)".into(),
                x_label: "desired J~m/Jm".into(),
                y_label: "identified J~m/Jm".into(),
                series: vec![
                    series("identified", &des, &act, SeriesStyle::Points),
                    series("desired", &des, &des, SeriesStyle::Dashed),
                ],
            });
            panels.push(panel("link angle under 0.2 Nm", "theta_L [rad]", pos));
        }
        "a4-blow" => {
            let mut pos = Vec::new();
            let expect_for = |kt: f64| j.j_m_kgm2 / (1.0 + n * kt) * n * n + j.j_l_kgm2;
            for (v, t) in runs {
                let kt = v.kt.unwrap_or(0.0);
                let th = t.col(|r| r.theta_l_rad);
                let start = th.first().copied().unwrap_or(0.0);
                let moved = th.iter().map(|x| (x - start).abs()).fold(0.0, f64::max);
                // A joint that did not move has no measurable inertia.
                let japp = if moved > 0.01 { apparent_link_inertia(t, A4_PUFF, 0.1) } else { f64::NAN };
                s.insert(
                    v.name.clone(),
                    json!({"kt": kt, "friction_compensation": v.cfg.controller.friction_compensation,
                           "max_link_displacement_rad": moved, "moved": moved > 0.01,
                           "apparent_inertia_kgm2": if japp.is_finite() { json!(japp) } else { Value::Null },
                           "passive_joint_inertia_kgm2": expect_for(kt),
                           "rel_error": if japp.is_finite() { json!((japp - expect_for(kt)) / expect_for(kt)) } else { Value::Null }}),
                );
                pos.push(series(&v.name, &t.col(|r| r.t_s), &th, SeriesStyle::Line));
            }
            let t0 = &runs[0].1;
            panels.push(panel("link angle (blown at 1.0 s)", "theta_L [rad]", pos));
            panels.push(panel(
                "external torque",
                "tau_ext [Nm]",
                vec![series("puff", &t0.col(|r| r.t_s), &t0.col(|r| r.tau_ext_nm), SeriesStyle::Line)],
            ));
        }
        "b-conditions" => {
            for (v, t) in runs {
                let ts = t.col(|r| r.t_s);
                let th = t.col(|r| r.theta_l_rad);
                let target = v.cfg.joint_b.step_deg.to_radians();
                let at = |time: f64| -> f64 {
                    let i = ts.iter().position(|&x| x >= time).unwrap_or(ts.len().saturating_sub(1));
                    th.get(i).copied().unwrap_or(f64::NAN)
                };
                let t90 = ts
                    .iter()
                    .zip(&th)
                    .find(|(x, y)| **x >= v.cfg.joint_b.step_at_s && **y >= 0.9 * target)
                    .map(|(x, _)| x - v.cfg.joint_b.step_at_s);
                // The largest |θ_A − base| over [from_s, to_s] (0 if no sample is in it).
                let deflection = |from_s: f64, to_s: f64, base: f64| {
                    ts.iter()
                        .zip(&th)
                        .filter(|(x, _)| **x >= from_s && **x <= to_s)
                        .map(|(_, y)| (y - base).abs())
                        .fold(0.0, f64::max)
                };
                let soft = deflection(6.5, 10.55, at(6.45));
                let impulse = deflection(14.5, 15.5, at(14.45));
                let final_err = (at(18.45) - target).abs();
                s.insert(
                    v.name.clone(),
                    json!({
                        "condition": v.name,
                        "step_error_at_6_4s_rad": (at(6.4) - target).abs(),
                        "time_to_90pct_s": t90,
                        "converged": (at(6.4) - target).abs() < 0.1 * target,
                        "deflection_under_soft_torque_rad": soft,
                        "impulse_deflection_rad": impulse,
                        "final_error_rad": final_err,
                        "returned": final_err < 0.1 * target,
                    }),
                );
                // One panel per condition, as in Fig. 12: arm angle, target, measured torque.
                panels.push(Panel {
                    x_ticks: Vec::new(),
                    title: format!(
                        "({}) {}",
                        v.name,
                        match v.name.as_str() {
                            "a" => "no compensation",
                            "b" => "feed-forward",
                            "c" => "disturbance observer",
                            _ => "feed-forward + DOB",
                        }
                    ),
                    x_label: "t [s]".into(),
                    y_label: "rad / Nm".into(),
                    series: vec![
                        series("arm angle [rad]", &ts, &th, SeriesStyle::Line),
                        series("target [rad]", &ts, &t.col(|r| r.ref_rad), SeriesStyle::Dashed),
                        series("sensor torque [Nm]", &ts, &t.col(|r| r.tau_t_meas_nm), SeriesStyle::Line),
                    ],
                });
            }
        }
        _ => {}
    }
    let summary = json!({"scenario": name, "ideal": ideal, "results": Value::Object(s)});
    let title = SCENARIOS.iter().find(|x| x.0 == name).map(|x| x.1).unwrap_or(name);
    let title = title.split(':').next().unwrap_or(title);
    let cols = if name == "b-conditions" { 2 } else { panels.len().max(1) };
    let rows = panels.len().div_ceil(cols).max(1);
    let fig = Figure {
        title: format!("{name}{}: {title}", if ideal { " (ideal)" } else { "" }),
        panels,
        grid: (rows, cols),
        size_px: (640 * cols as u32, 480 * rows as u32),
    };
    (summary, fig)
}

/// Runs scenario `name` on the simulated clock; with `realtime`, also on the real-time
/// pipeline, and prints both beside the paper's expectation.
pub fn run(name: &str, base: &LaunchConfig, out: &Path, ideal: bool, realtime: bool) -> Result<(), ScenarioError> {
    run_on(name, base, out, ideal, ClockMode::Sim)?;
    if realtime {
        run_on(name, base, out, ideal, ClockMode::Realtime)?;
        print_comparison(name, &out.join(name), &out.join(format!("{name}-realtime")));
    }
    Ok(())
}

/// The simulated and the real-time figures side by side (a3: the identified ratios beside
/// 1/(1 + N·K_t)).
fn print_comparison(name: &str, sim_dir: &Path, rt_dir: &Path) {
    let read = |d: &Path| -> Value {
        std::fs::read_to_string(d.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default()
    };
    let (sim, rt) = (read(sim_dir), read(rt_dir));
    match name {
        "a3-inertia" => {
            backdrive_rt::outln!("a3-inertia, identified J~m/Jm: simulated clock vs real time (eq. 10: 1/(1 + N·K_t))");
            backdrive_rt::outln!(
                "{:>6} {:>12} {:>12} {:>12} {:>10}",
                "K_t",
                "eq. (10)",
                "simulated",
                "real time",
                "rt/eq.10"
            );
            let list = |v: &Value| v["results"]["variants"].as_array().cloned().unwrap_or_default();
            let (sv, rv) = (list(&sim), list(&rt));
            for (a, b) in sv.iter().zip(rv.iter()) {
                let d = a["desired_ratio"].as_f64().unwrap_or(f64::NAN);
                let r = b["identified_ratio"].as_f64().unwrap_or(f64::NAN);
                backdrive_rt::outln!(
                    "{:>6} {:>12.4} {:>12.4} {:>12.4} {:>10.3}",
                    a["kt"],
                    d,
                    a["identified_ratio"].as_f64().unwrap_or(f64::NAN),
                    r,
                    r / d
                );
            }
        }
        _ => {
            backdrive_rt::outln!("{name}: simulated clock {}", serde_json::to_string(&sim).unwrap_or_default());
            backdrive_rt::outln!("{name}: real time       {}", serde_json::to_string(&rt).unwrap_or_default());
        }
    }
}

fn run_on(name: &str, base: &LaunchConfig, out: &Path, ideal: bool, clock: ClockMode) -> Result<(), ScenarioError> {
    let vs = variants(name, base, ideal)?;
    let vs: Vec<Variant> = vs
        .into_iter()
        .map(|mut v| {
            v.cfg.pipeline.clock = clock;
            if clock == ClockMode::Realtime {
                v.cfg.pipeline.runner = backdrive_config::Runner::Processes;
            }
            v
        })
        .collect();
    let rt = clock == ClockMode::Realtime;
    let dir = if rt { out.join(format!("{name}-realtime")) } else { out.join(name) };
    std::fs::create_dir_all(&dir).map_err(|source| ScenarioError::CreateDir { dir: dir.clone(), source })?;
    let runs_dir: PathBuf = dir.join("runs");
    // The Torque Encoder's angle-dependent offset (II.E) is compensated with a calibrated map
    // (feed-forward, as in the paper): calibrate first unless a map is configured or the
    // sensor is ideal (on the simulated clock; a real-time run reuses that map).
    let mut vs = vs;
    let joint_a = vs.iter().all(|v| v.cfg.plant.model == backdrive_config::PlantModel::JointA);
    if joint_a && base.estimator.offset_map.is_none() && !ideal && base.plant.torque_encoder.angle_offset {
        let map = out.join(name).join("torque-offset.map");
        if !rt || !map.exists() {
            backdrive_rt::elogln!(
                "backdrive: scenario {name}: calibrating the torque offset first ({CALIBRATION_SWEEP_S} s sweep)"
            );
            crate::calibrate::torque_offset(base, &map, CALIBRATION_SWEEP_S, 1.2)
                .map_err(ScenarioError::Calibration)?;
        }
        for v in &mut vs {
            v.cfg.estimator.offset_map = Some(map.display().to_string());
        }
    }
    let mut runs = Vec::new();
    for v in vs {
        if let Some(violation) = v.cfg.validate().into_iter().next() {
            return Err(ScenarioError::Invalid { scenario: name.into(), variant: v.name, violation });
        }
        crate::config_check::check_controller(&v.cfg, &format!("scenario {name}/{}", v.name))
            .map_err(ScenarioError::Controller)?;
        let clock_label = if rt { "s, real time" } else { "s simulated" };
        backdrive_rt::elogln!(
            "backdrive: scenario {name}: variant {} ({} {clock_label})",
            v.name,
            v.cfg.pipeline.duration_s
        );
        let opts = RunOptions {
            out: runs_dir.clone(),
            config_label: format!("scenario {name}/{}", v.name),
            quiet: true,
            progress: false,
        };
        let r = run_pipeline(v.cfg.clone(), &opts);
        let Some(run_dir) = r.completed_dir().map(|d| d.to_path_buf()) else {
            return Err(ScenarioError::Run { scenario: name.into(), variant: v.name, code: r.failed_code() });
        };
        let csv = dir.join(format!("{}.csv", v.name));
        if name == "b-conditions" {
            write_b_csv(&run_dir.join("trace.csv"), &csv)
                .map_err(|source| ScenarioError::BCsv { csv: csv.clone(), source })?;
        } else {
            std::fs::copy(run_dir.join("trace.csv"), &csv)
                .map_err(|source| ScenarioError::Copy { csv: csv.clone(), source })?;
        }
        let traced = if name == "b-conditions" { run_dir.join("trace.csv") } else { csv.clone() };
        let t = Trace::load(&traced).map_err(ScenarioError::Trace)?;
        runs.push((v, t));
    }
    let (summary, fig) = summarise(name, &runs, ideal);
    let _ = std::fs::write(dir.join("summary.json"), serde_json::to_string_pretty(&summary).unwrap_or_default());
    let png = dir.join(format!("{name}.png"));
    match render_png(&fig, &png) {
        Ok(o) if !o.text_rendered => backdrive_rt::elogln!("backdrive: no font found: {} has no text", png.display()),
        Ok(_) => {}
        Err(e) => backdrive_rt::elogln!("backdrive: plot {}: {e}", png.display()),
    }
    backdrive_rt::outln!("{}", serde_json::to_string_pretty(&summary).unwrap_or_default());
    backdrive_rt::outln!("scenario {name}: {} ({}), summary.json, {}", dir.display(), runs.len(), png.display());
    Ok(())
}
