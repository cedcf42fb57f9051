//! README claims about the hot-swap's settings and refusals, each through the real processes:
//! a `[swap] bin` of another sample layout is refused and rolled back (simulated clock), and the
//! non-default joining settings `join_startup = "direct"`, `join_connect = "in-cycle"` and
//! `join_lock = "populate"` take effect in real time (against a run with the defaults), with
//! each swap's window figures as the README defines them.

use backdrive_e2e::*;
use std::process::Command;

/// The example stand-in for another build of another sample layout, built on first use
/// (as in `tests/replay.rs`).
fn foreign_layout_estimator() -> std::path::PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let st = Command::new(cargo)
        .current_dir(root())
        .args(["build", "-q", "--example", "foreign_layout_estimator"])
        .status()
        .expect("run cargo build");
    assert!(st.success(), "building the example failed");
    let p = backdrive().parent().unwrap().join("examples").join("foreign_layout_estimator");
    assert!(p.is_file(), "{}", p.display());
    p.canonicalize().unwrap()
}

/// README (hot-swap, what it does not cover): "A new build must have the same sample layouts
/// (else it is refused at connect, and the swap rolls back)". The example opens the sensor
/// topic with one field more and exits at connect: the swap is rolled back, the first
/// generation stays active, no cycle lacks a fresh estimate, and the trajectory is that of
/// the run without the swap.
#[test]
fn a_swap_bin_of_another_sample_layout_is_refused_and_rolled_back() {
    let _slot = sim_slot();
    let foreign = foreign_layout_estimator();
    let dir = tmpdir("swap-layout");
    let mut traces = Vec::new();
    let mut reps = Vec::new();
    for (name, extra) in
        [("base", String::new()), ("swap", format!("\n[swap]\nswap_at_s = [0.3]\nbin = \"{}\"\n", foreign.display()))]
    {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let cfg = config(&d, &[], &extra);
        let (o, run) = launch(&cfg, &d.join("out"), &["--sim", "--duration", "1.5"]);
        exited_with(&o, 0);
        let run = run.unwrap();
        traces.push(trace(&run));
        reps.push(report(&run));
    }
    let rep = &reps[1];
    assert_eq!(rep.swaps.len(), 1, "{:?}", rep.swaps);
    let w = &rep.swaps[0];
    assert!(!w.ok, "{w:?}");
    assert_eq!(w.bin.as_deref(), Some(foreign.display().to_string().as_str()), "{w:?}");
    let why = w.reason.as_deref().unwrap_or_default();
    assert!(why.contains("did not start") || why.contains("crashed"), "{w:?}");
    assert_eq!(w.shadow_cycles, 0, "{w:?}");
    let ctl = controller(rep);
    assert_eq!((ctl.active_generation, ctl.switches), (1, 0), "{ctl:?}");
    assert_eq!(ctl.cycles_without_fresh_estimate, 0, "{ctl:?}");
    let (a, b) = (&traces[0], &traces[1]);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.tau_m_nm.to_bits(), x.theta_m_rad.to_bits()), (y.tau_m_nm.to_bits(), y.theta_m_rad.to_bits()));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// README ("What a swap costs the running loop", configuration table): with the defaults a
/// candidate does its start-up on the housekeeping CPU (`startup_cpu` 0) and the running
/// stages meet its ports in connection slots (`connect_slots` > 0); with
/// `join_startup = "direct"` it ends its start-up on its own core (`startup_cpu` 1), with
/// `join_connect = "in-cycle"` no stage takes a connection slot, and with
/// `join_lock = "populate"` its memory is locked (one `mlockall`, as at start: the outcome
/// is recorded, the mode itself is not observable from outside). A swap succeeds either way.
#[test]
fn the_joining_settings_take_effect_in_real_time() {
    let _slot = real_time_slot();
    let dir = tmpdir("swap-join");
    let settings =
        "out_dir = \"runs\"\njoin_startup = \"direct\"\njoin_connect = \"in-cycle\"\njoin_lock = \"populate\"";
    for (name, replace) in [("defaults", None), ("settings", Some(settings))] {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let replace: Vec<(&str, &str)> = replace.map(|r| ("out_dir = \"runs\"", r)).into_iter().collect();
        let cfg = config(&d, &replace, "\n[swap]\nswap_at_s = [1.0]\n");
        let (o, run) = launch(&cfg, &d.join("out"), &["--duration", "3"]);
        exited_with(&o, 0);
        let run = run.unwrap();
        let rep = report(&run);
        assert_eq!(rep.swaps.len(), 1, "{name}: {:?}", rep.swaps);
        assert!(rep.swaps[0].ok, "{name}: {:?}", rep.swaps[0]);
        // README (hot-swap): every swap's figures, the swap window against the same-length
        // window before it; plant-observed misses counted here from the trace's MISSED flags.
        let w = &rep.swaps[0];
        let rows = trace(&run);
        let missed = |a: u64, b: u64| {
            rows.iter().filter(|r| r.cycle >= a && r.cycle < b && r.flags & backdrive_types::flags::MISSED != 0).count()
                as u64
        };
        assert!(w.start_cycle >= 2000 && w.start_cycle < w.switch_cycle && w.switch_cycle < w.end_cycle, "{w:?}");
        let len = w.end_cycle - w.start_cycle;
        assert_eq!(w.misses_in_window, Some(missed(w.start_cycle, w.end_cycle)), "{name}: {w:?}");
        assert_eq!(w.misses_in_window_before, Some(missed(w.start_cycle - len, w.start_cycle)), "{name}: {w:?}");
        assert!(w.cycles_without_fresh_estimate_before.is_some(), "{name}: {w:?}");
        let times = [w.ready_after_ms, w.trial_after_ms, w.switch_after_ms, w.duration_ms];
        assert!(times[0] > 0.0 && times.windows(2).all(|p| p[0] <= p[1]), "{name}: {times:?}");
        assert!(w.max_abs_dtau_at_switch_nm.is_finite() && w.p999_abs_dtau_normal_nm > 0.0, "{name}: {w:?}");
        // each control stage's compute time, inside and outside the swap windows, covers every
        // cycle (the plant, the hardware, has no such split)
        for st in ["sensor-reader", "estimator", "controller", "actuator-writer", "estimator.g2"] {
            let s = stats(&run, st);
            let (i, o) = (s.compute_in_swaps_ns.unwrap().count, s.compute_outside_swaps_ns.unwrap().count);
            assert!(i > 0 && i + o == s.counters.cycles, "{name}: {st}: {i} + {o} vs {}", s.counters.cycles);
        }
        let g2 = stats(&run, "estimator.g2");
        assert_eq!(g2.loop_cpu, Some(1), "{name}: {g2:?}");
        assert!(matches!(g2.rt.mlockall, Some(Ok(()))), "{name}: {:?}", g2.rt.mlockall);
        let slots: u64 = ["plant", "sensor-reader", "controller", "actuator-writer"]
            .iter()
            .map(|s| stats(&run, s).counters.connect_slots)
            .sum();
        if replace.is_empty() {
            assert_eq!(g2.startup_cpu, Some(0), "defaults: start-up on the housekeeping CPU");
            assert!(slots > 0, "defaults: the stages connect in slots");
        } else {
            assert_eq!(g2.startup_cpu, Some(1), "direct: start-up ends on its own core");
            assert_eq!(slots, 0, "in-cycle: no connection slot");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
