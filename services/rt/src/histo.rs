//! Preallocated HDR histograms and the per-stage timing record.
//!
//! Each histogram covers 1 ns – 10 s at 3 significant digits and is allocated once, before the
//! loop; recording is `saturating_record` (never allocates, never fails; values above the range
//! are clamped and counted) or `record_correct` (coordinated-omission back-fill, bounded).

use hdrhistogram::Histogram;
use std::fmt::Write as _;

/// Highest trackable value: 10 s in ns.
pub const MAX_NS: u64 = 10_000_000_000;

/// One fixed-size HDR histogram of nanosecond values.
pub struct Histo {
    h: Histogram<u64>,
    saturated: u64,
}

impl Default for Histo {
    fn default() -> Self {
        Self::new()
    }
}

impl Histo {
    pub fn new() -> Self {
        Self::with_precision(3)
    }

    /// A histogram with `sigfig` significant digits (1–5). Fewer digits mean fewer buckets: a
    /// quantile query walks the buckets, so a histogram queried inside a real-time cycle wants
    /// 2 (about 3 500 buckets instead of about 25 000).
    pub fn with_precision(sigfig: u8) -> Self {
        let mut h = Histogram::<u64>::new_with_bounds(1, MAX_NS, sigfig).expect("valid bounds");
        h.auto(false);
        // Touch the counts so their pages are resident before mlockall.
        h.reset();
        Histo { h, saturated: 0 }
    }

    /// Records `v` ns (0 is recorded as the lowest bucket); O(1), allocation-free.
    #[inline]
    pub fn record(&mut self, v: u64) {
        if v > MAX_NS {
            self.saturated += 1;
        }
        self.h.saturating_record(v.min(MAX_NS));
    }

    /// Records `v` and back-fills `v − P, v − 2P, …` (the latencies skipped releases would have
    /// seen). Bounded: at most `MAX_NS / P` extra records.
    #[inline]
    pub fn record_correct(&mut self, v: u64, period_ns: u64) {
        if v > MAX_NS {
            self.saturated += 1;
        }
        let _ = self.h.record_correct(v.min(MAX_NS), period_ns);
    }

    pub fn len(&self) -> u64 {
        self.h.len()
    }
    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }
    pub fn saturated(&self) -> u64 {
        self.saturated
    }
    pub fn inner(&self) -> &Histogram<u64> {
        &self.h
    }

    pub fn summary(&self) -> Summary {
        let q = |p: f64| {
            if self.h.is_empty() {
                0
            } else {
                self.h.value_at_quantile(p)
            }
        };
        Summary {
            count: self.h.len(),
            min: if self.h.is_empty() { 0 } else { self.h.min() },
            p50: q(0.50),
            p90: q(0.90),
            p99: q(0.99),
            p999: q(0.999),
            p9999: q(0.9999),
            max: if self.h.is_empty() { 0 } else { self.h.max() },
            mean: if self.h.is_empty() { 0.0 } else { self.h.mean() },
            saturated: self.saturated,
        }
    }

    /// HdrHistogram "percentile distribution" text (`.hgrm`), values in µs.
    pub fn to_hgrm(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{:>12} {:>14} {:>10} {:>14}\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)");
        if !self.h.is_empty() {
            for v in self.h.iter_quantiles(5) {
                let p = v.quantile_iterated_to();
                let inv = if p < 1.0 { format!("{:>14.2}", 1.0 / (1.0 - p)) } else { String::new() };
                let _ = writeln!(
                    s,
                    "{:>12.3} {:>14.12} {:>10} {}",
                    v.value_iterated_to() as f64 / 1000.0,
                    p,
                    v.count_since_last_iteration() + 0,
                    inv
                );
            }
        }
        let (mean, sd, max) = if self.h.is_empty() {
            (0.0, 0.0, 0.0)
        } else {
            (self.h.mean() / 1000.0, self.h.stdev() / 1000.0, self.h.max() as f64 / 1000.0)
        };
        let _ = writeln!(s, "#[Mean    = {mean:>12.3}, StdDeviation   = {sd:>12.3}]");
        let _ = writeln!(s, "#[Max     = {max:>12.3}, Total count    = {:>12}]", self.h.len());
        let _ = writeln!(s, "#[Buckets = {:>12}, SubBuckets     = {:>12}]", self.h.buckets(), self.h.distinct_values());
        s
    }
}

/// Percentiles of one histogram (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Summary {
    pub count: u64,
    pub min: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub p9999: u64,
    pub max: u64,
    pub mean: f64,
    pub saturated: u64,
}

impl Summary {
    /// The value at a percentile given in parts per million (500 000 = p50, 1 000 000 = max)
    /// for the percentiles a summary holds; None for others.
    pub fn at_ppm(&self, ppm: u32) -> Option<u64> {
        Some(match ppm {
            500_000 => self.p50,
            900_000 => self.p90,
            990_000 => self.p99,
            999_000 => self.p999,
            999_900 => self.p9999,
            1_000_000 => self.max,
            _ => return None,
        })
    }
}

/// Miss and data counters of one stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// Cycles run.
    pub cycles: u64,
    /// Releases skipped after an overrun (each one counted), or never-arrived inputs for
    /// event-triggered stages.
    pub missed_releases: u64,
    /// Overrun events (a burst of consecutive misses counts once).
    pub miss_events: u64,
    /// Longest run of consecutive missed releases.
    pub longest_burst: u64,
    /// Cycles whose input sample was not from this cycle.
    pub stale_inputs: u64,
    /// Jumps in the cycle numbers of the input.
    pub sequence_gaps: u64,
    /// Outputs clipped at a limit.
    pub saturations: u64,
    /// Inputs flagged invalid (NaN, out of range, upstream fault).
    pub faults: u64,
    /// Cycles with a safe (zero) output.
    pub safe_outputs: u64,
    /// Wake-ups at least 100 µs late.
    pub wakeups_over_100us: u64,
    /// Wake-ups at least one period late.
    pub wakeups_over_period: u64,
    /// Connection slots used while a joining process created its ports (connecting to them
    /// after the cycle, `stage::CONNECT_SLOT_FRACTION`).
    #[serde(default)]
    pub connect_slots: u64,
    /// The longest connection step in a slot (ns): what the set-up would have added to a cycle.
    #[serde(default)]
    pub connect_slot_max_ns: u64,
    /// A process that joined the running pipeline: ports it created after their cycle's
    /// connection slot (its peers then connected to them inside a cycle).
    #[serde(default)]
    pub join_ports_late: u64,
    /// Event- and spin-triggered stages: cycles in which the upstream sample had not come by
    /// the stage's deadline, so its own timer woke it and it published its safe output.
    #[serde(default)]
    pub deadline_wakes: u64,
    /// Samples the stage could not publish (no sample to loan, or the send failed): outputs
    /// lost before any subscriber could see them.
    #[serde(default)]
    pub failed_publishes: u64,
}

impl Counters {
    /// Counts `n` skipped releases as one miss event.
    #[inline]
    pub fn miss(&mut self, n: u64) {
        if n == 0 {
            return;
        }
        self.missed_releases += n;
        self.miss_events += 1;
        self.longest_burst = self.longest_burst.max(n);
    }
}

/// Everything a stage records per cycle.
pub struct StageTiming {
    pub period_ns: u64,
    /// Wake − scheduled release (cyclictest's figure).
    pub wakeup: Histo,
    /// The same with coordinated-omission correction.
    pub wakeup_corrected: Histo,
    /// |(wake(k) − wake(k−1)) − P| (LinuxCNC-style period jitter).
    pub period_jitter: Histo,
    pub jitter_min_ns: i64,
    pub jitter_max_ns: i64,
    /// Done − wake.
    pub compute: Histo,
    /// Done − scheduled release.
    pub response: Histo,
    pub counters: Counters,
    last_wake_ns: u64,
    last_cycle: Option<u64>,
}

impl StageTiming {
    pub fn new(period_ns: u64) -> Self {
        StageTiming {
            period_ns,
            wakeup: Histo::new(),
            wakeup_corrected: Histo::new(),
            period_jitter: Histo::new(),
            jitter_min_ns: 0,
            jitter_max_ns: 0,
            compute: Histo::new(),
            response: Histo::new(),
            counters: Counters::default(),
            last_wake_ns: 0,
            last_cycle: None,
        }
    }

    /// Records a wake-up for cycle `k` released at `release_ns`.
    #[inline]
    pub fn on_wake(&mut self, k: u64, release_ns: u64, wake_ns: u64) {
        let lat = wake_ns.saturating_sub(release_ns);
        self.wakeup.record(lat);
        self.wakeup_corrected.record_correct(lat, self.period_ns);
        if lat >= 100_000 {
            self.counters.wakeups_over_100us += 1;
        }
        if lat >= self.period_ns {
            self.counters.wakeups_over_period += 1;
        }
        if let Some(prev) = self.last_cycle {
            if k == prev + 1 {
                let j = wake_ns as i64 - self.last_wake_ns as i64 - self.period_ns as i64;
                self.period_jitter.record(j.unsigned_abs());
                self.jitter_min_ns = self.jitter_min_ns.min(j);
                self.jitter_max_ns = self.jitter_max_ns.max(j);
            }
        }
        self.last_wake_ns = wake_ns;
        self.last_cycle = Some(k);
        self.counters.cycles += 1;
    }

    /// Records the end of the cycle's work.
    #[inline]
    pub fn on_done(&mut self, release_ns: u64, wake_ns: u64, done_ns: u64) {
        self.compute.record(done_ns.saturating_sub(wake_ns));
        self.response.record(done_ns.saturating_sub(release_ns));
    }

    pub fn summaries(&self) -> TimingSummary {
        TimingSummary {
            wakeup_latency_ns: self.wakeup.summary(),
            wakeup_latency_corrected_ns: self.wakeup_corrected.summary(),
            period_jitter_ns: self.period_jitter.summary(),
            period_jitter_signed_min_ns: self.jitter_min_ns,
            period_jitter_signed_max_ns: self.jitter_max_ns,
            compute_ns: self.compute.summary(),
            response_ns: self.response.summary(),
        }
    }

    /// `(file stem, histogram)` pairs for the `.hgrm` files.
    pub fn histograms(&self) -> [(&'static str, &Histo); 5] {
        [
            ("wakeup_latency", &self.wakeup),
            ("wakeup_latency_corrected", &self.wakeup_corrected),
            ("period_jitter", &self.period_jitter),
            ("compute", &self.compute),
            ("response", &self.response),
        ]
    }
}

/// The summaries of a [`StageTiming`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TimingSummary {
    pub wakeup_latency_ns: Summary,
    pub wakeup_latency_corrected_ns: Summary,
    pub period_jitter_ns: Summary,
    pub period_jitter_signed_min_ns: i64,
    pub period_jitter_signed_max_ns: i64,
    pub compute_ns: Summary,
    pub response_ns: Summary,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_saturation() {
        let mut h = Histo::new();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        h.record(20_000_000_000);
        let s = h.summary();
        assert_eq!(s.count, 1001);
        assert_eq!(s.saturated, 1);
        // 501st of 1001 samples = 501 µs, to 3 significant digits
        assert!((s.p50 as f64 - 501_000.0).abs() / 501_000.0 < 0.001, "{}", s.p50);
        assert!(s.max >= MAX_NS - MAX_NS / 500);
    }

    #[test]
    fn coordinated_omission_backfills() {
        let mut h = Histo::new();
        h.record_correct(2_100_000, 500_000);
        // 2.1 ms, 1.6, 1.1, 0.6 ms (and 0.1 ms is below P and not back-filled)
        assert_eq!(h.len(), 4);
    }

    #[test]
    fn jitter_is_period_to_period() {
        let mut t = StageTiming::new(500_000);
        t.on_wake(0, 1_000_000, 1_010_000);
        t.on_wake(1, 1_500_000, 1_540_000); // period 530 µs: +30 µs
        t.on_wake(2, 2_000_000, 2_005_000); // period 465 µs: −35 µs
        assert_eq!(t.period_jitter.len(), 2);
        assert_eq!(t.jitter_max_ns, 30_000);
        assert_eq!(t.jitter_min_ns, -35_000);
        assert_eq!(t.counters.cycles, 3);
    }

    #[test]
    fn a_burst_counts_every_release_and_one_event() {
        let mut c = Counters::default();
        c.miss(0);
        c.miss(20);
        c.miss(3);
        assert_eq!((c.missed_releases, c.miss_events, c.longest_burst), (23, 2, 20));
    }

    #[test]
    fn hgrm_has_the_standard_footer() {
        let mut h = Histo::new();
        for v in [1000, 2000, 3000] {
            h.record(v);
        }
        let s = h.to_hgrm();
        assert!(s.contains("Percentile"));
        assert!(s.contains("#[Max     ="));
        assert!(s.contains("Total count    =            3"));
    }
}
