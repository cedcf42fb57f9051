//! The same experiment through both hardware back-ends, on the simulated clock, through the
//! real six-process pipeline: `configs/joint-a-ethercat.toml` (paper 000's a1-step: eq. (12)
//! step 0 → 20π rad motor at 0.1 s, K_p = 2.9e-3 Nm/rad, K_d = 6.1e-4 Nm·s/rad, friction
//! compensation L = 30, 4 s) once with `[hardware] backend = "ethercat"` (ethercrab's frames
//! answered by the drive emulator, joint A behind it) and once with the `[hardware]` tables
//! removed (the loopback plant). Same joint code, same actuation delay; the EtherCAT path adds
//! only the CiA 402 quantisation.
//!
//! **The tolerance, from the quantisation.** The drive applies the target torque 0x6071 in
//! whole per-mille of the rated torque 0x6076: with `rated_torque_nm` = 0.5 Nm the quantum is
//! q = 0.5 mNm and the applied torque differs from the command by |δ| ≤ q/2 = 0.25 mNm in every
//! cycle. The position loop seen from that torque error is J·θ̈_m + K_d·θ̇_m + K_p·θ_m = δ with
//! J = J_m + J_L/N² = 2.94e-5 + 2.08e-2/100² = 3.148e-5 kg·m²; its damping
//! ζ = K_d / (2·√(K_p·J)) = 6.1e-4 / (2·√(2.9e-3 · 3.148e-5)) = 1.009 ≥ 1, so its impulse response
//! (torque → motor angle) never changes sign and its peak gain over any bounded input equals its
//! static gain 1/K_p (the L1 norm of a non-negative impulse response is its integral). Hence
//! |Δθ_m| ≤ (q/2)/K_p = 0.25e-3 / 2.9e-3 = 0.0862 rad. Both back-ends read the same 1000-count
//! encoder (0x6064 is ⌊θ_m / count⌋ exactly like the loopback plant's register), so the loop
//! cannot tell apart positions within one count: + 2π/1000 = 0.00628 rad. Motor tolerance
//! 0.0925 rad. The link follows the motor through the gear and the spring:
//! Δθ_L ≤ Δθ_m / N + N·(q/2)/K = 9.25e-4 + 100 · 0.25e-3 / K_series rad.
//! (Linear argument: the friction observer cancels the friction in both runs alike as far as
//! it can; its residual is not bounded by this arithmetic, which is why the measured figure is
//! printed beside the bound.)
//!
//! The in-process runner (`--in-process`) gives the processes' trace byte for byte with the
//! EtherCAT back-end too.
//!
//! Also: a lost frame and a drive fault injected into the emulator mid-run
//! (`hardware.ethercat.sim_fault`) give zero torque in the trace within 2 periods and a
//! DEGRADED verdict.

use backdrive_e2e::*;
use backdrive_report::VerdictClass;

const ETHERCAT: &str = "configs/joint-a-ethercat.toml";

fn ethercat_text() -> String {
    std::fs::read_to_string(root().join(ETHERCAT)).unwrap()
}

/// The same file without its `[hardware]` tables: the loopback plant.
fn loopback_text() -> String {
    let t = ethercat_text();
    let at = t.find("\n[hardware]\n").expect("the config has a [hardware] table");
    assert!(!t[at..].contains("\n[plant") && !t[at..].contains("\n[controller"), "[hardware] is last");
    t[..at + 1].to_string()
}

fn run(name: &str, text: &str, expect_exit: i32) -> std::path::PathBuf {
    run_with(name, text, expect_exit, &["--sim"])
}

fn run_with(name: &str, text: &str, expect_exit: i32, args: &[&str]) -> std::path::PathBuf {
    let dir = tmpdir(name);
    let cfg = dir.join("launch.toml");
    std::fs::write(&cfg, text).unwrap();
    let (o, run) = launch(&cfg, &dir.join("out"), args);
    exited_with(&o, expect_exit);
    run.expect("a run folder")
}

#[test]
fn a1_step_through_both_back_ends_agrees_within_the_cia402_quantisation() {
    let cfg = backdrive_config::LaunchConfig::parse(&ethercat_text(), ETHERCAT).unwrap();
    let e = cfg.hardware.ethercat.as_ref().unwrap();
    assert_eq!(e.gear_ratio, 1.0, "the argument below assumes a motor-side encoder");
    assert_eq!(e.encoder_counts_per_rev, cfg.sensor.encoder_counts_per_rev, "the same encoder in both runs");
    let joint = plant::joint_a::JointAParams::default();
    let (kp, kd) = (cfg.controller.kp_nm_per_rad, cfg.controller.kd_nms_per_rad);
    let n = joint.n;
    let j = joint.j_m_kgm2 + joint.j_l_kgm2 / (n * n);
    let zeta = kd / (2.0 * (kp * j).sqrt());
    assert!(zeta >= 1.0, "ζ = {zeta}: the peak-gain argument needs a non-oscillating loop");
    let q_nm = e.rated_torque_nm * 1e-3;
    let count_rad = std::f64::consts::TAU / e.encoder_counts_per_rev as f64;
    let tol_m_rad = q_nm / 2.0 / kp + count_rad;
    let tol_l_rad = tol_m_rad / n + n * (q_nm / 2.0) / joint.k_nm_per_rad;

    let ec = run("ecat-a1-ethercat", &ethercat_text(), 0);
    let lb = run("ecat-a1-loopback", &loopback_text(), 0);
    for r in [&ec, &lb] {
        assert_eq!(report(r).verdict_class, VerdictClass::Ok, "{}", report(r).verdict);
    }
    let bus = report(&ec).plant().ethercat.clone().expect("bus figures");
    // Start-up's enabling exchanges, then two frames per cycle, then the shutdown's four.
    assert!(bus.exchanges >= 16_000 && bus.lost == 0 && bus.wrong_wkc == 0, "{bus:?}");
    assert_eq!(bus.master_fault, None);
    assert!(report(&lb).plant().ethercat.is_none());
    let (te, tl) = (trace(&ec), trace(&lb));
    assert_eq!(te.len(), 8000);
    assert_eq!(te.len(), tl.len());
    // The EtherCAT run's torques are whole per-mille of the rated torque (it went through the
    // drive), the loopback run's are not.
    let quantised = |t: &[backdrive_report::TraceRow]| {
        t.iter().all(|r| ((r.tau_m_nm / q_nm) - (r.tau_m_nm / q_nm).round()).abs() < 1e-6)
    };
    assert!(quantised(&te), "the EtherCAT run applied per-mille torques");
    assert!(!quantised(&tl), "the loopback run did not");
    let (mut dm, mut dl, mut at_m) = (0.0f64, 0.0f64, 0.0);
    for (a, b) in te.iter().zip(&tl) {
        assert_eq!(a.cycle, b.cycle);
        let d = (a.theta_m_rad - b.theta_m_rad).abs();
        if d > dm {
            dm = d;
            at_m = a.t_s;
        }
        dl = dl.max((a.theta_l_rad - b.theta_l_rad).abs());
    }
    let (fe, fl) = (te.last().unwrap().theta_m_rad, tl.last().unwrap().theta_m_rad);
    println!(
        "a1-step, ethercat vs loopback: max |Δθ_m| = {dm:.5} rad (at {at_m} s; tolerance {tol_m_rad:.5}), \
         max |Δθ_L| = {dl:.3e} rad (tolerance {tol_l_rad:.3e}); final θ_m {fe:.5} vs {fl:.5} rad"
    );
    assert!(dm <= tol_m_rad, "motor trajectories differ by {dm} rad > {tol_m_rad}");
    assert!(dl <= tol_l_rad, "link trajectories differ by {dl} rad > {tol_l_rad}");
    // The experiment happened in both: the step of 20π rad was followed.
    let target = 20.0 * std::f64::consts::PI;
    assert!((fe - target).abs() < 0.1 && (fl - target).abs() < 0.1, "final θ_m {fe}, {fl}");
    // The in-process runner runs the same back-end code (`plant::process::sim_cycle` with the
    // EtherCAT back-end): the same trace, byte for byte.
    let ip = run_with("ecat-a1-inprocess", &ethercat_text(), 0, &["--sim", "--in-process"]);
    // ... and it ran in process: no stage process was spawned (the launcher writes pids.json
    // of the processes it started; the processes' run has one, with six distinct pids), and
    // every stage's stats carry one pid, the launcher's.
    assert!(!ip.join("pids.json").exists(), "the in-process run spawned stage processes");
    let pids: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ec.join("pids.json")).unwrap()).unwrap();
    let spawned: std::collections::HashSet<i64> =
        pids.as_object().unwrap().values().filter_map(|v| v.as_i64()).collect();
    assert_eq!(spawned.len(), 6, "the processes' run: six processes {pids}");
    let rep_ip = report(&ip);
    let one: std::collections::HashSet<u32> = ["plant", "sensor-reader", "estimator", "controller", "actuator-writer"]
        .iter()
        .map(|s| stage_of(&rep_ip, s).pid)
        .collect();
    assert_eq!(one.len(), 1, "the in-process run's stages in one process: {one:?}");
    assert!(!spawned.iter().any(|p| one.contains(&(*p as u32))));
    let read = |r: &std::path::Path| std::fs::read(r.join("trace.csv")).unwrap();
    assert!(read(&ip) == read(&ec), "the in-process EtherCAT trace differs from the processes' one");
    for r in [ec, lb, ip] {
        remove_test_dir(&r);
    }
}

/// Removes the test folder a run folder (`<dir>/out/<run>`) is in.
fn remove_test_dir(run: &std::path::Path) {
    if let Some(dir) = run.parent().and_then(|o| o.parent()) {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// A fault injected by the emulator at 1.5 s (cycle 3000), each of the four `sim_fault` kinds
/// set through the config: the registers of that cycle are flagged, the master latches it and
/// sends quick stop with zero torque, and the trace's applied torque is zero from the next cycle
/// at the latest (within 2 periods); the run ends DEGRADED (exit 4), not OK. On the simulated
/// clock a frame the emulator does not answer in its exchange (lost, or answered late) is lost
/// at once; a wrong working counter is a bus fault with the frame answered.
#[test]
fn a_lost_frame_or_a_drive_fault_mid_run_zeroes_the_motor_within_two_periods() {
    for kind in ["lost-frame", "drive", "wrong-wkc", "late-frame"] {
        let text = ethercat_text().replace("duration_s = 4.0", "duration_s = 2.0").replace(
            "joint_torque = {",
            &format!("sim_fault = {{ kind = \"{kind}\", at_s = 1.5 }}\njoint_torque = {{"),
        );
        let r = run(&format!("ecat-fault-{kind}"), &text, 4);
        let rep = report(&r);
        assert_eq!(rep.verdict_class, VerdictClass::Degraded, "{kind}: {}", rep.verdict);
        let bus = rep.plant().ethercat.clone().expect("the plant's stats carry the bus figures");
        let fault = bus.master_fault.clone().unwrap_or_default();
        match kind {
            "lost-frame" | "late-frame" => {
                assert!(
                    bus.lost == 1 && bus.wrong_wkc == 0 && fault.starts_with("Bus { cycle: 3000"),
                    "{kind}: {bus:?}"
                )
            }
            "wrong-wkc" => {
                assert!(
                    bus.lost == 0 && bus.wrong_wkc == 1 && fault.starts_with("Bus { cycle: 3000"),
                    "{kind}: {bus:?}"
                )
            }
            _ => assert!(bus.lost == 0 && bus.wrong_wkc == 0 && fault.starts_with("Drive { cycle: 3000"), "{bus:?}"),
        }
        let t = trace(&r);
        let k = 3000usize;
        assert_eq!(t[k].cycle, k as u64);
        assert!(t[k - 50..k].iter().all(|r| r.tau_m_nm != 0.0), "{kind}: driven before the fault");
        let first_zero = t[k - 50..].iter().position(|r| r.tau_m_nm == 0.0).unwrap() + k - 50;
        println!("{kind} at cycle {k}: applied torque zero from cycle {first_zero}");
        assert!(first_zero <= k + 1, "{kind}: zero at cycle {first_zero}, more than 2 periods after {k}");
        assert!(t[k + 1..].iter().all(|r| r.tau_m_nm == 0.0), "{kind}: the fault latches (zero to the end)");
        remove_test_dir(&r);
    }
}
