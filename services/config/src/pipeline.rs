//! `[pipeline]` (period, clock, triggers, transports, run folders) and `[stages.*]` (the
//! scheduling of each process).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// CLOCK_MONOTONIC absolute deadlines.
    Realtime,
    /// The plant drives time: lock-step, deterministic, as fast as the processes allow.
    Sim,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RtPolicy {
    /// Run anyway when SCHED_FIFO, mlockall or affinity fail or the kernel is not RT; the
    /// report is stamped "untuned".
    Warn,
    /// Refuse to start in those cases.
    Strict,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    /// The stage's own absolute schedule at its phase offset; reads the newest input.
    Time,
    /// Woken by the upstream stage's iceoryx2 event, or at the latest by its own timer at its
    /// deadline (`phase_us`): then it counts the miss and publishes its safe output.
    Event,
    /// A bounded busy-poll on the upstream sample until the stage's deadline (`phase_us`), for
    /// a stage alone on an isolated core. Refused on a core shared with another process.
    Spin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pipeline {
    /// Control period (µs). 500 = 2 kHz (both papers).
    pub period_us: u64,
    pub clock: ClockMode,
    /// Run length (s) when `--duration` is not given.
    pub duration_s: f64,
    pub rt_policy: RtPolicy,
    /// Default trigger of the estimator, controller and actuator-writer.
    pub trigger: Trigger,
    /// Where run folders go when `--out` is not given.
    pub out_dir: String,
    /// Root of the per-run iceoryx2 folders.
    pub ipc_root: String,
    /// How a process started into a running pipeline (hot-swap, restart) locks its memory.
    pub join_lock: JoinLock,
    /// Where a process started into a running pipeline does its start-up.
    pub join_startup: JoinStartup,
    /// When the running stages connect to the ports of a hot-swap candidate.
    pub join_connect: JoinConnect,
    /// The loop's actuation delay (µs): sensor sample → command applied to the motor. The
    /// simulated clock applies every command exactly this long after its sample; the stability
    /// check and the friction observer's applied-torque model assume it; a real-time run
    /// measures the true delay and warns when its p99 exceeds this. Default 50 µs: the event
    /// chain's sensor→actuator p99 on a tuned host (~30 µs) plus `plant.drive_latency_us`.
    pub actuation_delay_us: u64,
    /// How the control topics' consumers are woken (both clocks).
    pub event_transport: EventTransport,
    /// How a simulated-clock run is executed: the real processes in lock-step (the reference
    /// the end-to-end tests use) or the same stages in one process (`backdrive launch --sim
    /// --in-process`; scenarios, calibration and identification use it unless `--processes`).
    pub runner: Runner,
    /// Write `run.mcap` (the recorder and the in-process runner). Its writer thread costs
    /// about 6 µs of CPU per cycle (release build): more than the in-process runner's loop, so
    /// a sweep may turn it off; `backdrive replay` then reads `inputs.csv`.
    pub mcap: bool,
}

/// How a simulated-clock run is executed (`pipeline.runner`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Runner {
    /// The six processes over iceoryx2, in lock-step with the plant.
    #[default]
    Processes,
    /// The same stage types, `cycle` code and plant in one process and one thread, in the same
    /// order, with no IPC: the same `trace.csv`, at hundreds of simulated seconds per second.
    /// Simulated clock only; no hot-swaps and no process-ending fault injection.
    InProcess,
}

/// The wake-up mechanism of a control topic's event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EventTransport {
    /// A process-shared semaphore (futex) in shared memory (`SemaphoreShmCountingBitSet`):
    /// fewer system calls per hop (`bench/transport`). Its wait has no timeout, so each
    /// waiting stage runs a deadline thread that notifies it at its deadline.
    #[default]
    Semaphore,
    /// iceoryx2's default: a Unix datagram socket, waited on with `ppoll` and the deadline.
    Socket,
}

/// Memory locking of a process that joins a running pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JoinLock {
    /// `mlockall(… | MCL_ONFAULT)` and the pool touched page by page: many short page faults
    /// instead of one long populating system call while the loop runs.
    #[default]
    OnFault,
    /// One populating `mlockall(MCL_CURRENT | MCL_FUTURE)`, as at the pipeline's start.
    Populate,
}

/// Where a process started into a running pipeline (hot-swap candidate, restart) does its
/// start-up: exec, loading, prefault, locking, creating and connecting its ports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JoinStartup {
    /// On the housekeeping CPU (`stages.recorder.core`, the pipeline's SCHED_OTHER core; any
    /// CPU if it has none) at SCHED_OTHER, from the exec on; it moves to its configured core
    /// and priority at a cycle boundary, once its ports are connected, just before its first
    /// cycle.
    #[default]
    Housekeeping,
    /// Where the launcher runs (in real time the launcher pins itself to the housekeeping CPU
    /// once the pipeline runs) at SCHED_OTHER until its memory is locked, then on its
    /// configured core and priority for the rest (connecting its ports there).
    Direct,
}

/// When the running stages connect to the ports a hot-swap candidate creates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JoinConnect {
    /// In the first send or receive that meets the new port (iceoryx2's own discovery):
    /// inside a peer's cycle, once per port.
    InCycle,
    /// In a connection slot after each cycle's output (0.5 P into the period: an extra timed
    /// wake of every stage in the cycles while the joining process creates its ports), with
    /// the candidate creating one port per cycle early in it: the set-up leaves the cycle.
    #[default]
    Slot,
}

/// The longest a held (controller) or stale (actuator-writer) command may drive the motor
/// without a fresh input (µs).
pub const MAX_HOLD_US: u64 = 100_000;

/// The default `pipeline.ipc_root`: a runtime directory of the user, never a fixed shared
/// path, on a RAM file system where there is one. The candidates, in order:
/// `$XDG_RUNTIME_DIR/backdrive` when `XDG_RUNTIME_DIR` names a directory owned by us (and the
/// result fits [`MAX_IPC_ROOT_BYTES`]), `/run/backdrive` for root, `/dev/shm/backdrive-<uid>`,
/// `/tmp/backdrive-<uid>`. The first whose parent is a tmpfs or ramfs is taken; when none is,
/// the first candidate (as before: `/dev/shm` is skipped).
///
/// Why RAM: iceoryx2 creates, fsyncs and removes a few files under the root for every node and
/// port, and a hot-swap's candidate creates dozens. On a disk (the development VM's `/run` is
/// ext4) that is journal commits and block I/O inside the swap: a joining estimator took
/// 37–38 ms to be ready with the root on ext4 and 24–28 ms on tmpfs (`bench/swap`, idle), and
/// the fsyncs and writes held the plant's CPU off for up to 250 µs (ftrace).
///
/// The launcher creates it 0700 and refuses it unless it is a real directory owned by us that
/// no one else can enter (`runfolder::prepare_ipc_root`).
pub fn default_ipc_root() -> String {
    use std::os::unix::fs::MetadataExt;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    let xdg = std::env::var_os("XDG_RUNTIME_DIR").map(std::path::PathBuf::from);
    let dir_owner = |d: &std::path::Path| std::fs::symlink_metadata(d).ok().filter(|m| m.is_dir()).map(|m| m.uid());
    select_ipc_root(uid, xdg.as_deref(), dir_owner, is_ram_fs)
}

/// The selection of [`default_ipc_root`] as a function of its inputs: the effective uid, the
/// value of `XDG_RUNTIME_DIR`, the owner of a path when it is a directory (not following a
/// symbolic link), and whether a folder is on a RAM file system.
pub(crate) fn select_ipc_root(
    uid: u32,
    xdg_runtime_dir: Option<&std::path::Path>,
    dir_owner: impl Fn(&std::path::Path) -> Option<u32>,
    is_ram: impl Fn(&std::path::Path) -> bool,
) -> String {
    let mut candidates: Vec<(String, bool)> = Vec::new(); // (root, used when no parent is RAM)
    if let Some(xdg) = xdg_runtime_dir {
        let ours = dir_owner(xdg) == Some(uid);
        let root = xdg.join("backdrive").display().to_string();
        if ours && xdg.is_absolute() && root.len() <= MAX_IPC_ROOT_BYTES {
            candidates.push((root, true));
        }
    }
    if uid == 0 {
        candidates.push(("/run/backdrive".into(), true));
    }
    candidates.push((format!("/dev/shm/backdrive-{uid}"), false));
    candidates.push((format!("/tmp/backdrive-{uid}"), true));
    let on_ram = |root: &str| std::path::Path::new(root).parent().is_some_and(&is_ram);
    if let Some((r, _)) = candidates.iter().find(|(r, _)| on_ram(r)) {
        return r.clone();
    }
    candidates.into_iter().find(|(_, fallback)| *fallback).map(|(r, _)| r).unwrap_or_default()
}

/// Whether `dir` is on a RAM file system (tmpfs or ramfs): `statfs`'s file system type.
pub fn is_ram_fs(dir: &std::path::Path) -> bool {
    const TMPFS_MAGIC: i64 = 0x0102_1994;
    const RAMFS_MAGIC: i64 = 0x8584_58f6;
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()) else { return false };
    // SAFETY: a NUL-terminated path and a zeroed statfs the call fills in.
    let mut st: libc::statfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statfs(c.as_ptr(), &mut st) } != 0 {
        return false;
    }
    matches!(st.f_type as i64, TMPFS_MAGIC | RAMFS_MAGIC)
}

impl Default for Pipeline {
    fn default() -> Self {
        Pipeline {
            period_us: 500,
            clock: ClockMode::Realtime,
            duration_s: 10.0,
            rt_policy: RtPolicy::Warn,
            trigger: Trigger::Event,
            out_dir: "runs".into(),
            ipc_root: default_ipc_root(),
            join_lock: JoinLock::OnFault,
            join_startup: JoinStartup::Housekeeping,
            join_connect: JoinConnect::Slot,
            actuation_delay_us: 50,
            event_transport: EventTransport::default(),
            runner: Runner::default(),
            mcap: true,
        }
    }
}

/// Scheduling of one process.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// CPU to pin to.
    pub core: Option<usize>,
    /// SCHED_FIFO priority 1–99; absent = SCHED_OTHER.
    pub priority: Option<i32>,
    /// Offset within the period (µs). Time trigger: the release phase (defaults 0/100/200/300
    /// along the chain). Event and spin triggers: the deadline by which the upstream sample must
    /// have come; past it the stage wakes on its own timer, counts the miss and publishes its
    /// safe output (defaults: estimator 250, controller 300, actuator-writer 350). The plant has
    /// no phase: its deadline is `plant.deadline_us`.
    pub phase_us: Option<u64>,
    /// Overrides `pipeline.trigger` (estimator, controller, actuator-writer only).
    pub trigger: Option<Trigger>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stages {
    pub plant: StageConfig,
    #[serde(rename = "sensor-reader")]
    pub sensor_reader: StageConfig,
    pub estimator: StageConfig,
    pub controller: StageConfig,
    #[serde(rename = "actuator-writer")]
    pub actuator_writer: StageConfig,
    pub recorder: StageConfig,
}

impl Stages {
    pub fn get(&self, id: backdrive_types::StageId) -> &StageConfig {
        use backdrive_types::StageId::*;
        match id {
            Plant => &self.plant,
            SensorReader => &self.sensor_reader,
            Estimator => &self.estimator,
            Controller => &self.controller,
            ActuatorWriter => &self.actuator_writer,
            Recorder => &self.recorder,
        }
    }
}

/// Longest `pipeline.ipc_root`: under it go `<run-id>/iox2/<prefix><hash>.event` sockets (73
/// bytes more), and a Unix socket path has 108 bytes.
pub const MAX_IPC_ROOT_BYTES: usize = 32;
