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
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let run = run.unwrap();
        let (h, rows) = trace(&run);
        assert_eq!(rows.len(), 3000, "one row per cycle");
        let cyc = col(&h, "cycle");
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r[cyc] as usize, i, "continuous cycles");
        }
        let last = rows.last().unwrap();
        let target_l = std::f64::consts::TAU / 100.0;
        let theta_l = last[col(&h, "theta_l_rad")];
        assert!((theta_l - target_l).abs() < 4e-3, "link at {theta_l}, target {target_l}");
        assert!(last[col(&h, "omega_m_rad_s")].abs() < 0.5, "settled");
        // before the step at 0.1 s the joint holds still under gravity compensation
        let before = &rows[150];
        assert!(before[col(&h, "theta_l_rad")].abs() < 1e-3);
        let rep = report(&run);
        assert_eq!(rep["clock"], "sim");
        assert_eq!(rep["plant_observed_misses"], 0, "lock-step never misses");
        traces.push(std::fs::read(run.join("trace.csv")).unwrap());
    }
    assert!(traces[0] == traces[1], "two sim runs must give byte-identical trace.csv");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real-time stages allocate only inside iceoryx2 (one `loan_uninit` per publish), the
/// pool's high-water mark does not grow after warm-up, and the heap break never moves.
#[test]
fn allocations_per_cycle_are_bounded_and_the_heap_never_grows() {
    let dir = tmpdir("sim-alloc");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "1"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let rep = report(&run.unwrap());
    for (stage, publishes) in
        [("plant", 2), ("sensor-reader", 1), ("estimator", 1), ("controller", 1), ("actuator-writer", 1)]
    {
        let a = &rep["stages"][stage]["alloc"];
        assert!(a["cycles"].as_u64().unwrap() >= 1900, "{stage}: {a}");
        assert!(a["max_per_cycle"].as_u64().unwrap() <= publishes, "{stage}: {a}");
        assert_eq!(a["peak_growth_after_warmup_bytes"], 0, "{stage}: {a}");
        assert_eq!(a["brk_growth_bytes"], 0, "{stage}: {a}");
        assert_eq!(a["after_loop"]["failures"], 0, "{stage}: {a}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
