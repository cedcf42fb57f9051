//! The tables `jitter` prints: each window, all windows, the summary per trigger.

use crate::summary::TriggerSummary;
use crate::window::Window;
use backdrive_bench::{ct_expected_cycles, AppSource, PERCENTILES};

fn fmt_ratio(r: Option<f64>) -> String {
    r.map_or("-".into(), |r| format!("{r:.2}"))
}

fn fmt_opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or("-".into(), |v| v.to_string())
}

pub(crate) fn print_window(w: &Window, total: usize) {
    println!();
    println!(
        "window {}/{}  trigger {}  cyclictest CPU {} prio {}  vs  {} (core {}, prio {})  {} s  samples app {} / ct {}",
        w.index,
        total,
        w.trigger.as_str(),
        w.cpu,
        w.ct_priority,
        w.compared_stage,
        w.cpu,
        w.stage_priority,
        w.duration_s,
        w.app_samples,
        w.ct_samples
    );
    println!("  {:<10} {:>9} {:>9} {:>8} {:>10}", "", "app µs", "ct µs", "app/ct", "excess µs");
    for p in &w.percentiles {
        let mark = if p.app_source == AppSource::HgrmUpper { "*" } else { " " };
        println!(
            "  {:<10} {:>8}{} {:>9} {:>8} {:>10}",
            p.label,
            p.app_us,
            mark,
            p.ct.to_string(),
            fmt_ratio(p.ratio),
            p.excess_us.map_or("-".into(), |e| format!("{e:+}"))
        );
    }
    println!(
        "  {:<10} {:>9} {:>9} {:>8}",
        "n ≥100 µs",
        w.ge_100us.app,
        fmt_opt(w.ge_100us.ct),
        fmt_ratio(w.ge_100us.ratio)
    );
    println!(
        "  {:<10} {:>9} {:>9} {:>8}",
        format!("n ≥{} µs", w.period_us),
        w.ge_period.app,
        fmt_opt(w.ge_period.ct),
        fmt_ratio(w.ge_period.ratio)
    );
    println!(
        "  missed releases: {} {} (in {} events) | cyclictest {} ({} of {} expected) | app/ct {}",
        w.compared_stage,
        w.app_stage_missed_releases,
        w.app_stage_miss_events,
        w.ct_missed_releases,
        w.ct_cycles,
        w.ct_expected_cycles,
        fmt_ratio(w.missed_ratio_stage_over_ct)
    );
    println!(
        "  plant-observed misses (whole pipeline, {} trigger): {} of {} cycles{}",
        w.trigger.as_str(),
        w.plant_observed_misses,
        w.pipeline_cycles,
        w.plant_observed_miss_events.map_or(String::new(), |e| format!(" in {e} events"))
    );
    println!(
        "  overlap: cyclictest {:.2}–{:.2} s, pipeline process {:.2}–{:.2} s (its loop starts after set-up)",
        w.timeline.ct_start_s, w.timeline.ct_end_s, w.timeline.pipeline_start_s, w.timeline.pipeline_end_s
    );
    for warn in &w.warnings {
        println!("  warning: {warn}");
    }
}

pub(crate) fn print_table(ws: &[Window]) {
    println!();
    println!("windows: app/ct ratio per percentile (excess µs in brackets)");
    let mut head = format!("{:>3} {:<6} {:<17}", "#", "trig", "vs (CPU)");
    for (l, _) in PERCENTILES {
        head += &format!(" {:>15}", l);
    }
    head += &format!(
        " {:>6} {:>6} {:>12} {:>9} {:>7} {:>13}",
        "≥100", "≥P", "missed st/ct", "ct-miss", "plant", "plant/ct-miss"
    );
    println!("{head}");
    for w in ws {
        let mut line =
            format!("{:>3} {:<6} {:<17}", w.index, w.trigger.as_str(), format!("{} ({})", w.compared_stage, w.cpu));
        for p in &w.percentiles {
            line += &format!(
                " {:>15}",
                format!("{} ({})", fmt_ratio(p.ratio), p.excess_us.map_or("-".into(), |e| format!("{e:+}")))
            );
        }
        line += &format!(
            " {:>6} {:>6} {:>12} {:>9} {:>7} {:>13}",
            fmt_ratio(w.ge_100us.ratio),
            fmt_ratio(w.ge_period.ratio),
            fmt_ratio(w.missed_ratio_stage_over_ct),
            w.ct_missed_releases,
            w.plant_observed_misses,
            fmt_ratio(w.plant_misses_per_ct_missed)
        );
        println!("{line}");
    }
}

pub(crate) fn print_summary(sum: &[TriggerSummary]) {
    for s in sum {
        println!();
        println!(
            "summary, trigger {} ({} windows): median app/ct ratio [range], median excess app−ct [range] (µs; counts for the n rows)",
            s.trigger.as_str(),
            s.windows
        );
        for m in &s.metrics {
            let f = |x: Option<f64>, d: usize| x.map_or("-".into(), |x| format!("{x:.d$}"));
            println!(
                "  {:<18} {:>6} [{} – {}]   {:>8} [{} – {}]   (n={})",
                m.metric,
                f(m.ratio_median, 2),
                f(m.ratio_min, 2),
                f(m.ratio_max, 2),
                f(m.excess_median_us, 1),
                f(m.excess_min_us, 0),
                f(m.excess_max_us, 0),
                m.windows
            );
        }
        println!(
            "  plant-observed misses: {} in {} cycles ({} per 1000 cycles); cyclictest missed releases in the same windows: {}",
            s.plant_observed_misses_total,
            s.pipeline_cycles_total,
            s.plant_observed_misses_per_1000_cycles.map_or("-".into(), |x| format!("{x:.2}")),
            s.ct_missed_releases_total
        );
        let m = &s.plant_misses_per_ct_missed;
        let f = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.2}"));
        println!(
            "  plant-observed misses per cyclictest missed release (same window): median {} [{} – {}] (n={})",
            f(m.ratio_median),
            f(m.ratio_min),
            f(m.ratio_max),
            m.windows
        );
    }
}

pub(crate) fn print_sample_note(duration_s: u64, period_us: u64) {
    let n = ct_expected_cycles(duration_s, period_us);
    println!();
    println!(
        "note: a {duration_s} s window holds ~{n} wake-ups per side, so p99.9 rests on ~{} samples above it, p99.99 on ~{} \
         and max on 1 (rt-measurement.md §4.7): tail ratios are indications, the medians over windows are the figures.",
        n / 1000,
        n / 10_000
    );
}
