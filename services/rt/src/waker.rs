//! The deadline thread of a stage that waits on a semaphore event.
//!
//! A semaphore's wait has no usable timeout (iceoryx2's `timed_wait` on it polls), so a stage
//! blocked in `blocking_wait` could wait for a dead upstream forever. Its [`DeadlineWaker`]
//! sleeps on the stage's own absolute schedule (`T0 + k·P + deadline`, `clock_nanosleep`) and,
//! if the stage has not finished cycle k by then, notifies the stage's input event with
//! [`EVENT_DEADLINE`]: the stage wakes, finds no sample and takes its deadline path (counts the
//! miss, publishes its safe output). Race-free: a notification sent before the stage blocks
//! stays pending in the semaphore. The same wake-up bounds a stop request (≤ one period).
//!
//! The thread is created, pinned to the stage's core at the stage's priority and connected
//! before the stage's loop; in its loop it only sleeps, loads an atomic and notifies (no
//! allocation, no lock).

use crate::clock::{now_ns, sleep_until_ns, Schedule};
use crate::ipc::{create_node, event_service, load_config, sem_event_name, IpcError, EVENT_DEADLINE};
use crate::sem_service::SemService;
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

/// Handle of a running deadline thread; stops it on drop.
pub struct DeadlineWaker {
    /// Last finished cycle + 1 (0: none yet).
    done: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
    /// The CPU the thread's iceoryx2 set-up ran on (the housekeeping CPU when one is named).
    pub setup_cpu: Option<u32>,
}

impl DeadlineWaker {
    /// Starts the thread for a stage named `node_name` waiting on `topic`, on `sched` (the
    /// stage's deadline phase), pinned to `core` at SCHED_FIFO `priority` when given. Its
    /// set-up and tear-down run at SCHED_OTHER on `housekeeping_core` (every CPU when `None`).
    /// Returns once its notifier exists.
    pub fn spawn(
        node_name: &str,
        iceoryx2_toml: &std::path::Path,
        topic: &str,
        sched: Schedule,
        (core, priority): (Option<usize>, Option<i32>),
        housekeeping_core: Option<usize>,
    ) -> Result<DeadlineWaker, IpcError> {
        let done = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel::<Result<Option<u32>, IpcError>>();
        let (d, st) = (done.clone(), stop.clone());
        let toml = iceoryx2_toml.to_path_buf();
        let name = format!("{node_name}-deadline");
        let topic = sem_event_name(topic);
        let handle = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || {
                // A thread inherits its creator's SCHED_FIFO priority and core: do the
                // iceoryx2 set-up (files, shared memory: milliseconds) as SCHED_OTHER on the
                // housekeeping CPU, so it never holds up the running chain (a candidate joins a
                // live loop). Not "any CPU": on a kernel without full preemption, a SCHED_OTHER
                // thread in a system call on the real-time core holds the chain off it (a
                // joining estimator's set-up did so for 490 µs, in ftrace, and the plant
                // missed).
                demote(housekeeping_core);
                // The node outlives the notifier (both dropped when the thread ends).
                let (_node, notifier) = match open_notifier(&name, &toml, &topic) {
                    Ok(n) => n,
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                let setup_cpu = crate::stats::current_cpu();
                pin_and_prioritise(core, priority);
                let _ = tx.send(Ok(setup_cpu));
                let mut k = sched.next_cycle_after(now_ns());
                while !st.load(Ordering::Relaxed) {
                    if sleep_until_ns(sched.release_ns(k)) == crate::clock::Sleep::Interrupted {
                        continue;
                    }
                    if d.load(Ordering::Acquire) <= k {
                        let _ = notifier.notify_with_custom_event_id(EventId::new(EVENT_DEADLINE));
                    }
                    k = (k + 1).max(sched.next_cycle_after(now_ns()));
                }
                demote(housekeeping_core); // the tear-down (removing the node's files) off the real-time path too
                drop(notifier);
            })
            .map_err(|e| IpcError::Setup { what: "deadline thread".into(), detail: e.to_string() })?;
        match rx.recv() {
            Ok(Ok(setup_cpu)) => Ok(DeadlineWaker { done, stop, handle: Some(handle), setup_cpu }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(IpcError::Setup { what: "deadline thread".into(), detail: "exited during start-up".into() }),
        }
    }

    /// The stage finished cycle `k` (its output is published): no deadline wake for it.
    #[inline]
    pub fn cycle_done(&self, k: u64) {
        self.done.store(k + 1, Ordering::Release);
    }
}

impl Drop for DeadlineWaker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn open_notifier(
    name: &str,
    toml: &std::path::Path,
    topic: &str,
) -> Result<(Node<SemService>, iceoryx2::port::notifier::Notifier<SemService>), IpcError> {
    let node = create_node::<SemService>(name, &load_config(toml)?)?;
    let notifier = event_service(&node, topic)?
        .notifier_builder()
        .create()
        .map_err(|e| IpcError::Setup { what: format!("notifier {topic}"), detail: format!("{e:?}") })?;
    Ok((node, notifier))
}

/// The calling thread to SCHED_OTHER, pinned to `housekeeping_core` (allowed on every CPU
/// when `None`). The CPU first, while the thread may still be SCHED_FIFO: a SCHED_OTHER thread
/// left on the real-time core even for one system call can hold the chain off there.
fn demote(housekeeping_core: Option<usize>) {
    // SAFETY: plain libc calls on the calling thread with valid arguments.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        match housekeeping_core {
            Some(c) => libc::CPU_SET(c, &mut set),
            None => {
                for c in 0..(libc::CPU_SETSIZE as usize).min(1024) {
                    libc::CPU_SET(c, &mut set);
                }
            }
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        let sp = libc::sched_param { sched_priority: 0 };
        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &sp);
    }
}

/// Pins the calling thread to `core` and sets SCHED_FIFO `priority` (best effort: the stage's
/// own set-up reports what the host refused).
fn pin_and_prioritise(core: Option<usize>, priority: Option<i32>) {
    // SAFETY: plain libc calls on the calling thread with valid arguments.
    unsafe {
        if let Some(c) = core {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(c, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        }
        if let Some(p) = priority {
            let sp = libc::sched_param { sched_priority: p };
            libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &sp);
        }
    }
}
