//! The run report: collects every stage's stats, writes `report.json`, prints the table and
//! a one-line verdict.

use backdrive_rt::histo::Summary;
use backdrive_rt::stats::StageStats;
use backdrive_types::StageId;
use serde_json::{json, Value};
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
pub fn estimator_generations(run_dir: &Path) -> Value {
    let mut v: Vec<(u64, Value)> = std::fs::read_dir(run_dir.join("stats"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let g: u64 = name.strip_prefix("estimator.g")?.strip_suffix(".json")?.parse().ok()?;
            let st: StageStats = serde_json::from_str(&std::fs::read_to_string(e.path()).ok()?).ok()?;
            Some((
                g,
                json!({
                    "generation": g,
                    "pid": st.pid,
                    "exe": st.exe,
                    "cycles": st.alloc.cycles,
                    "missed_releases": st.counters.missed_releases,
                    "stale_inputs": st.counters.stale_inputs,
                    "swap": st.extra.get("swap").cloned().unwrap_or(Value::Null),
                }),
            ))
        })
        .collect();
    v.sort_by_key(|(g, _)| *g);
    Value::Array(v.into_iter().map(|(_, x)| x).collect())
}

fn summary_json(s: &Summary) -> Value {
    json!({"count": s.count, "min": s.min, "p50": s.p50, "p90": s.p90, "p99": s.p99, "p999": s.p999,
           "p9999": s.p9999, "max": s.max, "mean": s.mean, "saturated": s.saturated})
}

/// Inputs of the report that do not come from the stages.
pub struct RunInfo<'a> {
    pub period_ns: u64,
    pub clock: &'a str,
    pub duration_s: f64,
    pub host: Value,
    pub untuned: bool,
    pub failure: Option<String>,
    pub stop_reason: String,
    pub config_file: String,
    /// Estimator restarts of the run, one line each (a restart bridged a loss: degraded).
    pub restarts: Vec<String>,
}

/// The class of a run's verdict, and the launcher's exit code for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum VerdictClass {
    /// Ran to the end, every cycle in time, nothing faulted (exit 0).
    Ok,
    /// Ran to the end without faults, but cycles missed at the plant (timing, exit 0: the
    /// figure is the run's result; on an untuned host it is expected).
    Misses,
    /// Ran to the end but not cleanly: invalid sensor data, invalid estimates or commands
    /// (each such cycle drove the motor to its safe zero), an estimator restarted after a
    /// death or hang, or an incomplete trace (exit 4).
    Degraded,
    /// A stage died, hung or had to be killed at the stop, or the report could not be
    /// written (exit 1).
    Failed,
    /// The plant wrote no stats (exit 1).
    Incomplete,
}

impl VerdictClass {
    pub fn exit_code(self) -> i32 {
        match self {
            VerdictClass::Ok | VerdictClass::Misses => crate::launch::exit::OK,
            VerdictClass::Degraded => crate::launch::exit::DEGRADED,
            VerdictClass::Failed | VerdictClass::Incomplete => crate::launch::exit::PIPELINE_FAILED,
        }
    }
}

/// The faults of a run that make it degraded, one phrase each (empty: none).
fn degradations(info: &RunInfo, stats: &[StageStats]) -> Vec<String> {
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
    if let Some(e) =
        stats.iter().find(|s| s.stage == "recorder").and_then(|s| s.extra.get("write_error")).and_then(Value::as_str)
    {
        v.push(format!("the trace is incomplete ({e})"));
    }
    v
}

/// Builds `report.json`.
pub fn build(info: &RunInfo, stats: &[StageStats]) -> Value {
    let mut stages = serde_json::Map::new();
    let mut seq_gaps = 0;
    let mut e2e = Value::Null;
    let mut plant_misses = Value::Null;
    let mut cycles = 0u64;
    let mut extra_plant = Value::Null;
    for s in stats {
        seq_gaps += s.counters.sequence_gaps;
        if let Some(e) = &s.end_to_end_ns {
            e2e = summary_json(e);
        }
        if s.stage == "plant" {
            plant_misses = s.extra.get("plant_observed_misses").cloned().unwrap_or(Value::Null);
            cycles = s.extra.get("cycles").and_then(Value::as_u64).unwrap_or(0);
            extra_plant = s.extra.clone();
        }
        let t = &s.timing;
        stages.insert(
            s.stage.clone(),
            json!({
                "pid": s.pid, "exe": s.exe, "core": s.core, "priority": s.priority, "trigger": s.trigger, "rt_setup": s.rt,
                "wakeup_latency_ns": summary_json(&t.wakeup_latency_ns),
                "wakeup_latency_corrected_ns": summary_json(&t.wakeup_latency_corrected_ns),
                "period_jitter_ns": summary_json(&t.period_jitter_ns),
                "period_jitter_signed_min_ns": t.period_jitter_signed_min_ns,
                "period_jitter_signed_max_ns": t.period_jitter_signed_max_ns,
                "compute_ns": summary_json(&t.compute_ns),
                "response_ns": summary_json(&t.response_ns),
                "missed_releases": s.counters.missed_releases,
                "counters": s.counters,
                "first_cycle": s.first_cycle,
                "next_cycle": s.next_cycle,
                "alloc": s.alloc,
                "extra": s.extra,
            }),
        );
    }
    let (class, verdict) = verdict(info, stats, cycles, plant_misses.as_u64(), &extra_plant);
    let actuation = actuation_delay_json(&extra_plant);
    json!({
        "period_ns": info.period_ns,
        "clock": info.clock,
        "cycles": cycles,
        "duration_s": info.duration_s,
        "config": info.config_file,
        "host": info.host,
        "untuned": info.untuned,
        "stages": stages,
        "end_to_end_ns": e2e,
        "plant_observed_misses": plant_misses,
        "plant": extra_plant,
        "actuation_delay": actuation,
        "sequence_gaps": seq_gaps,
        "stop_reason": info.stop_reason,
        "failure": info.failure,
        "verdict": verdict,
        "verdict_class": class,
    })
}

/// The measured actuation delay (sensor sample → command applied, real time) beside the
/// delay the simulated clock and the stability check assume, and whether its p99 exceeds it.
fn actuation_delay_json(plant: &Value) -> Value {
    let assumed_us = plant.get("actuation_delay_assumed_us").and_then(Value::as_u64);
    let measured = plant.get("actuation_delay_ns").filter(|v| v.is_object());
    match (assumed_us, measured) {
        (Some(a), Some(m)) => {
            let p99 = m["p99"].as_u64().unwrap_or(0);
            json!({
                "assumed_us": a,
                "drive_latency_us": plant.get("drive_latency_us"),
                "measured_ns": m,
                "p99_exceeds_assumption": p99 > a * 1000,
            })
        }
        (Some(a), None) => json!({ "assumed_us": a, "measured_ns": Value::Null, "p99_exceeds_assumption": false }),
        _ => Value::Null,
    }
}

/// The warning printed when a real-time run's actuation delay is longer than the loop model's.
pub fn actuation_delay_warning(report: &Value) -> Option<String> {
    let a = &report["actuation_delay"];
    if a["p99_exceeds_assumption"] != true {
        return None;
    }
    Some(format!(
        "warning: the measured actuation delay's p99 ({} µs) exceeds pipeline.actuation_delay_us = {} µs, which the \
         stability check and the simulated clock assume: the torque loop's stability margin is smaller than checked \
         (tune the host, or raise pipeline.actuation_delay_us to the measured p99 and re-check the gains)",
        us(a["measured_ns"]["p99"].as_u64().unwrap_or(0)),
        a["assumed_us"]
    ))
}

/// The verdict line and its class: the first of failed, incomplete, degraded, misses, ok.
fn verdict(
    info: &RunInfo,
    stats: &[StageStats],
    cycles: u64,
    misses: Option<u64>,
    plant: &Value,
) -> (VerdictClass, String) {
    let tuned = if info.untuned { " (untuned host: not a tuned PREEMPT_RT machine)" } else { "" };
    if let Some(f) = &info.failure {
        return (
            VerdictClass::Failed,
            format!("FAILED: {f}; motor command at stop {} Nm", plant.get("final_applied_nm").unwrap_or(&Value::Null)),
        );
    }
    let Some(m) = misses else {
        return (VerdictClass::Incomplete, "INCOMPLETE: the plant wrote no stats".into());
    };
    let timing = if m == 0 {
        "no cycle missed by the plant".to_string()
    } else {
        let ev = plant.get("plant_observed_miss_events").and_then(Value::as_u64).unwrap_or(0);
        let burst = plant.get("plant_observed_longest_burst").and_then(Value::as_u64).unwrap_or(0);
        format!(
            "{m} of {cycles} cycles ({:.3} %) missed at the plant in {ev} events, longest {burst} cycles",
            100.0 * m as f64 / cycles.max(1) as f64
        )
    };
    let bad = degradations(info, stats);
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
pub fn exit_code(report: &Value) -> i32 {
    match report["verdict_class"].as_str() {
        Some("ok") | Some("misses") => crate::launch::exit::OK,
        Some("degraded") => crate::launch::exit::DEGRADED,
        _ => crate::launch::exit::PIPELINE_FAILED,
    }
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

/// The human-readable report.
pub fn render(report: &Value) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nbackdrive run: clock {}, period {} µs, {} cycles, {} s",
        report["clock"].as_str().unwrap_or("?"),
        report["period_ns"].as_u64().unwrap_or(0) / 1000,
        report["cycles"],
        report["duration_s"]
    );
    let _ = writeln!(
        s,
        "{:<16} {:<16} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}   (µs)",
        "stage", "figure", "count", "min", "p50", "p90", "p99", "p99.9", "p99.99", "max"
    );
    let figures = [
        ("wakeup_latency_ns", "wake-up latency"),
        ("wakeup_latency_corrected_ns", "wake-up (CO-corr)"),
        ("period_jitter_ns", "|period jitter|"),
        ("compute_ns", "compute"),
        ("response_ns", "response"),
    ];
    let line = |s: &mut String, stage: &str, fig: &str, v: &Value| {
        let g = |k: &str| v[k].as_u64().unwrap_or(0);
        let _ = writeln!(
            s,
            "{:<16} {:<16} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}",
            stage,
            fig,
            g("count"),
            us(g("min")),
            us(g("p50")),
            us(g("p90")),
            us(g("p99")),
            us(g("p999")),
            us(g("p9999")),
            us(g("max"))
        );
    };
    for id in StageId::RT {
        let Some(st) = report["stages"].get(id.name()) else {
            continue;
        };
        for (key, label) in figures {
            line(&mut s, id.name(), label, &st[key]);
        }
        let c = &st["counters"];
        let _ = writeln!(
            s,
            "{:<16} missed releases {} in {} events (longest {}), deadline wakes {}, stale inputs {}, sequence gaps {}, saturations {}, faults {}, safe outputs {}, allocations/cycle ≤ {}",
            "",
            c["missed_releases"],
            c["miss_events"],
            c["longest_burst"],
            c["deadline_wakes"].as_u64().unwrap_or(0),
            c["stale_inputs"],
            c["sequence_gaps"],
            c["saturations"],
            c["faults"],
            c["safe_outputs"],
            st["alloc"]["max_per_cycle"]
        );
    }
    if report["end_to_end_ns"].is_object() {
        line(&mut s, "end-to-end", "sensor→actuator", &report["end_to_end_ns"]);
    }
    let a = &report["actuation_delay"];
    if a["measured_ns"].is_object() {
        line(&mut s, "actuation delay", "sample→applied", &a["measured_ns"]);
        let _ = writeln!(
            s,
            "{:<16} (sensor sample at T0 + k·P → command applied by the drive, incl. plant.drive_latency_us = {} µs; \
             assumed by the loop model: pipeline.actuation_delay_us = {} µs)",
            "", a["drive_latency_us"], a["assumed_us"]
        );
    }
    if let Some(w) = actuation_delay_warning(report) {
        let _ = writeln!(s, "{w}");
    }
    let p = &report["plant"];
    let _ = writeln!(
        s,
        "plant (oracle): {} cycles without their command in time ({} events, longest {}), watchdog trips {}, final motor command {} (Nm; V for a voltage-driven joint)",
        report["plant_observed_misses"],
        p["plant_observed_miss_events"],
        p["plant_observed_longest_burst"],
        p["watchdog_trips"],
        p["final_applied_nm"]
    );
    if let Some(swaps) = report["swaps"].as_array().filter(|a| !a.is_empty()) {
        let ok = swaps.iter().filter(|w| w["ok"] == true).count();
        let _ = writeln!(s, "estimator hot-swaps: {ok} of {} ok", swaps.len());
        for w in swaps {
            let _ = writeln!(s, "  {}", swap_line(w));
        }
    }
    if let Some(rs) = report["restarts"].as_array().filter(|a| !a.is_empty()) {
        for r in rs {
            let _ = writeln!(
                s,
                "estimator restart: generation {} (pid {}) {}; generation {} (pid {}) adopted after a gap of {} cycles ({:.0} ms){}",
                r["dead_generation"],
                r["dead_pid"],
                r["how"].as_str().unwrap_or(""),
                r["new_generation"],
                r["new_pid"],
                r["gap_cycles"],
                r["restart_ms"].as_f64().unwrap_or(0.0),
                r["reason"].as_str().map(|x| format!(" — {x}")).unwrap_or_default()
            );
        }
    }
    let _ = writeln!(s, "{}", report["verdict"].as_str().unwrap_or(""));
    s
}

/// One swap record as a line (report and `backdrive swap`).
pub fn swap_line(w: &Value) -> String {
    if w["ok"] == true {
        format!(
            "ok: generation {} (pid {}) → {} (pid {}) at cycle {} after {} shadow cycles; {} cycles without a fresh estimate \
             ({} in the window before); |Δτ_m| at the switch {:.3e} Nm (normal p99.9 {:.3e}); {:.0} ms",
            w["old_generation"],
            w["old_pid"],
            w["new_generation"],
            w["new_pid"],
            w["switch_cycle"],
            w["shadow_cycles"],
            w["cycles_without_fresh_estimate"],
            w["cycles_without_fresh_estimate_before"],
            w["max_abs_dtau_at_switch_nm"].as_f64().unwrap_or(0.0),
            w["p999_abs_dtau_normal_nm"].as_f64().unwrap_or(0.0),
            w["duration_ms"].as_f64().unwrap_or(0.0)
        )
    } else if w["new_pid"] == 0 {
        format!(
            "refused: generation {} (pid {}) stays active: {}",
            w["old_generation"],
            w["old_pid"],
            w["reason"].as_str().unwrap_or("?")
        )
    } else {
        format!(
            "rolled back: generation {} (pid {}) stays active; the new generation {} (pid {}) was stopped: {}",
            w["old_generation"],
            w["old_pid"],
            w["new_generation"],
            w["new_pid"],
            w["reason"].as_str().unwrap_or("?")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_has_the_required_keys() {
        let mut plant = StageStats { stage: "plant".into(), ..Default::default() };
        plant.extra = json!({"plant_observed_misses": 3, "cycles": 100, "plant_observed_miss_events": 1, "plant_observed_longest_burst": 3});
        let info = RunInfo {
            period_ns: 500_000,
            clock: "realtime",
            duration_s: 0.05,
            host: json!({"preempt_rt": false}),
            untuned: true,
            failure: None,
            stop_reason: "finished".into(),
            config_file: "launch.toml".into(),
            restarts: Vec::new(),
        };
        let r = build(&info, &[plant]);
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
            assert!(r.get(k).is_some(), "{k}");
        }
        let st = &r["stages"]["plant"];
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
        assert!(r["verdict"].as_str().unwrap().starts_with("MISSES: 3 of 100"));
        assert!(render(&r).contains("plant (oracle)"));
    }

    #[test]
    fn a_measured_actuation_delay_beyond_the_assumption_warns() {
        let info = RunInfo {
            period_ns: 500_000,
            clock: "realtime",
            duration_s: 1.0,
            host: json!({}),
            untuned: true,
            failure: None,
            stop_reason: "finished".into(),
            config_file: "launch.toml".into(),
            restarts: Vec::new(),
        };
        let plant = |p99_ns: u64| {
            let mut s = StageStats { stage: "plant".into(), ..Default::default() };
            s.extra = json!({
                "plant_observed_misses": 0, "cycles": 2000,
                "actuation_delay_assumed_us": 50, "drive_latency_us": 20,
                "actuation_delay_ns": {"count": 2000, "min": 30000, "p50": 40000, "p90": 45000, "p99": p99_ns,
                                        "p999": p99_ns, "p9999": p99_ns, "max": p99_ns, "mean": 41000.0, "saturated": 0},
            });
            s
        };
        let ok = build(&info, &[plant(50_000)]);
        assert_eq!(ok["actuation_delay"]["p99_exceeds_assumption"], false);
        assert!(actuation_delay_warning(&ok).is_none());
        assert!(render(&ok).contains("actuation delay"));
        let late = build(&info, &[plant(50_001)]);
        assert_eq!(late["actuation_delay"]["p99_exceeds_assumption"], true);
        let w = actuation_delay_warning(&late).unwrap();
        assert!(w.contains("pipeline.actuation_delay_us = 50 µs") && w.contains("(50.0 µs)"), "{w}");
        assert!(render(&late).contains(&w));
    }

    /// A stage that lost outputs (a publish that could not be sent) makes the run DEGRADED,
    /// naming the stage and the count; a run without any is not.
    #[test]
    fn failed_publishes_degrade_the_run() {
        let info = RunInfo {
            period_ns: 500_000,
            clock: "realtime",
            duration_s: 1.0,
            host: json!({}),
            untuned: false,
            failure: None,
            stop_reason: "finished".into(),
            config_file: "launch.toml".into(),
            restarts: Vec::new(),
        };
        let mut ctl = StageStats { stage: "controller".into(), ..Default::default() };
        assert!(degradations(&info, std::slice::from_ref(&ctl)).is_empty());
        ctl.counters.failed_publishes = 7;
        assert_eq!(degradations(&info, &[ctl]), vec!["7 samples the controller could not publish".to_string()]);
    }
}
