//! Estimator hot-swap through the real processes.
//!
//! Control behaviour on the simulated clock (a candidate on trial is part of the lock-step, so
//! the trajectories are deterministic): a swap mid-step leaves the trajectory bit-identical, a
//! swap to L = 60 is bumpless, a crashing candidate is rolled back and the loop never misses.
//! In real time, only counts: every swap ok with no hand-over gap, and the fallback and
//! restart path after `kill -9` of the active estimator.

use backdrive_e2e::*;
use std::time::Duration;

/// Columns of the trace that describe the joint and the command (not the flags, which mark
/// the switch cycle).
const SIGNALS: [(&str, fn(&TraceRow) -> f64); 8] = [
    ("theta_m_rad", |r| r.theta_m_rad),
    ("theta_l_rad", |r| r.theta_l_rad),
    ("omega_m_rad_s", |r| r.omega_m_rad_s),
    ("tau_m_nm", |r| r.tau_m_nm),
    ("tau_t_nm", |r| r.tau_t_nm),
    ("tau_f_hat_nm", |r| r.tau_f_hat_nm),
    ("tau_t_meas_nm", |r| r.tau_t_meas_nm),
    ("ref_rad", |r| r.ref_rad),
];

fn sim_run(dir: &std::path::Path, name: &str, extra: &str, duration: &str) -> (Report, Vec<TraceRow>) {
    let (_, rep, rows) = sim_run_in(dir, name, &[], extra, duration, 0);
    (rep, rows)
}

/// A simulated-clock run of the shipped `launch.toml` with `replace` and `extra`, expecting
/// exit `code`; returns the run folder, its report and its trace.
fn sim_run_in(
    dir: &std::path::Path,
    name: &str,
    replace: &[(&str, &str)],
    extra: &str,
    duration: &str,
    code: i32,
) -> (std::path::PathBuf, Report, Vec<TraceRow>) {
    let cfg_dir = dir.join(name);
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let cfg = config(&cfg_dir, replace, extra);
    let (o, run) = launch(&cfg, &cfg_dir.join("out"), &["--sim", "--duration", duration]);
    assert_eq!(o.status.code(), Some(code), "{name}: {}", text(&o));
    let run = run.unwrap();
    let rows = trace(&run);
    (run.clone(), report(&run), rows)
}

/// The row of controller cycle `k` (the simulated clock records every cycle, in order).
fn row_of(rows: &[TraceRow], k: u64) -> usize {
    let i = k as usize;
    assert_eq!(rows[i].cycle, k, "the trace has one row per cycle from 0");
    i
}

/// Joint A's period and the paper 000 model constants of `launch.toml` (N, actuation delay).
const TS_S: f64 = 500e-6;
const GEAR_RATIO: f64 = 100.0;
const ACTUATION_DELAY_S: f64 = 50e-6;

/// The friction observer's gain L, fitted from the trace over the cycles `[from, to)` in which
/// the motor stands still (plant ω_m = 0 in the cycle and the two before).
///
/// Paper 000 eq. (6)–(7), forward Euler (the form the README and the observer's notes give):
/// τ̂_f(k) = τ̂_f(k−1) + L·Ts·(d_k − τ̂_f(k−1)), with the disturbance the observer sees
/// d_k = τ_m,applied − τ_t(k)/N − J_m·(ω_k − ω_{k−1})/Ts. At standstill the inertia term is 0
/// and d_k comes from logged signals only: the commands applied over the last period (u_{k−2}
/// until the 50 µs actuation delay, then u_{k−1}) and the joint-torque sensor `tau_t_meas_nm`.
/// A swap that was rolled back left the loop as it was: the first generation still active, no
/// switch, a fresh estimate in every cycle, no plant-observed miss, and (given the run without
/// the swap, `base`) a bit-identical trajectory.
fn assert_rolled_back_untouched(what: &str, rep: &Report, rows: Option<(&[TraceRow], &[TraceRow])>) {
    let ctl = controller(rep);
    assert_eq!((ctl.active_generation, ctl.switches), (1, 0), "{what}: {ctl:?}");
    assert_eq!(ctl.cycles_without_fresh_estimate, 0, "{what}: {ctl:?}");
    assert_eq!(rep.plant_observed_misses, Some(0), "{what}: the loop never misses");
    if let Some((base, rows)) = rows {
        let d = max_signal_diff(base, rows);
        assert_eq!(d, 0.0, "{what}: a rolled-back swap must not touch the loop ({d})");
    }
}

/// The run's first swap, which must have been rolled back, for a reason that contains `why`.
fn first_swap_rolled_back<'a>(what: &str, rep: &'a Report, why: &str) -> &'a SwapRecord {
    let w = &rep.swaps[0];
    assert!(!w.ok, "{what}: {w:?}");
    assert!(w.reason.as_deref().unwrap().contains(why), "{what}: {w:?}");
    w
}

/// Least squares of Δτ̂_f on (d − τ̂_f): returns (L, cycles used).
fn standstill_observer_gain(rows: &[TraceRow], from: usize, to: usize) -> (f64, usize) {
    let (mut num, mut den, mut n) = (0.0, 0.0, 0);
    for k in from.max(2)..to {
        if rows[k].omega_m_rad_s != 0.0 || rows[k - 1].omega_m_rad_s != 0.0 || rows[k - 2].omega_m_rad_s != 0.0 {
            continue;
        }
        let u = (ACTUATION_DELAY_S * rows[k - 2].tau_m_nm + (TS_S - ACTUATION_DELAY_S) * rows[k - 1].tau_m_nm) / TS_S;
        let e = u - rows[k].tau_t_meas_nm / GEAR_RATIO - rows[k - 1].tau_f_hat_nm;
        num += (rows[k].tau_f_hat_nm - rows[k - 1].tau_f_hat_nm) * e;
        den += e * e;
        n += 1;
    }
    (num / den / TS_S, n)
}

fn max_signal_diff(a: &[TraceRow], b: &[TraceRow]) -> f64 {
    assert_eq!(a.len(), b.len(), "same number of cycles");
    let mut m: f64 = 0.0;
    for (_, c) in SIGNALS {
        for (x, y) in a.iter().zip(b) {
            m = m.max((c(x) - c(y)).abs());
        }
    }
    m
}

/// A swap in the middle of the step response (default `launch.toml`: one motor turn at
/// 0.1 s), to the same parameters: the trajectory is bit-identical to the run without it, and
/// the old process answered the snapshot, stopped after the switch and wrote its own stats.
#[test]
fn a_swap_mid_step_leaves_the_trajectory_unchanged() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-same");
    let (_, base) = sim_run(&dir, "base", "", "1.5");
    // (both traces have the same columns: each row is a TraceRow)
    let (run, rep, swapped) = sim_run_in(&dir, "swap", &[], "\n[swap]\nswap_at_s = [0.3]\n", "1.5", 0);
    let swaps = &rep.swaps;
    assert_eq!(swaps.len(), 1, "{swaps:?}");
    let w = &swaps[0];
    assert!(w.ok, "{w:?}");
    assert_eq!(w.new_generation, 2);
    assert!(w.shadow_cycles >= u64::from(backdrive_config::SwapConfig::default().shadow_cycles), "{w:?}");
    assert_eq!(w.cycles_without_fresh_estimate, 0, "{w:?}");
    assert_eq!(w.max_abs_diff_in_shadow_nm, 0.0, "the restored estimator is bit-identical: {w:?}");
    let (start, sw) = (w.start_cycle, w.switch_cycle);
    assert!(sw > start, "{w:?}");
    assert_eq!(rep.plant_observed_misses, Some(0));
    assert_eq!(controller(&rep).active_generation, 2);
    // The old process (generation 1) exited through its own shutdown path after the switch:
    // its stats file is written on that path only (not after a SIGKILL), it is that process's
    // (pid), it answered the snapshot request, and it stopped well before the run's end.
    let old = stats(&run, "estimator");
    let old_swap = extra_of::<EstimatorExtra>(&old.extra).unwrap().swap;
    assert_eq!(old.pid, w.old_pid, "stats/estimator.json is the old process's: {w:?}");
    assert_eq!(old_swap.generation, 1, "{old_swap:?}");
    // It answered the candidate's request (a request repeated before the answer arrived, as
    // under load, is answered again: never more answers than requests).
    let answered = old_swap.snapshots_answered;
    let requested = rep.estimator_generations[0].swap.as_ref().unwrap().requests_sent;
    assert!(answered >= 1 && answered <= requested, "answered {answered} of {requested}: {old_swap:?}");
    assert_eq!(old.counters.faults, 0);
    let old_cycles = old.counters.cycles;
    // it ran up to the switch (cycles from 0) and was stopped long before the run's 3000 cycles
    assert!(old_cycles >= sw && old_cycles < base.len() as u64 - 1000, "old cycles {old_cycles}, switch {sw}");
    // Every trace column is bit-identical, except the two that must differ: `cmd_generation`
    // (the command's estimator generation: 2 from the switch cycle on) and `cmd_flags` (the
    // switch cycle's command carries SWITCHED).
    let switched = backdrive_types::flags::SWITCHED as f64;
    assert_eq!(base.len(), swapped.len(), "same number of cycles");
    let i_sw = row_of(&swapped, sw);
    for (i, (x, y)) in base.iter().zip(&swapped).enumerate() {
        for ((name, x), (_, y)) in columns(x).into_iter().zip(columns(y)) {
            if name == "cmd_generation" {
                assert_eq!((x, y), (1.0, if i >= i_sw { 2.0 } else { 1.0 }), "row {i}: {name}");
            } else if name == "cmd_flags" && i == i_sw {
                assert_eq!(y, x + switched, "row {i}: the switch cycle's command is flagged SWITCHED");
            } else {
                assert_eq!(x.to_bits(), y.to_bits(), "row {i}: {name} differs with a swap ({x} vs {y})");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A swap to a changed observer gain (L = 30 → 60) mid-step. (b) L = 60 took effect: the
/// observer gain fitted from the trace (paper 000 eq. (6)–(7) at standstill, see
/// [`standstill_observer_gain`]) is 30 before the switch and 60 after it (a swap that changed
/// nothing would fit 30). (a) The switch-cycle command jump is the settled difference of the
/// two observers' estimates and nothing more: predicted from eq. (8) by running the L = 60
/// recursion from the snapshot on the disturbance the L = 30 observer saw (recovered from its
/// logged τ̂_f). With friction compensation, u = PD + gravity + τ̂_f, and at standstill the PD
/// and gravity terms are constant, so Δu = Δτ̂_f.
#[test]
fn a_swap_to_observer_gain_60_is_bumpless() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-l60");
    let (_, base) = sim_run(&dir, "base", "", "1.5");
    let extra = "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.observer_gain_per_s = 60\"]\n";
    let (rep, swapped) = sim_run(&dir, "swap", extra, "1.5");
    let w = &rep.swaps[0];
    assert!(w.ok, "{w:?}");
    let sw = row_of(&swapped, w.switch_cycle);
    let restored = rep.estimator_generations[0].swap.as_ref().unwrap().restored_from.unwrap().1 as usize;
    let window = backdrive_config::SwapConfig::default().shadow_cycles as usize;
    assert!(restored > 200 && sw >= restored + window, "snapshot {restored}, switch {sw}");
    // (b) the gain in effect, fitted from the trace; 1 %: the fit uses the sensor's τ_t where
    // the observer uses the fused Torque Encoder value (equal to well under 1 % at standstill);
    // 30 and 60 are a factor 2 apart.
    let (l_before, n_before) = standstill_observer_gain(&swapped, 250, sw);
    let (l_after, n_after) = standstill_observer_gain(&swapped, sw + 1, swapped.len());
    let (l_base, _) = standstill_observer_gain(&base, sw + 1, base.len());
    assert!(n_before >= 100 && n_after >= 100, "standstill cycles: {n_before} before, {n_after} after");
    assert!((l_before - 30.0).abs() < 0.3, "L fitted before the swap: {l_before} (method check)");
    assert!((l_base - 30.0).abs() < 0.3, "L fitted in the run without a swap: {l_base}");
    assert!((l_after - 60.0).abs() < 0.6, "L fitted after the switch: {l_after}, not the swapped-in 60");
    // (a) the jump at the switch cycle, from the trace
    let (tm, tf) = (|r: &TraceRow| r.tau_m_nm, |r: &TraceRow| r.tau_f_hat_nm);
    let jump = tm(&swapped[sw]) - tm(&swapped[sw - 1]);
    let reported = w.max_abs_dtau_at_switch_nm;
    assert!((jump.abs() - reported).abs() < 1e-12, "trace jump {jump} vs reported {reported}");
    // the disturbance the L = 30 observer saw, d_k = τ̂(k−1) + Δτ̂(k)/(L·Ts), drives an L = 60
    // observer that starts from the snapshot's τ̂_f (the last cycle's d is repeated)
    let (g30, g60) = (30.0 * TS_S, 60.0 * TS_S);
    let d = |k: usize| tf(&swapped[k - 1]) + (tf(&swapped[k]) - tf(&swapped[k - 1])) / g30;
    let mut x = tf(&swapped[restored]);
    for k in restored + 1..sw {
        x += g60 * (d(k) - x);
    }
    x += g60 * (d(sw - 1) - x);
    let predicted = x - tf(&swapped[sw - 1]);
    let one_cycle = (tm(&swapped[sw - 1]) - tm(&swapped[sw - 2])).abs();
    eprintln!(
        "switch jump {jump:.3e} Nm, predicted settled difference {predicted:.3e} Nm, the loop's one-cycle change \
         there {one_cycle:.3e} Nm"
    );
    assert!(predicted.abs() > 1e-3, "the two observers differ by {predicted} at the switch: no test of the jump");
    // 5 %: the recovered disturbance reproduces the candidate's estimate to about 1 % (the
    // observer's fused τ_t is not in the trace); a hand-over bump would add to it.
    assert!(
        (jump - predicted).abs() <= 0.05 * predicted.abs() + one_cycle,
        "switch jump {jump} Nm vs the observers' settled difference {predicted} Nm (+ one cycle {one_cycle})"
    );
    // the joint still reaches the target like without the swap
    let (a, b) = (base.last().unwrap().theta_l_rad, swapped.last().unwrap().theta_l_rad);
    // 1 mrad at the link: 1.6 % of the 0.0628 rad step; the faster observer ends elsewhere
    // in the friction's dead band by much less
    assert!((a - b).abs() < 1e-3, "final link angle {b} vs {a} without the swap");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Swaps to a candidate that crashes, one that produces NaN and one that disagrees: each is
/// rolled back with its reason, the old estimator stays active, and the loop never misses a
/// cycle (the trajectory is that of the run without any swap). (6 s simulated, about 0.4 s of
/// wall time: the launcher starts a swap when it sees the simulated 0.3 s pass, and once, under
/// heavy load, a 2 s run had ended before it did.)
#[test]
fn failing_candidates_are_rolled_back_and_the_loop_never_misses() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-bad");
    let (_, base) = sim_run(&dir, "base", "", "6.0");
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
        let (rep, rows) = sim_run(&dir, name, &extra, "6.0");
        first_swap_rolled_back(name, &rep, why);
        assert_rolled_back_untouched(name, &rep, Some((&base, &rows)));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Real time, 20 swaps in a 20 s run: each ok, the generations in order, each switch bumpless,
/// and the joint ends undriven. (This VM stalls for milliseconds at random, which starves any
/// estimator, old or new: cycles without a fresh estimate are counted, not asserted here; the
/// zero-loss hand-over is asserted on the simulated clock,
/// `five_swaps_on_the_simulated_clock_lose_no_cycle`.)
///
/// Bumpless, per swap, from the trace: same parameters, so the switch cycle's command (the
/// candidate's) agrees with the one the old estimator gave for that cycle within
/// `swap.tolerance_nm` (1 mNm, the agreement the switch required); its step is therefore at
/// most the loop's own largest one-cycle step around it (±200 cycles, the shadow window's
/// length) plus that tolerance.
#[test]
fn twenty_swaps_in_twenty_seconds_of_real_time() {
    let _slot = real_time_slot();
    let dir = tmpdir("swap-rt20");
    let at: Vec<String> = (0..20).map(|i| format!("{:.2}", 0.5 + 0.8 * i as f64)).collect();
    let cfg = config(&dir, &[], &format!("\n[swap]\nswap_at_s = [{}]\n", at.join(", ")));
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "20"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let rep = report(&run);
    let swaps = &rep.swaps;
    assert_eq!(swaps.len(), 20, "{}", text(&o));
    let rows = trace(&run);
    let by_cycle: std::collections::HashMap<u64, usize> = rows.iter().enumerate().map(|(i, r)| (r.cycle, i)).collect();
    let step = |k: u64| -> Option<f64> {
        Some((rows[*by_cycle.get(&k)?].tau_m_nm - rows[*by_cycle.get(&(k - 1))?].tau_m_nm).abs())
    };
    let tolerance_nm = 1e-3; // swap.tolerance_nm (default)
    let mut bumps = Vec::new();
    let mut measured = 0;
    for (i, w) in swaps.iter().enumerate() {
        assert!(w.ok, "swap {i}: {w:?}");
        // (cycles_without_fresh_estimate: a required number of every swap record)
        assert_eq!(w.new_generation as usize, i + 2);
        assert!(w.misses_in_window.is_some() && w.misses_in_window_before.is_some(), "swap {i}: {w:?}");
        let sw = w.switch_cycle;
        // the recorder may drop rows under load: a swap whose cycles are not all recorded
        // is not measured (counted below)
        let Some(at_switch) = step(sw) else { continue };
        // In real time the plant may have applied a held command in the switch cycle (a late
        // switch command): then that swap is not measured either (at least 18 must be).
        if rows[by_cycle[&sw]].cmd_flags & backdrive_types::flags::SWITCHED == 0 {
            continue;
        }
        let normal = (sw - 200..sw + 200).filter(|&k| k != sw && k != sw + 1).filter_map(step).fold(0.0_f64, f64::max);
        measured += 1;
        eprintln!("swap {i}: |Δτ_m| at the switch {at_switch:.3e} Nm, largest step around it {normal:.3e} Nm");
        if at_switch > normal + tolerance_nm {
            bumps.push(format!("swap {i}: |Δτ_m| {at_switch:.3e} Nm at the switch > {normal:.3e} + {tolerance_nm}"));
        }
    }
    assert!(measured >= 18, "only {measured} of 20 switches are in the trace");
    assert!(bumps.is_empty(), "{bumps:#?}");
    assert_eq!(controller(&rep).active_generation, 21);
    // Every candidate did its start-up on the housekeeping CPU (the recorder's, core 0) and
    // looped on its own core with the set-up of the first generation (`join_startup`).
    let first = stats(&run, "estimator");
    assert_eq!((first.startup_cpu, first.loop_cpu), (Some(1), Some(1)), "generation 1 is set up in place");
    for g in 2..=21 {
        let st = stats(&run, &format!("estimator.g{g}"));
        assert_eq!(st.startup_cpu, Some(0), "generation {g}: {st:?}");
        assert_eq!(st.loop_cpu, Some(1), "generation {g}");
        // and so did its deadline thread (on the loop's core, its SCHED_OTHER set-up in a
        // system call held the real-time chain off for hundreds of µs)
        assert_eq!(st.deadline_thread_setup_cpu, Some(0), "generation {g}: the deadline thread's set-up");
        assert_eq!((&st.rt.affinity, &st.rt.sched_fifo), (&first.rt.affinity, &first.rt.sched_fifo), "generation {g}");
    }
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Five swaps on the simulated clock (a candidate on trial is part of the lock-step): every
/// hand-over has a fresh estimate of the active generation in every cycle of its window, and
/// the plant never misses a cycle. (Spaced 0.3 s in a 10 s run: the new process's start-up
/// and the old one's stop are not part of the lock-step, so how many simulated cycles a swap
/// takes depends on the host's load; under load a swap took up to ~1 simulated second.)
#[test]
fn five_swaps_on_the_simulated_clock_lose_no_cycle() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-sim10");
    let at: Vec<String> = (0..5).map(|i| format!("{:.2}", 0.3 + 0.3 * i as f64)).collect();
    let (rep, _) = sim_run(&dir, "swaps", &format!("\n[swap]\nswap_at_s = [{}]\n", at.join(", ")), "10.0");
    let swaps = &rep.swaps;
    assert_eq!(swaps.len(), 5, "{swaps:?}");
    for (i, w) in swaps.iter().enumerate() {
        assert!(w.ok, "swap {i}: {w:?}");
        assert!(w.end_cycle > 0, "swap {i} finished before the run's end: {w:?}");
        assert_eq!(w.new_generation as usize, i + 2, "swap {i}: {w:?}");
        assert_eq!(w.cycles_without_fresh_estimate, 0, "swap {i}: {w:?}");
        assert_eq!(w.misses_in_window, Some(0), "swap {i}: {w:?}");
    }
    let ctl = controller(&rep);
    assert_eq!(ctl.cycles_without_fresh_estimate, 0, "{ctl:?}");
    assert_eq!(ctl.active_generation, 6, "{ctl:?}");
    assert_eq!(rep.plant_observed_misses, Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A candidate that runs but never settles (L = 60 judged with a tolerance no changing
/// difference can meet): no agreeing window within `swap.timeout_s`, so the swap is rolled
/// back for the timeout, the old estimator stays active and the loop is untouched.
///
/// On the simulated clock the timeout counts simulated time from the swap's start cycle (the
/// candidate is in lock-step from the announcement), so the rollback comes 1.5 simulated s
/// after the swap began on any host: the 2.5 s run cannot end first, however fast the
/// simulation runs against the wall clock, and the reason says so. (With the timeout on the
/// wall clock, the run needed 1.5 s of wall time after the swap began: at ≈ 1.5 simulated s
/// per wall s with a candidate on trial, as on an idle development VM, that is ≈ 2.6 simulated
/// s, past a 2.5 s run's end.) The trial lasts no longer than the timeout plus the launcher's
/// look: at most 1.1 × 1.5 s / 500 µs shadow cycles. (On a very slow host, 0.03 simulated s per wall s under a
/// parallel suite and mutation runs, a wall-clock bound had fired first: the launcher's wall
/// bound on the simulated clock is only for a candidate that produces nothing.)
#[test]
fn a_candidate_that_never_agrees_is_rolled_back_on_timeout() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-timeout");
    let extra = "\n[swap]\nswap_at_s = [0.3]\ntimeout_s = 1.5\ntolerance_nm = 1e-15\nsettled_bound_nm = 1.0\n\
                 set = [\"estimator.observer_gain_per_s = 60\"]\n";
    let (rep, _) = sim_run(&dir, "swap", extra, "2.5");
    let w = first_swap_rolled_back("timeout", &rep, "timed out");
    let reason = w.reason.as_deref().unwrap();
    assert!(reason.contains("simulated s: ") && reason.contains("shadow cycles"), "{w:?}");
    assert!(w.shadow_cycles > 0, "the candidate was producing: {w:?}");
    // The launcher looks at the trial every few ms of wall time, and the simulated clock runs on
    // meanwhile: the rollback comes at the timeout plus at most one look (10 %: a fast host
    // runs some 5 simulated s per wall s; seen: 1.506 s, 3011 shadow cycles).
    assert!(w.shadow_cycles <= (1.1 * 1.5 / TS_S) as u64, "a trial much longer than the timeout: {w:?}");
    assert!(w.start_cycle >= (0.3 / TS_S) as u64, "the swap began at 0.3 s: {w:?}");
    assert_rolled_back_untouched("timeout", &rep, None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A candidate that stops publishing after 30 cycles (`estimator.inject_fault = silent` via
/// `[swap] set`): it never completes a window, the swap is rolled back (timeout, the
/// candidate's last shadow cycles counted), the old estimator stays active, the controller
/// never lacks a fresh estimate and the trajectory is that of the run without the swap.
#[test]
fn a_silent_candidate_is_rolled_back_and_the_old_one_stays_active() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-silent");
    let (_, base) = sim_run(&dir, "base", "", "1.5");
    // timeout 2 s: it also bounds the new process's start-up (~0.5 s here under load); the
    // lock-step waits for the silent candidate, so the simulated run does not end first (on
    // the simulated clock a candidate that produces no shadow cycle is timed out after
    // max(swap.timeout_s, supervision.sim_progress_timeout_s) = 10 s of wall time without one)
    let extra = "\n[swap]\nswap_at_s = [0.3]\ntimeout_s = 2.0\n\
                 set = [\"estimator.inject_fault = silent\", \"estimator.inject_after_cycles = 30\"]\n";
    let (rep, rows) = sim_run(&dir, "swap", extra, "1.5");
    let w = first_swap_rolled_back("silent", &rep, "timed out");
    // it fell silent after 30 of its cycles: fewer shadow cycles than a window
    assert!(w.shadow_cycles < u64::from(backdrive_config::SwapConfig::default().shadow_cycles), "{w:?}");
    assert_rolled_back_untouched("silent", &rep, Some((&base, &rows)));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A candidate of an incompatible build (`estimator.inject_fault = foreign-snapshot`: it expects
/// the next snapshot content version, as a `[swap] bin` of another layout would) refuses every
/// snapshot and says so in its estimates (`SNAPSHOT_REFUSED`): it never restores and never
/// shadows, the launcher rolls the swap back at once with that reason (not at its timeout),
/// the refusal is in the candidate's own stats, the old estimator stays active and the loop
/// is untouched.
#[test]
fn a_candidate_that_refuses_the_snapshot_layout_is_rolled_back() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-foreign");
    let (_, base) = sim_run(&dir, "base", "", "1.5");
    let extra =
        "\n[swap]\nswap_at_s = [0.3]\ntimeout_s = 30.0\nset = [\"estimator.inject_fault = foreign-snapshot\"]\n";
    let (rep, rows) = sim_run(&dir, "swap", extra, "1.5");
    let w = first_swap_rolled_back("foreign snapshot", &rep, "refused the active one's snapshot");
    assert_eq!(w.shadow_cycles, 0, "a candidate without state must never be compared: {w:?}");
    let g2 = &rep.estimator_generations[0];
    assert_eq!(g2.generation, 2, "{g2:?}");
    let g2_swap = g2.swap.as_ref().unwrap_or_else(|| panic!("no swap figures: {g2:?}"));
    assert_eq!(g2_swap.restore_error.as_deref(), Some("the snapshot's content version differs"), "{g2:?}");
    assert_eq!(g2_swap.restored_from, None, "{g2:?}");
    assert_rolled_back_untouched("foreign snapshot", &rep, Some((&base, &rows)));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A swap to another binary (`[swap] bin`): a copy of `backdrive` at a path of its own, so
/// that which program file ran is observable. The new process is started from the copy (its
/// `/proc/self/exe`, recorded in its stats, is the copy; the first generation's is the
/// original), takes over, and the trajectory is unchanged (same build, same parameters). (4 s:
/// the new process's start-up is not part of the lock-step and takes a load-dependent part of
/// the simulated run.)
#[test]
fn a_swap_with_bin_starts_the_named_binary_and_takes_over() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-bin");
    let (_, base) = sim_run(&dir, "base", "", "4.0");
    let own = backdrive().canonicalize().unwrap();
    let copy = dir.join("backdrive-candidate");
    std::fs::copy(&own, &copy).unwrap();
    let bin = copy.canonicalize().unwrap();
    let (rep, rows) =
        sim_run(&dir, "swap", &format!("\n[swap]\nswap_at_s = [0.3]\nbin = \"{}\"\n", bin.display()), "4.0");
    let w = &rep.swaps[0];
    assert!(w.ok, "{w:?}");
    assert_eq!(w.bin, Some(bin.display().to_string()), "{w:?}");
    assert_eq!(w.cycles_without_fresh_estimate, 0, "{w:?}");
    let g2 = &rep.estimator_generations[0];
    assert_eq!((g2.generation, g2.pid), (2, w.new_pid), "{g2:?}");
    assert_eq!(g2.exe, bin.display().to_string(), "generation 2 ran from the copy: {g2:?}");
    assert_eq!(stage_of(&rep, "estimator").exe, own.display().to_string(), "generation 1 from the original");
    assert_eq!(g2.swap.as_ref().and_then(|s| s.restored_from).map(|r| r.0), Some(1), "{g2:?}");
    assert_eq!(controller(&rep).active_generation, 2);
    let d = max_signal_diff(&base, &rows);
    assert_eq!(d, 0.0, "same build, same parameters: trajectory unchanged ({d})");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `swap.max_restarts = 1` with the NaN hook in the run's own configuration: every estimator
/// (the first and the restarted one) publishes NaN after 200 cycles and is killed as unsound;
/// the first loss is bridged by one restart, the second stops the pipeline (exit 1) with the
/// reason in the report's restarts.
#[test]
fn exhausting_max_restarts_stops_the_pipeline() {
    let _slot = sim_slot();
    let dir = tmpdir("swap-maxr");
    let nan = "[estimator]\ninject_fault = \"nan\"\ninject_after_cycles = 200";
    let (_, rep, _) = sim_run_in(&dir, "maxr", &[("[estimator]", nan)], "\n[swap]\nmax_restarts = 1\n", "1.5", 1);
    let r = &rep.restarts;
    assert_eq!(r.len(), 2, "{r:?}");
    assert_eq!((r[0].ok, r[0].dead_generation), (true, 1), "{:?}", r[0]);
    assert_eq!(r[0].new_generation, 2, "{:?}", r[0]);
    assert_eq!((r[1].ok, r[1].dead_generation), (false, 2), "{:?}", r[1]);
    assert_eq!(r[1].reason.as_deref(), Some("swap.max_restarts = 1 used up"), "{:?}", r[1]);
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `kill -9` of the active estimator in real time: the controller bridges the gap (hold, then
/// a safe zero), the launcher restarts the estimator, the controller adopts the new
/// generation, and the run goes on to its end. Its verdict is DEGRADED (exit 4): a process
/// was lost, even if the loss was bridged.
#[test]
fn kill_9_of_the_estimator_falls_back_and_restarts() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("swap-kill", "");
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "4"], 1000, "estimator", SIGKILL);
    let o = child.wait_with_output().unwrap();
    exited_with(&o, 4);
    let run = run_dir(&out).unwrap();
    let rep = report(&run);
    let v = &rep.verdict;
    assert!(v.starts_with("DEGRADED") && v.contains("the estimator was restarted once"), "{v}");
    let r = &rep.restarts[0];
    assert!(r.ok, "{r:?}");
    assert_eq!(i64::from(r.dead_pid), pid as i64);
    assert!(r.how.contains("signal 9"), "{r:?}");
    assert_eq!(r.new_generation, 2);
    let gap = r.gap_cycles;
    assert!(gap > 0, "{r:?}");
    let ctl = controller(&rep);
    assert_eq!(ctl.active_generation, 2);
    assert_eq!(ctl.adoptions, 1);
    // The gap was bridged by the fallback, read from the commands of the trace (by their
    // cycle: the recorder may drop a row under load, the plant may apply a late command
    // twice). In the gap, the commands before the first of generation 2, the first
    // `controller.hold_cycles` (3) hold the last command (FALLBACK), the rest are safe zeros.
    // Before the loss no command is a fallback, except one per cycle the controller itself
    // counted without a fresh estimate outside the gap, or the actuator-writer woke at its
    // deadline without a command (host stalls; 0 on a quiet host).
    // After the adoption generation 2 drives (a late estimate there still gives a held
    // command now and then on a loaded host: not bounded here).
    let rows = trace(&run);
    assert!(rows.iter().all(|r| r.tau_m_nm.is_finite()));
    let (fallback, safe) = (backdrive_types::flags::FALLBACK, backdrive_types::flags::SAFE_OUTPUT);
    let hold_cycles = 3;
    let mut by_cmd = std::collections::BTreeMap::new();
    for r in &rows {
        by_cmd.entry(r.cmd_cycle).or_insert(r);
    }
    let adopted = rows.iter().filter(|r| r.cmd_generation == 2).map(|r| r.cmd_cycle).min().unwrap();
    // The loss: the start of the run of fallback commands that ends at the adoption (the
    // report's `gap_cycles` is the controller's last gap when the launcher looked: at least
    // this run, unless a later short gap overwrote it first).
    let is_fallback = |r: &TraceRow| r.cmd_flags & (fallback | safe) != 0;
    let lost = by_cmd.range(..adopted).rev().take_while(|(_, r)| is_fallback(r)).last().map(|(c, _)| *c).unwrap();
    // A restart takes a process start (README: ready in tens of ms): 10 ms = 20 cycles at least.
    assert!(adopted - lost >= 20, "gap [{lost}, {adopted}) too short for a restart: {r:?}");
    assert!(by_cmd.contains_key(&(lost - 1)), "the command before the loss is in the trace");
    let held = by_cmd.range(..lost).next_back().map(|(_, r)| r.tau_m_nm);
    let (mut recorded, mut aw_held) = (0, 0u64);
    for (&c, r) in by_cmd.range(lost..adopted) {
        recorded += 1;
        let f = r.cmd_flags;
        assert_ne!(r.cmd_generation, 2, "cycle {c} of the gap [{lost}, {adopted}): {r:?}");
        if c - lost < hold_cycles {
            assert!(f & fallback != 0 && f & safe == 0, "cycle {c}, hold {} of the gap: flags {f:#x}", c - lost);
            assert_eq!(Some(r.tau_m_nm), held, "cycle {c}: the held command");
        } else if f & safe == 0 {
            // The actuator-writer's own fallback after a host stall: it holds the last command
            // it had (the controller's held one), counted against its deadline wakes below.
            assert!(
                f & fallback != 0 && Some(r.tau_m_nm) == held,
                "cycle {c} after the hold: flags {f:#x}, τ {}",
                r.tau_m_nm
            );
            aw_held += 1;
        } else {
            assert_eq!(r.tau_m_nm, 0.0, "cycle {c} after the hold: the safe zero");
        }
    }
    let gap = adopted - lost;
    assert!(recorded * 10 >= gap * 9, "only {recorded} of the gap's {gap} commands are in the trace");
    let others = ctl.cycles_without_fresh_estimate.checked_sub(gap).unwrap_or_else(|| panic!("{ctl:?}"));
    let before: Vec<u64> =
        by_cmd.range(..lost).filter(|(_, r)| r.cmd_flags & (fallback | safe) != 0).map(|(c, _)| *c).collect();
    // Beside the controller's own, the actuator-writer's fallback: a cycle it woke at its
    // deadline without the controller's command (a host stall), at most its deadline wakes.
    let aw_own = rep.stages.actuator_writer.as_ref().map_or(0, |a| a.counters.deadline_wakes);
    assert!(aw_held <= aw_own, "{aw_held} held commands after the hold, {aw_own} actuator-writer deadline wakes");
    assert!(
        before.len() as u64 <= others + aw_own,
        "fallback before the loss at {lost}: {before:?} ({others} counted by the controller, {aw_own} actuator-writer deadline wakes)"
    );
    assert!(rows.iter().all(|r| r.cmd_cycle < adopted || r.cmd_generation == 2), "generation 1 after the adoption");
    // The restarted estimator has no snapshot (its predecessor is dead): its Torque Encoder
    // fusion starts afresh, so its first estimates say TORQUE_NOT_READY (the controller leaves
    // the torque feedback out), until the fusion has found the incremental channel's zero.
    let not_ready = backdrive_types::flags::TORQUE_NOT_READY;
    let g2: Vec<u32> = rows.iter().filter(|r| r.cmd_generation == 2).map(|r| r.est_flags).collect();
    assert!(g2.len() > 1000, "generation 2 drove {} cycles", g2.len());
    assert_ne!(g2[0] & not_ready, 0, "the restarted estimator's first estimate: flags {:#x}", g2[0]);
    assert_eq!(g2[g2.len() - 1] & not_ready, 0, "its fusion never became ready");
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `swap.restart = "never"`: `kill -9` of the active estimator stops the pipeline (exit 1),
/// nothing is restarted, the reason is in the report's restarts, and the joint ends undriven.
#[test]
fn kill_9_with_restart_never_stops_the_pipeline() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("swap-never", "\n[swap]\nrestart = \"never\"\n");
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "4"], 1000, "estimator", SIGKILL);
    let o = child.wait_with_output().unwrap();
    exited_with(&o, 1);
    let rep = report(&run_dir(&out).unwrap());
    let r = &rep.restarts;
    assert_eq!(r.len(), 1, "{r:?}");
    assert!(!r[0].ok, "{:?}", r[0]);
    assert_eq!(i64::from(r[0].dead_pid), pid as i64);
    assert_eq!(r[0].reason.as_deref(), Some("swap.restart = \"never\""), "{:?}", r[0]);
    assert_eq!(r[0].new_generation, 0, "nothing restarted: {:?}", r[0]);
    assert!(rep.estimator_generations.is_empty(), "{:?}", rep.estimator_generations);
    assert_eq!(rep.plant().final_applied_nm, 0.0);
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
    // a user's --set may not reach another table, the fault-injection hooks (launch.toml's
    // [swap] set may: see failing_candidates_are_rolled_back_and_the_loop_never_misses) nor the
    // scheduling: the command refuses it as a bad argument (exit 2), and the launcher refuses
    // it on the control socket too
    for key in ["pipeline.period_us", "estimator.inject_fault", "stages.estimator.priority"] {
        let (code, t) = swap(&["--set", &format!("{key}=1")]);
        assert_eq!(code, Some(2), "{t}");
        assert!(t.contains(&format!("key `{key}`")), "{t}");
    }
    let sock = control_socket(&ipc_root);
    let v =
        raw_request(&sock, "{\"cmd\":\"swap\",\"stage\":\"estimator\",\"set\":[\"estimator.inject_fault=abort\"]}\n");
    assert!(!v.ok, "{v:?}");
    let reason = v.reason.as_deref().unwrap_or_default();
    assert!(reason.starts_with("refused") && reason.contains("estimator.inject_fault"), "{v:?}");
    let (code, t) = swap(&["--bin", "/nonexistent/estimator"]);
    assert_eq!(code, Some(2), "{t}");
    // the launcher checks --bin itself: a bare name is not looked up in PATH
    let v = raw_request(&sock, "{\"cmd\":\"swap\",\"stage\":\"estimator\",\"bin\":\"sh\"}\n");
    assert!(!v.ok, "{v:?}");
    assert!(v.reason.as_deref().unwrap().contains("absolute path"), "{v:?}");
    let o = child.wait_with_output().unwrap();
    exited_with(&o, 0);
    let rep = report(&run_dir(&out).unwrap());
    // two swaps and the two the launcher refused (the command's refusals never reached it)
    assert_eq!(rep.swaps.len(), 4);
    assert_eq!(controller(&rep).active_generation, 3);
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

/// The launcher's answer on the control socket: a swap record, or a refusal (both have these).
#[derive(Debug, serde::Deserialize)]
struct Answer {
    ok: bool,
    reason: Option<String>,
}

/// Sends `line` as it is and returns the answer.
fn raw_request(sock: &std::path::Path, line: &str) -> Answer {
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
    let _slot = sim_slot();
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
    exited_with(&o, 0);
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
    exited_with(&o, 3);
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
    let _slot = sim_slot();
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
            let w = &rep.swaps[0];
            assert!(w.ok, "{w:?}");
            assert_eq!(w.max_abs_diff_in_shadow_nm, 0.0, "{w:?}");
        }
        traces.push(trace(&run));
    }
    let (a, b) = (&traces[0], &traces[1]);
    assert_eq!(a.len(), b.len());
    let signals: [(&str, fn(&TraceRow) -> f64); 4] = [
        ("theta_m_rad", |r| r.theta_m_rad),
        ("e_v", |r| r.e_v),
        ("tau_t_meas_nm", |r| r.tau_t_meas_nm),
        ("cmd_diag3", |r| r.cmd_diag3),
    ];
    for (s, c) in signals {
        assert!(a.iter().zip(b).all(|(x, y)| c(x) == c(y)), "{s} differs with a swap");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
