//! `[swap]` (the estimator's hot-swap and restart) and `[supervision]` (hang and stall bounds).

use serde::{Deserialize, Serialize};

/// What the launcher does when the active estimator dies unplanned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Restart it (up to `max_restarts` times); the controller bridges the gap.
    OnFailure,
    /// Stop the pipeline.
    Never,
}

/// Estimator hot-swap: make-before-break with a shadow trial, and restart after a loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwapConfig {
    /// Consecutive agreeing shadow cycles before the controller switches. Default 100 (50 ms at
    /// 2 kHz): with the same parameters the restored estimator agrees from its first cycle (the
    /// difference is 0 to the bit on the simulated clock), and with changed ones the settled
    /// rule (a difference varying by at most `tolerance_nm` over the window) is judged over 50 ms,
    /// three time constants of the fastest observer shipped (L = 60 /s). Until issue 11 it was
    /// 200; half of a swap's duration was this window.
    pub shadow_cycles: u32,
    /// Agreement: |τ_m(new estimate) − τ_m(old estimate)| ≤ this (Nm), every shadow cycle.
    pub tolerance_nm: f64,
    /// Changed parameters: the new estimate has settled when that difference varies by at
    /// most `tolerance_nm` over the shadow window and stays within this bound (Nm).
    pub settled_bound_nm: f64,
    /// Whole swap (start, snapshot, shadow, switch) must finish within this (s), else rollback.
    pub timeout_s: f64,
    /// Scheduled swaps, seconds after the start (simulated seconds on the simulated clock).
    pub swap_at_s: Vec<f64>,
    /// `key = value` overrides for the scheduled swaps' new estimator (estimator keys only).
    pub set: Vec<String>,
    /// The binary the scheduled swaps start (default: the launcher's own `backdrive`).
    pub bin: Option<String>,
    /// Unplanned loss of the active estimator.
    pub restart: RestartPolicy,
    pub max_restarts: u32,
}

impl Default for SwapConfig {
    fn default() -> Self {
        SwapConfig {
            shadow_cycles: 100,
            tolerance_nm: 1e-3,
            settled_bound_nm: 1e-2,
            timeout_s: 5.0,
            swap_at_s: Vec::new(),
            set: Vec::new(),
            bin: None,
            restart: RestartPolicy::OnFailure,
            max_restarts: 3,
        }
    }
}

/// The launcher's supervision of the stage processes (heartbeats, see
/// `backdrive_rt::heartbeat`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisionConfig {
    /// Real time: a process whose cycle counter does not advance for this many periods is
    /// declared hung, named, killed and handled as a dead one (the estimator is restarted; any
    /// other stage stops the pipeline with the motor at zero). The same bound applies to an
    /// active estimator whose estimates are invalid while its input is valid. Default 200
    /// (100 ms at 2 kHz): well above this VM's ~10 ms host stalls, and the plant's amplifier
    /// watchdog (`plant.watchdog_cycles`) zeroes the motor long before.
    pub hang_cycles: u32,
    /// Simulated clock: a run in which no process advances for this long (wall-clock seconds)
    /// is stuck; the launcher names the stalled process, kills it and ends the run (exit 1).
    pub sim_progress_timeout_s: f64,
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        SupervisionConfig { hang_cycles: 200, sim_progress_timeout_s: 10.0 }
    }
}
