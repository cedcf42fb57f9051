//! The monitor's data model: one [`Snapshot`] of a running launch, as the launcher serves it
//! (JSON) on its control socket.

use serde::{Deserialize, Serialize};

/// Wake-up latency percentiles over a window (ns). Values are the upper bounds of the live
/// view's log buckets (at most 12.5 % above the true value); `max_ns` since start is exact.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
}

/// One stage process.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageView {
    /// Its stats name (`estimator.g2` for a later generation).
    pub name: String,
    pub pid: u32,
    /// The configured core, and the CPU its loop was on when it started (None: unknown).
    pub core: Option<usize>,
    pub loop_cpu: Option<usize>,
    /// The real-time priority its loop runs at (0: SCHED_OTHER).
    pub priority: i32,
    /// Cycles run (its heartbeat counter).
    pub cycles: u64,
    /// Wake-up latency over the last second (None: no cycle in it) and since start.
    pub wakeup_last_s: Option<Percentiles>,
    pub wakeup_since_start: Option<Percentiles>,
    pub missed_releases: u64,
    pub stale_inputs: u64,
    /// "running", or how it ended / why it is being replaced ("retiring").
    pub state: String,
}

/// The plant's view of the command stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlantView {
    pub observed_misses: u64,
    pub watchdog_trips: u64,
}

/// The estimator hot-swap machinery.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SwapView {
    /// The generation whose estimates the controller uses.
    pub active_generation: u32,
    /// The swap in progress ("idle" when none).
    pub state: String,
    pub swaps_ok: u64,
    pub swaps_rolled_back: u64,
    pub restarts: u64,
}

/// Everything one frame shows.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub launcher_pid: u32,
    pub run_dir: String,
    /// "realtime" or "sim".
    pub clock: String,
    pub period_us: u64,
    /// Wall time since the pipeline's start (s).
    pub uptime_s: f64,
    pub stages: Vec<StageView>,
    pub plant: Option<PlantView>,
    /// None when hot-swap is unavailable in this run.
    pub swap: Option<SwapView>,
    /// The link (joint A) or arm (joint B) angle and the motor torque applied, oldest first,
    /// sampled every `trend_period_ms`.
    pub angle_rad: Vec<f64>,
    pub torque_nm: Vec<f64>,
    pub trend_period_ms: u64,
}
