//! [`InFlight`]: the real-time cycle's process-data frame, kept across cycles until its reply
//! or its give-up time, so that no cycle waits beyond its reply budget for it.
//!
//! ethercrab's `SubDeviceGroup::tx_rx` is a future that owns the frame: dropping it before the
//! reply releases the frame's slot, and a reply that still comes for a released slot ends
//! ethercrab 0.7.1's io_uring task (`Pdu(InvalidIndex)`). A cycle that must not wait past its
//! budget, on a segment or host that may stall for milliseconds, therefore keeps the future
//! instead of dropping it: the next cycles poll it again (without sending, since the future
//! holds the process image's lock while it is pending), and only a frame not back by
//! `hardware.ethercat.reply_give_up_us` is dropped, i.e. lost.
//!
//! The future's type is ethercrab's unnameable `async fn` type, so the slot is generic over it
//! and the back-end keeps it as a `Box<dyn FrameSlot>` made once at start-up: the cycle
//! allocates nothing (the future lives inside the slot; starting a frame writes it in place).

use ethercrab::error::Error;
use ethercrab::MainDevice;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

/// A frame's outcome: its working counter, or ethercrab's error.
pub type Lrw = Result<u16, Error>;

/// The cycle's one frame in flight (see the module docs).
pub trait FrameSlot {
    /// A frame is out, not yet answered or given up.
    fn in_flight(&self) -> bool;
    /// When the frame in flight was queued (CLOCK_MONOTONIC ns).
    fn sent_ns(&self) -> u64;
    /// Queues a new frame on `md` with the group's outputs as they are now; a frame still in
    /// flight is given up first.
    fn start(&mut self, md: &'static MainDevice<'static>, sent_ns: u64);
    /// Polls the frame in flight; ready (and the slot empty) once its reply is processed.
    /// Without a frame: `Err(Error::Internal)`.
    fn poll(&mut self, cx: &mut Context<'_>) -> Poll<Lrw>;
    /// Gives the frame in flight up (its future dropped: ethercrab releases the slot).
    fn abandon(&mut self);
}

/// A [`FrameSlot`] for the futures `make` returns (one per frame).
pub struct InFlight<F, M> {
    make: M,
    fut: Option<F>,
    sent_ns: u64,
}

impl<F, M> InFlight<F, M>
where
    M: FnMut(&'static MainDevice<'static>) -> F,
    F: Future<Output = Lrw>,
{
    /// The slot, boxed (its address must not change while a future is pinned in it).
    pub fn boxed(make: M) -> Box<Self> {
        Box::new(InFlight { make, fut: None, sent_ns: 0 })
    }
}

impl<F, M> FrameSlot for InFlight<F, M>
where
    M: FnMut(&'static MainDevice<'static>) -> F,
    F: Future<Output = Lrw>,
{
    fn in_flight(&self) -> bool {
        self.fut.is_some()
    }

    fn sent_ns(&self) -> u64 {
        self.sent_ns
    }

    fn start(&mut self, md: &'static MainDevice<'static>, sent_ns: u64) {
        self.abandon();
        self.fut = Some((self.make)(md));
        self.sent_ns = sent_ns;
    }

    fn poll(&mut self, cx: &mut Context<'_>) -> Poll<Lrw> {
        let Some(f) = self.fut.as_mut() else {
            return Poll::Ready(Err(Error::Internal));
        };
        // SAFETY: the slot is only ever used behind the `Box` of `boxed` (its address is fixed),
        // and `fut` is never moved while `Some`: it is polled in place and ends by being
        // dropped in place (`abandon`, or below once ready).
        let r = unsafe { Pin::new_unchecked(f) }.poll(cx);
        if r.is_ready() {
            self.fut = None;
        }
        r
    }

    fn abandon(&mut self) {
        self.fut = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;
    use std::task::Waker;

    /// A future ready on its `n`-th poll with working counter 3, counting its drops.
    struct After {
        polls_left: u32,
        dropped: Rc<Cell<u32>>,
    }
    impl Future for After {
        type Output = Lrw;
        fn poll(mut self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Lrw> {
            self.polls_left -= 1;
            if self.polls_left == 0 {
                Poll::Ready(Ok(3))
            } else {
                Poll::Pending
            }
        }
    }
    impl Drop for After {
        fn drop(&mut self) {
            self.dropped.set(self.dropped.get() + 1);
        }
    }

    fn md() -> &'static MainDevice<'static> {
        use ethercrab::{MainDeviceConfig, PduStorage, Timeouts};
        static STORAGE: PduStorage<2, { PduStorage::element_size(64) }> = PduStorage::new();
        static MD: std::sync::OnceLock<MainDevice<'static>> = std::sync::OnceLock::new();
        MD.get_or_init(|| {
            let (_tx, _rx, pdu_loop) = STORAGE.try_split().expect("splits once");
            MainDevice::new(pdu_loop, Timeouts::default(), MainDeviceConfig::default())
        })
    }

    /// The frame is kept across polls until ready (not dropped by a poll that is pending),
    /// empties the slot when ready, and a new start or `abandon` drops a pending one.
    #[test]
    fn a_pending_frame_is_kept_until_its_reply_or_abandoned() {
        let dropped = Rc::new(Cell::new(0));
        let d = dropped.clone();
        let mut slot = InFlight::boxed(move |_md| After { polls_left: 3, dropped: d.clone() });
        let mut cx = Context::from_waker(Waker::noop());
        assert!(!slot.in_flight());
        assert!(matches!(slot.poll(&mut cx), Poll::Ready(Err(Error::Internal))), "no frame: an error");
        slot.start(md(), 42);
        assert_eq!((slot.in_flight(), slot.sent_ns()), (true, 42));
        assert!(slot.poll(&mut cx).is_pending());
        assert!(slot.poll(&mut cx).is_pending());
        assert_eq!(dropped.get(), 0, "a pending frame is kept");
        assert!(matches!(slot.poll(&mut cx), Poll::Ready(Ok(3))));
        assert!(!slot.in_flight());
        assert_eq!(dropped.get(), 1);
        slot.start(md(), 50);
        assert!(slot.poll(&mut cx).is_pending());
        slot.start(md(), 60);
        assert_eq!(dropped.get(), 2, "a new start gives the pending frame up");
        slot.abandon();
        assert_eq!((dropped.get(), slot.in_flight()), (3, false));
    }
}
