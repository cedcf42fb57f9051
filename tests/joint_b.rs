//! Joint B (paper 001, `configs/joint-b.toml`) through the real pipeline: a short real-time
//! run, the 12 V clamp at the actuator-writer, an invalid estimate never reaching the motor,
//! and two simulated pipelines at once.

use backdrive_e2e::*;
use backdrive_types::flags;
use std::path::{Path, PathBuf};

/// `configs/joint-b.toml` with `replace` pairs substituted, written to `dir`, with an
/// `ipc_root` of its own (short: iceoryx2's sockets live under it), so that pipelines of
/// other test runs on the host cannot meet this one's.
fn joint_b_config(dir: &Path, replace: &[(&str, &str)], extra: &str) -> PathBuf {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let text = std::fs::read_to_string(root().join("configs/joint-b.toml")).unwrap();
    let ipc = format!("[pipeline]\nipc_root = \"/tmp/bdjb{}-{n}\"\n", std::process::id());
    let text = text.replacen("[pipeline]\n", &ipc, 1);
    let p = dir.join("joint-b.toml");
    std::fs::write(&p, edited_config(text, "joint-b.toml", replace, extra)).unwrap();
    p
}

/// Removes the private `ipc_root` that [`joint_b_config`] wrote into `cfg` (the run leaves
/// the empty folder behind).
fn remove_ipc_root(cfg: &Path) {
    let text = std::fs::read_to_string(cfg).unwrap();
    if let Some(l) = text.lines().find(|l| l.starts_with("ipc_root = \"/tmp/bdjb")) {
        let _ = std::fs::remove_dir_all(l.trim_start_matches("ipc_root = ").trim_matches('"'));
    }
}

/// A simulated run of `cfg` (from [`joint_b_config`]) for `duration_s`, out under `dir`,
/// expecting exit `code`: its trace (the run's private `ipc_root` removed).
fn sim_trace(dir: &Path, cfg: &Path, duration_s: &str, code: i32) -> Vec<TraceRow> {
    let (o, run) = launch(cfg, &dir.join("out"), &["--sim", "--duration", duration_s]);
    remove_ipc_root(cfg);
    exited_with(&o, code);
    trace(&run.unwrap())
}

fn column(rows: &[TraceRow], c: impl Fn(&TraceRow) -> f64) -> Vec<f64> {
    rows.iter().map(c).collect()
}

/// A 1.5 s real-time run of the shipped joint-B configuration: every stage cycled, no stage
/// allocates outside iceoryx2's one loan per publish after warm-up (the pool's high-water
/// mark and the heap break do not grow), and the motor is left at 0 V, flagged STOPPING.
/// Counts only, no timing.
#[test]
fn joint_b_realtime_run_cycles_every_stage_without_allocating_and_stops_at_zero() {
    let _slot = real_time_slot();
    let dir = tmpdir("jb-rt");
    let cfg = joint_b_config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "1.5"]);
    remove_ipc_root(&cfg);
    exited_with(&o, 0);
    let r = report(&run.expect("run folder"));
    // 1.5 s at 500 µs = 3000 cycles; a real-time stop may cut the last few.
    let cycles = r.cycles;
    assert!(cycles >= 2_900, "cycles {cycles}");
    for (s, publishes) in PUBLISHES {
        assert_real_time_allocation_budget(&r, s, publishes, 2_900);
    }
    let p = r.plant();
    assert_eq!(p.final_command_nm, 0.0, "{p:?}");
    assert!(p.final_command_flags & flags::STOPPING != 0, "{p:?}");
}

/// A command beyond e_max is clamped to ±12 V (e_max, notes: "12 V class winding") at the
/// actuator-writer and flagged SATURATED. The controller's own limit (`joint_b.e_max_v`) is
/// raised to 100 V so that only the actuator-writer's `actuator.e_max_v = 12` can clamp, and
/// a 90° arm step makes the PID ask for more (its sum e_u + ê_f + Δê_f is in the trace).
#[test]
fn joint_b_commands_beyond_e_max_are_clamped_to_12_v() {
    let _slot = sim_slot();
    let dir = tmpdir("jb-clamp");
    let cfg = joint_b_config(
        &dir,
        &[("step_deg = 5.0", "step_deg = 90.0"), ("e_max_v = 12.0\nomega_l", "e_max_v = 100.0\nomega_l")],
        "",
    );
    let rows = sim_trace(&dir, &cfg, "1.0", 0);
    let e = column(&rows, |r| r.e_v);
    let fl = column(&rows, |r| r.cmd_flags as f64);
    let asked: Vec<f64> = (0..rows.len()).map(|i| rows[i].cmd_diag1 + rows[i].cmd_diag2 + rows[i].cmd_diag3).collect();
    assert!(e.iter().all(|v| v.is_finite() && v.abs() <= 12.0), "|e_v| > 12 V");
    let clamped: Vec<usize> = (0..e.len()).filter(|&i| fl[i] as u32 & flags::SATURATED != 0).collect();
    assert!(clamped.len() > 10, "no SATURATED command: the step did not exceed e_max");
    for &i in &clamped {
        // exactly at the rail (clamp, not a scaled value)
        assert_eq!(e[i].abs(), 12.0, "row {i}: flagged SATURATED at {} V", e[i]);
    }
    assert!(asked.iter().any(|v| v.abs() > 12.0), "the controller never asked for more than 12 V");
}

/// An estimator that starts publishing NaN (test hook) after cycle 1000 never drives the
/// motor with it: every applied voltage is finite, and after the actuator-writer's hold
/// (`actuator.max_stale_cycles` = 3, plus one cycle per downstream stage) the applied voltage
/// is 0. The run ends DEGRADED (exit 4).
#[test]
fn joint_b_a_nan_estimate_never_reaches_the_motor() {
    let _slot = sim_slot();
    let dir = tmpdir("jb-nan");
    // Supervision would restart the unsound estimator, and a restart on the simulated clock can
    // stall the lock-step under load (issue 16 note; tests/faults.rs tests the restart in real
    // time): here the NaN estimates must last, so the bound is set beyond the run.
    let cfg = joint_b_config(
        &dir,
        &[],
        "\n[estimator]\ninject_fault = \"nan\"\ninject_after_cycles = 1000\n[supervision]\nhang_cycles = 20000\n",
    );
    let rows = sim_trace(&dir, &cfg, "1.0", 4);
    let e = column(&rows, |r| r.e_v);
    let cyc = column(&rows, |r| r.cycle as f64);
    assert!(e.iter().all(|v| v.is_finite()), "a non-finite voltage reached the motor");
    // One generation throughout (no restart within the run).
    let gen = column(&rows, |r| r.cmd_generation as f64);
    let after: Vec<usize> = (0..e.len()).filter(|&i| cyc[i] > 1000.0 + 3.0 + 4.0 && gen[i] == gen[0]).collect();
    assert!(after.len() > 100, "no cycles between the hold and the restart: {} rows", after.len());
    for &i in &after {
        assert_eq!(e[i], 0.0, "cycle {}: {} V applied after the hold", cyc[i], e[i]);
    }
    // before the fault the servo drove the motor (the step is at 0.5 s = cycle 1000 … use 0.3 s)
    assert!(e.iter().zip(&cyc).any(|(v, c)| *c < 1000.0 && *v != 0.0), "the motor was never driven");
}

/// Isolation: two simulated pipelines started at once (own `--out`) both finish with exit 0
/// and write byte-identical traces to the same configuration run alone (the simulated clock
/// is deterministic, so any cross-talk between the two shows as a difference).
#[test]
fn two_simulated_pipelines_at_once_do_not_disturb_each_other() {
    let _slot = sim_slot();
    let dir = tmpdir("jb-two");
    // the three runs share one ipc_root: the two at once meet there
    let cfg = joint_b_config(&dir, &[], "");
    let args = ["--sim", "--duration", "1.0"];
    let (o, alone) = launch(&cfg, &dir.join("alone"), &args);
    exited_with(&o, 0);
    let alone = alone.unwrap();
    // joint B on the simulated clock allocates as joint A does (tests/sim_clock.rs)
    let rep = report(&alone);
    for (stage, publishes) in PUBLISHES {
        assert_simulated_allocation_budget(&rep, stage, publishes, 1900);
    }
    let alone = std::fs::read(alone.join("trace.csv")).unwrap();
    let spawn = |name: &str| {
        std::process::Command::new(backdrive())
            .current_dir(root())
            .args(["launch", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(dir.join(name))
            .args(args)
            .output()
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| spawn("one"));
        let b = s.spawn(|| spawn("two"));
        (a.join().unwrap().unwrap(), b.join().unwrap().unwrap())
    });
    for (name, o) in [("one", &a), ("two", &b)] {
        assert_eq!(o.status.code(), Some(0), "{name}: {}", text(o));
        let t = std::fs::read(run_dir(&dir.join(name)).unwrap().join("trace.csv")).unwrap();
        assert!(t == alone, "{name}: trace differs from the run alone ({} vs {} bytes)", t.len(), alone.len());
    }
    remove_ipc_root(&cfg);
}
