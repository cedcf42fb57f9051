//! What each stage writes when it exits, and the launcher reads into `report.json`.

use crate::alloc::AllocStats;
use crate::histo::{Counters, Summary, TimingSummary};
use crate::rtsetup::RtOutcome;
use backdrive_config::{ClockMode, Trigger};

/// Allocations during the real-time loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopAllocations {
    pub before_loop: AllocStats,
    pub after_loop: AllocStats,
    /// Allocations made inside the loop (all of them iceoryx2's, one per `loan_uninit`).
    pub total: u64,
    /// Most allocations in any one cycle after the warm-up cycles.
    pub max_per_cycle: u64,
    /// The first loop cycle (counted from 0 at the loop's start) with `max_per_cycle`.
    pub max_at_loop_cycle: u64,
    /// Cycles after warm-up that allocated more than once per publish: a peer's connection
    /// set up (a hot-swap candidate joining: tens of pool allocations) or torn down (a peer
    /// leaving, at the stop: one more).
    pub over_budget_cycles: u64,
    /// The allocations beyond one per publish in those cycles.
    pub over_budget_allocations: u64,
    /// Allocations in the first `WARMUP_CYCLES` cycles.
    pub warmup_allocations: u64,
    pub cycles: u64,
    /// Growth of the pool's high-water mark after the first 100 cycles (0 = the heap did not
    /// grow in steady state).
    pub peak_growth_after_warmup_bytes: u64,
    /// Growth of the process break (`sbrk(0)`) over the loop: 0, the pool is static.
    pub brk_growth_bytes: u64,
}

/// One stage's figures.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageStats {
    pub stage: String,
    pub pid: u32,
    /// The program file this process ran (`/proc/self/exe`, resolved by the kernel): which
    /// binary a `[swap] bin` candidate really was.
    #[serde(default)]
    pub exe: String,
    pub core: Option<usize>,
    pub priority: Option<i32>,
    /// The CPU the process ran on when it reported ready (start-up done) and when its loop
    /// began: a process joining a running pipeline with `pipeline.join_startup =
    /// "housekeeping"` starts up on the housekeeping CPU and loops on `core`.
    #[serde(default)]
    pub startup_cpu: Option<u32>,
    #[serde(default)]
    pub loop_cpu: Option<u32>,
    /// The CPU the stage's deadline thread did its iceoryx2 set-up on (event trigger on a
    /// semaphore): the housekeeping CPU, never the real-time core.
    #[serde(default)]
    pub deadline_thread_setup_cpu: Option<u32>,
    pub trigger: Option<Trigger>,
    pub clock: Option<ClockMode>,
    pub rt: RtOutcome,
    pub timing: TimingSummary,
    pub counters: Counters,
    /// The first release the stage owned: in real time its first release after the start
    /// (cycle 0 for a stage started with the pipeline, later for one joining it); on the
    /// simulated clock the first cycle it ran.
    pub first_cycle: Option<u64>,
    /// The first cycle the loop did not reach: every release from `first_cycle` up to this
    /// one was either run (a recorded wake-up) or counted as missed, so
    /// `wakes + missed_releases − deadline_wakes == next_cycle − first_cycle`.
    pub next_cycle: Option<u64>,
    pub alloc: LoopAllocations,
    /// End-to-end latency, sensor read → actuator write of the same cycle (actuator-writer).
    pub end_to_end_ns: Option<Summary>,
    /// Compute time (wake → publish) of the cycles inside and outside the launcher's hot-swap
    /// windows: what a swap costs a stage's cycle (a peer's connection set-up lands here).
    #[serde(default)]
    pub compute_in_swaps_ns: Option<Summary>,
    #[serde(default)]
    pub compute_outside_swaps_ns: Option<Summary>,
    /// Stage-specific figures.
    pub extra: serde_json::Value,
}

/// This process's program file as the kernel sees it (empty if unreadable).
pub fn own_exe() -> String {
    std::fs::read_link("/proc/self/exe").map(|p| p.display().to_string()).unwrap_or_default()
}

/// The calling thread's real-time priority (`sched_getparam`; 0 under SCHED_OTHER), None if
/// unknown.
pub fn current_priority() -> Option<i32> {
    let mut p = libc::sched_param { sched_priority: 0 };
    // SAFETY: `p` is valid for writes; pid 0 is the calling thread.
    let r = unsafe { libc::sched_getparam(0, &mut p) };
    (r == 0).then_some(p.sched_priority)
}

/// The CPU the calling thread runs on now (`sched_getcpu`), None if unknown.
pub fn current_cpu() -> Option<u32> {
    // SAFETY: no preconditions; returns -1 on failure.
    let c = unsafe { libc::sched_getcpu() };
    u32::try_from(c).ok()
}
