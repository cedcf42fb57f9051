//! Real-time set-up of a stage process, LinuxCNC/cyclictest style: prefault, `mlockall`,
//! CPU affinity, SCHED_FIFO, and `/dev/cpu_dma_latency` held at 0 for the process lifetime.
//!
//! Each step reports its own outcome; the caller decides (per `rt_policy`) whether a failure
//! is fatal ("strict") or a warning that stamps the run "untuned" ("warn").

use std::fs::File;
use std::io::Write;

/// What a stage asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtRequest {
    /// CPU to pin to.
    pub core: Option<usize>,
    /// SCHED_FIFO priority (1–99); `None` = stay SCHED_OTHER.
    pub priority: Option<i32>,
    /// Lock all current and future memory.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at 0.
    pub dma_latency_zero: bool,
    /// Bytes of stack to prefault.
    pub prefault_stack_bytes: usize,
    /// Lock pages as they are faulted in (`MCL_ONFAULT`) and fault the pool in by touching it,
    /// instead of populating every mapping in one `mlockall`: for a process started into a
    /// running pipeline (hot-swap, restart; `pipeline.join_lock`). On the development VM
    /// (non-preemptible kernel) the one populating `mlockall` of a starting estimator cost the
    /// running loop plant-observed misses (README, Measured); faulting page by page leaves the
    /// CPU to the real-time stages between faults.
    pub lock_on_fault: bool,
}

/// Why a real-time set-up step failed; the `Display` text is the reason recorded in
/// [`RtOutcome`] (and so in the stats and the report).
#[derive(Debug)]
pub enum RtSetupError {
    /// The requested CPU is not one of this host's `cpus`.
    NoSuchCore { core: usize, cpus: usize },
    /// `sched_setaffinity` refused.
    Affinity { error: std::io::Error },
    /// `sched_setscheduler(SCHED_FIFO, priority)` refused (typically EPERM).
    SchedFifo { priority: i32, error: std::io::Error },
    /// `mlockall` refused (typically EPERM or ENOMEM).
    Mlockall { error: std::io::Error },
    /// `/dev/cpu_dma_latency` could not be opened or written.
    DmaLatency { error: std::io::Error },
}

impl std::fmt::Display for RtSetupError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RtSetupError::NoSuchCore { core, cpus } => write!(f, "core {core} does not exist (this host has {cpus} CPUs)"),
            RtSetupError::Affinity { error } => write!(f, "sched_setaffinity: {error}"),
            RtSetupError::SchedFifo { priority, error } => write!(
                f,
                "sched_setscheduler(SCHED_FIFO, {priority}): {error} (needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority})"
            ),
            RtSetupError::Mlockall { error } => {
                write!(f, "mlockall: {error} (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)")
            }
            RtSetupError::DmaLatency { error } => write!(f, "/dev/cpu_dma_latency: {error}"),
        }
    }
}

impl std::error::Error for RtSetupError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            RtSetupError::NoSuchCore { .. } => None,
            RtSetupError::Affinity { error }
            | RtSetupError::SchedFifo { error, .. }
            | RtSetupError::Mlockall { error }
            | RtSetupError::DmaLatency { error } => Some(error),
        }
    }
}

/// One step's recorded outcome: `Ok(())`, `Err(reason)`, or not requested (`None`).
// String: the stats-JSON shape (`{"Err": "reason"}`) that the report and bench read back.
pub type StepOutcome = Option<Result<(), String>>;

/// Outcome of each set-up step: `Ok(())`, `Err(reason)`, or not requested (`None`).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RtOutcome {
    pub affinity: StepOutcome,
    pub sched_fifo: StepOutcome,
    pub mlockall: StepOutcome,
    pub dma_latency: StepOutcome,
}

/// The recorded form of a step's outcome.
fn recorded(r: Result<(), RtSetupError>) -> StepOutcome {
    Some(r.map_err(|e| e.to_string()))
}

impl RtOutcome {
    /// Each step by name, whether `rt_policy = "strict"` requires it, and its outcome.
    fn steps(&self) -> [(&'static str, bool, &StepOutcome); 4] {
        [
            ("affinity", true, &self.affinity),
            ("SCHED_FIFO", true, &self.sched_fifo),
            ("mlockall", true, &self.mlockall),
            // a latency hint, not a guarantee the loop depends on: only warned about
            ("cpu_dma_latency", false, &self.dma_latency),
        ]
    }
    fn failures_where(&self, keep: impl Fn(bool) -> bool) -> Vec<String> {
        self.steps()
            .into_iter()
            .filter(|(_, strict, _)| keep(*strict))
            .filter_map(|(name, _, r)| match r {
                Some(Err(e)) => Some(format!("{name}: {e}")),
                _ => None,
            })
            .collect()
    }
    /// The failures, as "step: reason".
    pub fn failures(&self) -> Vec<String> {
        self.failures_where(|_| true)
    }
    /// Failures of the steps `rt_policy = "strict"` requires (affinity, SCHED_FIFO, mlockall).
    pub fn strict_failures(&self) -> Vec<String> {
        self.failures_where(|strict| strict)
    }
}

/// Keeps `/dev/cpu_dma_latency` open (the constraint lasts as long as the file is open).
pub struct RtGuard {
    _dma: Option<File>,
}

/// Touches `bytes` of stack so the loop never faults on it (call before `mlockall`).
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(remaining: usize) {
        let mut buf = [0u8; CHUNK];
        // SAFETY: volatile write into a local buffer keeps it from being optimised away.
        unsafe { core::ptr::write_volatile(buf.as_mut_ptr(), 1) };
        if remaining > CHUNK {
            touch(remaining - CHUNK);
        }
        core::hint::black_box(&buf);
    }
    touch(bytes);
}

/// Pins the calling thread to `core`.
pub fn set_affinity(core: usize) -> Result<(), RtSetupError> {
    let n = backdrive_config::online_cpus();
    if core >= n {
        return Err(RtSetupError::NoSuchCore { core, cpus: n });
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        Ok(())
    } else {
        Err(RtSetupError::Affinity { error: std::io::Error::last_os_error() })
    }
}

/// Sets SCHED_FIFO at `priority` for the calling thread.
pub fn set_sched_fifo(priority: i32) -> Result<(), RtSetupError> {
    let p = libc::sched_param { sched_priority: priority };
    // SAFETY: valid sched_param; 0 = calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
        Ok(())
    } else {
        Err(RtSetupError::SchedFifo { priority, error: std::io::Error::last_os_error() })
    }
}

/// Back to SCHED_OTHER: a stage's exit work (stats files, port teardown) must not hold up the
/// real-time stages sharing its core (during a hot-swap the old estimator exits while its
/// successor runs at the same priority on the same core).
pub fn leave_realtime() {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid sched_param; 0 = calling thread. Failure leaves the policy as it was.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &p) };
}

/// Leaves the real-time path for the exit work: SCHED_OTHER ([`leave_realtime`]) and, when a
/// housekeeping CPU is named, onto it, so that the tear-down's kernel work (unmapping a locked
/// pool and shared memory: long non-preemptible stretches on a kernel without full
/// preemption) runs beside the real-time core, not on it (a hot-swap's old estimator exits
/// while its successor runs on the same core).
/// The CPU first, then the policy: a thread that turned SCHED_OTHER while still on the
/// real-time core could hold the chain off there in its next system call.
pub fn retire_to(housekeeping_core: Option<usize>) {
    if let Some(c) = housekeeping_core {
        let _ = set_affinity(c);
    }
    leave_realtime();
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
pub fn lock_memory() -> Result<(), RtSetupError> {
    lock_memory_with(0)
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE | extra)`.
fn lock_memory_with(extra: i32) -> Result<(), RtSetupError> {
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | extra) } == 0 {
        Ok(())
    } else {
        Err(RtSetupError::Mlockall { error: std::io::Error::last_os_error() })
    }
}

/// Bytes locked per system call by [`lock_on_fault_in_steps`].
const LOCK_STEP_BYTES: usize = 128 << 10;

/// What `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)` does, in short steps: future
/// mappings locked on fault (`mlockall(MCL_FUTURE | MCL_ONFAULT)`), then each current mapping
/// of `/proc/self/maps` by `mlock2(MLOCK_ONFAULT)`, 128 KiB per call (1 MiB steps still held the plant off for up to 288 µs). For a process started
/// into a running pipeline: the one `mlockall` walks every mapping in one system call (546 µs
/// for a joining estimator on the development VM, in ftrace) and, on a kernel without full
/// preemption, holds the housekeeping CPU's real-time task (the plant there) off for as long;
/// between two short calls it is preempted.
fn lock_on_fault_in_steps() -> Result<(), RtSetupError> {
    let err = || RtSetupError::Mlockall { error: std::io::Error::last_os_error() };
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_FUTURE | libc::MCL_ONFAULT) } != 0 {
        return Err(err());
    }
    let maps = std::fs::read_to_string("/proc/self/maps").map_err(|error| RtSetupError::Mlockall { error })?;
    for line in maps.lines() {
        // "start-end perms offset dev inode [path]"; the kernel's special mappings ([vvar],
        // [vsyscall]...) are not lockable and mlockall skips them too
        let mut f = line.split_whitespace();
        let (Some(range), path) = (f.next(), f.nth(4)) else { continue };
        if path.is_some_and(|p| p.starts_with('[') && p != "[heap]" && p != "[stack]") {
            continue;
        }
        let Some((a, b)) = range.split_once('-') else { continue };
        let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16)) else { continue };
        let mut at = a;
        while at < b {
            let len = (b - at).min(LOCK_STEP_BYTES);
            // SAFETY: a range of this process's own mapping, locked in place (no access).
            if unsafe { libc::mlock2(at as *const libc::c_void, len, libc::MLOCK_ONFAULT) } != 0 {
                let e = std::io::Error::last_os_error();
                // a mapping that went away meanwhile (ENOMEM) is not an error
                if e.raw_os_error() != Some(libc::ENOMEM) {
                    return Err(RtSetupError::Mlockall { error: e });
                }
            }
            at += len;
        }
    }
    Ok(())
}

/// Opens `/dev/cpu_dma_latency` and writes a 32-bit 0 (what cyclictest does by default).
pub fn hold_dma_latency_zero() -> Result<File, RtSetupError> {
    let dma = |error| RtSetupError::DmaLatency { error };
    let mut f = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency").map_err(dma)?;
    f.write_all(&0i32.to_ne_bytes()).map_err(dma)?;
    Ok(f)
}

/// Applies `req` to the calling thread, in the order: prefault, mlockall, affinity, SCHED_FIFO.
pub fn apply(req: &RtRequest) -> (RtGuard, RtOutcome) {
    let mut out = RtOutcome::default();
    if req.lock_on_fault {
        if req.lock_memory {
            out.mlockall = recorded(lock_on_fault_in_steps());
        }
        prefault_stack(req.prefault_stack_bytes);
        crate::alloc::prefault_pool_writable();
    } else {
        prefault_stack(req.prefault_stack_bytes);
        crate::alloc::prefault_pool();
        if req.lock_memory {
            out.mlockall = recorded(lock_memory());
        }
    }
    promote(req.core, req.priority, &mut out);
    let mut dma = None;
    if req.dma_latency_zero {
        match hold_dma_latency_zero() {
            Ok(f) => {
                dma = Some(f);
                out.dma_latency = Some(Ok(()));
            }
            Err(e) => out.dma_latency = recorded(Err(e)),
        }
    }
    (RtGuard { _dma: dma }, out)
}

/// Moves the calling thread to its real-time place, `core` and SCHED_FIFO `priority` (each when
/// given), recording both steps in `out`: the last step of a process that did its start-up on
/// the housekeeping CPU at SCHED_OTHER (`pipeline.join_startup = "housekeeping"`).
pub fn promote(core: Option<usize>, priority: Option<i32>, out: &mut RtOutcome) {
    if let Some(c) = core {
        out.affinity = recorded(set_affinity(c));
    }
    if let Some(p) = priority {
        out.sched_fifo = recorded(set_sched_fifo(p));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_core_that_does_not_exist_is_refused() {
        let e = set_affinity(100_000).unwrap_err();
        assert!(matches!(e, RtSetupError::NoSuchCore { core: 100_000, .. }), "{e:?}");
        assert!(e.to_string().contains("does not exist"), "{e}");
    }

    #[test]
    fn failures_are_named() {
        let o = RtOutcome {
            sched_fifo: Some(Err("EPERM".into())),
            dma_latency: Some(Err("ENOENT".into())),
            ..Default::default()
        };
        assert_eq!(o.failures().len(), 2);
        assert_eq!(o.strict_failures(), vec!["SCHED_FIFO: EPERM".to_string()]);
    }

    /// The stepwise lock locks what is resident now (the test's own pages) and what is
    /// faulted in later, like `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`.
    #[test]
    fn locking_in_steps_locks_current_and_future_pages() {
        let vm_lck_kb = || -> u64 {
            let s = std::fs::read_to_string("/proc/self/status").unwrap();
            let l = s.lines().find(|l| l.starts_with("VmLck:")).unwrap();
            l.split_whitespace().nth(1).unwrap().parse().unwrap()
        };
        if lock_on_fault_in_steps().is_err() {
            eprintln!("skipped: this host refuses mlock (no CAP_IPC_LOCK, small RLIMIT_MEMLOCK)");
            return;
        }
        let now = vm_lck_kb();
        assert!(now > 0, "resident pages are locked");
        let v = vec![1u8; 8 << 20]; // a new mapping, faulted in by the writes
        let later = vm_lck_kb();
        assert!(later >= now + 8 * 1024 - 64, "new pages are locked as they are faulted: {now} → {later} kB");
        drop(v);
        // SAFETY: plain syscall; the test process needs no locked memory afterwards.
        unsafe { libc::munlockall() };
    }

    #[test]
    fn prefault_does_not_crash() {
        prefault_stack(256 * 1024);
    }
}
