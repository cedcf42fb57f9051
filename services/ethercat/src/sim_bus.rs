//! [`SimBus`]: the simulated clock's transport of the EtherCAT back-end (see `backend`'s
//! module docs): ethercrab's PDU loop wired to the drive emulator in the calling thread, no bus
//! thread, no sleep, no wall-clock wait.

use crate::backend::SimEmulator;
use ethercat_sim::MAX_FRAME;
use ethercrab::{PduRx, PduTx};
use std::future::Future;
use std::pin::pin;
use std::task::{Context, Poll, Waker};

/// The simulated clock's bus: ethercrab's PDU loop wired to the drive emulator in this thread.
pub struct SimBus {
    pub(crate) tx: PduTx<'static>,
    pub(crate) rx: PduRx<'static>,
    pub emu: SimEmulator,
    pub(crate) frame: [u8; MAX_FRAME],
    pub(crate) reply: [u8; MAX_FRAME],
}

impl SimBus {
    /// Hands every queued frame to the emulator and its reply back; (frames sent, replies).
    fn pump(&mut self) -> (u32, u32) {
        let (mut sent, mut replies) = (0, 0);
        while let Some(f) = self.tx.next_sendable_frame() {
            let mut n = 0;
            let buf = &mut self.frame;
            let ok = f
                .send_blocking(|b| {
                    buf[..b.len()].copy_from_slice(b);
                    n = b.len();
                    Ok(b.len())
                })
                .is_ok();
            if !ok {
                continue;
            }
            sent += 1;
            let m = self.emu.process(&self.frame[..n], &mut self.reply);
            if m > 0 && self.rx.receive_frame(&self.reply[..m]).is_ok() {
                replies += 1;
            }
        }
        (sent, replies)
    }

    /// A late reply held back by the emulator arrives now: after its cycle, ignored by
    /// ethercrab (its frame was given up).
    pub(crate) fn deliver_late(&mut self) {
        let l = self.emu.take_late(&mut self.reply);
        if l > 0 {
            let _ = self.rx.receive_frame(&self.reply[..l]);
        }
    }

    /// Polls `fut` to completion with a no-op waker, answering its frames. `cyclic`: a poll
    /// round with nothing to send and no reply means the frame was lost (None). Start-up
    /// (`cyclic` = false) also waits out ethercrab's own state-machine ticks (zero-length).
    pub(crate) fn run<F: Future>(&mut self, fut: F, cyclic: bool) -> Option<F::Output> {
        let mut fut = pin!(fut);
        let mut cx = Context::from_waker(Waker::noop());
        let mut idle_rounds = 0u64;
        loop {
            if let Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
                return Some(v);
            }
            let (sent, replies) = self.pump();
            if sent == 0 && replies == 0 {
                if cyclic {
                    return None;
                }
                idle_rounds += 1;
                if idle_rounds > 50_000_000 {
                    return None;
                }
                std::hint::spin_loop();
            }
        }
    }
}
