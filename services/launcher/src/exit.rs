//! The launcher's exit codes, in one place (README "Exit codes"), and the mapping from a run's
//! verdict to its code.

pub const OK: i32 = 0;
/// A stage died or failed during the run.
pub const PIPELINE_FAILED: i32 = 1;
/// `launch.toml` (or the command line) is invalid.
pub const BAD_CONFIG: i32 = 2;
/// Refused to start: `rt_policy = "strict"` and the host is not real-time capable, or a
/// stage failed to start.
pub const REFUSED: i32 = 3;
/// The run reached its end but degraded: invalid sensor data, estimates or commands (the
/// motor went to its safe zero), an estimator restarted after a death or hang, or an
/// incomplete trace. The report's verdict says which.
pub const DEGRADED: i32 = 4;

/// The exit code a run's verdict calls for: OK and MISSES exit 0 (misses are figures, not
/// failures), DEGRADED 4, FAILED and INCOMPLETE 1.
pub fn of_verdict(class: backdrive_report::VerdictClass) -> i32 {
    use backdrive_report::VerdictClass as V;
    match class {
        V::Ok | V::Misses => OK,
        V::Degraded => DEGRADED,
        V::Failed | V::Incomplete => PIPELINE_FAILED,
    }
}

/// The exit code of a command whose pipeline run ended with exit `code` and no usable run
/// folder: that code, or PIPELINE_FAILED if the run itself exited 0.
pub fn of_failed_run(code: i32) -> i32 {
    if code == OK {
        PIPELINE_FAILED
    } else {
        code
    }
}
