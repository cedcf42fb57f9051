//! Paper 000's claims, through the real five-process pipeline on the simulated clock
//! (`backdrive scenario …`, `backdrive calibrate torque-offset`).

use backdrive_e2e::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn backdrive_run(args: &[&str]) -> std::process::Output {
    Command::new(backdrive()).current_dir(root()).args(args).output().expect("run backdrive")
}

/// One torque-offset calibration shared by the non-ideal scenarios, and a config using it.
fn calibrated_config() -> &'static PathBuf {
    static CFG: OnceLock<PathBuf> = OnceLock::new();
    CFG.get_or_init(|| {
        let dir = tmpdir("paper000-cal");
        let map = dir.join("torque-offset.map");
        let o = backdrive_run(&["calibrate", "torque-offset", "--out", map.to_str().unwrap(), "--sweep-s", "20"]);
        exited_with(&o, 0);
        let text = std::fs::read_to_string(&map).unwrap();
        assert!(
            text.starts_with("# backdrive torque-offset map") && text.contains("\njoint = \"joint-a\"\n"),
            "{text}"
        );
        let line = format!("offset_map = \"{}\"", map.display());
        config(&dir, &[("# offset_map = \"calibration/torque-offset.map\"", &line)], "")
    })
}

/// A scenario's summary (`results`) and the folder holding each variant's `<variant>.csv`.
fn scenario_dir(name: &str, cfg: &Path, ideal: bool) -> (serde_json::Value, PathBuf) {
    let out = tmpdir(&format!("paper000-{name}-{ideal}"));
    let mut args = vec!["scenario", name, "--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()];
    if ideal {
        args.push("--ideal");
    }
    let o = backdrive_run(&args);
    exited_with(&o, 0);
    let dir = out.join(name);
    assert!(dir.join(format!("{name}.png")).exists(), "plot");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    // every variant's CSV has one row per cycle and the required columns (t_s, ref_rad,
    // theta_m_rad, theta_l_rad, omega_m_rad_s, tau_m_nm, tau_t_nm, tau_f_hat_nm, tau_ext_nm,
    // …: it is a trace.csv, each row a TraceRow)
    let first =
        std::fs::read_dir(&dir).unwrap().flatten().find(|e| e.path().extension().is_some_and(|x| x == "csv")).unwrap();
    let rows = trace_file(&first.path());
    assert!(!rows.is_empty());
    (s["results"].clone(), dir)
}

/// A variant's `<variant>.csv` (a copy of its run's `trace.csv`).
fn trace_file(p: &Path) -> Vec<TraceRow> {
    backdrive_report::read_trace(p).unwrap_or_else(|e| panic!("{e}"))
}

/// Exp. 1 (Fig. 10): step 0 → 20π rad (motor) with the paper's low gains K_p = 2.9e-3 Nm/rad,
/// K_d = 6.1e-4 Nm·s/rad (ζ ≈ 1, ω_n = 9.6 rad/s, reading notes). Final error = mean
/// |ref − θ_m| over the last 0.1 s, computed here from each variant's trace.
///
/// * Without compensation the motor sticks where the spring of the PD loop no longer beats
///   friction: at rest |K_p·e| ≤ F_s, so e ≤ F_s/K_p = 13.8 rad (+1 encoder count); it
///   approaches from below without overshoot (ζ ≥ 1, friction ≥ F_c while sliding), so it
///   stops no nearer than F_c/K_p = 10.3 rad (−5 % for the lag of the estimated velocity in
///   the K_d term, which can slightly underdamp the approach).
/// * With compensation the friction observer acts as an integrator: at rest (ω = ω̇ = 0) the
///   observer input is τ_m − τ_t/N = K_p·e + τ̂_f + δ, so τ̂_f drifts at L·(K_p·e + δ) (L = 30/s,
///   δ the torque-channel error at the motor, ≤ half an incremental quantum, 0.063/2/N Nm).
///   Resting for T seconds requires that drift to stay within the stick band 2·F_s, so
///   |e| ≤ 2·F_s/(L·K_p·T) + δ/K_p, with T the time the motor has rested before the end of
///   the run (read from the trace). This is a bound from the loop, not a measured value.
#[test]
fn a1_friction_compensation_cuts_the_final_error_tenfold() {
    let (kp, fc, fs, l, n) = (2.9e-3, 0.030, 0.040, 30.0, 100.0);
    let count = std::f64::consts::TAU / 1000.0;
    let delta = 6.3e-2 / 2.0 / n;
    let (_, dir) = scenario_dir("a1-step", calibrated_config(), false);
    let final_error_and_rest = |variant: &str| {
        let rows = trace_file(&dir.join(format!("{variant}.csv")));
        let end = rows.last().unwrap().t_s;
        assert!((end - 3.9995).abs() < 1e-9, "4 s at 2 kHz: {end}");
        assert_eq!(rows.last().unwrap().ref_rad, 20.0 * std::f64::consts::PI, "the step reference");
        let last: Vec<&TraceRow> = rows.iter().filter(|x| x.t_s >= end - 0.1).collect();
        let e = last.iter().map(|x| (x.ref_rad - x.theta_m_rad).abs()).sum::<f64>() / last.len() as f64;
        let th_end = rows.last().unwrap().theta_m_rad;
        let moved = rows.iter().rposition(|x| x.theta_m_rad != th_end).unwrap();
        (e, end - rows[moved].t_s)
    };
    let (nocomp, _) = final_error_and_rest("nocomp");
    assert!(
        nocomp > 0.95 * fc / kp && nocomp < fs / kp + count,
        "without compensation the motor must stick in [F_c/K_p, F_s/K_p] = [{}, {}] rad: {nocomp}",
        fc / kp,
        fs / kp
    );
    let (comp, rested) = final_error_and_rest("comp");
    assert!(rested > 1.5, "the compensated motor rests at the end (rested {rested} s)");
    let bound = 2.0 * fs / (l * kp * rested) + delta / kp;
    assert!(comp < bound, "with compensation |e| ≤ 2F_s/(L·K_p·T) + δ/K_p = {bound} rad (T = {rested} s): {comp}");
    // with T > 1.5 s the two bounds alone give the claim: 0.95·F_c/K_p over the bound is ≥ 13
    assert!(nocomp >= 10.0 * comp, "comp {comp} rad, nocomp {nocomp} rad");
}

/// Exp. 2 (Fig. 11): the triangle is tracked with a lower RMS error with compensation.
///
/// The RMS error of `ref − θ_m` over 2–6 s (the README's figure) is computed here from each
/// variant's CSV (README: one row per cycle, columns `t_s, ref_rad, theta_m_rad, …`), after
/// checking that the reference is the triangle of the README (±20 rad, period 2 s); the
/// scenario's own `summary.json` must report the same figure.
#[test]
fn a2_friction_compensation_lowers_the_rms_error() {
    let (r, dir) = scenario_dir("a2-triangle", calibrated_config(), false);
    let rms = |variant: &str| {
        let rows = trace_file(&dir.join(format!("{variant}.csv")));
        assert!(rows.last().unwrap().t_s >= 6.0 - 0.001, "{variant}: the trace covers 2–6 s");
        let w: Vec<&TraceRow> = rows.iter().filter(|x| x.t_s >= 2.0 && x.t_s <= 6.0).collect();
        assert!(w.len() >= 7999, "{variant}: {} rows in 2–6 s at 2 kHz", w.len());
        // ±20 rad at 40 rad/s (80 rad per half period of 1 s): 0.02 rad per 0.5 ms sample.
        let (lo, hi) = w.iter().fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x.ref_rad), b.max(x.ref_rad)));
        assert!((hi - 20.0).abs() <= 0.021 && (lo + 20.0).abs() <= 0.021, "{variant}: reference {lo}..{hi}");
        let at = |t: f64| w.iter().min_by(|a, b| (a.t_s - t).abs().total_cmp(&(b.t_s - t).abs())).unwrap().ref_rad;
        for t in [2.1, 2.6, 3.3, 3.9] {
            // Period 2 s, and a zero-mean symmetric triangle: ref(t + 1 s) = −ref(t).
            assert!((at(t) - at(t + 2.0)).abs() < 1e-6, "{variant}: not periodic in 2 s at {t} s");
            assert!((at(t) + at(t + 1.0)).abs() < 1e-6, "{variant}: not antisymmetric at {t} s");
        }
        let e2 = w.iter().map(|x| (x.ref_rad - x.theta_m_rad).powi(2)).sum::<f64>() / w.len() as f64;
        let e = e2.sqrt();
        let reported = r[variant]["rms_error_2_6s_rad"].as_f64().unwrap();
        assert!((reported - e).abs() <= 1e-9 * e, "{variant}: summary {reported}, from the CSV {e}");
        e
    };
    let (comp, nocomp) = (rms("comp"), rms("nocomp"));
    assert!(comp > 0.0 && comp < nocomp, "RMS error 2–6 s: comp {comp} rad, nocomp {nocomp} rad");
}

/// Link-side angular acceleration by least squares of ω_L over `[from, to)` s, and the mean
/// τ_ext over the same rows (the plant's own columns, not the scenario's identification).
fn link_accel_and_push(rows: &[TraceRow], from: f64, to: f64) -> (f64, f64) {
    let sel: Vec<&TraceRow> = rows.iter().filter(|r| r.t_s >= from && r.t_s < to).collect();
    let n = sel.len() as f64;
    let (mt, mw) = (sel.iter().map(|r| r.t_s).sum::<f64>() / n, sel.iter().map(|r| r.omega_l_rad_s).sum::<f64>() / n);
    let sxy: f64 = sel.iter().map(|r| (r.t_s - mt) * (r.omega_l_rad_s - mw)).sum();
    let sxx: f64 = sel.iter().map(|r| (r.t_s - mt).powi(2)).sum();
    (sxy / sxx, sel.iter().map(|r| r.tau_ext_nm).sum::<f64>() / n)
}

/// Fig. 12 / eq. (10): without friction and sensor imperfections the inertia ratio equals
/// 1/(1 + N·K_t), for the K_t list of Fig. 12 (0 … 0.09), at the default actuation delay.
///
/// Computed here from each trace, independently of the scenario's fit of the motor side:
/// under torque feedback only (eq. 13, gravity compensated) the joint obeys eq. (14),
/// (J̃_m·N² + J_L)·θ̈_L = τ_ext, so J̃_m = (τ_ext/θ̈_L − J_L)/N² with θ̈_L the least-squares slope
/// of ω_L over the push (0.55–1.5 s, skipping the first 50 ms of the spring mode's ring-in).
///
/// Tolerance 1 % on the ratio: at constant acceleration the spring torque is constant, so the
/// delayed feedback K_t·τ_t(t − d) equals K_t·τ_t(t) and a pure delay leaves eq. (14) exact; the
/// decaying spring-mode transient averages out of a 0.95 s regression (mode ≈ 1e3 rad/s), and
/// subtracting J_L magnifies a relative error of J by at most J/(J̃_m·N²) = 1.7 (K_t = 0.09).
#[test]
fn a3_ideal_inertia_ratio_matches_eq_10() {
    let (n, j_m, j_l) = (100.0, 2.94e-5, 2.08e-2);
    let kts = [0.0, 0.01, 0.02, 0.03, 0.05, 0.09];
    let cfg = config(&tmpdir("paper000-a3cfg"), &[], "");
    let (r, dir) = scenario_dir("a3-inertia", &cfg, true);
    let listed: Vec<f64> = r["variants"].as_array().unwrap().iter().map(|v| v["kt"].as_f64().unwrap()).collect();
    assert_eq!(listed, kts, "the K_t list of Fig. 12");
    for kt in kts {
        let rows = trace_file(&dir.join(format!("kt{kt}.csv")));
        let (accel, push) = link_accel_and_push(&rows, 0.55, 1.5);
        assert!((push - 0.2).abs() < 1e-9, "K_t {kt}: the 0.2 Nm push over the window, got {push}");
        let ratio = (push / accel - j_l) / (n * n) / j_m;
        let want = 1.0 / (1.0 + n * kt);
        assert!(((ratio - want) / want).abs() < 0.01, "K_t {kt}: ratio from θ̈_L {ratio}, eq. (10) {want}");
    }
}

/// Fig. 13 / eq. (14): under torque feedback with K_t = 0.03 (ratio 1/4, the paper's achieved
/// shaping) the link moves like a passive joint of inertia J̃_m·N² + J_L = 2.94e-5/4·1e4 +
/// 2.08e-2 = 0.0943 kg·m²; with K_t = 0 it is the plain J_m·N² + J_L = 0.3148 kg·m².
///
/// Computed here from each trace by the momentum balance over the 0.3 Nm puff (1.0–1.4 s):
/// J = ∫τ_ext dt / (ω_L after − ω_L before), each velocity the mean over 0.1 s outside the
/// puff (the joint coasts there, eq. 14 with τ_ext = 0, so the spring mode averages out).
/// Tolerance 1 %: as in a3, a pure delay does not change eq. (14); what is left is the spring
/// and observer modes' ring-down inside the 0.1 s averages.
#[test]
fn a4_ideal_link_moves_like_a_passive_joint() {
    let cfg = config(&tmpdir("paper000-a4cfg"), &[], "");
    let (_, dir) = scenario_dir("a4-blow", &cfg, true);
    for (v, want) in [("kt0.03", 2.94e-5 / 4.0 * 1e4 + 2.08e-2), ("kt0", 2.94e-5 * 1e4 + 2.08e-2)] {
        let rows = trace_file(&dir.join(format!("{v}.csv")));
        let dt = rows[1].t_s - rows[0].t_s;
        let pushed: Vec<f64> = rows.iter().filter(|r| r.tau_ext_nm != 0.0).map(|r| r.t_s).collect();
        let (from, to) = (pushed[0], *pushed.last().unwrap() + dt);
        assert!((from - 1.0).abs() < 1e-6 && (to - 1.4).abs() < 1e-6, "{v}: puff {from}..{to}");
        let impulse: f64 = rows.iter().map(|r| r.tau_ext_nm * dt).sum();
        assert!((impulse - 0.3 * 0.4).abs() < 1e-6, "{v}: impulse {impulse}");
        let mean = |a: f64, b: f64| {
            let s: Vec<f64> = rows.iter().filter(|r| r.t_s >= a && r.t_s < b).map(|r| r.omega_l_rad_s).collect();
            s.iter().sum::<f64>() / s.len() as f64
        };
        let got = impulse / (mean(to, to + 0.1) - mean(from - 0.1, from));
        assert!(((got - want) / want).abs() < 0.01, "{v}: apparent {got} kg·m², passive joint {want}");
    }
}

/// The stable range of the ratio, as the refusal states it: `(ratio_min, kt_max)` from
/// "the stable range is ratio ≥ X (K_t ≤ Y)".
fn stated_bound(t: &str) -> (f64, f64) {
    let after = |key: &str| -> f64 {
        let i = t.find(key).unwrap_or_else(|| panic!("no {key:?} in {t}")) + key.len();
        let num: String = t[i..].chars().take_while(|c| c.is_ascii_digit() || *c == '.').collect();
        num.parse().unwrap_or_else(|_| panic!("{key:?} {num:?} in {t}"))
    };
    (after("stable range is ratio ≥ "), after("(K_t ≤ "))
}

fn launch_ratio(name: &str, ratio: f64) -> (std::process::Output, Option<PathBuf>) {
    let dir = tmpdir(name);
    let set = format!("inertia_ratio = {ratio}\nmode = \"torque\" ");
    let cfg = config(&dir, &[("mode = \"position\" ", &set)], "");
    launch(&cfg, &dir.join("out"), &["--sim", "--duration", "1"])
}

/// A desired inertia ratio outside the stable range of the sampled-data loop is refused at
/// start-up, with the key and the bound in the message; a ratio just inside the bound runs,
/// one just outside it is refused with the same bound.
///
/// The bound's value, from the README (paper 000 modelling choices, series spring, 50 µs
/// actuation delay): every gain of Fig. 12 is stable (K_t = 0.09 is, so K_t_max > 0.09), and
/// the zero-delay bound K_t ≤ 0.148 caps it (the series bound falls with the delay), so
/// ratio_min = 1/(1 + N·K_t_max) (eq. 10, N = 100) lies in (1/15.8, 1/10).
#[test]
fn an_unstable_inertia_ratio_is_refused_with_its_bound() {
    let n = 100.0;
    let (o, run) = launch_ratio("paper000-unstable", 0.05);
    let t = exited_with(&o, 2);
    assert!(t.contains("controller.inertia_ratio") && t.contains("stable range is ratio ≥"), "{t}");
    assert!(run.is_none());
    // eq. (10): the refused ratio 0.05 is K_t = (1/0.05 − 1)/N = 0.19.
    assert!(t.contains("K_t = 0.1900 gives spectral radius"), "{t}");
    let (ratio_min, kt_max) = stated_bound(&t);
    assert!(kt_max > 0.09 && kt_max < 0.148, "K_t ≤ {kt_max}: outside (0.09, 0.148)");
    assert!(ratio_min > 1.0 / (1.0 + n * 0.148) && ratio_min < 1.0 / (1.0 + n * 0.09), "{ratio_min}");
    assert!((ratio_min - 1.0 / (1.0 + n * kt_max)).abs() < 2e-4, "eq. (10): {ratio_min} vs K_t {kt_max}");
    // Both sides of the bound (it is printed to 4 decimals: ±0.001 is outside the rounding).
    let (o, run) = launch_ratio("paper000-inside", ratio_min + 0.001);
    exited_with(&o, 0);
    assert!(run.is_some_and(|r| r.join("report.json").exists()), "the run just inside the bound");
    let (o, run) = launch_ratio("paper000-outside", ratio_min - 0.001);
    let t = exited_with(&o, 2);
    assert!(run.is_none(), "{t}");
    assert_eq!(stated_bound(&t), (ratio_min, kt_max), "the same bound: {t}");
}
