//! The live view of a running stage, for `backdrive monitor`: a fixed-size block in the
//! stage's heartbeat page ([`crate::heartbeat`]) that the stage's loop updates with a few
//! relaxed stores per cycle, and the launcher samples off the real-time path.
//!
//! The wake-up latencies go into a fixed log-bucket histogram of [`BUCKETS`] cumulative
//! counters (never reset): values below 16 ns exactly, above that 8 buckets per power of two
//! (a bucket is at most 12.5 % of its value wide), up to 2^34 ns (17 s). The stage only adds
//! one to one counter; the reader keeps copies ([`LiveReading`]) and takes the difference of
//! two of them for the distribution over a window (the last second), the copy itself for the
//! distribution since start.

use core::sync::atomic::{AtomicU64, Ordering};

/// Sub-buckets per power of two (2^3).
const SUB_BITS: u32 = 3;
const SUB: usize = 1 << SUB_BITS;
/// Buckets of the wake-up histogram: 16 exact ones, then 8 per power of two from 2^4 to 2^33.
pub const BUCKETS: usize = 256;

/// The bucket of `v` ns (allocation-free, a few instructions).
#[inline]
pub fn bucket_of(v: u64) -> usize {
    if v < 2 * SUB as u64 {
        return v as usize;
    }
    let e = 63 - v.leading_zeros(); // floor(log2 v) ≥ 4
    let mantissa = (v >> (e - SUB_BITS)) as usize; // in [8, 16)
    let i = (e as usize - SUB_BITS as usize) * SUB + mantissa;
    i.min(BUCKETS - 1)
}

/// The highest value (ns) of bucket `i` (what a percentile in that bucket is reported as, as
/// HdrHistogram's "highest equivalent value").
pub fn bucket_upper_ns(i: usize) -> u64 {
    if i < 2 * SUB {
        return i as u64;
    }
    let e = (i / SUB) as u32 + SUB_BITS - 1;
    let mantissa = (i % SUB + SUB) as u64;
    let width = 1u64 << (e - SUB_BITS);
    (mantissa << (e - SUB_BITS)) + width - 1
}

/// The shared words of the live view (inside [`crate::heartbeat::Beat`]). Single writer: the
/// stage's loop; every store is relaxed (the reader wants recent figures, not a consistent cut).
#[repr(C)]
pub struct Live {
    /// 1 + the CPU the loop runs on (0: not known yet); stored once before the loop.
    pub loop_cpu: AtomicU64,
    /// The scheduling priority the loop runs at (0: SCHED_OTHER); stored once before the loop.
    pub priority: AtomicU64,
    /// The stage's counters as of its last cycle.
    pub missed_releases: AtomicU64,
    pub stale_inputs: AtomicU64,
    /// Largest wake-up latency since start (ns).
    pub wakeup_max_ns: AtomicU64,
    /// The plant only: misses it observed on the command stream, amplifier watchdog trips, the
    /// link angle (rad, `f64` bits) and the motor torque applied (Nm, `f64` bits).
    pub plant_observed_misses: AtomicU64,
    pub watchdog_trips: AtomicU64,
    pub angle_rad_bits: AtomicU64,
    pub torque_nm_bits: AtomicU64,
    /// Cumulative wake-up latency counts per [`bucket_of`].
    pub wakeup_buckets: [AtomicU64; BUCKETS],
}

impl Live {
    /// Real-time path: one cycle woke `wakeup_ns` after its release; the counters as of now.
    /// One bucket increment (a load and a store: single writer), three stores, one compare.
    #[inline]
    pub fn cycle(&self, wakeup_ns: u64, missed_releases: u64, stale_inputs: u64) {
        let b = &self.wakeup_buckets[bucket_of(wakeup_ns)];
        b.store(b.load(Ordering::Relaxed) + 1, Ordering::Relaxed);
        if wakeup_ns > self.wakeup_max_ns.load(Ordering::Relaxed) {
            self.wakeup_max_ns.store(wakeup_ns, Ordering::Relaxed);
        }
        self.missed_releases.store(missed_releases, Ordering::Relaxed);
        self.stale_inputs.store(stale_inputs, Ordering::Relaxed);
    }

    /// Real-time path, the plant: its command-stream figures and the joint's state.
    #[inline]
    pub fn plant(&self, observed_misses: u64, watchdog_trips: u64, angle_rad: f64, torque_nm: f64) {
        self.plant_observed_misses.store(observed_misses, Ordering::Relaxed);
        self.watchdog_trips.store(watchdog_trips, Ordering::Relaxed);
        self.angle_rad_bits.store(angle_rad.to_bits(), Ordering::Relaxed);
        self.torque_nm_bits.store(torque_nm.to_bits(), Ordering::Relaxed);
    }

    /// Start-up: where and at which priority the loop runs.
    pub fn placed(&self, cpu: Option<usize>, priority: Option<i32>) {
        self.loop_cpu.store(cpu.map_or(0, |c| c as u64 + 1), Ordering::Relaxed);
        self.priority.store(priority.unwrap_or(0).max(0) as u64, Ordering::Relaxed);
    }

    /// Reader side: a copy of everything (no allocation).
    pub fn read(&self, cycles: u64, at_ns: u64) -> LiveReading {
        let mut buckets = [0u64; BUCKETS];
        for (d, s) in buckets.iter_mut().zip(self.wakeup_buckets.iter()) {
            *d = s.load(Ordering::Relaxed);
        }
        let cpu = self.loop_cpu.load(Ordering::Relaxed);
        LiveReading {
            at_ns,
            cycles,
            loop_cpu: cpu.checked_sub(1).map(|c| c as usize),
            priority: self.priority.load(Ordering::Relaxed) as i32,
            missed_releases: self.missed_releases.load(Ordering::Relaxed),
            stale_inputs: self.stale_inputs.load(Ordering::Relaxed),
            wakeup_max_ns: self.wakeup_max_ns.load(Ordering::Relaxed),
            plant_observed_misses: self.plant_observed_misses.load(Ordering::Relaxed),
            watchdog_trips: self.watchdog_trips.load(Ordering::Relaxed),
            angle_rad: f64::from_bits(self.angle_rad_bits.load(Ordering::Relaxed)),
            torque_nm: f64::from_bits(self.torque_nm_bits.load(Ordering::Relaxed)),
            wakeup_buckets: buckets,
        }
    }
}

/// A copy of a [`Live`] block at `at_ns` (reader's clock).
#[derive(Clone, Debug, PartialEq)]
pub struct LiveReading {
    pub at_ns: u64,
    /// The heartbeat's cycle counter (1 + the last cycle).
    pub cycles: u64,
    pub loop_cpu: Option<usize>,
    pub priority: i32,
    pub missed_releases: u64,
    pub stale_inputs: u64,
    pub wakeup_max_ns: u64,
    pub plant_observed_misses: u64,
    pub watchdog_trips: u64,
    pub angle_rad: f64,
    pub torque_nm: f64,
    pub wakeup_buckets: [u64; BUCKETS],
}

/// Percentiles of a bucket distribution (ns, bucket upper bounds).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LivePercentiles {
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
}

/// The percentiles of `counts` (None when empty).
pub fn percentiles(counts: &[u64; BUCKETS]) -> Option<LivePercentiles> {
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return None;
    }
    let at = |q: f64| {
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (i, c) in counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return bucket_upper_ns(i);
            }
        }
        bucket_upper_ns(BUCKETS - 1)
    };
    let max = counts.iter().rposition(|&c| c > 0).map_or(0, bucket_upper_ns);
    Some(LivePercentiles { count: total, p50_ns: at(0.50), p99_ns: at(0.99), max_ns: max })
}

impl LiveReading {
    /// The distribution since start; its max is the exact one the stage stored.
    pub fn since_start(&self) -> Option<LivePercentiles> {
        percentiles(&self.wakeup_buckets).map(|p| LivePercentiles { max_ns: self.wakeup_max_ns.max(1), ..p })
    }

    /// The distribution of the wake-ups between `older` and `self`.
    pub fn since(&self, older: &LiveReading) -> Option<LivePercentiles> {
        let mut d = [0u64; BUCKETS];
        for ((d, a), b) in d.iter_mut().zip(self.wakeup_buckets.iter()).zip(older.wakeup_buckets.iter()) {
            *d = a.saturating_sub(*b);
        }
        percentiles(&d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_contiguous_monotone_and_tight() {
        assert_eq!(bucket_of(0), 0);
        assert_eq!(bucket_of(15), 15);
        assert_eq!(bucket_of(16), 16);
        assert_eq!(bucket_upper_ns(15), 15);
        assert_eq!(bucket_upper_ns(16), 17, "16 and 17 share a bucket");
        for i in 1..BUCKETS {
            assert_eq!(bucket_of(bucket_upper_ns(i - 1) + 1), i, "bucket {i} starts where {} ends", i - 1);
            assert_eq!(bucket_of(bucket_upper_ns(i)), i);
        }
        for v in [20u64, 1_000, 12_345, 500_000, 3_000_000_000] {
            let up = bucket_upper_ns(bucket_of(v));
            assert!(up >= v && (up - v) as f64 <= 0.125 * v as f64, "{v} -> {up}");
        }
        assert_eq!(bucket_of(u64::MAX), BUCKETS - 1, "clamped");
        assert!(bucket_upper_ns(BUCKETS - 1) > 10_000_000_000, "covers 10 s");
    }

    #[test]
    fn percentiles_of_a_window_and_since_start() {
        let page: Box<Live> = Box::new(unsafe { core::mem::zeroed() });
        // 990 wake-ups at 10 µs, 10 at 200 µs
        for i in 0..1000u64 {
            page.cycle(if i % 100 == 99 { 200_000 } else { 10_000 }, 0, 0);
        }
        let first = page.read(1000, 0);
        let s = first.since_start().unwrap();
        assert_eq!(s.count, 1000);
        assert_eq!(s.p50_ns, bucket_upper_ns(bucket_of(10_000)));
        assert_eq!(s.p99_ns, bucket_upper_ns(bucket_of(10_000)), "the 990th of 1000 is still 10 µs");
        assert_eq!(s.max_ns, 200_000, "the exact max");
        // then 100 wake-ups at 50 µs: the window sees only those
        for _ in 0..100 {
            page.cycle(50_000, 3, 7);
        }
        let second = page.read(1100, 1);
        let w = second.since(&first).unwrap();
        assert_eq!((w.count, w.p50_ns), (100, bucket_upper_ns(bucket_of(50_000))));
        assert_eq!((second.missed_releases, second.stale_inputs), (3, 7));
        assert!(second.since(&second).is_none(), "an empty window");
    }
}
