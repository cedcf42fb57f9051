//! The run report: collects every stage's stats into a [`Report`] (`report.json`, the types
//! of `backdrive-report`), prints the table and a one-line verdict.

use backdrive_report::{
    ActuationDelay, ClockMode, EstimatorGeneration, Host, PlantExtra, Report, StageStats, Stages, Summary, SwapRecord,
    VerdictClass,
};
use backdrive_types::StageId;
use std::fmt::Write as _;
use std::path::Path;

/// Reads `stats/<stage>.json` for every stage that wrote one.
pub fn load_stats(run_dir: &Path) -> Vec<StageStats> {
    let mut v = Vec::new();
    for id in StageId::ALL {
        let p = run_dir.join("stats").join(format!("{}.json", id.name()));
        if let Ok(s) = std::fs::read_to_string(&p) {
            if let Ok(st) = serde_json::from_str::<StageStats>(&s) {
                v.push(st);
            }
        }
    }
    v
}

/// The estimator processes of later generations (hot-swaps, restarts): `stats/estimator.g<G>.json`.
pub fn estimator_generations(run_dir: &Path) -> Vec<EstimatorGeneration> {
    let mut v: Vec<EstimatorGeneration> = std::fs::read_dir(run_dir.join("stats"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let g: u64 = name.strip_prefix("estimator.g")?.strip_suffix(".json")?.parse().ok()?;
            let st: StageStats = serde_json::from_str(&std::fs::read_to_string(e.path()).ok()?).ok()?;
            Some(EstimatorGeneration::of(g, &st))
        })
        .collect();
    v.sort_by_key(|x| x.generation);
    v
}

/// Inputs of the report that do not come from the stages.
pub struct RunInfo<'a> {
    pub period_ns: u64,
    pub clock: ClockMode,
    pub duration_s: f64,
    pub host: Host,
    pub untuned: bool,
    pub failure: Option<String>,
    pub stop_reason: String,
    pub config_file: &'a str,
    /// Estimator restarts of the run, one line each (a restart bridged a loss: degraded).
    pub restarts: Vec<String>,
}

/// The faults of a run that make it degraded, one phrase each (empty: none).
fn degradations(info: &RunInfo, stats: &[StageStats], stages: &Stages) -> Vec<String> {
    let mut v = Vec::new();
    for s in stats {
        let f = s.counters.faults;
        if f > 0 {
            v.push(format!("{f} cycles with invalid data at the {}", s.stage));
        }
    }
    if let Some(aw) = stats.iter().find(|s| s.stage == "actuator-writer") {
        if !v.is_empty() && aw.counters.safe_outputs > 0 {
            v.push(format!("{} safe-zero commands written by the actuator-writer", aw.counters.safe_outputs));
        }
    }
    for s in stats.iter().filter(|s| s.counters.failed_publishes > 0) {
        v.push(format!("{} samples the {} could not publish", s.counters.failed_publishes, s.stage));
    }
    if !info.restarts.is_empty() {
        let n = match info.restarts.len() {
            1 => "once".to_string(),
            n => format!("{n} times"),
        };
        v.push(format!("the estimator was restarted {n} ({})", info.restarts.join("; ")));
    }
    if let Some(e) = stages.recorder.as_ref().and_then(|r| r.extra.write_error.as_ref()) {
        v.push(format!("the trace is incomplete ({e})"));
    }
    if let Some(e) = stages.recorder.as_ref().and_then(|r| r.extra.mcap_error.as_ref()) {
        v.push(format!("the recording run.mcap is incomplete ({e})"));
    }
    // The simulated clock is lossless: a trace without every cycle the plant ran (a row lost
    // on the way) is no reproducible result.
    if let (ClockMode::Sim, Some(p), Some(r)) = (info.clock, &stages.plant, &stages.recorder) {
        let (cycles, rec) = (p.extra.cycles, &r.extra);
        if rec.rows != cycles || rec.gaps != 0 || (cycles > 0 && rec.first_cycle != Some(0)) {
            v.push(format!(
                "the trace is incomplete ({} of the plant's {cycles} cycles, first {:?}, {} gaps)",
                rec.rows, rec.first_cycle, rec.gaps
            ));
        }
    }
    v
}

/// Builds the run's [`Report`] (`swaps`, `restarts`, `estimator_generations` and `t0_ns`
/// empty: the launcher fills them from the swapper and the run folder). A stage whose stats'
/// `extra` does not have its type's shape is reported without it, with a warning; a plant
/// whose `extra` is unreadable makes the run incomplete.
pub fn build(info: &RunInfo, stats: &[StageStats]) -> Report {
    let mut stages = Stages::default();
    let mut seq_gaps = 0;
    let mut e2e = None;
    let mut unreadable_plant = None;
    for s in stats {
        seq_gaps += s.counters.sequence_gaps;
        if let Some(e) = &s.end_to_end_ns {
            e2e = Some(*e);
        }
        if let Err(e) = stages.insert(s) {
            backdrive_rt::elogln!("backdrive: warning: {e}");
            if s.stage == "plant" {
                unreadable_plant = Some(e.to_string());
            }
        }
    }
    let plant = if unreadable_plant.is_some() { None } else { stages.plant.as_ref().map(|p| p.extra.clone()) };
    let cycles = plant.as_ref().map_or(0, |p| p.cycles);
    let (class, verdict) = verdict(info, stats, &stages, plant.as_ref(), unreadable_plant.as_deref());
    Report {
        period_ns: info.period_ns,
        clock: info.clock,
        cycles,
        duration_s: info.duration_s,
        config: info.config_file.to_string(),
        host: info.host.clone(),
        untuned: info.untuned,
        end_to_end_ns: e2e,
        plant_observed_misses: plant.as_ref().map(|p| p.plant_observed_misses),
        actuation_delay: actuation_delay(plant.as_ref()),
        plant,
        stages,
        sequence_gaps: seq_gaps,
        stop_reason: info.stop_reason.clone(),
        failure: info.failure.clone(),
        verdict,
        verdict_class: class,
        swaps: Vec::new(),
        restarts: Vec::new(),
        estimator_generations: Vec::new(),
        t0_ns: 0,
    }
}

/// The measured actuation delay (sensor sample → command applied, real time) beside the
/// delay the simulated clock and the stability check assume, and whether its p99 exceeds it.
fn actuation_delay(plant: Option<&PlantExtra>) -> Option<ActuationDelay> {
    let p = plant?;
    let a = p.actuation_delay_assumed_us;
    Some(match p.actuation_delay_ns {
        Some(m) => ActuationDelay {
            assumed_us: a,
            drive_latency_us: Some(p.drive_latency_us),
            measured_ns: Some(m),
            p99_exceeds_assumption: m.p99 > a * 1000,
        },
        None => {
            ActuationDelay { assumed_us: a, drive_latency_us: None, measured_ns: None, p99_exceeds_assumption: false }
        }
    })
}

/// The warning printed when a real-time run's actuation delay is longer than the loop model's.
pub fn actuation_delay_warning(report: &Report) -> Option<String> {
    let a = report.actuation_delay.as_ref().filter(|a| a.p99_exceeds_assumption)?;
    Some(format!(
        "warning: the measured actuation delay's p99 ({} µs) exceeds pipeline.actuation_delay_us = {} µs, which the \
         stability check and the simulated clock assume: the torque loop's stability margin is smaller than checked \
         (tune the host, or raise pipeline.actuation_delay_us to the measured p99 and re-check the gains)",
        us(a.measured_ns.map_or(0, |m| m.p99)),
        a.assumed_us
    ))
}

/// A value as `report.json` writes it (`null` for None and non-finite floats): the text of
/// the report table and the verdict is what it always was.
fn js<T: serde::Serialize>(x: &T) -> String {
    serde_json::to_string(x).unwrap_or_default()
}

/// A float as the report's readers saw it: a non-finite one (`null` in JSON) as 0.
fn finite_or_0(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

/// The verdict line and its class: the first of failed, incomplete, degraded, misses, ok.
fn verdict(
    info: &RunInfo,
    stats: &[StageStats],
    stages: &Stages,
    plant: Option<&PlantExtra>,
    unreadable_plant: Option<&str>,
) -> (VerdictClass, String) {
    let tuned = if info.untuned { " (untuned host: not a tuned PREEMPT_RT machine)" } else { "" };
    if let Some(f) = &info.failure {
        return (
            VerdictClass::Failed,
            format!("FAILED: {f}; motor command at stop {} Nm", js(&plant.map(|p| p.final_applied_nm))),
        );
    }
    let Some(p) = plant else {
        return match unreadable_plant {
            Some(e) => (VerdictClass::Incomplete, format!("INCOMPLETE: the plant's stats are unreadable ({e})")),
            None => (VerdictClass::Incomplete, "INCOMPLETE: the plant wrote no stats".into()),
        };
    };
    let (m, cycles) = (p.plant_observed_misses, p.cycles);
    let timing = if m == 0 {
        "no cycle missed by the plant".to_string()
    } else {
        let (ev, burst) = (p.plant_observed_miss_events, p.plant_observed_longest_burst);
        format!(
            "{m} of {cycles} cycles ({:.3} %) missed at the plant in {ev} events, longest {burst} cycles",
            100.0 * m as f64 / cycles.max(1) as f64
        )
    };
    let bad = degradations(info, stats, stages);
    if !bad.is_empty() {
        return (VerdictClass::Degraded, format!("DEGRADED: {cycles} cycles: {}; {timing}{tuned}", bad.join("; ")));
    }
    if m == 0 {
        (VerdictClass::Ok, format!("OK: {cycles} cycles, {timing}{tuned}"))
    } else {
        (VerdictClass::Misses, format!("MISSES: {timing}{tuned}"))
    }
}

/// The exit code a report's verdict calls for.
pub fn exit_code(report: &Report) -> i32 {
    crate::exit::of_verdict(report.verdict_class)
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

/// The human-readable report.
pub fn render(report: &Report) -> String {
    let mut s = String::new();
    let clock = match report.clock {
        ClockMode::Realtime => "realtime",
        ClockMode::Sim => "sim",
    };
    let _ = writeln!(
        s,
        "\nbackdrive run: clock {clock}, period {} µs, {} cycles, {} s",
        report.period_ns / 1000,
        report.cycles,
        js(&report.duration_s)
    );
    let _ = writeln!(
        s,
        "{:<16} {:<16} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}   (µs)",
        "stage", "figure", "count", "min", "p50", "p90", "p99", "p99.9", "p99.99", "max"
    );
    let line = |s: &mut String, stage: &str, fig: &str, v: &Summary| {
        let _ = writeln!(
            s,
            "{:<16} {:<16} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}",
            stage,
            fig,
            v.count,
            us(v.min),
            us(v.p50),
            us(v.p90),
            us(v.p99),
            us(v.p999),
            us(v.p9999),
            us(v.max)
        );
    };
    for id in StageId::RT {
        let Some(st) = report.stages.of(id) else {
            continue;
        };
        let t = &st.timing;
        let figures = [
            (&t.wakeup_latency_ns, "wake-up latency"),
            (&t.wakeup_latency_corrected_ns, "wake-up (CO-corr)"),
            (&t.period_jitter_ns, "|period jitter|"),
            (&t.compute_ns, "compute"),
            (&t.response_ns, "response"),
        ];
        for (v, label) in figures {
            line(&mut s, id.name(), label, v);
        }
        let c = &st.counters;
        let _ = writeln!(
            s,
            "{:<16} missed releases {} in {} events (longest {}), deadline wakes {}, stale inputs {}, sequence gaps {}, saturations {}, faults {}, safe outputs {}, allocations/cycle ≤ {}",
            "",
            c.missed_releases,
            c.miss_events,
            c.longest_burst,
            c.deadline_wakes,
            c.stale_inputs,
            c.sequence_gaps,
            c.saturations,
            c.faults,
            c.safe_outputs,
            st.alloc.max_per_cycle
        );
    }
    if let Some(e2e) = &report.end_to_end_ns {
        line(&mut s, "end-to-end", "sensor→actuator", e2e);
    }
    if let Some((a, m)) = report.actuation_delay.as_ref().and_then(|a| Some((a, a.measured_ns.as_ref()?))) {
        line(&mut s, "actuation delay", "sample→applied", m);
        let _ = writeln!(
            s,
            "{:<16} (sensor sample at T0 + k·P → command applied by the drive, incl. plant.drive_latency_us = {} µs; \
             assumed by the loop model: pipeline.actuation_delay_us = {} µs)",
            "",
            js(&a.drive_latency_us),
            a.assumed_us
        );
    }
    if let Some(w) = actuation_delay_warning(report) {
        let _ = writeln!(s, "{w}");
    }
    let p = report.plant.as_ref();
    let _ = writeln!(
        s,
        "plant (oracle): {} cycles without their command in time ({} events, longest {}), watchdog trips {}, final motor command {} (Nm; V for a voltage-driven joint)",
        js(&report.plant_observed_misses),
        js(&p.map(|p| p.plant_observed_miss_events)),
        js(&p.map(|p| p.plant_observed_longest_burst)),
        js(&p.map(|p| p.watchdog_trips)),
        js(&p.map(|p| p.final_applied_nm))
    );
    if !report.swaps.is_empty() {
        let ok = report.ok_swaps().count();
        let _ = writeln!(s, "estimator hot-swaps: {ok} of {} ok", report.swaps.len());
        for w in &report.swaps {
            let _ = writeln!(s, "  {}", swap_line(w));
        }
    }
    for r in &report.restarts {
        let _ = writeln!(
            s,
            "estimator restart: generation {} (pid {}) {}; generation {} (pid {}) adopted after a gap of {} cycles ({:.0} ms){}",
            r.dead_generation,
            r.dead_pid,
            r.how,
            r.new_generation,
            r.new_pid,
            r.gap_cycles,
            finite_or_0(r.restart_ms),
            r.reason.as_ref().map(|x| format!(" — {x}")).unwrap_or_default()
        );
    }
    let _ = writeln!(s, "{}", report.verdict);
    s
}

/// One swap record as a line (report and `backdrive swap`).
pub fn swap_line(w: &SwapRecord) -> String {
    let reason = w.reason.as_deref().unwrap_or("?");
    if w.ok {
        format!(
            "ok: generation {} (pid {}) → {} (pid {}) at cycle {} after {} shadow cycles; {} cycles without a fresh estimate \
             ({} in the window before); |Δτ_m| at the switch {:.3e} Nm (normal p99.9 {:.3e}); {:.0} ms",
            w.old_generation,
            w.old_pid,
            w.new_generation,
            w.new_pid,
            w.switch_cycle,
            w.shadow_cycles,
            w.cycles_without_fresh_estimate,
            js(&w.cycles_without_fresh_estimate_before),
            finite_or_0(w.max_abs_dtau_at_switch_nm),
            finite_or_0(w.p999_abs_dtau_normal_nm),
            finite_or_0(w.duration_ms)
        )
    } else if w.new_pid == 0 {
        format!("refused: generation {} (pid {}) stays active: {reason}", w.old_generation, w.old_pid)
    } else {
        format!(
            "rolled back: generation {} (pid {}) stays active; the new generation {} (pid {}) was stopped: {reason}",
            w.old_generation, w.old_pid, w.new_generation, w.new_pid
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use backdrive_report::extra_json;

    fn info(duration_s: f64, host: Host) -> RunInfo<'static> {
        RunInfo {
            period_ns: 500_000,
            clock: ClockMode::Realtime,
            duration_s,
            host,
            untuned: true,
            failure: None,
            stop_reason: "finished".into(),
            config_file: "launch.toml",
            restarts: Vec::new(),
        }
    }

    /// The plant's stats with `extra` as its stage-specific figures.
    fn plant_stats(extra: serde_json::Value) -> StageStats {
        StageStats { stage: "plant".into(), extra, ..Default::default() }
    }

    #[test]
    fn report_has_the_required_keys() {
        let plant = plant_stats(extra_json(&PlantExtra {
            plant_observed_misses: 3,
            cycles: 100,
            plant_observed_miss_events: 1,
            plant_observed_longest_burst: 3,
            ..Default::default()
        }));
        let r = build(&info(0.05, Host { preempt_rt: Some(false), ..Default::default() }), &[plant]);
        // the JSON written to report.json, by its keys
        let j = serde_json::to_value(&r).unwrap();
        for k in [
            "period_ns",
            "clock",
            "cycles",
            "duration_s",
            "host",
            "stages",
            "end_to_end_ns",
            "plant_observed_misses",
            "sequence_gaps",
        ] {
            assert!(j.get(k).is_some(), "{k}");
        }
        let st = &j["stages"]["plant"];
        for k in [
            "pid",
            "core",
            "priority",
            "wakeup_latency_ns",
            "period_jitter_ns",
            "compute_ns",
            "response_ns",
            "missed_releases",
        ] {
            assert!(st.get(k).is_some(), "{k}");
        }
        for k in ["count", "min", "p50", "p90", "p99", "p999", "p9999", "max"] {
            assert!(st["wakeup_latency_ns"].get(k).is_some(), "{k}");
        }
        assert!(j["host"].get("preempt_rt").is_some());
        assert!(r.verdict.starts_with("MISSES: 3 of 100"));
        assert!(render(&r).contains("plant (oracle)"));
        // and it reads back as the same report
        assert_eq!(Report::from_json(&r.to_json_pretty()).unwrap(), r);
    }

    #[test]
    fn a_measured_actuation_delay_beyond_the_assumption_warns() {
        let plant = |p99_ns: u64| {
            plant_stats(extra_json(&PlantExtra {
                plant_observed_misses: 0,
                cycles: 2000,
                actuation_delay_assumed_us: 50,
                drive_latency_us: 20,
                actuation_delay_ns: Some(Summary {
                    count: 2000,
                    min: 30000,
                    p50: 40000,
                    p90: 45000,
                    p99: p99_ns,
                    p999: p99_ns,
                    p9999: p99_ns,
                    max: p99_ns,
                    mean: 41000.0,
                    saturated: 0,
                }),
                ..Default::default()
            }))
        };
        let info = info(1.0, Host::default());
        let ok = build(&info, &[plant(50_000)]);
        assert!(!ok.actuation_delay.as_ref().unwrap().p99_exceeds_assumption);
        assert!(actuation_delay_warning(&ok).is_none());
        assert!(render(&ok).contains("actuation delay"));
        let late = build(&info, &[plant(50_001)]);
        assert!(late.actuation_delay.as_ref().unwrap().p99_exceeds_assumption);
        let w = actuation_delay_warning(&late).unwrap();
        assert!(w.contains("pipeline.actuation_delay_us = 50 µs") && w.contains("(50.0 µs)"), "{w}");
        assert!(render(&late).contains(&w));
    }

    /// No plant stats at all (the plant wrote no stats file): INCOMPLETE, as the README's
    /// verdict table says, even with every other stage's stats there.
    #[test]
    fn a_run_without_plant_stats_is_incomplete() {
        let ctl = StageStats { stage: "controller".into(), ..Default::default() };
        let r = build(&info(1.0, Host::default()), &[ctl]);
        assert_eq!(r.verdict_class, VerdictClass::Incomplete, "{}", r.verdict);
        assert_eq!(r.verdict, "INCOMPLETE: the plant wrote no stats");
        assert_eq!(crate::exit::of_verdict(r.verdict_class), 1);
    }

    /// A plant whose stats do not have the plant's shape: the run is incomplete, not OK.
    #[test]
    fn an_unreadable_plant_block_makes_the_run_incomplete() {
        let plant = plant_stats(serde_json::json!({"cycles": "many"}));
        let r = build(&info(1.0, Host::default()), &[plant]);
        assert_eq!(r.verdict_class, VerdictClass::Incomplete, "{}", r.verdict);
        assert!(r.plant.is_none() && r.plant_observed_misses.is_none());
    }

    /// A stage that lost outputs (a publish that could not be sent) makes the run DEGRADED,
    /// naming the stage and the count; a run without any is not.
    #[test]
    fn failed_publishes_degrade_the_run() {
        let info = RunInfo { untuned: false, ..info(1.0, Host::default()) };
        let mut ctl = StageStats { stage: "controller".into(), ..Default::default() };
        let none = Stages::default();
        assert!(degradations(&info, std::slice::from_ref(&ctl), &none).is_empty());
        ctl.counters.failed_publishes = 7;
        assert_eq!(degradations(&info, &[ctl], &none), vec!["7 samples the controller could not publish".to_string()]);
    }

    /// The simulated clock is lossless: a trace short of the plant's cycles (or starting late,
    /// or with a gap) makes the run DEGRADED; a complete one does not, nor a short real-time one.
    #[test]
    fn a_short_simulated_trace_degrades_the_run() {
        use backdrive_report::RecorderExtra;
        let plant = plant_stats(extra_json(&PlantExtra { cycles: 2000, ..Default::default() }));
        let rec = |rows: u64, first: u64| StageStats {
            stage: "recorder".into(),
            extra: extra_json(&RecorderExtra {
                rows,
                first_cycle: Some(first),
                last_cycle: Some(first + rows - 1),
                ..Default::default()
            }),
            ..Default::default()
        };
        let sim = RunInfo { clock: ClockMode::Sim, untuned: false, ..info(1.0, Host::default()) };
        let ok = build(&sim, &[plant.clone(), rec(2000, 0)]);
        assert_eq!(ok.verdict_class, VerdictClass::Ok, "{}", ok.verdict);
        for (rows, first) in [(1997, 0), (1997, 3)] {
            let r = build(&sim, &[plant.clone(), rec(rows, first)]);
            assert_eq!(r.verdict_class, VerdictClass::Degraded, "{}", r.verdict);
            assert!(
                r.verdict.contains(&format!("the trace is incomplete ({rows} of the plant's 2000 cycles")),
                "{}",
                r.verdict
            );
        }
        let rt = RunInfo { untuned: false, ..info(1.0, Host::default()) };
        let r = build(&rt, &[plant, rec(1997, 0)]);
        assert_ne!(r.verdict_class, VerdictClass::Degraded, "{}", r.verdict);
    }
}
