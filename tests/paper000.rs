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
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let text = std::fs::read_to_string(&map).unwrap();
        assert!(text.starts_with("# backdrive torque-offset map v1 joint=joint-a"), "{text}");
        let line = format!("offset_map = \"{}\"", map.display());
        config(&dir, &[("# offset_map = \"calibration/torque-offset.map\"", &line)], "")
    })
}

fn scenario(name: &str, cfg: &Path, ideal: bool) -> serde_json::Value {
    let out = tmpdir(&format!("paper000-{name}-{ideal}"));
    let mut args = vec!["scenario", name, "--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()];
    if ideal {
        args.push("--ideal");
    }
    let o = backdrive_run(&args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let dir = out.join(name);
    assert!(dir.join(format!("{name}.png")).exists(), "plot");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    // every variant's CSV has one row per cycle and the required columns
    let first =
        std::fs::read_dir(&dir).unwrap().flatten().find(|e| e.path().extension().is_some_and(|x| x == "csv")).unwrap();
    let (h, rows) = trace_file(&first.path());
    for c in [
        "t_s",
        "ref_rad",
        "theta_m_rad",
        "theta_l_rad",
        "omega_m_rad_s",
        "tau_m_nm",
        "tau_t_nm",
        "tau_f_hat_nm",
        "tau_ext_nm",
    ] {
        col(&h, c);
    }
    assert!(!rows.is_empty());
    s["results"].clone()
}

fn trace_file(p: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let s = std::fs::read_to_string(p).unwrap();
    let mut lines = s.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    (header, rows)
}

/// Exp. 1 (Fig. 10): with the low gains (K_p 2.9e-3) static friction leaves a large error
/// (F_s/K_p ≈ 14 rad); the friction observer's compensation must cut it at least 10×.
#[test]
fn a1_friction_compensation_cuts_the_final_error_tenfold() {
    let r = scenario("a1-step", calibrated_config(), false);
    let comp = r["comp"]["final_error_rad"].as_f64().unwrap();
    let nocomp = r["nocomp"]["final_error_rad"].as_f64().unwrap();
    assert!(nocomp > 1.0, "without compensation the joint sticks far from the target: {nocomp}");
    assert!(nocomp >= 10.0 * comp, "comp {comp} rad, nocomp {nocomp} rad");
}

/// Exp. 2 (Fig. 11): the triangle is tracked with a lower RMS error with compensation.
#[test]
fn a2_friction_compensation_lowers_the_rms_error() {
    let r = scenario("a2-triangle", calibrated_config(), false);
    let comp = r["comp"]["rms_error_2_6s_rad"].as_f64().unwrap();
    let nocomp = r["nocomp"]["rms_error_2_6s_rad"].as_f64().unwrap();
    assert!(comp < nocomp, "comp {comp}, nocomp {nocomp}");
}

/// Fig. 12 / eq. (10): without friction and sensor imperfections the identified inertia ratio
/// equals 1/(1 + N·K_t), at the default actuation delay (`pipeline.actuation_delay_us` = 50 µs,
/// the delay the real-time chain is assumed to deliver), K_t = 0.09 included.
///
/// Tolerance 1 %, from the physics: the ratio is identified from the acceleration under a
/// constant push. At constant acceleration the spring torque τ_t is constant, so the delayed
/// feedback K_t·τ_t(t − d) equals K_t·τ_t(t): a pure delay d does not change the steady-state
/// ratio at all. It enters only through the decaying transient of the spring mode (the loop is
/// stable at every K_t here: the launcher refuses unstable gains), a relative error of the order
/// of d·|τ̇_t|/|τ_t| averaged over the fit window, well below 1 %.
#[test]
fn a3_ideal_inertia_ratio_matches_eq_10() {
    let cfg = config(&tmpdir("paper000-a3cfg"), &[], "");
    let r = scenario("a3-inertia", &cfg, true);
    let vs = r["variants"].as_array().unwrap();
    assert_eq!(vs.len(), 6);
    for v in vs {
        let (d, got) = (v["desired_ratio"].as_f64().unwrap(), v["identified_ratio"].as_f64().unwrap());
        assert!(((got - d) / d).abs() < 0.01, "K_t {}: identified {got}, desired {d}", v["kt"]);
    }
}

/// Fig. 13 / eq. (14): under torque feedback with K_t = 0.03 the link moves like a passive
/// joint of inertia J̃_m·N² + J_L (within 1 % without friction and sensor imperfections).
#[test]
fn a4_ideal_link_moves_like_a_passive_joint() {
    let cfg = config(&tmpdir("paper000-a4cfg"), &[], "");
    let r = scenario("a4-blow", &cfg, true);
    for v in ["kt0.03", "kt0"] {
        let x = &r[v];
        let (got, want) =
            (x["apparent_inertia_kgm2"].as_f64().unwrap(), x["passive_joint_inertia_kgm2"].as_f64().unwrap());
        assert!(((got - want) / want).abs() < 0.01, "{v}: apparent {got}, passive joint {want}");
    }
    assert!(
        (r["kt0.03"]["passive_joint_inertia_kgm2"].as_f64().unwrap() - (2.94e-5 / 4.0 * 1e4 + 2.08e-2)).abs() < 1e-9
    );
}

/// A desired inertia ratio outside the stable range of the sampled-data loop is refused at
/// start-up, with the key and the bound in the message.
#[test]
fn an_unstable_inertia_ratio_is_refused_with_its_bound() {
    let dir = tmpdir("paper000-unstable");
    let cfg = config(&dir, &[("mode = \"position\" ", "inertia_ratio = 0.05\nmode = \"torque\" ")], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "1"]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("controller.inertia_ratio") && t.contains("stable range is ratio ≥"), "{t}");
    assert!(run.is_none());
}
