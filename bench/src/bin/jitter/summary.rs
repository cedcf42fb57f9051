//! The windows reduced per trigger, and which trigger had fewer plant-observed misses.

use crate::window::Window;
use backdrive_bench::{median, range, Trigger, PERCENTILES};
use serde::Serialize;

#[derive(Serialize)]
pub(crate) struct MetricSummary {
    pub(crate) metric: String,
    pub(crate) windows: usize,
    pub(crate) ratio_median: Option<f64>,
    pub(crate) ratio_min: Option<f64>,
    pub(crate) ratio_max: Option<f64>,
    pub(crate) excess_median_us: Option<f64>,
    pub(crate) excess_min_us: Option<f64>,
    pub(crate) excess_max_us: Option<f64>,
}

#[derive(Serialize)]
pub(crate) struct TriggerSummary {
    pub(crate) trigger: Trigger,
    pub(crate) windows: usize,
    pub(crate) metrics: Vec<MetricSummary>,
    pub(crate) plant_observed_misses_total: u64,
    pub(crate) pipeline_cycles_total: u64,
    pub(crate) plant_observed_misses_per_1000_cycles: Option<f64>,
    pub(crate) ct_missed_releases_total: i64,
    /// Median and range over windows of plant-observed misses / cyclictest missed releases.
    pub(crate) plant_misses_per_ct_missed: MetricSummary,
}

fn metric(name: &str, ratios: Vec<Option<f64>>, excesses: Vec<Option<i64>>) -> MetricSummary {
    let r: Vec<f64> = ratios.into_iter().flatten().collect();
    let e: Vec<f64> = excesses.into_iter().flatten().map(|x| x as f64).collect();
    let (rmin, rmax) = range(&r).unzip();
    let (emin, emax) = range(&e).unzip();
    MetricSummary {
        metric: name.to_string(),
        windows: r.len(),
        ratio_median: median(&r),
        ratio_min: rmin,
        ratio_max: rmax,
        excess_median_us: median(&e),
        excess_min_us: emin,
        excess_max_us: emax,
    }
}

pub(crate) fn summarize(t: Trigger, ws: &[Window]) -> TriggerSummary {
    let ws: Vec<&Window> = ws.iter().filter(|w| w.trigger == t).collect();
    let mut metrics = Vec::new();
    for (i, (label, _)) in PERCENTILES.iter().enumerate() {
        metrics.push(metric(
            label,
            ws.iter().map(|w| w.percentiles[i].ratio).collect(),
            ws.iter().map(|w| w.percentiles[i].excess_us).collect(),
        ));
    }
    let diff = |a: u64, b: Option<u64>| b.map(|b| a as i64 - b as i64);
    metrics.push(metric(
        "n ≥100 µs",
        ws.iter().map(|w| w.ge_100us.ratio).collect(),
        ws.iter().map(|w| diff(w.ge_100us.app, w.ge_100us.ct)).collect(),
    ));
    metrics.push(metric(
        "n ≥P",
        ws.iter().map(|w| w.ge_period.ratio).collect(),
        ws.iter().map(|w| diff(w.ge_period.app, w.ge_period.ct)).collect(),
    ));
    metrics.push(metric(
        "missed (stage/ct)",
        ws.iter().map(|w| w.missed_ratio_stage_over_ct).collect(),
        ws.iter().map(|w| Some(w.app_stage_missed_releases as i64 - w.ct_missed_releases)).collect(),
    ));
    let misses: u64 = ws.iter().map(|w| w.plant_observed_misses).sum();
    let cycles: u64 = ws.iter().map(|w| w.pipeline_cycles).sum();
    TriggerSummary {
        trigger: t,
        windows: ws.len(),
        metrics,
        plant_observed_misses_total: misses,
        pipeline_cycles_total: cycles,
        plant_observed_misses_per_1000_cycles: if cycles > 0 {
            Some(misses as f64 * 1000.0 / cycles as f64)
        } else {
            None
        },
        ct_missed_releases_total: ws.iter().map(|w| w.ct_missed_releases).sum(),
        plant_misses_per_ct_missed: metric(
            "plant-observed / ct missed",
            ws.iter().map(|w| w.plant_misses_per_ct_missed).collect(),
            vec![],
        ),
    }
}

/// Which trigger had fewer plant-observed misses (by misses per cycle; totals when the
/// window counts are equal), and in how many adjacent (time, event) pairs event had fewer.
pub(crate) fn verdict(sum: &[TriggerSummary], ws: &[Window]) -> (Option<String>, Option<(usize, usize)>) {
    let (Some(t), Some(e)) =
        (sum.iter().find(|s| s.trigger == Trigger::Time), sum.iter().find(|s| s.trigger == Trigger::Event))
    else {
        return (None, None);
    };
    let mut pairs = (0, 0);
    for p in ws.chunks(2) {
        if let [a, b] = p {
            if a.trigger == Trigger::Time && b.trigger == Trigger::Event {
                pairs.1 += 1;
                if b.plant_observed_misses < a.plant_observed_misses {
                    pairs.0 += 1;
                }
            }
        }
    }
    let (rt, re) = (
        t.plant_observed_misses_per_1000_cycles.unwrap_or(0.0),
        e.plant_observed_misses_per_1000_cycles.unwrap_or(0.0),
    );
    let winner = if t.windows == e.windows {
        match t.plant_observed_misses_total.cmp(&e.plant_observed_misses_total) {
            std::cmp::Ordering::Less => "time",
            std::cmp::Ordering::Greater => "event",
            std::cmp::Ordering::Equal => "neither (equal)",
        }
    } else if rt < re {
        "time"
    } else if re < rt {
        "event"
    } else {
        "neither (equal)"
    };
    let v = format!(
        "fewer plant-observed misses: {winner}  (time {} in {} windows = {rt:.2}/1000 cycles; event {} in {} windows = {re:.2}/1000 cycles; \
         event fewer in {} of {} adjacent time/event pairs; per cyclictest missed release: time {}, event {} (medians))",
        t.plant_observed_misses_total,
        t.windows,
        e.plant_observed_misses_total,
        e.windows,
        pairs.0,
        pairs.1,
        t.plant_misses_per_ct_missed.ratio_median.map_or("-".into(), |x| format!("{x:.2}")),
        e.plant_misses_per_ct_missed.ratio_median.map_or("-".into(), |x| format!("{x:.2}")),
    );
    (Some(v), Some(pairs))
}
