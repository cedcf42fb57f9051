//! [`RtBus`]: the real-time transport of the EtherCAT back-end (see `backend`'s module docs):
//! ethercrab's `tx_rx_task_io_uring` on a pinned SCHED_FIFO thread of its own, the cycle's
//! bounded wait for its frame in flight ([`RtBus::wait`]), the wake-up frame after a frame given
//! up, and the spare TX/RX thread that takes over once when the first one ends.

use crate::backend::{split, BackendError, STARTUP_STEP_S};
use backdrive_config::LaunchConfig;
use ethercrab::{MainDevice, PduRx, PduTx};
use std::future::Future;
use std::pin::pin;
use std::sync::Arc;
use std::task::{Context, Poll, Wake, Waker};
use std::time::Duration;

/// Unparks the cycle thread when ethercrab's receiver completes its frame.
struct Unpark(std::thread::Thread);

impl Wake for Unpark {
    fn wake(self: Arc<Self>) {
        self.0.unpark();
    }
    fn wake_by_ref(self: &Arc<Self>) {
        self.0.unpark();
    }
}

/// An EtherCAT frame without datagrams from the master's MAC (ethercrab's 10:10:10:10:10:10),
/// the wake-up frame: the SubDevice echoes it (source MAC with the locally-administered bit),
/// ethercrab ignores the echo (no payload), and its arrival completes the read that
/// `tx_rx_task_io_uring` is blocked in after a lost frame (ethercrab 0.7.1 waits in
/// `submit_and_wait` for every frame's read; until some frame arrives it sends nothing more).
pub const WAKE_UP_FRAME: [u8; 60] = {
    let mut f = [0u8; 60];
    let mut i = 0;
    while i < 6 {
        f[i] = 0xFF;
        f[6 + i] = 0x10;
        i += 1;
    }
    f[12] = 0x88;
    f[13] = 0xA4;
    f[15] = 0x10; // EtherCAT header: type 1 (PDUs), length 0
    f
};

/// A PDU loop kept in reserve: a MainDevice on a PDU storage of its own and a parked thread
/// that runs `tx_rx_task_io_uring` on it once told to. ethercrab's `PduTx`/`PduRx` are moved
/// into the io_uring task and dropped with it when it ends with an error, and a storage splits
/// only once, so a restart needs a second storage; the group's `tx_rx` takes the MainDevice as
/// an argument, so the cycle switches to the spare without re-initialising the segment (the
/// SubDevice keeps its addresses, mapping and state).
struct Spare {
    md: &'static MainDevice<'static>,
    go: Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Result<(), std::io::Error>>,
}

/// The real-time bus: `tx_rx_task_io_uring` on its own thread.
pub struct RtBus {
    pub(crate) waker: Waker,
    /// The cycle's frame, kept in flight across cycles (made when the group reaches OP).
    pub(crate) frame: Option<Box<dyn crate::in_flight::FrameSlot>>,
    /// When the last frame was queued (CLOCK_MONOTONIC ns): the spare's start waits for its
    /// give-up time ([`RtBus::alive`]).
    last_sent_ns: u64,
    pub(crate) io: Option<std::thread::JoinHandle<Result<(), std::io::Error>>>,
    pub(crate) interface: String,
    /// The second raw socket on the interface, for [`WAKE_UP_FRAME`] (opened at start-up).
    pub(crate) wake: ethercat_sim::wire::RawSocket,
    /// The TX/RX threads that ended, kept (not dropped in the cycle: a join handle's drop frees).
    pub(crate) ended: [Option<std::thread::JoinHandle<Result<(), std::io::Error>>>; 2],
    spare: Option<Spare>,
    /// The round trip of each exchange answered in time (queued → reply processed, ns).
    pub(crate) reply_ns: backdrive_rt::histo::Histo,
    /// Replies after `reply_budget_us` (come in a later cycle, not used), wake-up frames sent,
    /// TX/RX threads ended, spares started.
    pub late_replies: u64,
    pub wake_ups: u64,
    pub io_ended: u32,
    pub io_restarts: u32,
    /// A wake-up frame could not be sent (the socket's error; counted, not printed in the cycle).
    pub wake_errors: u64,
}

/// How a wait for the frame in flight ended ([`RtBus::wait`]).
pub(crate) enum Waited {
    /// Its reply (or ethercrab's error).
    Reply(crate::in_flight::Lrw),
    /// Not back by the cycle's budget: still in flight.
    Pending,
    /// Not back by its give-up time: dropped (lost).
    GaveUp,
}

impl RtBus {
    /// Polls the frame in flight until its reply, `until_ns` (the cycle's budget) or its
    /// give-up time (`give_up_ns` after its send, when it is dropped), whichever is first; the
    /// thread parks in between (woken by ethercrab's receiver). Without a frame in flight:
    /// `Reply(Err(Internal))`.
    pub(crate) fn wait(&mut self, until_ns: u64, give_up_ns: u64) -> Waited {
        let Some(slot) = self.frame.as_mut() else {
            return Waited::Reply(Err(ethercrab::error::Error::Internal));
        };
        let mut cx = Context::from_waker(&self.waker);
        let give_up_at = slot.sent_ns().saturating_add(give_up_ns);
        loop {
            if let Poll::Ready(r) = slot.poll(&mut cx) {
                return Waited::Reply(r);
            }
            let now = backdrive_rt::clock::now_ns();
            if now >= give_up_at {
                slot.abandon();
                return Waited::GaveUp;
            }
            if now >= until_ns {
                return Waited::Pending;
            }
            std::thread::park_timeout(Duration::from_nanos(until_ns.min(give_up_at) - now));
        }
    }

    pub(crate) fn in_flight(&self) -> bool {
        self.frame.as_ref().is_some_and(|f| f.in_flight())
    }

    /// Whether the TX/RX thread is running. If it ended, the bus is faulted for this cycle: the
    /// spare (if any is left) is started for the next ones, off the cycle (its thread opens the
    /// socket and the ring), and `md` switches to its MainDevice. The spare starts only once
    /// `give_up_ns` have passed since the last frame sent on the thread that ended: every raw
    /// socket on the interface sees every reply, and a late reply to one of those frames,
    /// taken by the spare's PDU loop, whose slots are indexed alike, would end the spare's task
    /// too (`InvalidIndex`); by then each such reply has come or counts as lost. Allocation-free:
    /// a flag, an unpark, handles moved, not dropped.
    pub(crate) fn alive(&mut self, md: &mut &'static MainDevice<'static>, give_up_ns: u64) -> bool {
        match &self.io {
            Some(t) if !t.is_finished() => return true,
            Some(_) => {
                self.io_ended += 1;
                // Its frame will never be answered (its slot is in the dead loop's storage).
                if let Some(f) = self.frame.as_mut() {
                    f.abandon();
                }
                let dead = self.io.take();
                if let Some(slot) = self.ended.iter_mut().find(|s| s.is_none()) {
                    *slot = dead;
                } else {
                    // More deaths than slots cannot happen (one spare); keep it anyway.
                    std::mem::forget(dead);
                }
            }
            None => {}
        }
        if self.spare.is_some() && backdrive_rt::clock::now_ns() >= self.last_sent_ns.saturating_add(give_up_ns) {
            if let Some(sp) = self.spare.take() {
                sp.go.store(true, std::sync::atomic::Ordering::Release);
                sp.thread.thread().unpark();
                *md = sp.md;
                self.io = Some(sp.thread);
                self.io_restarts += 1;
            }
        }
        false
    }

    /// Queues the cycle's frame on `md` (the group's outputs as packed) at `sent_ns`.
    pub(crate) fn send(&mut self, md: &'static MainDevice<'static>, sent_ns: u64) {
        if let Some(f) = self.frame.as_mut() {
            f.start(md, sent_ns);
            self.last_sent_ns = sent_ns;
        }
    }

    /// After a reply missed its deadline: the wake-up frame, so that ethercrab's task, blocked
    /// on the lost frame's read, sends the next cycle's frame.
    pub(crate) fn wake_up(&mut self) {
        self.wake_ups += 1;
        if self.wake.send(&WAKE_UP_FRAME).is_err() {
            self.wake_errors += 1;
        }
    }

    /// The frame round trip of the answered exchanges.
    pub fn reply_summary(&self) -> backdrive_rt::histo::Summary {
        self.reply_ns.summary()
    }

    /// Start-up step `step`: until ready, at most [`STARTUP_STEP_S`], failing at once if the
    /// io_uring thread ended (e.g. no CAP_NET_RAW for the raw socket).
    pub(crate) fn run_startup<F: Future>(&mut self, fut: F, step: &'static str) -> Result<F::Output, BackendError> {
        let mut fut = pin!(fut);
        let mut cx = Context::from_waker(&self.waker);
        let deadline = std::time::Instant::now() + Duration::from_secs(STARTUP_STEP_S);
        loop {
            if let Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
                return Ok(v);
            }
            if self.io.as_ref().is_some_and(|t| t.is_finished()) {
                let r = self.io.take().map(|t| t.join());
                let source = match r {
                    Some(Ok(Err(e))) => e,
                    _ => std::io::Error::other("the io_uring thread ended"),
                };
                return Err(BackendError::Io { interface: self.interface.clone(), source });
            }
            if std::time::Instant::now() >= deadline {
                return Err(BackendError::Stalled(step));
            }
            std::thread::park_timeout(Duration::from_millis(1));
        }
    }
}

/// Pins the calling thread to `core` and makes it SCHED_FIFO `priority` where allowed (a
/// warning otherwise).
fn place_io_thread(core: Option<usize>, priority: Option<i32>) {
    if let Some(c) = core {
        if let Err(e) = backdrive_rt::rtsetup::set_affinity(c) {
            backdrive_rt::elogln!("ethercat-io: not pinned to core {c}: {e}");
        }
    }
    if let Some(p) = priority {
        if let Err(e) = backdrive_rt::rtsetup::set_sched_fifo(p) {
            backdrive_rt::elogln!("ethercat-io: SCHED_FIFO {p} refused, running SCHED_OTHER: {e}");
        }
    }
}

/// Spawns `tx_rx_task_io_uring` on `interface`, pinned and SCHED_FIFO where allowed; opens the
/// wake-up frame's raw socket and parks a [`Spare`] TX/RX thread on a PDU loop of its own.
pub(crate) fn spawn_io(
    cfg: &LaunchConfig,
    interface: &str,
    tx: PduTx<'static>,
    rx: PduRx<'static>,
) -> Result<RtBus, BackendError> {
    let sc = &cfg.stages.plant;
    let (core, priority) = (sc.core, sc.priority.map(|p| (p + 1).min(99)));
    let io_err = |source| BackendError::Io { interface: interface.into(), source };
    let name = interface.to_string();
    let io = std::thread::Builder::new()
        .name("ethercat-io".into())
        .spawn(move || {
            place_io_thread(core, priority);
            ethercrab::std::tx_rx_task_io_uring(&name, tx, rx).map(|_| ())
        })
        .map_err(io_err)?;
    let wake = ethercat_sim::wire::RawSocket::open(interface)
        .map_err(|e| io_err(std::io::Error::other(format!("the wake-up frame's raw socket: {e}"))))?;
    let (stx, srx, smd) = split();
    let go = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (go2, name) = (go.clone(), interface.to_string());
    let thread = std::thread::Builder::new()
        .name("ethercat-io-spare".into())
        .spawn(move || {
            while !go2.load(std::sync::atomic::Ordering::Acquire) {
                std::thread::park();
            }
            place_io_thread(core, priority);
            ethercrab::std::tx_rx_task_io_uring(&name, stx, srx).map(|_| ())
        })
        .map_err(io_err)?;
    let waker = Waker::from(Arc::new(Unpark(std::thread::current())));
    Ok(RtBus {
        waker,
        frame: None,
        last_sent_ns: 0,
        io: Some(io),
        interface: interface.into(),
        wake,
        ended: [None, None],
        spare: Some(Spare { md: smd, go, thread }),
        reply_ns: backdrive_rt::histo::Histo::new(),
        late_replies: 0,
        wake_ups: 0,
        io_ended: 0,
        io_restarts: 0,
        wake_errors: 0,
    })
}
