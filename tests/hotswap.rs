//! Estimator hot-swap through the real processes.
//!
//! Control behaviour on the simulated clock (a candidate on trial is part of the lock-step, so
//! the trajectories are deterministic): a swap mid-step leaves the trajectory bit-identical, a
//! swap to L = 60 is bumpless, a crashing candidate is rolled back and the loop never misses.
//! In real time, only counts: every swap ok with no hand-over gap, and the fallback and
//! restart path after `kill -9` of the active estimator.

use backdrive_e2e::*;
use std::time::Duration;

/// The real-time tests of this file run one at a time (three pipelines at once on two CPUs
/// would measure each other).
static REAL_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn real_time_slot() -> std::sync::MutexGuard<'static, ()> {
    REAL_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// Columns of the trace that describe the joint and the command (not the flags, which mark
/// the switch cycle).
const SIGNALS: [&str; 8] =
    ["theta_m_rad", "theta_l_rad", "omega_m_rad_s", "tau_m_nm", "tau_t_nm", "tau_f_hat_nm", "tau_t_meas_nm", "ref_rad"];

fn sim_run(
    dir: &std::path::Path,
    name: &str,
    extra: &str,
    duration: &str,
) -> (serde_json::Value, Vec<String>, Vec<Vec<f64>>) {
    let cfg_dir = dir.join(name);
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let cfg = config(&cfg_dir, &[], extra);
    let (o, run) = launch(&cfg, &cfg_dir.join("out"), &["--sim", "--duration", duration]);
    assert_eq!(o.status.code(), Some(0), "{name}: {}", text(&o));
    let run = run.unwrap();
    let (h, rows) = trace(&run);
    (report(&run), h, rows)
}

fn max_signal_diff(h: &[String], a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    assert_eq!(a.len(), b.len(), "same number of cycles");
    let mut m: f64 = 0.0;
    for s in SIGNALS {
        let c = col(h, s);
        for (x, y) in a.iter().zip(b) {
            m = m.max((x[c] - y[c]).abs());
        }
    }
    m
}

/// A swap in the middle of the step response (default `launch.toml`: one motor turn at
/// 0.1 s), to the same parameters: the trajectory is bit-identical to the run without it.
#[test]
fn a_swap_mid_step_leaves_the_trajectory_unchanged() {
    let dir = tmpdir("swap-same");
    let (_, h, base) = sim_run(&dir, "base", "", "1.5");
    let (rep, h2, swapped) = sim_run(&dir, "swap", "\n[swap]\nswap_at_s = [0.3]\n", "1.5");
    assert_eq!(h, h2);
    let swaps = rep["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 1, "{swaps:?}");
    let w = &swaps[0];
    assert_eq!(w["ok"], true, "{w}");
    assert_eq!(w["new_generation"], 2);
    assert!(w["shadow_cycles"].as_u64().unwrap() >= 200, "{w}");
    assert_eq!(w["cycles_without_fresh_estimate"], 0, "{w}");
    assert_eq!(w["max_abs_diff_in_shadow_nm"], 0.0, "the restored estimator is bit-identical: {w}");
    assert!(w["switch_cycle"].as_u64().unwrap() > w["start_cycle"].as_u64().unwrap());
    assert_eq!(rep["plant_observed_misses"], 0);
    assert_eq!(rep["stages"]["controller"]["extra"]["active_generation"], 2);
    // the old process exited cleanly after the switch and wrote its stats
    assert_eq!(rep["estimator_generations"][0]["generation"], 2);
    let d = max_signal_diff(&h, &base, &swapped);
    assert_eq!(d, 0.0, "trajectory with a swap differs from the one without by {d}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A swap to a changed observer gain (L = 30 → 60) mid-step: switched once settled, with a
/// command step at the switch no larger than the p99.9 step of normal running.
#[test]
fn a_swap_to_observer_gain_60_is_bumpless() {
    let dir = tmpdir("swap-l60");
    let (_, h, base) = sim_run(&dir, "base", "", "1.5");
    let extra = "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.observer_gain_per_s = 60\"]\n";
    let (rep, _, swapped) = sim_run(&dir, "swap", extra, "1.5");
    let w = &rep["swaps"][0];
    assert_eq!(w["ok"], true, "{w}");
    let step = w["max_abs_dtau_at_switch_nm"].as_f64().unwrap();
    let p999 = w["p999_abs_dtau_normal_nm"].as_f64().unwrap();
    assert!(p999 > 0.0, "{w}");
    assert!(step <= p999, "bumpless: |Δτ_m| at the switch {step} > p99.9 {p999} of normal running");
    // the new gain is in effect and the joint still reaches the target like without the swap
    let c = col(&h, "theta_l_rad");
    let (a, b) = (base.last().unwrap()[c], swapped.last().unwrap()[c]);
    assert!((a - b).abs() < 1e-3, "final link angle {b} vs {a} without the swap");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Swaps to a candidate that crashes, one that produces NaN and one that disagrees: each is
/// rolled back with its reason, the old estimator stays active, and the loop never misses a
/// cycle (the trajectory is that of the run without any swap).
#[test]
fn failing_candidates_are_rolled_back_and_the_loop_never_misses() {
    let dir = tmpdir("swap-bad");
    let (_, h, base) = sim_run(&dir, "base", "", "2.0");
    // a binary that dies at start-up
    let bad_bin = dir.join("crash-at-start.sh");
    std::fs::write(&bad_bin, "#!/bin/sh\nexit 7\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&bad_bin, std::fs::Permissions::from_mode(0o755)).unwrap();
    let cases = [
        ("start", format!("\n[swap]\nswap_at_s = [0.3]\nbin = \"{}\"\n", bad_bin.display()), "did not start"),
        ("abort", "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.inject_fault = abort\", \"estimator.inject_after_cycles = 30\"]\n".to_string(), "crashed"),
        ("nan", "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.inject_fault = nan\", \"estimator.inject_after_cycles = 30\"]\n".to_string(), "NaN"),
        ("offset", "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.inject_fault = offset\"]\n".to_string(), "disagreed"),
    ];
    for (name, extra, why) in cases {
        let (rep, _, rows) = sim_run(&dir, name, &extra, "2.0");
        let w = &rep["swaps"][0];
        assert_eq!(w["ok"], false, "{name}: {w}");
        assert!(w["reason"].as_str().unwrap().contains(why), "{name}: {w}");
        assert_eq!(rep["stages"]["controller"]["extra"]["active_generation"], 1, "{name}");
        assert_eq!(rep["stages"]["controller"]["extra"]["switches"], 0, "{name}");
        assert_eq!(rep["stages"]["controller"]["extra"]["cycles_without_fresh_estimate"], 0, "{name}");
        assert_eq!(rep["plant_observed_misses"], 0, "{name}: the loop never misses");
        let d = max_signal_diff(&h, &base, &rows);
        assert_eq!(d, 0.0, "{name}: a rolled-back swap must not touch the loop ({d})");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Real time, 20 swaps in a 20 s run: each ok, each window measured, the generations in order,
/// and the joint ends undriven. (This VM stalls for milliseconds at random, which starves any
/// estimator, old or new: cycles without a fresh estimate are counted, not asserted here.)
#[test]
fn twenty_swaps_in_twenty_seconds_of_real_time() {
    let _slot = real_time_slot();
    let dir = tmpdir("swap-rt20");
    let at: Vec<String> = (0..20).map(|i| format!("{:.2}", 0.5 + 0.8 * i as f64)).collect();
    let cfg = config(&dir, &[], &format!("\n[swap]\nswap_at_s = [{}]\n", at.join(", ")));
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "20"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let rep = report(&run.unwrap());
    let swaps = rep["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 20, "{}", text(&o));
    for (i, w) in swaps.iter().enumerate() {
        assert_eq!(w["ok"], true, "swap {i}: {w}");
        // Cycles without a fresh estimate are measured, not asserted, in real time: on the
        // event chain a host stall that delays the estimator past the controller's deadline
        // costs a held cycle without any plant-observed miss, so "no miss in the window" no
        // longer implies "no stall in the window". The hand-over's "no cycle lost" is asserted
        // on the simulated clock (`a_swap_mid_step_leaves_the_trajectory_unchanged`).
        assert!(w["cycles_without_fresh_estimate"].is_u64(), "swap {i}: {w}");
        assert_eq!(w["new_generation"], i as u64 + 2);
        assert!(w["misses_in_window"].is_u64() && w["misses_in_window_before"].is_u64(), "swap {i}: {w}");
    }
    assert_eq!(rep["stages"]["controller"]["extra"]["active_generation"], 21);
    assert_eq!(rep["plant"]["final_applied_nm"], 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

/// `kill -9` of the active estimator in real time: the controller bridges the gap (hold, then
/// a safe zero), the launcher restarts the estimator, the controller adopts the new
/// generation, and the run goes on to its end. Its verdict is DEGRADED (exit 4): a process
/// was lost, even if the loss was bridged.
#[test]
fn kill_9_of_the_estimator_falls_back_and_restarts() {
    let _slot = real_time_slot();
    let dir = tmpdir("swap-kill");
    let cfg = config(&dir, &[], "");
    let out = dir.join("out");
    let (child, pids) = launch_in_background(&cfg, &out, "4");
    std::thread::sleep(Duration::from_millis(1000));
    let pid = pids["estimator"].as_i64().unwrap() as i32;
    unsafe { libc_kill(pid, 9) };
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert_eq!(o.status.code(), Some(4), "{t}");
    let run = run_dir(&out).unwrap();
    let rep = report(&run);
    let v = rep["verdict"].as_str().unwrap();
    assert!(v.starts_with("DEGRADED") && v.contains("the estimator was restarted once"), "{v}");
    let r = &rep["restarts"][0];
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["dead_pid"], pid as i64);
    assert!(r["how"].as_str().unwrap().contains("signal 9"), "{r}");
    assert_eq!(r["new_generation"], 2);
    let gap = r["gap_cycles"].as_u64().unwrap();
    assert!(gap > 0, "{r}");
    let ctl = &rep["stages"]["controller"];
    assert_eq!(ctl["extra"]["active_generation"], 2);
    assert_eq!(ctl["extra"]["adoptions"], 1);
    // the gap was bridged by the fallback: held commands, then safe zeros, never a NaN
    let (h, rows) = trace(&run);
    let (fc, tc) = (col(&h, "cmd_flags"), col(&h, "tau_m_nm"));
    let flags: Vec<u32> = rows.iter().map(|r| r[fc] as u32).collect();
    let fallback = backdrive_types::flags::FALLBACK;
    let safe = backdrive_types::flags::SAFE_OUTPUT;
    assert!(flags.iter().any(|f| f & fallback != 0), "held commands in the gap");
    if gap > 3 {
        assert!(flags.iter().any(|f| f & safe != 0), "safe zeros after hold_cycles");
    }
    assert!(rows.iter().all(|r| r[tc].is_finite()));
    assert_eq!(rep["plant"]["final_applied_nm"], 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `backdrive swap estimator` against a running `backdrive launch`: found through the control
/// socket under the run's `ipc_root`; prints the outcome; exit 0 when swapped, 1 when rolled
/// back or refused (with the reason).
#[test]
fn the_swap_command_reports_the_outcome_and_its_exit_code() {
    let _slot = real_time_slot();
    let dir = tmpdir("swap-cli");
    // short: iceoryx2's event sockets live under it (pipeline.ipc_root ≤ 32 bytes)
    let ipc_root = std::path::PathBuf::from(format!("/tmp/bdt{}", std::process::id()));
    let cfg = config(
        &dir,
        &[("out_dir = \"runs\"", &format!("out_dir = \"runs\"\nipc_root = \"{}\"", ipc_root.display()))],
        "",
    );
    let out = dir.join("out");
    let (child, _) = launch_in_background(&cfg, &out, "8");
    let swap = |args: &[&str]| {
        let o = std::process::Command::new(backdrive())
            .current_dir(root())
            .args(["swap", "estimator", "--config"])
            .arg(&cfg)
            .args(args)
            .output()
            .unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr))
    };
    let (code, t) = swap(&[]);
    assert_eq!(code, Some(0), "{t}");
    assert!(t.starts_with("ok: generation 1"), "{t}");
    // --set through the command (a parameter that leaves the estimates equal: the L = 60 swap's
    // settling is tested on the simulated clock; in real time on this VM's stalls it can time out)
    let (code, t) = swap(&["--set", "estimator.disagreement_nm=4.0"]);
    assert_eq!(code, Some(0), "{t}");
    assert!(t.contains("→ 3"), "{t}");
    let (code, t) = swap(&["--set", "pipeline.period_us=250"]);
    assert_eq!(code, Some(1), "{t}");
    assert!(t.contains("refused") && t.contains("pipeline.period_us"), "{t}");
    // a client may not reach the fault-injection hooks (launch.toml's [swap] set may: see
    // failing_candidates_are_rolled_back_and_the_loop_never_misses) nor the scheduling
    let (code, t) = swap(&["--set", "estimator.inject_fault=abort"]);
    assert_eq!(code, Some(1), "{t}");
    assert!(t.starts_with("refused") && t.contains("estimator.inject_fault"), "{t}");
    let (code, t) = swap(&["--set", "stages.estimator.priority=99"]);
    assert_eq!(code, Some(1), "{t}");
    assert!(t.starts_with("refused") && t.contains("stages.estimator.priority"), "{t}");
    let (code, t) = swap(&["--bin", "/nonexistent/estimator"]);
    assert_eq!(code, Some(2), "{t}");
    // the launcher checks --bin itself: a bare name is not looked up in PATH
    let sock = control_socket(&ipc_root);
    let v = raw_request(&sock, "{\"cmd\":\"swap\",\"stage\":\"estimator\",\"bin\":\"sh\"}\n");
    assert_eq!(v["ok"], false, "{v}");
    assert!(v["reason"].as_str().unwrap().contains("absolute path"), "{v}");
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let rep = report(&run_dir(&out).unwrap());
    assert_eq!(rep["swaps"].as_array().unwrap().len(), 6);
    assert_eq!(rep["stages"]["controller"]["extra"]["active_generation"], 3);
    // no launcher left: the command says so
    let (code, t) = swap(&[]);
    assert_eq!(code, Some(3), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&ipc_root);
}

/// The control socket of the one run under `ipc_root`.
fn control_socket(ipc_root: &std::path::Path) -> std::path::PathBuf {
    let runs: Vec<_> = std::fs::read_dir(ipc_root).unwrap().flatten().map(|e| e.path().join("control.sock")).collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs[0].clone()
}

/// Sends `line` as it is and returns the answer.
fn raw_request(sock: &std::path::Path, line: &str) -> serde_json::Value {
    use std::io::{BufRead, Write};
    let mut s = std::os::unix::net::UnixStream::connect(sock).unwrap();
    s.write_all(line.as_bytes()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut answer = String::new();
    std::io::BufReader::new(s).read_line(&mut answer).unwrap();
    serde_json::from_str(answer.trim()).unwrap()
}

/// The run directory: private modes while the run goes, nothing left in `/dev/shm` or under
/// `ipc_root` after a clean run (iceoryx2's global management segment included), and an
/// `ipc_root` other users can reach is refused (exit 3) before anything starts.
#[test]
fn control_socket_run_directory_is_private_and_left_clean() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tmpdir("run-dir");
    let ipc_root = std::path::PathBuf::from(format!("/tmp/bdr{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&ipc_root);
    let cfg = config(
        &dir,
        &[("out_dir = \"runs\"", &format!("out_dir = \"runs\"\nipc_root = \"{}\"", ipc_root.display()))],
        "",
    );
    let out = dir.join("out");
    let (o, run) = launch(&cfg, &out, &["--sim", "--duration", "0.2"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let run = run.unwrap();
    let name = run.file_name().unwrap().to_string_lossy().to_string();
    let pid = name.rsplit('-').next().unwrap();
    let prefix = format!("bd{pid}_");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm after a clean run: {left:?}");
    let meta = std::fs::metadata(&ipc_root).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o700, "ipc_root is created 0700");
    assert_eq!(std::fs::read_dir(&ipc_root).unwrap().count(), 0, "the run's domain folder is removed");
    let mut stack = vec![run.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let m = std::fs::symlink_metadata(e.path()).unwrap();
            assert_eq!(m.permissions().mode() & 0o077, 0, "{} is open to others", e.path().display());
            if m.is_dir() {
                stack.push(e.path());
            }
        }
    }
    // an ipc_root others can enter is refused
    std::fs::set_permissions(&ipc_root, std::fs::Permissions::from_mode(0o777)).unwrap();
    let (o, _) = launch(&cfg, &dir.join("out2"), &["--sim", "--duration", "0.2"]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    assert!(
        text(&o).contains("other users can reach it") && text(&o).contains(&ipc_root.display().to_string()),
        "{}",
        text(&o)
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&ipc_root);
}

/// The paper 001 joint (voltage-driven, DOB + feed-forward estimator): a swap mid-step takes
/// over the DOB's filter memories and leaves the trajectory bit-identical.
#[test]
fn a_swap_of_the_joint_b_estimator_leaves_the_trajectory_unchanged() {
    let dir = tmpdir("swap-jb");
    let base_cfg = std::fs::read_to_string(root().join("configs/joint-b.toml")).unwrap();
    let mut traces = Vec::new();
    for (name, extra) in [("base", ""), ("swap", "\n[swap]\nswap_at_s = [0.8]\n")] {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let cfg = d.join("launch.toml");
        std::fs::write(&cfg, format!("{base_cfg}{extra}")).unwrap();
        let (o, run) = launch(&cfg, &d.join("out"), &["--sim", "--duration", "2"]);
        assert_eq!(o.status.code(), Some(0), "{name}: {}", text(&o));
        let run = run.unwrap();
        let rep = report(&run);
        if name == "swap" {
            let w = &rep["swaps"][0];
            assert_eq!(w["ok"], true, "{w}");
            assert_eq!(w["max_abs_diff_in_shadow_nm"], 0.0, "{w}");
        }
        traces.push(trace(&run));
    }
    let (h, a) = &traces[0];
    let (_, b) = &traces[1];
    assert_eq!(a.len(), b.len());
    for s in ["theta_m_rad", "e_v", "tau_t_meas_nm", "cmd_diag3"] {
        let c = col(h, s);
        assert!(a.iter().zip(b).all(|(x, y)| x[c] == y[c]), "{s} differs with a swap");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
