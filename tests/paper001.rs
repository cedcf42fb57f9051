//! Paper 001's procedures and claims, through the real pipeline on the simulated clock
//! (`configs/joint-b.toml`).

use backdrive_e2e::*;
use std::process::Command;

fn run(args: &[&str]) -> String {
    let o = Command::new(backdrive()).current_dir(root()).args(args).output().expect("run backdrive");
    let t = text(&o);
    assert_eq!(o.status.code(), Some(0), "{t}");
    t
}

fn value_after(text: &str, key: &str) -> f64 {
    let rest = &text[text.find(key).unwrap_or_else(|| panic!("no `{key}` in {text}")) + key.len()..];
    rest.trim_start()
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e'))
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// IV.B: the calibration rig's least-squares line recovers the sensor's τ = 6.53·e + 0.20
/// within 1 % (gain) and 1 % of the 2 Nm range (offset), and the estimator loads the file.
#[test]
fn torque_sensor_calibration_recovers_gain_and_offset() {
    let dir = tmpdir("paper001-cal");
    let out = dir.join("ts.cal");
    run(&["calibrate", "torque-sensor", "--config", "configs/joint-b.toml", "--out", out.to_str().unwrap()]);
    let text = std::fs::read_to_string(&out).unwrap();
    let a = value_after(&text, "a_nm_per_v=");
    let b = value_after(&text, "b_nm=");
    assert!((a - 6.53).abs() / 6.53 < 0.01, "gain {a}");
    assert!((b - 0.20).abs() < 0.02, "offset {b}");
    assert!(text.contains("joint=joint-b"));
}

/// IV.A: the duty sweep through the pipeline and the least-squares fit of eq. (4) recover
/// the plant's E_c = 1.8295 V and E_v = 0.030374 V·s/rad within 5 % (a short sweep: 0.05 s
/// per step up to 40 % duty).
#[test]
fn friction_identification_recovers_ec_and_ev() {
    let dir = tmpdir("paper001-id");
    let out = dir.join("f.model");
    run(&["identify", "friction", "--out", out.to_str().unwrap(), "--dwell-s", "0.05", "--max-duty-pct", "40"]);
    let text = std::fs::read_to_string(&out).unwrap();
    let ec = value_after(&text, "e_c_v=");
    let ev = value_after(&text, "e_v_vs_per_rad=");
    assert!((ec - 1.8295).abs() / 1.8295 < 0.05, "E_c {ec}");
    assert!((ev - 0.030374).abs() / 0.030374 < 0.05, "E_v {ev}");
    assert!(out.with_extension("png").exists());
}

/// IV.C, Fig. 12: (c) and (d) converge to the 5° step, (a) and (b) do not; (c) yields to the
/// soft external torque and returns after it is removed.
#[test]
fn b_conditions_reproduce_the_papers_claims() {
    let out = tmpdir("paper001-b");
    run(&["scenario", "b-conditions", "--config", "configs/joint-b.toml", "--out", out.to_str().unwrap()]);
    let dir = out.join("b-conditions");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let r = &s["results"];
    for c in ["c", "d"] {
        assert_eq!(r[c]["converged"], true, "({c}) must converge: {}", r[c]);
    }
    for c in ["a", "b"] {
        assert_eq!(r[c]["converged"], false, "({c}) must not converge: {}", r[c]);
    }
    let target = 5f64.to_radians();
    assert!(r["c"]["deflection_under_soft_torque_rad"].as_f64().unwrap() > 0.1 * target, "(c) yields: {}", r["c"]);
    assert_eq!(r["c"]["returned"], true, "(c) returns: {}", r["c"]);
    let (h, rows) = {
        let t = std::fs::read_to_string(dir.join("c.csv")).unwrap();
        let mut l = t.lines();
        let h: Vec<String> = l.next().unwrap().split(',').map(String::from).collect();
        (h, l.count())
    };
    assert_eq!(
        h.join(","),
        "t_s,ref_arm_rad,filtered_ref_motor_rad,theta_motor_rad,theta_arm_rad,e_u_v,e_f_hat_v,delta_e_f_hat_v,e_applied_v,tau_sensor_nm,tau_ext_nm"
    );
    assert_eq!(rows, 37_000, "one row per cycle over 18.5 s");
    assert!(dir.join("b-conditions.png").exists());
}
