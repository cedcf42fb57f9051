//! Real-time runs on this (noisy, non-RT) machine. Nothing here asserts a latency: only that
//! the real parts ran and that every cycle is accounted for.

use backdrive_e2e::*;
use std::collections::HashSet;
use std::time::Duration;

const STAGES: [&str; 5] = ["plant", "sensor-reader", "estimator", "controller", "actuator-writer"];

#[test]
fn smoke_five_processes_full_histograms_and_a_complete_report() {
    let _slot = real_time_slot();
    let dir = tmpdir("rt-smoke");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "3"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    // report() reads report.json as the typed Report, which requires every key of it
    // (period_ns, clock, cycles, duration_s, host with preempt_rt, stages, end_to_end_ns,
    // plant_observed_misses, sequence_gaps, …; null where a figure is missing)
    let rep = report(&run);
    assert!(rep.end_to_end_ns.is_some() && rep.plant_observed_misses.is_some(), "report.json lacks figures");
    assert_eq!(rep.period_ns, 500_000);
    assert_eq!(rep.clock, ClockMode::Realtime);
    let _undecided_or_not: Option<bool> = rep.host.preempt_rt;
    let expected = 3.0 / 500e-6;
    let mut releases_of = Vec::new();
    let mut pids = HashSet::new();
    for s in STAGES {
        let st = stage_of(&rep, s);
        pids.insert(st.pid as u64);
        // full histograms: count, min, p50, p90, p99, p999, p9999, max of each (the type's)
        let t = &st.timing;
        for (fig, h) in [
            ("wakeup_latency_ns", &t.wakeup_latency_ns),
            ("period_jitter_ns", &t.period_jitter_ns),
            ("compute_ns", &t.compute_ns),
            ("response_ns", &t.response_ns),
        ] {
            assert!(h.count > 0, "{s}.{fig}: empty: {h:?}");
        }
        // Every release is either a recorded wake-up or a counted missed release. A
        // time-triggered stage counts each skipped release; an event-triggered one counts the
        // gaps in its cycle numbers plus each deadline wake (a cycle it did run, on its timer),
        // so its releases are wake-ups + misses − deadline wakes. Exact, against the cycles the
        // stage reports it spanned: from cycle 0 (t0 is in the future at start) to the first
        // cycle it did not reach.
        let c = &st.counters;
        let wakes = st.timing.wakeup_latency_ns.count;
        assert_eq!(c.failed_publishes, 0, "{s}: every output was sent");
        let releases = wakes + c.missed_releases - c.deadline_wakes;
        assert_eq!(st.first_cycle, Some(0), "{s}");
        let spanned = st.next_cycle.unwrap();
        assert_eq!(releases, spanned, "{s}: {wakes} wake-ups + misses {c:?} for cycles 0..{spanned}");
        releases_of.push((s, releases));
        assert_real_time_allocation_budget(&rep, s, if s == "plant" { 2 } else { 1 }, (0.9 * expected) as u64);
        assert!(run.join("hgrm").join(format!("{s}.wakeup_latency.hgrm")).exists());
    }
    let rows = trace(&run);
    let plant_cycles = rep.cycles;
    // the plant is the time master of the run: its releases are exactly the run's cycles
    assert_eq!(releases_of[0], ("plant", plant_cycles), "plant: wake-ups + missed releases = cycles");
    // The actuator-writer's last cycle is in the trace too: after its last cycle k it publishes
    // its safe zero stamped next_cycle + 1 = k + 2, which the plant applies.
    let last_cmd = rows.iter().map(|r| r.cmd_cycle).max().unwrap();
    let aw_next = stage_of(&rep, "actuator-writer").next_cycle.unwrap();
    assert_eq!(last_cmd, aw_next + 1, "actuator-writer: its final zero is stamped after its last cycle");
    // The stages' own counts against the plant's view (the trace, one row per plant cycle):
    // a cycle whose command reached the plant in time was run by the actuator-writer, and one
    // the actuator-writer did not run (a miss it counted) reached the plant late or never
    // (MISSED); a cycle the controller did not run left the actuator-writer without a fresh
    // command (it held, FALLBACK, or wrote its safe zero) or the plant without one (MISSED).
    use backdrive_types::flags::{FALLBACK, MISSED, SAFE_OUTPUT, STOPPING};
    let running = |r: &&TraceRow| r.cmd_flags & STOPPING == 0;
    for (s, bad) in [("actuator-writer", MISSED), ("controller", MISSED | FALLBACK | SAFE_OUTPUT)] {
        let st = stage_of(&rep, s);
        let (wakes, c) = (st.timing.wakeup_latency_ns.count, &st.counters);
        let span: Vec<&TraceRow> = rows.iter().filter(|r| r.cycle < st.next_cycle.unwrap()).filter(running).collect();
        let on_time =
            span.iter().filter(|r| r.cmd_cycle == r.cycle && r.flags & bad == 0 && r.cmd_flags & bad == 0).count();
        let not_normal = span.iter().filter(|r| r.flags & bad != 0 || r.cmd_flags & bad != 0).count() as u64;
        assert!(on_time as u64 <= wakes, "{s}: {on_time} cycles' commands reached the plant in time, {wakes} wake-ups");
        let not_run = c.missed_releases - c.deadline_wakes;
        assert!(not_run <= not_normal, "{s}: {not_run} cycles not run, the plant saw {not_normal} without its command");
    }
    // the plant's own miss count is the trace's MISSED rows
    let missed_rows = rows.iter().filter(|r| r.flags & MISSED != 0).count() as u64;
    assert_eq!(rep.plant_observed_misses, Some(missed_rows), "the plant's misses against its trace");
    // The others ran from cycle 0 through at least 90 % of the 3 s (the stop reaches them
    // hundreds of cycles apart on this VM), and none past the plant's cycles.
    for &(s, n) in &releases_of[1..4] {
        assert!((n as f64) > 0.9 * expected && n <= plant_cycles, "{s}: {n} releases, plant {plant_cycles}");
    }
    assert_eq!(pids.len(), 5, "five distinct processes");
    assert!(!pids.contains(&(std::process::id() as u64)));
    assert!(rep.end_to_end_ns.unwrap().count > 0);
    assert!(run.join("hgrm").join("actuator-writer.end_to_end.hgrm").exists());
    // trace.csv: one row per plant cycle, written by the recorder.
    assert_eq!(rows.len() as u64, rep.cycles);
    assert!(rows.windows(2).all(|w| w[1].cycle == w[0].cycle + 1), "trace rows are continuous");
    for f in ["host.txt", "host.json", "launch.toml", "iceoryx2.toml"] {
        assert!(run.join(f).exists(), "{f}");
    }
    // the final command was the actuator-writer's safe zero
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    assert!(rep.plant().stop_seen);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The estimator goes silent after 1000 cycles (its process lives on, it just stops
/// publishing). The event-triggered controller must not wait for it: it wakes at its own
/// deadline every cycle, counts the miss and publishes its safe output, so the motor is held
/// for `hold_cycles`, then commanded to zero by the controller itself. Counts only: every
/// release of the controller is a wake-up or a counted miss, its timer woke it, and the
/// plant kept receiving the controller's safe commands after the silence.
#[test]
fn a_stage_whose_upstream_is_silent_publishes_its_safe_output_at_its_deadline() {
    let _slot = real_time_slot();
    let dir = tmpdir("rt-silent");
    // Supervision would restart the silent estimator (tests/faults.rs); here the silence
    // must last, so its bound is set beyond the run.
    let cfg = config_with_estimator_fault(&dir, "silent", 1000, "\n[supervision]\nhang_cycles = 20000\n");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "2"]);
    let run = run.unwrap_or_else(|| panic!("no run folder: {}", text(&o)));
    let rep = report(&run);
    let ctl = stage_of(&rep, "controller");
    let c = &ctl.counters;
    let expected = 2.0 / 500e-6;
    let releases = ctl.timing.wakeup_latency_ns.count + c.missed_releases;
    assert!(
        (releases as f64) > 0.9 * expected,
        "the controller ran only {releases} of {expected} releases: it waited for its silent upstream ({c:?})"
    );
    let deadline_wakes = c.deadline_wakes;
    assert!(deadline_wakes > 0, "{c:?}");
    assert!(c.safe_outputs > 0, "{c:?}");
    // The deadline path (a timer wake, no input, the hold and the safe zero) allocates as the
    // normal one: once per publish.
    // (cycles: a stage on its deadline path runs fewer, the rest are counted missed)
    for s in ["sensor-reader", "estimator", "controller", "actuator-writer"] {
        assert_real_time_allocation_budget(&rep, s, 1, 1000);
    }
    // The plant's view: after the silence (and the hold), commands of the controller's own
    // safe zero arrive; nothing drives the motor.
    let rows = trace(&run);
    let safe = backdrive_types::flags::SAFE_OUTPUT;
    let fallback = backdrive_types::flags::FALLBACK;
    let after: Vec<_> = rows.iter().filter(|r| r.cycle >= 1200).collect();
    assert!(!after.is_empty());
    let from_controller = after
        .iter()
        .filter(|r| r.cmd_cycle == r.cycle && r.cmd_flags & safe != 0 && r.cmd_flags & fallback == 0)
        .count();
    assert!(from_controller > 0, "no safe command of the controller reached the plant after the silence");
    // Every cycle after the silence and the hold: the plant got the controller's safe zero of
    // that cycle (a deadline wake of the controller's), or the actuator-writer's own fallback
    // (itself woken by its deadline), or nothing in time (MISSED); never anything else.
    let (missed, stopping) = (backdrive_types::flags::MISSED, backdrive_types::flags::STOPPING);
    let aw = &stage_of(&rep, "actuator-writer").counters;
    let running: Vec<_> = after.iter().filter(|r| r.cmd_flags & stopping == 0).collect();
    let (mut ctl_safe, mut aw_own, mut late, mut other) = (0u64, 0u64, 0, Vec::new());
    for r in &running {
        match (r.flags & missed != 0, r.cmd_cycle == r.cycle, r.cmd_flags & safe != 0, r.cmd_flags & fallback != 0) {
            (true, ..) => late += 1,
            (false, true, true, false) => ctl_safe += 1,
            (false, true, _, true) => aw_own += 1,
            _ => other.push((r.cycle, r.cmd_cycle, r.cmd_flags, r.tau_m_nm)),
        }
    }
    assert!(other.is_empty(), "cycles after the silence with another command (cycle, cmd_cycle, flags, τ): {other:?}");
    assert!(ctl_safe > 0 && ctl_safe <= deadline_wakes, "{ctl_safe} safe commands, {deadline_wakes} deadline wakes");
    println!("after the silence: {ctl_safe} controller safe zeros, {aw_own} actuator-writer fallbacks, {late} late");
    assert!(aw_own <= aw.deadline_wakes, "{aw_own} fallbacks of the actuator-writer: {aw:?}");
    assert!(after.iter().all(|r| r.tau_m_nm == 0.0), "the motor was driven after the estimator went silent");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The last cycle whose command the whole chain computed normally (valid, no hold, no safe
/// zero, not the stop's), as the plant received it, late or not: every stage on the path ran
/// that cycle, so a stage that died had run at least up to it.
fn last_normal_command(rows: &[TraceRow]) -> Option<u64> {
    use backdrive_types::flags::{FALLBACK, SAFE_OUTPUT, STOPPING, VALID};
    rows.iter()
        .filter(|r| r.cmd_flags & VALID != 0 && r.cmd_flags & (FALLBACK | SAFE_OUTPUT | STOPPING) == 0)
        .map(|r| r.cmd_cycle)
        .max()
}

/// `kill -9` of any child but the estimator mid-run: the launcher stops the pipeline, names
/// the child, exits non-zero, and the motor is undriven from the child's last cycle plus the
/// hold bound (the trace; the recorder's death ends the trace, then only the final motor
/// command at zero is checked). (The
/// estimator is restarted instead: `tests/hotswap.rs`.)
#[test]
fn kill_9_of_any_child_stops_the_pipeline_safely() {
    let _slot = real_time_slot();
    for victim in ["sensor-reader", "controller", "actuator-writer", "recorder"] {
        let (dir, cfg, out) = fresh_run(&format!("kill-{victim}"), "");
        let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "60"], 500, victim, SIGKILL);
        let o = child.wait_with_output().unwrap();
        let t = text(&o);
        assert_eq!(o.status.code(), Some(1), "{victim}: {t}");
        assert!(t.contains(&format!("{victim} (pid {pid}) died: killed by signal 9")), "{victim}: {t}");
        let rep = report(&run_dir(&out).unwrap());
        let run = run_dir(&out).unwrap();
        if victim != "recorder" {
            // The trace (the recorder lives on): undriven from the victim's last cycle plus the
            // hold bound, not only by the actuator-writer's final zero.
            let rows = trace(&run);
            let last = last_normal_command(&rows).unwrap_or_else(|| panic!("{victim}: no normal command"));
            assert_undriven_after(&rows, last, victim);
        }
        assert_eq!(rep.plant().final_applied_nm, 0.0, "{victim}: the motor must end undriven: {:?}", rep.plant);
        assert!(rep.failure.as_deref().unwrap().contains(victim));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// A dropped ssh session sends the launcher SIGHUP: it stops the pipeline in order (the motor
/// ends at zero) and writes its report, as for SIGTERM.
#[test]
fn sighup_stops_the_pipeline_in_order_with_a_report() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("rt-sighup", "");
    let (child, _) = launch_in_background(&cfg, &out, "60");
    std::thread::sleep(Duration::from_millis(500));
    send_signal(child.id() as i32, SIGHUP);
    let o = child.wait_with_output().unwrap();
    assert!(o.status.code().is_some(), "the launcher was killed by the signal: {}", text(&o));
    let rep = report(&run_dir(&out).unwrap());
    assert_eq!(rep.plant().final_applied_nm, 0.0, "{:?}", rep.plant);
    assert!(rep.plant().stop_seen);
    let _ = std::fs::remove_dir_all(&dir);
}
