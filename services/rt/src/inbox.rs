//! The input side of a stage as the stage's own code sees it: a queue of samples it takes
//! from ([`Inbox`]). In a process it is an iceoryx2 subscriber ([`crate::ipc::Sub`]); in the
//! in-process runner of the simulated clock it is a [`LocalInbox`], handed the upstream
//! stage's output directly. A stage's `take_input` is the same code over either.

use std::cell::{Cell, RefCell};

/// A queue of input samples (oldest first).
pub trait Inbox<T: Copy> {
    /// Drains the queue and returns the newest sample (by cycle number), if any.
    fn latest(&self) -> Option<T>;
    /// Drains the queue, handing every sample to `f` in arrival order.
    fn drain_each(&self, f: impl FnMut(&T));
    /// Takes the oldest queued sample.
    fn next(&self) -> Option<T>;
}

/// How many samples a [`LocalInbox`] holds: the lock-step delivers one per cycle and topic
/// (the estimator's applied command and its sensor sample), so a few slots are ample.
pub const LOCAL_INBOX_DEPTH: usize = 8;

/// An allocation-free, single-threaded FIFO of [`LOCAL_INBOX_DEPTH`] samples: the in-process
/// runner's stand-in for a subscriber. A push into a full inbox drops the oldest (as a
/// subscriber's queue does) and counts it.
pub struct LocalInbox<T: Copy + Default> {
    slots: RefCell<[T; LOCAL_INBOX_DEPTH]>,
    head: Cell<usize>,
    len: Cell<usize>,
    /// Samples dropped because the inbox was full.
    pub dropped: Cell<u64>,
}

impl<T: Copy + Default> Default for LocalInbox<T> {
    fn default() -> Self {
        LocalInbox {
            slots: RefCell::new([T::default(); LOCAL_INBOX_DEPTH]),
            head: Cell::new(0),
            len: Cell::new(0),
            dropped: Cell::new(0),
        }
    }
}

impl<T: Copy + Default> LocalInbox<T> {
    /// Queues `v` (the upstream stage's publish).
    pub fn push(&self, v: T) {
        if self.len.get() == LOCAL_INBOX_DEPTH {
            self.head.set((self.head.get() + 1) % LOCAL_INBOX_DEPTH);
            self.len.set(self.len.get() - 1);
            self.dropped.set(self.dropped.get() + 1);
        }
        let at = (self.head.get() + self.len.get()) % LOCAL_INBOX_DEPTH;
        self.slots.borrow_mut()[at] = v;
        self.len.set(self.len.get() + 1);
    }

    /// Queued samples.
    pub fn len(&self) -> usize {
        self.len.get()
    }

    /// Nothing queued.
    pub fn is_empty(&self) -> bool {
        self.len.get() == 0
    }

    fn pop(&self) -> Option<T> {
        if self.len.get() == 0 {
            return None;
        }
        let v = self.slots.borrow()[self.head.get()];
        self.head.set((self.head.get() + 1) % LOCAL_INBOX_DEPTH);
        self.len.set(self.len.get() - 1);
        Some(v)
    }
}

impl<T: Copy + Default + crate::ipc::Sample> Inbox<T> for LocalInbox<T> {
    fn latest(&self) -> Option<T> {
        let mut best: Option<T> = None;
        while let Some(v) = self.pop() {
            if best.is_none_or(|b| v.header().cycle >= b.header().cycle) {
                best = Some(v);
            }
        }
        best
    }

    fn drain_each(&self, mut f: impl FnMut(&T)) {
        while let Some(v) = self.pop() {
            f(&v);
        }
    }

    fn next(&self) -> Option<T> {
        self.pop()
    }
}

impl<T: crate::ipc::Sample> Inbox<T> for crate::ipc::Sub<T> {
    #[inline]
    fn latest(&self) -> Option<T> {
        crate::ipc::Sub::latest(self)
    }
    #[inline]
    fn drain_each(&self, f: impl FnMut(&T)) {
        crate::ipc::Sub::drain_each(self, f)
    }
    #[inline]
    fn next(&self) -> Option<T> {
        crate::ipc::Sub::next(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use backdrive_types::Command;

    fn cmd(k: u64) -> Command {
        let mut c = Command::default();
        c.header.cycle = k;
        c
    }

    #[test]
    fn a_local_inbox_is_a_fifo_that_drops_the_oldest_when_full() {
        let q = LocalInbox::<Command>::default();
        assert!(q.next().is_none());
        for k in 0..LOCAL_INBOX_DEPTH as u64 + 2 {
            q.push(cmd(k));
        }
        assert_eq!(q.dropped.get(), 2);
        assert_eq!(q.next().map(|c| c.header.cycle), Some(2), "the two oldest went");
        let mut seen = Vec::new();
        q.drain_each(|c| seen.push(c.header.cycle));
        assert_eq!(seen, (3..LOCAL_INBOX_DEPTH as u64 + 2).collect::<Vec<_>>());
        q.push(cmd(7));
        q.push(cmd(5));
        assert_eq!(q.latest().map(|c| c.header.cycle), Some(7), "newest by cycle, not arrival");
        assert!(q.is_empty());
    }
}
