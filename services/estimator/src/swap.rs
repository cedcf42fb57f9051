//! The estimator's side of the hot-swap (make-before-break):
//!
//! 1. The new process (`--shadow`, generation g) publishes a [`SnapshotRequest`] every cycle
//!    until it has the active estimator's state; meanwhile its output is never valid
//!    (`AWAITING_SNAPSHOT`).
//! 2. Any estimator of a lower generation answers with an [`EstimatorSnapshot`] of its state
//!    after its current cycle c (fixed size, versioned).
//! 3. The new one restores it at its input of cycle c (it then publishes the snapshot's
//!    estimate) or c + 1 (it folds that input in); a later input means the state is too old,
//!    and it asks again. From then on it runs in shadow under generation g; the controller
//!    decides when to switch.
//!
//! The ports are created before the loop; a request or answer in the loop is one publish.

use backdrive_rt::ipc::{Ipc, IpcError, Pub, Qos, Sub};
use backdrive_types::{topic, EstimatorSnapshot, SnapshotRequest};

/// The four hot-swap ports every estimator has (any of them may later hand over).
pub struct SwapPorts {
    pub req_pub: Pub<SnapshotRequest>,
    pub req_sub: Sub<SnapshotRequest>,
    pub snap_pub: Pub<EstimatorSnapshot>,
    pub snap_sub: Sub<EstimatorSnapshot>,
}

impl SwapPorts {
    pub fn create(ipc: &Ipc) -> Result<SwapPorts, IpcError> {
        Ok(SwapPorts {
            req_pub: ipc.publisher(topic::SNAPSHOT_REQUEST, Qos::Control)?,
            req_sub: ipc.subscriber(topic::SNAPSHOT_REQUEST, Qos::Control)?,
            snap_pub: ipc.publisher(topic::SNAPSHOT, Qos::Control)?,
            snap_sub: ipc.subscriber(topic::SNAPSHOT, Qos::Control)?,
        })
    }

    pub fn update_connections(&self) {
        self.req_pub.update_connections();
        self.req_sub.update_connections();
        self.snap_pub.update_connections();
        self.snap_sub.update_connections();
    }

    /// The highest generation above `own` that asked for a snapshot since the last call.
    pub fn pending_request(&self, own: u32) -> Option<u32> {
        let mut want = None;
        self.req_sub.drain_each(|r| {
            let g = r.header.generation;
            if g > own && want.is_none_or(|w| g > w) {
                want = Some(g);
            }
        });
        want
    }

    /// The newest snapshot addressed to generation `own` since the last call.
    pub fn snapshot_for(&self, own: u32) -> Option<EstimatorSnapshot> {
        let mut best: Option<EstimatorSnapshot> = None;
        self.snap_sub.drain_each(|s| {
            if s.for_generation == own
                && s.header.generation < own
                && best.is_none_or(|b| s.header.cycle >= b.header.cycle)
            {
                best = Some(*s);
            }
        });
        best
    }
}

/// What to do with a snapshot of cycle `c` at an input of cycle `input_cycle`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RestoreAt {
    /// The input is cycle c: restore and publish the snapshot's estimate.
    SameCycle,
    /// The input is cycle c + 1: restore, then process the input.
    NextCycle,
    /// The input is older than c: keep the snapshot until the input catches up.
    Early,
    /// The input is past c + 1: the state is too old; ask again.
    TooOld,
}

pub fn restore_at(snapshot_cycle: u64, input_cycle: u64) -> RestoreAt {
    match input_cycle {
        k if k == snapshot_cycle => RestoreAt::SameCycle,
        k if k == snapshot_cycle + 1 => RestoreAt::NextCycle,
        k if k < snapshot_cycle => RestoreAt::Early,
        _ => RestoreAt::TooOld,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_snapshot_applies_at_its_cycle_or_the_next() {
        assert_eq!(restore_at(10, 10), RestoreAt::SameCycle);
        assert_eq!(restore_at(10, 11), RestoreAt::NextCycle);
        assert_eq!(restore_at(10, 9), RestoreAt::Early);
        assert_eq!(restore_at(10, 12), RestoreAt::TooOld);
    }
}
