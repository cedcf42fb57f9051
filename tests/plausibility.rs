//! Implausible but finite sensor input never reaches the motor (issue 16, class 8), through the
//! real five-process pipeline on the simulated clock: a motor-encoder jump and a Torque Encoder
//! jump injected at the plant, and a calibration file with an implausible entry at launch.

use backdrive_e2e::*;

/// `backdrive_types::flags`, as the trace writes them.
const SAFE_OUTPUT: u32 = 1 << 4;
const FALLBACK: u32 = 1 << 8;
const TORQUE_DISAGREE: u32 = 1 << 11;
const FAULT_RATE: u32 = 1 << 15;
const TORQUE_UNTRUSTED: u32 = 1 << 16;
const P_S: f64 = 5e-4;

/// Runs the shipped configuration on the simulated clock for `duration` with `plant` lines
/// added to `[plant]`; returns its trace.
fn sim_run(name: &str, plant: &str, duration: &str) -> Vec<TraceRow> {
    sim_run_with(name, plant, "", duration)
}

/// As [`sim_run`], with `estimator` lines added to `[estimator]`.
fn sim_run_with(name: &str, plant: &str, estimator: &str, duration: &str) -> Vec<TraceRow> {
    let dir = tmpdir(name);
    let cfg = config(
        &dir,
        &[
            ("substeps = 20\n", &format!("substeps = 20\n{plant}\n")),
            ("[estimator]\n", &format!("[estimator]\n{estimator}\n")),
        ],
        "",
    );
    let (o, run) = launch(&cfg, &dir.join("runs"), &["--sim", "--duration", duration]);
    // Invalid sensor data drove the motor to its safe zero: the run is DEGRADED (exit 4).
    exited_with(&o, 4);
    let run = run.expect("run folder");
    assert!(report(&run).verdict.starts_with("DEGRADED"));
    let t = trace(&run);
    let _ = std::fs::remove_dir_all(&dir);
    t
}

/// Checks the rows of a jump at cycle `kj`: no rate fault before; from the jump on every
/// applied command carries FAULT_RATE in `est_flags`; for the controller's 3 hold cycles the
/// applied torque is the last good command's (not computed from the bogus sample), from then
/// on it is exactly 0 (a safe output), to the end of the run (the fault latches).
fn assert_never_driven_by_the_jump(rows: &[TraceRow], kj: u64) {
    let hold = 3; // controller.hold_cycles of the shipped launch.toml
    let before = rows.iter().rfind(|r| r.cmd_cycle == kj - 1).expect("the command before the jump").tau_m_nm;
    assert!(before.abs() < 1.0, "the loop was not saturated before the jump: {before}");
    let mut after = 0;
    for r in rows {
        let (k, f, cmd_f) = (r.cmd_cycle, r.est_flags, r.cmd_flags);
        if k < kj {
            assert_eq!(f & FAULT_RATE, 0, "cycle {k}: a rate fault before the jump");
            continue;
        }
        after += 1;
        assert_ne!(f & FAULT_RATE, 0, "cycle {k}: est_flags {f:#x} without FAULT_RATE");
        if k < kj + hold {
            assert_ne!(cmd_f & FALLBACK, 0, "cycle {k}: held");
            assert_eq!(r.tau_m_nm, before, "cycle {k}: the held command, not one from the bogus sample");
        } else {
            assert_ne!(cmd_f & SAFE_OUTPUT, 0, "cycle {k}: cmd_flags {cmd_f:#x}");
            assert_eq!(r.tau_m_nm, 0.0, "cycle {k}: the motor is driven after the jump");
        }
    }
    assert!(after > 100, "only {after} rows after the jump");
}

/// A 10 rad jump of the motor encoder in one 500 µs cycle is 2e4 rad/s, 32× joint A's no-load
/// motor speed (60 rpm × N = 100 = 628 rad/s, paper 000 Table II). Read as a position error
/// it would command K_p·10 rad = 1.2 Nm, the motor's full torque.
#[test]
fn a_motor_encoder_jump_never_drives_the_motor() {
    let at_s = 0.2;
    let rows = sim_run("plaus-enc", &format!("encoder_jump_rad = 10.0\nencoder_jump_at_s = {at_s}"), "0.35");
    assert_never_driven_by_the_jump(&rows, (at_s / P_S).round() as u64);
}

/// A miscount of 1000 incremental counts is a 63 Nm Torque Encoder jump within the 200 Nm range
/// (1.26e5 Nm/s, above a rigid collision's K·ω_m/N = 7.8e4 Nm/s).
#[test]
fn a_torque_encoder_jump_never_drives_the_motor() {
    let at_s = 0.2;
    let rows = sim_run(
        "plaus-te",
        &format!("torque_encoder.miscount_counts = 1000\ntorque_encoder.miscount_at_s = {at_s}"),
        "0.35",
    );
    assert_never_driven_by_the_jump(&rows, (at_s / P_S).round() as u64);
}

/// The incremental channel drifting at 20 Nm/s, 40× the fusion's 0.5 Nm/s correction bound:
/// the channels' residual passes the 5 Nm accuracy and TORQUE_DISAGREE shows in the trace;
/// 20 cycles (`estimator.disagree_cycles`) later the estimate is TORQUE_UNTRUSTED, and after
/// the controller's 3 hold cycles the motor gets exactly 0 to the end (latched). The
/// motor-side check is off here: it sees the drifting torque first (tests/motor_side_check.rs),
/// and this is the channel comparison's path.
#[test]
fn a_persistent_torque_disagreement_stops_the_motor() {
    let rows = sim_run_with("plaus-dis", "torque_encoder.inc_drift_nm_per_s = 20.0", "motor_check = false", "1.5");
    let first = |bit: u32| rows.iter().find(|r| r.est_flags & bit != 0).map(|r| r.cmd_cycle);
    let d = first(TORQUE_DISAGREE).expect("TORQUE_DISAGREE never in the trace");
    let u = first(TORQUE_UNTRUSTED).expect("TORQUE_UNTRUSTED never in the trace");
    assert_eq!(u, d + 20, "disagree at cycle {d}, untrusted at {u}");
    assert!(rows.iter().all(|r| r.est_flags & FAULT_RATE == 0), "a 20 Nm/s drift is not a rate fault");
    let mut stopped = 0;
    for r in rows.iter().filter(|r| r.cmd_cycle >= u + 3) {
        assert_eq!(r.tau_m_nm, 0.0, "cycle {}: driven on an untrusted torque", r.cmd_cycle);
        assert_ne!(r.est_flags & TORQUE_UNTRUSTED, 0, "cycle {}: latched", r.cmd_cycle);
        stopped += 1;
    }
    assert!(stopped > 100, "only {stopped} rows after the stop (disagree at {d})");
}

/// An offset map with a 1e6 Nm entry is a bad configuration: exit 2 before anything starts,
/// naming the key, the map's file and line and the bound (10 % of the 200 Nm range), without
/// echoing the file's other content.
#[test]
fn an_implausible_offset_map_is_refused_at_launch() {
    let dir = tmpdir("plaus-map");
    let map = dir.join("bad.map");
    std::fs::write(
        &map,
        "version = 1\njoint = \"joint-a\"\npoints = [\n    [-1.0, 0.5],\n    [0.25, 1e6],\n    [1.0, -0.5],\n]\n",
    )
    .unwrap();
    let line = format!("offset_map = \"{}\"", map.display());
    let cfg = config(&dir, &[("# offset_map = \"calibration/torque-offset.map\"", &line)], "");
    let (o, run) = launch(&cfg, &dir.join("runs"), &["--sim", "--duration", "0.1"]);
    let t = exited_with(&o, 2);
    assert!(run.is_none(), "nothing may start: {t}");
    assert!(t.contains("key `estimator.offset_map`"), "{t}");
    assert!(t.contains(&format!("{}: torque-offset map: line 5: `points[1]`", map.display())), "{t}");
    assert!(t.contains("1000000") && t.contains("±20 Nm"), "{t}");
    assert!(!t.contains("0.25"), "the file's content is echoed: {t}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Joint B's torque-sensor calibration with a flipped slope (paper 001 eq. 11: τ = 6.53·e +
/// 0.20) would turn the disturbance observer's compensation into positive feedback: a bad
/// configuration, exit 2, naming the key and the value.
#[test]
fn a_flipped_torque_sensor_calibration_is_refused_at_launch() {
    let dir = tmpdir("plaus-cal");
    let cal = dir.join("flipped.cal");
    std::fs::write(&cal, "version = 1\njoint = \"joint-a\"\na_nm_per_v = -6.53\nb_nm = 0.2\n").unwrap();
    let extra = format!("\n[joint_b]\ntorque_calibration = \"{}\"\n", cal.display());
    let cfg = config(&dir, &[("substeps = 20\n", "substeps = 20\nmodel = \"joint-b\"\n")], &extra);
    let (o, run) = launch(&cfg, &dir.join("runs"), &["--sim", "--duration", "0.1"]);
    let t = exited_with(&o, 2);
    assert!(run.is_none(), "nothing may start: {t}");
    assert!(t.contains("key `joint_b.torque_calibration`"), "{t}");
    assert!(t.contains("a_nm_per_v = -6.53") && t.contains("positive"), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
}
