//! Issue #25 item 5: a common-mode Torque Encoder bias (both channels agree, so the fusion's
//! channel comparison cannot see it) is caught by the estimator's motor-side check (paper 000
//! eq. 2 against the measured joint torque, `estimator::motor_side_check`), through the real
//! five-process pipeline on the simulated clock.
//!
//! The bound at rest, from the module's derivation with the shipped defaults (link side, Nm):
//! Torque Encoder accuracy 5 (paper 000 V.2: 2.5 % of 200 Nm) + incremental resolution 0.063
//! (II.D) + N·F_s = 100 × 0.04 (the breakaway friction) + the motor encoder's quantum through
//! the observer, N·L·J_m·q_θ/T_s·(1 + 2L·T_s) = 100 × 30 × 2.94e-5 × 12.57 × 1.03 = 1.14, and
//! the viscous and inertia terms of one velocity quantum (0.25 + 0.11): 10.6 Nm. With ideal
//! sensors (no quantisation) and `plant.friction = false` only 5 + 4 = 9 Nm are left, and
//! the residual a bias b leaves at rest is exactly b.

use backdrive_e2e::*;

/// `backdrive_types::flags`, as the trace writes them.
const SAFE_OUTPUT: u32 = 1 << 4;
const TORQUE_NOT_READY: u32 = 1 << 10;
const TORQUE_DISAGREE: u32 = 1 << 11;
const TORQUE_UNTRUSTED: u32 = 1 << 16;
const TORQUE_INCONSISTENT: u32 = 1 << 21;
const P_S: f64 = 5e-4;
/// `estimator.motor_check_persist_s` (default): 50 ms = 100 cycles.
const PERSIST_CYCLES: u64 = 100;
/// `controller.hold_cycles` of the shipped launch.toml.
const HOLD: u64 = 3;
/// The observer gain L of the shipped launch.toml (1/s).
const L: f64 = 30.0;

/// The ideal Torque Encoder and motor encoder (the scenario's `--ideal`) and no friction, with
/// the absolute channel biased by `bias_nm`.
fn ideal_with_bias(bias_nm: f64) -> String {
    format!(
        "\n[plant.torque_encoder]\nabs_bias_nm = {bias_nm}\nrandom_incremental_zero = false\nhysteresis = false\n\
         wave = false\nangle_offset = false\nnoise = false\n\
         [sensor]\nencoder_counts_per_rev = 2147483647\nte_incremental_resolution_nm = 1e-9\n\
         te_absolute_resolution_nm = 1e-9\n"
    )
}

/// Runs the shipped configuration (`replace`d, `extra` appended) on the simulated clock for
/// `duration` s; returns the exit code, the report and the trace.
fn sim_run(name: &str, replace: &[(&str, &str)], extra: &str, duration: &str) -> (i32, Report, Vec<TraceRow>) {
    let dir = tmpdir(name);
    let cfg = config(&dir, replace, extra);
    let (o, run) = launch(&cfg, &dir.join("runs"), &["--sim", "--duration", duration]);
    let run = run.unwrap_or_else(|| panic!("no run folder: {}", text(&o)));
    let (rep, rows) = (report(&run), trace(&run));
    let _ = std::fs::remove_dir_all(&dir);
    (o.status.code().unwrap_or(-1), rep, rows)
}

fn first(rows: &[TraceRow], bit: u32) -> Option<u64> {
    rows.iter().find(|r| r.est_flags & bit != 0).map(|r| r.cmd_cycle)
}

/// The cycle of the first estimate with the torque ready (the fusion's start-up is over).
fn ready(rows: &[TraceRow]) -> u64 {
    rows.iter().find(|r| r.est_flags & TORQUE_NOT_READY == 0).expect("the torque never became ready").cmd_cycle
}

/// From `u + HOLD` on every applied command is the safe zero and the estimate stays
/// untrusted (latched); returns how many rows that was.
fn assert_stopped_from(rows: &[TraceRow], u: u64) -> usize {
    let mut n = 0;
    for r in rows.iter().filter(|r| r.cmd_cycle >= u + HOLD) {
        assert_eq!(r.tau_m_nm, 0.0, "cycle {}: driven on an untrusted torque", r.cmd_cycle);
        assert_ne!(r.cmd_flags & SAFE_OUTPUT, 0, "cycle {}: not the safe output", r.cmd_cycle);
        assert_ne!(r.est_flags & TORQUE_UNTRUSTED, 0, "cycle {}: latched", r.cmd_cycle);
        n += 1;
    }
    n
}

/// The run: the shipped configuration with `plant.torque_encoder.abs_bias_nm = 30`.
/// Before, it ran OK with no fault: 30.49 Nm measured against a true 0.029 Nm, the friction
/// estimate at −0.29 Nm (−b/N, eq. 8 of a biased input) fed forward, and the motor ended
/// 2.57 rad off its reference (K_p·e = b/N: 0.3/0.12 = 2.5 rad).
///
/// Now: the channels still agree (no `TORQUE_DISAGREE`), the motor side does not
/// (`TORQUE_INCONSISTENT`), and once that has lasted the persistence time the torque is
/// untrusted, the estimate invalid, and after the controller's hold the motor gets exactly 0
/// (the channel-disagreement fault's reaction, tests/plausibility.rs): DEGRADED, exit 4.
///
/// Stated time: τ̂_f follows the bias as (b/N)(1 − e^{−Lt}) (eq. 8) from the moment the torque
/// is ready, so |r| passes a bound B after −ln(1 − B/b)/L. Here the step of one motor turn
/// starts at the same moment and B rises above its rest value 10.6 Nm by its velocity,
/// acceleration and sampling terms (N·b·W ≤ 2 Nm at W ≤ 100 rad/s, N·u_J·J_m·|A| ≤ 3 Nm at
/// |A| ≤ 1e4 rad/s², g·X + E ≤ 2 Nm at |J_m·θ̈_m| ≤ 0.75 Nm, the step's K_p·2π): B < 20 Nm, so
/// 37 ms for b = 30 Nm, then the 50 ms persistence: untrusted within 100 ms of the torque
/// being ready.
#[test]
fn a_common_mode_torque_encoder_bias_marks_the_torque_untrusted() {
    let (code, rep, rows) = sim_run("msc-bias30", &[], "\n[plant.torque_encoder]\nabs_bias_nm = 30.0\n", "2");
    assert_eq!(code, 4, "{}", rep.verdict);
    assert!(rep.verdict.starts_with("DEGRADED"), "{}", rep.verdict);
    assert!(first(&rows, TORQUE_DISAGREE).is_none(), "a common-mode bias: the two channels agree");
    let k0 = ready(&rows);
    let c = first(&rows, TORQUE_INCONSISTENT).expect("TORQUE_INCONSISTENT never in the trace");
    let u = first(&rows, TORQUE_UNTRUSTED).expect("TORQUE_UNTRUSTED never in the trace");
    assert!(c > k0 && u >= c + PERSIST_CYCLES, "ready {k0}, inconsistent {c}, untrusted {u}");
    let t_cross = -(1.0 - 20.0 / 30.0_f64).ln() / L;
    let limit = ((t_cross + PERSIST_CYCLES as f64 * P_S) / P_S).ceil() as u64;
    assert!(limit <= 200, "{limit}");
    assert!(u - k0 <= limit, "untrusted {} cycles after ready, stated ≤ {limit} (100 ms: 200)", u - k0);
    let stopped = assert_stopped_from(&rows, u);
    assert!(stopped > 3000, "only {stopped} rows after the stop");
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    // The motor is not driven to the biased equilibrium: it is left limp where the stop found
    // it (friction holds it; the link hangs at θ_m/N ≈ 0.05 rad).
    let at_stop = rows.iter().find(|r| r.cmd_cycle == u + HOLD).unwrap().theta_m_rad;
    let end = rows.last().unwrap();
    assert!((end.theta_m_rad - at_stop).abs() < 0.5, "moved from {at_stop} to {} undriven", end.theta_m_rad);
}

/// No false positive: the shipped configuration on the simulated clock for its 10 s (a step of
/// one motor turn, every Torque Encoder imperfection on, the paper's friction) never raises the
/// motor-side flag and ends OK.
#[test]
fn a_clean_run_never_trips_the_motor_side_check() {
    let (code, rep, rows) = sim_run("msc-clean", &[], "", "10");
    assert_eq!(code, 0, "{}", rep.verdict);
    assert!(rows.len() > 19_000);
    assert!(first(&rows, TORQUE_INCONSISTENT).is_none(), "inconsistent at {:?}", first(&rows, TORQUE_INCONSISTENT));
    assert!(first(&rows, TORQUE_UNTRUSTED).is_none());
}

/// The bound's edge, with ideal sensors and no friction (B = 9 Nm at rest). With the joint held
/// at rest (a constant reference, friction compensation off: the biased τ̂_f drives nothing) the
/// residual of a bias b is exactly b(1 − (1 − L·T_s)^k) (eq. 8, forward Euler) and the bound
/// its rest value: 0.3 Nm inside it never raises the flag; 0.3 Nm outside it does after
/// −ln(1 − 9/9.3)/L = 114 ms and trips after the 50 ms persistence, stopping the motor. With
/// the shipped step and compensation (the bias moves the motor, the bound only grows) the bias
/// inside passes too.
#[test]
fn a_bias_just_inside_the_bound_passes_and_just_outside_trips() {
    let no_friction = ("friction = true", "friction = false");
    let at_rest = [
        no_friction,
        ("friction_compensation = true", "friction_compensation = false"),
        ("final_rad = 6.283185307179586", "final_rad = 0.0"),
    ];
    let inconsistent = |rows: &[TraceRow]| first(rows, TORQUE_INCONSISTENT);
    for (name, replace) in [("msc-inside-rest", &at_rest[..]), ("msc-inside-step", &[no_friction][..])] {
        let (code, rep, rows) = sim_run(name, replace, &ideal_with_bias(8.7), "1.5");
        assert_eq!(code, 0, "{name}: {}", rep.verdict);
        assert!(inconsistent(&rows).is_none(), "{name}: inconsistent at {:?}", inconsistent(&rows));
    }
    let (code, rep, rows) = sim_run("msc-outside", &at_rest, &ideal_with_bias(9.3), "1.5");
    assert_eq!(code, 4, "{}", rep.verdict);
    let k0 = ready(&rows);
    let g = L * P_S;
    let crossing = ((1.0 - 9.0 / 9.3_f64).ln() / (1.0 - g).ln()).ceil() as u64; // 226 cycles = 113 ms
    let c = inconsistent(&rows).expect("TORQUE_INCONSISTENT never in the trace");
    let u = first(&rows, TORQUE_UNTRUSTED).expect("TORQUE_UNTRUSTED never in the trace");
    assert!(c.abs_diff(k0 + crossing) <= 2, "ready {k0}, inconsistent {c}, derived {}", k0 + crossing);
    assert_eq!(u, c + PERSIST_CYCLES - 1, "the 100th cycle beyond the bound");
    assert!(assert_stopped_from(&rows, u) > 2000);
}

/// No false positive in paper 000's experiments (the scenarios of tests/paper000.rs, with the
/// paper's friction, every Torque Encoder imperfection and a calibrated offset map): the step
/// of Exp. 1, the triangle of Exp. 2 (the fastest reversals), inertia scaling with K_t up to
/// 0.09 (Fig. 12) and the puff of Fig. 13, each with and without friction compensation where
/// the scenario has both. No variant's trace carries `TORQUE_INCONSISTENT` (and every run is
/// OK: the scenario fails otherwise).
#[test]
fn the_paper_000_scenarios_never_trip_the_motor_side_check() {
    let dir = tmpdir("msc-paper000");
    let map = dir.join("torque-offset.map");
    let run = |args: &[&str]| {
        let o = std::process::Command::new(backdrive()).current_dir(root()).args(args).output().unwrap();
        exited_with(&o, 0);
    };
    run(&["calibrate", "torque-offset", "--out", map.to_str().unwrap(), "--sweep-s", "20"]);
    let line = format!("offset_map = \"{}\"", map.display());
    let cfg = config(&dir, &[("# offset_map = \"calibration/torque-offset.map\"", &line)], "");
    let out = dir.join("out");
    let mut variants = 0;
    for name in ["a1-step", "a2-triangle", "a3-inertia", "a4-blow"] {
        run(&["scenario", name, "--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        for e in std::fs::read_dir(out.join(name)).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "csv") {
                let rows = backdrive_report::read_trace(&e.path()).unwrap();
                assert!(rows.len() > 1000, "{}", e.path().display());
                let bad = first(&rows, TORQUE_INCONSISTENT | TORQUE_UNTRUSTED);
                assert!(bad.is_none(), "{name}/{}: flagged at cycle {bad:?}", e.path().display());
                variants += 1;
            }
        }
    }
    assert_eq!(variants, 2 + 2 + 6 + 3, "every variant's trace");
    let _ = std::fs::remove_dir_all(&dir);
}
