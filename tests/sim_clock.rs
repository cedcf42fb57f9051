//! Control behaviour on the simulated clock: the five processes in lock-step with the plant.

use backdrive_e2e::*;

/// A step of one motor turn (0.0628 rad at the link) with K_p = 0.12, K_d = 2e-3.
///
/// Tolerance: the static friction band of the PD loop is F_s/K_p = 0.04/0.12 = 0.33 rad at
/// the motor, i.e. 3.3 mrad at the link, plus one encoder count (6.3 mrad motor, 0.06 mrad
/// link): the link must end within 4 mrad of the target and have settled (|ω_m| small).
#[test]
fn step_reference_moves_the_link_to_the_target_and_runs_are_byte_identical() {
    let dir = tmpdir("sim-step");
    let cfg = config(&dir, &[], "");
    let mut traces = Vec::new();
    for i in 0..2 {
        let out = dir.join(format!("out{i}"));
        let (o, run) = launch(&cfg, &out, &["--sim", "--duration", "1.5"]);
        exited_with(&o, 0);
        let run = run.unwrap();
        let rows = trace(&run);
        assert_eq!(rows.len(), 3000, "one row per cycle");
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r.cycle as usize, i, "continuous cycles");
        }
        let last = rows.last().unwrap();
        let target_l = std::f64::consts::TAU / 100.0;
        let theta_l = last.theta_l_rad;
        assert!((theta_l - target_l).abs() < 4e-3, "link at {theta_l}, target {target_l}");
        assert!(last.omega_m_rad_s.abs() < 0.5, "settled");
        let rep = report(&run);
        assert_eq!(rep.clock, ClockMode::Sim);
        assert_eq!(rep.plant_observed_misses, Some(0), "lock-step never misses");
        traces.push(std::fs::read(run.join("trace.csv")).unwrap());
    }
    assert!(traces[0] == traces[1], "two sim runs must give byte-identical trace.csv");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The link at θ_L = π/2 (horizontal), where gravity is largest: τ_g = m·g·l·sin θ_L = 0.765 Nm
/// (joint A, reading notes), 7.65 mNm at the motor. The PD loop (K_p = 0.12 Nm/rad motor, i.e.
/// K_p·N² = 1200 Nm/rad at the link) holds the reference only if the controller adds τ_g/N.
///
/// Plant and controller friction are off: with friction the stick band F_s/(K_p·N) = 3.3 mrad
/// (link) would hide the 0.64 mrad gravity deflection; here gravity is the only load.
/// The reference is the plant's at-rest motor angle N·(π/2 + τ_g/K), K = 1.246e4 Nm/rad, so
/// with compensation the equilibrium is the start.
///
/// * with compensation: |θ_L − π/2| < 2 encoder counts at the link (2·2π/1000/N = 0.13 mrad):
///   the motor settles within ±1 count of the reference (the loop acts on the quantised angle),
///   one more count for the first cycle's free fall (zero command before the first sample)
///   and sin θ_L's curvature (second order, < 1e-9 rad);
/// * without: the closed-form static deflection K_p(θ_ref − θ_m) = τ_g/N, i.e. π/2 − θ_L =
///   m·g·l/(K_p·N²) = 0.6375 mrad, within one count (0.063 mrad) of quantisation plus 5 %
///   for the PD transient not fully decayed — the link must sag by that, not hold.
#[test]
fn the_link_holds_at_horizontal_only_under_gravity_compensation() {
    use std::f64::consts::FRAC_PI_2;
    let (n, mgl, k_joint, kp) = (100.0, 0.765, 1.246e4, 0.12);
    let count_link = std::f64::consts::TAU / 1000.0 / n;
    let ref_motor = n * (FRAC_PI_2 + mgl / k_joint);
    let dir = tmpdir("sim-gravity");
    let reference = "kind = \"step\"\ninitial_rad = 0.0\nfinal_rad = 6.283185307179586   # one motor turn = 0.0628 rad at the link\nat_s = 0.1";
    let constant = format!("kind = \"constant\"\nvalue_rad = {ref_motor:?}");
    let initial = format!("initial_link_rad = {FRAC_PI_2:?}");
    let mut sag = Vec::new();
    for comp in [true, false] {
        let cfg = config(
            &dir,
            &[
                ("initial_link_rad = 0.0", &initial),
                ("\nfriction = true", "\nfriction = false"),
                ("friction_compensation = true", "friction_compensation = false"),
                (
                    "gravity_compensation = true",
                    if comp { "gravity_compensation = true" } else { "gravity_compensation = false" },
                ),
                (reference, &constant),
            ],
            "",
        );
        let (o, run) = launch(&cfg, &dir.join(format!("out-{comp}")), &["--sim", "--duration", "1"]);
        exited_with(&o, 0);
        let rows = trace(&run.unwrap());
        assert_eq!(rows.len(), 2000, "one row per cycle");
        // gravity acts in the plant: τ_g at the start is m·g·l·sin(π/2)
        assert!((rows[0].tau_g_nm - mgl).abs() < 1e-3, "τ_g {}", rows[0].tau_g_nm);
        let worst = rows.iter().map(|r| (r.theta_l_rad - FRAC_PI_2).abs()).fold(0.0, f64::max);
        let last = &rows[1000..];
        let mean_sag = last.iter().map(|r| FRAC_PI_2 - r.theta_l_rad).sum::<f64>() / last.len() as f64;
        eprintln!("comp {comp}: worst {worst:e}, mean sag over the last 0.5 s {mean_sag:e}");
        if comp {
            assert!(worst < 2.0 * count_link, "with compensation the link moved {worst} rad");
        }
        sag.push(mean_sag);
    }
    let want = mgl / (kp * n * n);
    assert!(
        (sag[1] - want).abs() < count_link + 0.05 * want,
        "without compensation the link must sag m·g·l/(K_p·N²) = {want} rad, sagged {}",
        sag[1]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real-time stages allocate only inside iceoryx2 (one `loan_uninit` per publish), the
/// pool's high-water mark does not grow after warm-up, and the heap break never moves.
#[test]
fn allocations_per_cycle_are_bounded_and_the_heap_never_grows() {
    let dir = tmpdir("sim-alloc");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "1"]);
    exited_with(&o, 0);
    let rep = report(&run.unwrap());
    for (stage, publishes) in PUBLISHES {
        assert_simulated_allocation_budget(&rep, stage, publishes, 1900);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `controller.mode = "full"` (paper 000 eq. 4–5: the PD position loop plus the torque
/// feedback K_t(τ_g − τ_t)) against `"position"`, holding a 2 Nm external torque on the link
/// at the reference θ_m = 0, on the ideal plant (no friction, no gravity, ideal Torque
/// Encoder; friction and gravity compensation off), so that the statics are exact:
/// at rest the motor carries the joint torque through the gear, τ_m = τ_t/N, and the law
/// gives K_p(0 − θ_m) − K_t·τ_t = τ_t/N, so θ_m = −τ_t·(1/N + K_t)/K_p. With K_t = 0.03 the
/// motor yields (1 + N·K_t) = 4 times as far as under position control: the torque feedback
/// is in the loop and has its closed-form effect.
///
/// Tolerance: one motor-encoder count (2π/1000 rad = 6.3 mrad, against deflections of 167 and
/// 667 mrad; the loop acts on the quantised angle) plus 1 % for the ringing of the joint mode,
/// averaged over the last 0.5 s.
#[test]
fn full_mode_yields_to_an_external_torque_by_the_closed_form_of_its_torque_feedback() {
    let (n, kp, kt) = (100.0, 0.12, 0.03);
    let count = std::f64::consts::TAU / 1000.0;
    let dir = tmpdir("sim-full");
    let mut deflection = Vec::new();
    for (mode, gain) in [("position", 0.0), ("full", kt)] {
        let cfg = config(
            &dir,
            &[
                ("mode = \"position\"", &format!("mode = \"{mode}\"\ntorque_feedback_gain = {gain}")),
                ("friction_compensation = true", "friction_compensation = false"),
                ("gravity_compensation = true", "gravity_compensation = false"),
                ("friction = true", "friction = false"),
                ("gravity = true", "gravity = false\nexternal_torque_nm = 2.0\nexternal_from_s = 0.5"),
                ("final_rad = 6.283185307179586", "final_rad = 0.0"),
            ],
            "\n[plant.torque_encoder]\nrandom_incremental_zero = false\nhysteresis = false\nwave = false\n\
             angle_offset = false\nnoise = false\n",
        );
        let (o, run) = launch(&cfg, &dir.join(mode), &["--sim", "--duration", "2.5"]);
        assert_eq!(o.status.code(), Some(0), "{mode}: {}", text(&o));
        let rows = trace(&run.unwrap());
        // means over the last 0.5 s: the lightly damped joint mode still rings around rest
        let tail = &rows[rows.len() - 1000..];
        let mean = |c: fn(&TraceRow) -> f64| tail.iter().map(c).sum::<f64>() / tail.len() as f64;
        let (theta_m, tau_t) = (mean(|r| r.theta_m_rad), mean(|r| r.tau_t_nm));
        assert!((tau_t.abs() - 2.0).abs() < 0.02, "{mode}: the joint carries the 2 Nm push: τ_t = {tau_t}");
        let want = -tau_t * (1.0 / n + gain) / kp;
        assert!(
            (theta_m - want).abs() < count + 0.01 * want.abs(),
            "{mode}: θ_m = {theta_m} rad, closed form −τ_t(1/N + K_t)/K_p = {want}"
        );
        deflection.push(theta_m);
    }
    let ratio = deflection[1] / deflection[0];
    assert!(
        (ratio - (1.0 + n * kt)).abs() < 0.05 * (1.0 + n * kt),
        "full/position deflection {ratio}, want 1 + N·K_t = 4"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
