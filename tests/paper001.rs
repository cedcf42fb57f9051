//! Paper 001's procedures and claims, through the real pipeline on the simulated clock
//! (`configs/joint-b.toml`).

use backdrive_e2e::*;
use std::process::Command;

fn run(args: &[&str]) -> String {
    let o = Command::new(backdrive()).current_dir(root()).args(args).output().expect("run backdrive");
    let t = exited_with(&o, 0);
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

/// `configs/joint-b.toml` with `replace` pairs substituted, written to `dir`.
fn joint_b_config(dir: &std::path::Path, replace: &[(&str, &str)]) -> std::path::PathBuf {
    let mut text = std::fs::read_to_string(root().join("configs/joint-b.toml")).unwrap();
    for (a, b) in replace {
        assert!(text.contains(a), "joint-b.toml has no `{a}`");
        text = text.replace(a, b);
    }
    let p = dir.join("joint-b.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// `text` with the value of its `key = ` line(s) replaced; panics if there is none.
fn set_value(text: &str, key: &str, value: &str) -> String {
    assert!(text.lines().any(|l| l.trim_start().starts_with(key)), "no `{key}` line in {text}");
    let lines: Vec<String> = text
        .lines()
        .map(|l| if l.trim_start().starts_with(key) { format!("{key}{value}") } else { l.to_string() })
        .collect();
    lines.join("\n") + "\n"
}

/// One column of a run's trace.csv.
fn trace_col(run: &std::path::Path, c: fn(&TraceRow) -> f64) -> Vec<f64> {
    trace(run).iter().map(c).collect()
}

/// IV.B: the calibration rig's least-squares line recovers the sensor's τ = 6.53·e + 0.20,
/// and the estimator uses the file: a run with the offset raised by 0.5 Nm reports τ̂_e
/// 0.5 Nm higher in every cycle, and a corrupted file is refused at launch (exit 2).
#[test]
fn torque_sensor_calibration_recovers_gain_and_offset() {
    let dir = tmpdir("paper001-cal");
    let out = dir.join("ts.cal");
    run(&["calibrate", "torque-sensor", "--config", "configs/joint-b.toml", "--out", out.to_str().unwrap()]);
    let text = std::fs::read_to_string(&out).unwrap();
    let a = value_after(&text, "a_nm_per_v = ");
    let b = value_after(&text, "b_nm = ");
    // The 16-bit ADC's 1.5e-4 V step over the ±0.3 V span of the 2 Nm range is 5e-4 of the
    // span per sample, averaged by the least squares over the sweep: 0.2 % on the gain
    // (achieved 0.03 %) and 5 ADC counts (5e-3 Nm) on the offset.
    assert!(a.is_finite() && (a - 6.53).abs() / 6.53 < 0.002, "gain {a}");
    assert!(b.is_finite() && (b - 0.20).abs() < 5e-3, "offset {b}");
    assert!(text.contains("\njoint = \"joint-b\"\n"), "{text}");

    // Condition (a) uses neither ê_f nor Δê_f, so τ̂_e (trace `tau_t_meas_nm`) does not feed
    // back and the two runs see the same sensor voltages: τ̂ = a·e + b shifts by exactly Δb.
    let shifted = dir.join("shifted.cal");
    std::fs::write(&shifted, set_value(&text, "b_nm = ", &format!("{}", b + 0.5))).unwrap();
    let runs: Vec<Vec<f64>> = [&out, &shifted]
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let d = dir.join(format!("run{i}"));
            std::fs::create_dir_all(&d).unwrap();
            let line = format!("step_at_s = 0.5\ntorque_calibration = \"{}\"", f.display());
            let cfg = joint_b_config(&d, &[("condition = \"d\"", "condition = \"a\""), ("step_at_s = 0.5", &line)]);
            let (o, r) = launch(&cfg, &d.join("out"), &["--sim", "--duration", "1.0"]);
            assert_eq!(o.status.code(), Some(0), "{}", backdrive_e2e::text(&o));
            trace_col(&r.unwrap(), |r| r.tau_t_meas_nm)
        })
        .collect();
    assert_eq!(runs[0].len(), runs[1].len());
    assert!(runs[0].len() >= 1_999, "{} rows", runs[0].len());
    for (i, (x, y)) in runs[0].iter().zip(&runs[1]).enumerate() {
        // f64 rounding of a·e + b at |τ| < 10 Nm is < 1e-14 Nm; 1e-9 leaves room for the CSV.
        assert!((y - x - 0.5).is_finite() && (y - x - 0.5).abs() < 1e-9, "cycle {i}: τ̂ {x} → {y}");
    }

    // A corrupted file (the slope is not a number) is a bad configuration: exit 2, key named.
    let bad = dir.join("bad.cal");
    std::fs::write(&bad, set_value(&text, "a_nm_per_v = ", "six")).unwrap();
    let line = format!("step_at_s = 0.5\ntorque_calibration = \"{}\"", bad.display());
    let cfg = joint_b_config(&dir, &[("step_at_s = 0.5", &line)]);
    let (o, _) = launch(&cfg, &dir.join("bad-out"), &["--sim", "--duration", "0.1"]);
    let t = backdrive_e2e::text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("joint_b.torque_calibration"), "{t}");
}

/// IV.A: the duty sweep through the pipeline and the least-squares fit of eq. (4) recover
/// the plant's E_c = 1.8295 V and E_v = 0.030374 V·s/rad, and the estimator's feed-forward
/// uses the file: condition (b) with a zero model drives the motor exactly as (a) does, with
/// the identified model it does not; a negative E_c is refused at launch (exit 2).
#[test]
fn friction_identification_recovers_ec_and_ev() {
    let dir = tmpdir("paper001-id");
    let out = dir.join("f.model");
    run(&["identify", "friction", "--out", out.to_str().unwrap(), "--dwell-s", "0.05", "--max-duty-pct", "40"]);
    let text = std::fs::read_to_string(&out).unwrap();
    let ec = value_after(&text, "e_c_v = ");
    let ev = value_after(&text, "e_v_vs_per_rad = ");
    // A 0.05 s dwell resolves ω to one encoder count per dwell (3.07e-3 rad / 0.05 s =
    // 0.061 rad/s, ~0.1 % of the sweep's speeds) and the breakaway to one 0.1 % duty step
    // (12 mV, 0.7 % of E_c); 1 % on both (achieved 0.2–0.3 %).
    assert!(ec.is_finite() && (ec - 1.8295).abs() / 1.8295 < 0.01, "E_c {ec}");
    assert!(ev.is_finite() && (ev - 0.030374).abs() / 0.030374 < 0.01, "E_v {ev}");
    assert!(out.with_extension("png").exists());

    let zero = dir.join("zero.model");
    let z = set_value(&set_value(&text, "e_c_v = ", "0"), "e_v_vs_per_rad = ", "0");
    std::fs::write(&zero, z).unwrap();
    let e_v = |name: &str, cond: &str, model: Option<&std::path::Path>| -> (Option<i32>, String, Vec<f64>) {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let line = match model {
            Some(m) => format!("step_at_s = 0.5\nfriction_model = \"{}\"", m.display()),
            None => "step_at_s = 0.5".into(),
        };
        let c = format!("condition = \"{cond}\"");
        let cfg = joint_b_config(&d, &[("condition = \"d\"", &c), ("step_at_s = 0.5", &line)]);
        let (o, r) = launch(&cfg, &d.join("out"), &["--sim", "--duration", "1.0"]);
        let v = if o.status.code() == Some(0) { trace_col(&r.unwrap(), |r| r.e_v) } else { Vec::new() };
        (o.status.code(), backdrive_e2e::text(&o), v)
    };
    let (ca, ta, a) = e_v("a", "a", None);
    let (cz, tz, bz) = e_v("b-zero", "b", Some(&zero));
    let (cf, tf, bf) = e_v("b-fit", "b", Some(&out));
    assert_eq!((ca, cz, cf), (Some(0), Some(0), Some(0)), "{ta}{tz}{tf}");
    let first = a.iter().zip(&bz).position(|(x, y)| x != y);
    assert!(
        a.len() == bz.len() && first.is_none(),
        "(b) with E_c = E_v = 0 must drive the motor as (a): differs at {first:?}"
    );
    assert!(a.len() == bf.len() && a.iter().zip(&bf).any(|(x, y)| x != y), "the identified model changed nothing");

    let neg = dir.join("neg.model");
    std::fs::write(&neg, set_value(&text, "e_c_v = ", "-1.8")).unwrap();
    let (cn, tn, _) = e_v("b-neg", "b", Some(&neg));
    assert_eq!(cn, Some(2), "{tn}");
    assert!(tn.contains("joint_b.friction_model"), "{tn}");
}

/// A column-wise CSV (header row, numbers).
fn csv_cols(path: &std::path::Path) -> std::collections::HashMap<String, Vec<f64>> {
    let t = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut l = t.lines();
    let h: Vec<String> = l.next().unwrap().split(',').map(String::from).collect();
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); h.len()];
    for row in l {
        for (c, v) in cols.iter_mut().zip(row.split(',')) {
            c.push(v.parse().unwrap_or(f64::NAN));
        }
    }
    h.into_iter().zip(cols).collect()
}

/// y of a strictly proper third-order system y/u = (b1·s + b0)/(s³ + a2·s² + a1·s + a0)
/// (controllable canonical form), integrated with RK4 at `dt` up to `t_end`; an independent
/// computation of the closed-loop responses the 2-DOF design (eq. 14–15) prescribes.
fn third_order(a: [f64; 3], b: [f64; 2], u: impl Fn(f64) -> f64, dt: f64, t_end: f64) -> Vec<(f64, f64)> {
    let f = |x: [f64; 3], u: f64| [x[1], x[2], u - a[0] * x[0] - a[1] * x[1] - a[2] * x[2]];
    let mut x = [0.0; 3];
    let mut out = Vec::new();
    let mut t = 0.0;
    while t < t_end {
        let add = |x: [f64; 3], k: [f64; 3], h: f64| [x[0] + h * k[0], x[1] + h * k[1], x[2] + h * k[2]];
        let k1 = f(x, u(t));
        let k2 = f(add(x, k1, dt / 2.0), u(t + dt / 2.0));
        let k3 = f(add(x, k2, dt / 2.0), u(t + dt / 2.0));
        let k4 = f(add(x, k3, dt), u(t + dt));
        for i in 0..3 {
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        t += dt;
        out.push((t, b[1] * x[1] + b[0] * x[0]));
    }
    out
}

/// Peak |y| of `ys` over `[from, to]`.
fn peak(ys: &[(f64, f64)], from: f64, to: f64) -> f64 {
    ys.iter().filter(|(t, _)| *t >= from && *t <= to).map(|(_, y)| y.abs()).fold(0.0, f64::max)
}

/// IV.C, Fig. 12, computed here from the four traces (not from the scenario's summary):
/// (a) is slow and does not reach the 5° target, (b) stalls short of it, (c) and (d)
/// converge with the design's rise time, yield to the soft torque and to the impulse about
/// as much as the compliant feedback loop (ω_n = 4.5 rad/s) prescribes, and return;
/// (d) is "almost no change" from (c).
#[test]
fn b_conditions_reproduce_the_papers_claims() {
    let out = tmpdir("paper001-b");
    run(&["scenario", "b-conditions", "--config", "configs/joint-b.toml", "--out", out.to_str().unwrap()]);
    let dir = out.join("b-conditions");
    // Paper IV.C: ω_n, ω'_n, ζ, α; Jn; γ; operation (1): a 5° arm step (at 0.5 s, assumed).
    let (wn, wn_ref, zeta, alpha, jn, gamma) = (4.5, 50.0, 1.2, 0.6, 1.27e-5, 80.0);
    let target = 5f64.to_radians();
    let step_at = 0.5;
    // Target response, eq. (14) with the loop of eq. (15): αω'³/((s+αω')(s²+2ζω's+ω'²)).
    let p = alpha * wn_ref;
    let g_ref = third_order(
        [p * wn_ref * wn_ref, 2.0 * zeta * wn_ref * p + wn_ref * wn_ref, p + 2.0 * zeta * wn_ref],
        [p * wn_ref * wn_ref, 0.0],
        |_| 1.0,
        1e-5,
        1.0,
    );
    let t90_design = g_ref.iter().find(|(_, y)| *y >= 0.9).unwrap().0;
    assert!((0.10..0.20).contains(&t90_design), "design t90 {t90_design}"); // ≈ 0.149 s
                                                                            // Response of the arm angle to an external arm torque through the feedback loop alone
                                                                            // (the DOB leaves the measured τ_e uncompensated, eq. 8): θ_m/τ_m = (s/Jn)/(charpoly of
                                                                            // eq. 15), τ_m = τ_ext/γ, θ_arm = θ_m/γ. Operations (2)–(4) as configured (notes: assumed
                                                                            // magnitudes): ramp to 0.3 Nm over 1 s at 6.5 s, hold to 10.5 s, off over 0.05 s; a
                                                                            // 1 Nm, 50 ms half-sine at 14.5 s.
    let pf = alpha * wn;
    let loop_a = [pf * wn * wn, 2.0 * zeta * wn * pf + wn * wn, pf + 2.0 * zeta * wn];
    let arm_gain = [0.0, 1.0 / (jn * gamma * gamma)];
    let soft = |t: f64| {
        if t < 6.5 {
            0.0
        } else if t < 7.5 {
            0.3 * (t - 6.5)
        } else if t < 10.5 {
            0.3
        } else if t < 10.55 {
            0.3 * (1.0 - (t - 10.5) / 0.05)
        } else {
            0.0
        }
    };
    let impulse =
        |t: f64| if (14.5..14.55).contains(&t) { (std::f64::consts::PI * (t - 14.5) / 0.05).sin() } else { 0.0 };
    let soft_design = peak(&third_order(loop_a, arm_gain, soft, 1e-4, 14.0), 6.5, 14.0);
    let impulse_design = peak(&third_order(loop_a, arm_gain, |t| impulse(t + 14.0), 1e-4, 4.0), 0.0, 4.0);
    assert!(soft_design > 0.04 && impulse_design > 0.015, "design {soft_design} {impulse_design}"); // 0.060, 0.021

    struct Run {
        t90: f64,
        err_before_soft: f64,
        soft: f64,
        err_before_impulse: f64,
        impulse: f64,
        err_end: f64,
        stalled_s: f64,
    }
    let analyse = |c: &str| -> Run {
        let d = csv_cols(&dir.join(format!("{c}.csv")));
        let (ts, arm, th_m, r) = (&d["t_s"], &d["theta_arm_rad"], &d["theta_motor_rad"], &d["ref_arm_rad"]);
        assert_eq!(ts.len(), 37_000, "({c}): one row per cycle over 18.5 s");
        assert!(arm.iter().chain(th_m).all(|x| x.is_finite()), "({c}): non-finite angle in the trace");
        let at = |time: f64| arm[ts.iter().position(|&x| x >= time).unwrap()];
        let dev = |from: f64, to: f64, base: f64| {
            (0..ts.len()).filter(|&i| ts[i] >= from && ts[i] <= to).map(|i| (arm[i] - base).abs()).fold(0.0, f64::max)
        };
        // Longest time the motor stands still while still > 10 % of the step from the target.
        let mut stalled_s = 0f64;
        let mut since: Option<f64> = None;
        for i in 1..ts.len() {
            let far = (r[i] - arm[i]).abs() > 0.1 * target && ts[i] > step_at && ts[i] < 6.5;
            if far && th_m[i] == th_m[i - 1] {
                let s = *since.get_or_insert(ts[i - 1]);
                stalled_s = stalled_s.max(ts[i] - s);
            } else {
                since = None;
            }
        }
        Run {
            t90: ts
                .iter()
                .zip(arm)
                .find(|(t, y)| **t >= step_at && **y >= 0.9 * target)
                .map_or(f64::INFINITY, |(t, _)| t - step_at),
            err_before_soft: (at(6.45) - target).abs(),
            soft: dev(6.5, 14.45, at(6.45)),
            err_before_impulse: (at(14.45) - target).abs(),
            impulse: dev(14.5, 18.5, at(14.45)),
            err_end: (at(18.45) - target).abs(),
            stalled_s,
        }
    };
    let [a, b, c, d] = ["a", "b", "c", "d"].map(analyse);
    // "Converges at the target": within 10 % of the 5° step (0.5°, the resolution Fig. 12's
    // 5° axis shows); achieved 0.1–0.4 % of the step for (c) and (d).
    let conv = 0.1 * target;
    for (n, x) in [("c", &c), ("d", &d)] {
        assert!(x.err_before_soft.is_finite() && x.err_before_soft < conv, "({n}) converges: {}", x.err_before_soft);
        // Rise time of the eq. (14) target response; ×2 covers the lag of the 600 rad/s DOB
        // and 300 rad/s sensor against residual friction (achieved 1.1× (d), 1.4× (c)), while
        // a friction-bound response is > 10× slower.
        assert_within_factors(x.t90, t90_design, (0.5, 2.0), &format!("({n}) t90"));
        // Yields to the soft torque as the ω_n = 4.5 rad/s loop does, ±50 % (residual friction
        // and the DOB's unmodelled J_A coupling; achieved 0.80–0.88×).
        assert_within_factors(x.soft, soft_design, (0.5, 1.5), &format!("({n}) yields:"));
        assert!(
            x.err_before_impulse.is_finite() && x.err_before_impulse < conv,
            "({n}) returns: {}",
            x.err_before_impulse
        );
        // Operation (4), same band and reason (achieved 0.9–1.04×).
        assert_within_factors(x.impulse, impulse_design, (0.5, 1.5), &format!("({n}) impulse:"));
        assert!(x.err_end.is_finite() && x.err_end < conv, "({n}) returns after the impulse: {}", x.err_end);
        assert!(x.stalled_s < 0.5, "({n}) does not stall: {} s", x.stalled_s);
    }
    // (a) "friction too large to be realized quick response": not at the target before the
    // soft torque, and > 10× the design rise time (achieved 37×).
    assert!(a.err_before_soft.is_finite() && a.err_before_soft > conv, "(a) must not converge: {}", a.err_before_soft);
    assert!(a.t90 > 10.0 * t90_design, "(a) is slow: t90 {}", a.t90);
    // (b) "residual friction causes stall of the motor": the motor stands still for > 1 s
    // while > 10 % of the step from the target (achieved 5.8 s), and it is not at the target.
    assert!(b.stalled_s > 1.0, "(b) stalls: {} s", b.stalled_s);
    assert!(b.err_before_soft.is_finite() && b.err_before_soft > conv, "(b) must not converge: {}", b.err_before_soft);
    // (d) "almost no change" from (c): rise times within half the design t90 of each
    // other (achieved 0.29), soft deflections within 25 % (achieved 9 %).
    assert!((d.t90 - c.t90).abs() < 0.5 * t90_design, "(d) vs (c) t90: {} {}", d.t90, c.t90);
    assert!((d.soft - c.soft).abs() < 0.25 * c.soft, "(d) vs (c) soft: {} {}", d.soft, c.soft);
    let h = std::fs::read_to_string(dir.join("c.csv")).unwrap();
    assert_eq!(
        h.lines().next().unwrap(),
        "t_s,ref_arm_rad,filtered_ref_motor_rad,theta_motor_rad,theta_arm_rad,e_u_v,e_f_hat_v,delta_e_f_hat_v,e_applied_v,tau_sensor_nm,tau_ext_nm"
    );
    assert!(dir.join("b-conditions.png").exists());
}

/// Asserts that the achieved figure `x` is finite and strictly between `lo·design` and
/// `hi·design`; the message is `what`, `x` and the design figure.
fn assert_within_factors(x: f64, design: f64, (lo, hi): (f64, f64), what: &str) {
    assert!(x.is_finite() && x > lo * design && x < hi * design, "{what} {x} vs {design}");
}
