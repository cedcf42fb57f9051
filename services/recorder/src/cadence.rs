//! How much of the recording a recorder crash can lose: what it has buffered is handed to the
//! kernel (`write(2)`) every [`FLUSH_EVERY_NS`] of run time, and what the kernel has survives
//! the process's death (`kill -9`; no `fsync` is needed for that, only for a host crash).
//!
//! The cadence is counted in the run's own time, the plant truth's release times (k·P on the
//! simulated clock, T0 + k·P in real time), not the wall clock: on the simulated clock the
//! recorder process and the in-process runner cut `run.mcap` into the same chunks, so the two
//! files stay byte-identical. One `write(2)` of ~50 KB per 100 ms keeps the recorder off a
//! system call per row.

/// Run time between two hand-overs to the kernel: 100 ms, 200 cycles at the shipped 2 kHz.
/// A recorder killed with SIGKILL loses at most the rows of this much run time, plus what was
/// still queued for it (its truth queue, normally one 1 ms poll); `run.mcap` ends at its last
/// chunk, cut on the same cadence.
pub const FLUSH_EVERY_NS: u64 = 100_000_000;

/// Says when the rows written so far are due to go to the kernel.
#[derive(Debug, Default, Clone, Copy)]
pub struct FlushCadence {
    next_ns: Option<u64>,
}

impl FlushCadence {
    /// After writing the row released at `release_ns`: true when it is [`FLUSH_EVERY_NS`] or
    /// more after the first row or the last due one (fewer than that many ns of rows are
    /// ever held back). One compare; no clock read.
    #[inline]
    pub fn due(&mut self, release_ns: u64) -> bool {
        match self.next_ns {
            Some(next) if release_ns < next => false,
            Some(_) => {
                self.next_ns = Some(release_ns.saturating_add(FLUSH_EVERY_NS));
                true
            }
            None => {
                self.next_ns = Some(release_ns.saturating_add(FLUSH_EVERY_NS));
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At 2 kHz: the 200th row after the first is due, then every 200th; rows are never held
    /// back for 100 ms or more of run time.
    #[test]
    fn rows_are_due_every_100_ms_of_run_time() {
        let period_ns = 500_000;
        let mut c = FlushCadence::default();
        let due: Vec<u64> = (0..1000u64).filter(|k| c.due(7 + k * period_ns)).collect();
        assert_eq!(due, vec![200, 400, 600, 800]);
    }

    /// A jump in release time (a recorder starved of CPU catches up on a backlog; a gap) is
    /// due at once, and the cadence restarts from it.
    #[test]
    fn a_jump_is_due_at_once() {
        let mut c = FlushCadence::default();
        assert!(!c.due(0));
        assert!(c.due(FLUSH_EVERY_NS * 5));
        assert!(!c.due(FLUSH_EVERY_NS * 6 - 1));
        assert!(c.due(FLUSH_EVERY_NS * 6));
    }
}
