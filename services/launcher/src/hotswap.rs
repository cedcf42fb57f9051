//! The launcher's side of the estimator hot-swap and of the restart after an unplanned loss.
//!
//! Make-before-break, driven from the supervision loop (never blocking it for longer than a
//! process start):
//!
//! 1. **Start** the new estimator, generation g = newest + 1, with `--shadow` (and the swap's
//!    `--set` overrides), pinned and prioritised per `[stages.estimator]`; it joins the
//!    running schedule at its next release.
//! 2. **Trial**: tell the controller (`SwapControl`) that g is on trial. The new estimator
//!    fetches the active one's snapshot and runs in shadow; the controller compares and
//!    switches at a cycle boundary after `swap.shadow_cycles` agreeing cycles (`SwapStatus`).
//! 3. **Break**: once the controller runs on g, the old estimator gets SIGTERM and exits
//!    cleanly (SIGKILL after a grace period).
//!
//! **Rollback** (the old one stays active, the new one is stopped, the reason is reported):
//! the new process crashes or fails to start, produces invalid or NaN estimates, disagrees
//! beyond the tolerance for as many cycles as the window needs agreeing ones, or the swap
//! does not finish within `swap.timeout_s`.
//!
//! **Unplanned loss** of the active estimator: the controller notices in the same cycle (no
//! fresh estimate), holds, then goes safe; the launcher cleans the dead node's resources,
//! starts generation g + 1 (no snapshot to take over: it starts from scratch) and names it
//! for adoption; the controller takes its first valid estimate. Per `swap.restart`.

use crate::supervisor::Pipeline;
use backdrive_config::{LaunchConfig, RestartPolicy, SetOrigin};
use backdrive_rt::child::{StageArgs, FIRST_GENERATION};
use backdrive_rt::ipc::{Ipc, IpcError, Pub, Qos, StatusReader};
use backdrive_types::{topic, StageId, SwapControl, SwapStatus};
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A requested swap: from `backdrive swap` (with the connection to answer on) or scheduled.
pub struct SwapRequest {
    pub bin: Option<PathBuf>,
    pub sets: Vec<String>,
    /// Where the outcome goes (one JSON line): the control socket's connection for a
    /// `backdrive swap` request, none for a scheduled swap.
    pub reply: Option<Box<dyn std::io::Write + Send>>,
    /// From `launch.toml`'s `[swap]` (the owner's file): may use the test hooks and
    /// `stages.estimator.*`; a client request (`false`) may not.
    pub scheduled: bool,
}

/// Why a `--bin` (or `swap.bin`) is refused ([`check_bin`]); the message starts with
/// `--bin <path>: `.
#[derive(Debug)]
pub enum BinError {
    NotAbsolute {
        bin: PathBuf,
    },
    /// Canonicalising or reading the file's metadata failed.
    Io {
        bin: PathBuf,
        source: std::io::Error,
    },
    NotAFile {
        bin: PathBuf,
    },
    NotExecutable {
        bin: PathBuf,
    },
    UntrustedOwner {
        bin: PathBuf,
        uid: u32,
        me: u32,
    },
    Writable {
        bin: PathBuf,
        mode: u32,
    },
    /// Reading its folder's metadata failed.
    FolderIo {
        bin: PathBuf,
        source: std::io::Error,
    },
    /// Its folder lets other users replace it.
    UnsafeFolder {
        bin: PathBuf,
        dir: PathBuf,
        uid: u32,
        mode: u32,
    },
}

impl std::fmt::Display for BinError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use BinError as E;
        let (E::NotAbsolute { bin }
        | E::Io { bin, .. }
        | E::NotAFile { bin }
        | E::NotExecutable { bin }
        | E::UntrustedOwner { bin, .. }
        | E::Writable { bin, .. }
        | E::FolderIo { bin, .. }
        | E::UnsafeFolder { bin, .. }) = self;
        write!(f, "--bin {}: ", bin.display())?;
        match self {
            E::NotAbsolute { .. } => write!(f, "must be an absolute path (a bare name is not looked up in PATH)"),
            E::Io { source, .. } => write!(f, "{source}"),
            E::NotAFile { .. } => write!(f, "not a regular file"),
            E::NotExecutable { .. } => write!(f, "not executable"),
            E::UntrustedOwner { uid, me, .. } => write!(f, "owned by uid {uid}, not by root or this user (uid {me})"),
            E::Writable { mode, .. } => write!(f, "group- or world-writable (mode {mode:04o})"),
            E::FolderIo { source, .. } => write!(f, "its folder: {source}"),
            E::UnsafeFolder { dir, uid, mode, .. } => {
                write!(f, "its folder {} (uid {uid}, mode {mode:04o}) lets other users replace it", dir.display())
            }
        }
    }
}

impl std::error::Error for BinError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            BinError::Io { source, .. } | BinError::FolderIo { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Checks a `--bin` (or `swap.bin`) before anything is started from it: an absolute path to
/// a regular, executable file that only root or we can change (owned by root or our
/// effective uid, not group- or world-writable, in a folder that is not group- or
/// world-writable either). Returns the canonical path to start.
pub fn check_bin(bin: &Path) -> Result<PathBuf, BinError> {
    use std::os::unix::fs::MetadataExt;
    let b = || bin.to_path_buf();
    if !bin.is_absolute() {
        return Err(BinError::NotAbsolute { bin: b() });
    }
    let real = bin.canonicalize().map_err(|source| BinError::Io { bin: b(), source })?;
    let m = std::fs::metadata(&real).map_err(|source| BinError::Io { bin: b(), source })?;
    if !m.is_file() {
        return Err(BinError::NotAFile { bin: b() });
    }
    if m.mode() & 0o111 == 0 {
        return Err(BinError::NotExecutable { bin: b() });
    }
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let trusted = |uid: u32| uid == 0 || uid == me;
    if !trusted(m.uid()) {
        return Err(BinError::UntrustedOwner { bin: b(), uid: m.uid(), me });
    }
    if m.mode() & 0o022 != 0 {
        return Err(BinError::Writable { bin: b(), mode: m.mode() & 0o7777 });
    }
    if let Some(dir) = real.parent() {
        let d = std::fs::metadata(dir).map_err(|source| BinError::FolderIo { bin: b(), source })?;
        if d.mode() & 0o022 != 0 || !trusted(d.uid()) {
            return Err(BinError::UnsafeFolder {
                bin: b(),
                dir: dir.to_path_buf(),
                uid: d.uid(),
                mode: d.mode() & 0o7777,
            });
        }
    }
    Ok(real)
}

/// A client's `--set` key it may not set ([`check_client_sets`]).
pub type ClientSetError = backdrive_config::KeyRefusal;

/// Checks a client's `--set` keys as a user's ([`backdrive_config::check_set_key`]): plain
/// `estimator.*` parameters only, never a test hook.
pub fn check_client_sets(sets: &[String]) -> Result<(), ClientSetError> {
    backdrive_config::check_sets(sets, SetOrigin::User)
}

/// The largest offset map a client may name (bytes); real ones are a few KiB.
const MAX_CLIENT_MAP_BYTES: u64 = 1 << 20;

/// Why a client's `estimator.offset_map` is refused ([`check_client_offset_map`]): the kind
/// of failure only, never the file's text.
#[derive(Debug)]
pub enum OffsetMapError {
    /// Reading it failed (the io error's kind only).
    Unreadable {
        kind: std::io::ErrorKind,
    },
    NotAFile,
    TooLarge,
    /// It does not parse as a map for `joint` (the parse error went to the launcher's log).
    NotAMap {
        joint: String,
    },
}

impl std::fmt::Display for OffsetMapError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        const CANNOT: &str = "cannot read the offset map given in estimator.offset_map";
        match self {
            OffsetMapError::Unreadable { kind } => write!(f, "{CANNOT}: {kind}"),
            OffsetMapError::NotAFile => write!(f, "{CANNOT}: not a regular file"),
            OffsetMapError::TooLarge => write!(f, "{CANNOT}: larger than {MAX_CLIENT_MAP_BYTES} bytes"),
            OffsetMapError::NotAMap { joint } => write!(
                f,
                "the file given in estimator.offset_map is not a torque-offset map for joint `{joint}` (details in \
                 the launcher's log)"
            ),
        }
    }
}

impl std::error::Error for OffsetMapError {}

/// Opens and parses a client's `estimator.offset_map` in the launcher, so that a failure is
/// answered with the key and the kind of error, never with the file's text (a parse error
/// of the estimator quotes the file's lines; it goes to the launcher's log only). Only a
/// regular file of at most [`MAX_CLIENT_MAP_BYTES`] is read: a FIFO or a device would block
/// the supervision loop, which runs this.
fn check_client_offset_map(cfg: &LaunchConfig) -> Result<(), OffsetMapError> {
    use backdrive_config::InputFileError;
    let Some(path) = &cfg.estimator.offset_map else { return Ok(()) };
    // The one opener of user-named files: never blocks in the open (a FIFO), fstat's the
    // descriptor it reads.
    let text = backdrive_config::read_regular_at_most(Path::new(path), MAX_CLIENT_MAP_BYTES).map_err(|e| {
        match InputFileError::of(&e) {
            Some(InputFileError::NotRegular { .. }) => OffsetMapError::NotAFile,
            Some(InputFileError::TooLarge { .. }) => OffsetMapError::TooLarge,
            None => OffsetMapError::Unreadable { kind: e.kind() },
        }
    })?;
    estimator::fusion::TorqueOffsetMap::parse_plausible(&text, cfg).map(|_| ()).map_err(|e| {
        backdrive_rt::elogln!("backdrive: swap refused: estimator.offset_map {path}: {e}");
        OffsetMapError::NotAMap { joint: cfg.joint.id.clone() }
    })
}

pub use backdrive_report::{RestartRecord, SwapRecord};

/// Launcher → controller control messages and controller → launcher status.
pub struct SwapLink {
    _ipc: Ipc,
    control: Pub<SwapControl>,
    status: StatusReader<SwapStatus>,
    msg: SwapControl,
}

impl SwapLink {
    pub fn open(run_dir: &Path) -> Result<SwapLink, IpcError> {
        let ipc = Ipc::new("launcher", &run_dir.join("iceoryx2.toml"))?;
        let control = ipc.publisher(topic::SWAP_CONTROL, Qos::Control)?;
        let status = ipc.status_reader(topic::SWAP_STATUS)?;
        Ok(SwapLink { _ipc: ipc, control, status, msg: SwapControl::default() })
    }

    pub fn status(&self) -> SwapStatus {
        self.status.get()
    }

    /// Sends the whole desired state (latest wins); returns its sequence number.
    pub fn send(&mut self, candidate: u32, params_changed: bool, adopt: u32) -> u64 {
        self.msg.header.cycle += 1;
        self.msg.candidate_generation = candidate;
        self.msg.params_changed = params_changed as u32;
        self.msg.adopt_generation = adopt;
        self.control.update_connections();
        self.control.publish(&self.msg);
        self.msg.header.cycle
    }

    /// Re-sends the last message (a late subscriber, or a lost sample).
    pub fn resend(&mut self) {
        self.control.publish(&self.msg);
    }
}

/// The controller's cumulative count of cycles without a fresh estimate, sampled by cycle
/// over the last minute: for the comparison window before each swap.
#[derive(Default)]
struct FreshHistory {
    samples: VecDeque<(u64, u64)>,
}

impl FreshHistory {
    const KEEP_CYCLES: u64 = 120_000;

    fn record(&mut self, st: &SwapStatus) {
        let (c, n) = (st.header.cycle, st.cycles_without_fresh_estimate);
        if self.samples.back().is_none_or(|b| c > b.0) {
            self.samples.push_back((c, n));
        }
        while self.samples.front().is_some_and(|f| f.0 + Self::KEEP_CYCLES < c) {
            self.samples.pop_front();
        }
    }

    /// The count at cycle `c`: the newest sample at or before it.
    fn at(&self, c: u64) -> Option<u64> {
        self.samples.iter().rev().find(|s| s.0 <= c).map(|s| s.1)
    }

    /// Cycles without a fresh estimate in the window of the same length before `[start, end)`.
    fn count_before(&self, start: u64, end: u64) -> Option<u64> {
        let len = end.checked_sub(start)?;
        let from = start.checked_sub(len)?;
        Some(self.at(start)?.saturating_sub(self.at(from)?))
    }
}

enum Phase {
    /// Trial running: waiting for the controller's switch.
    Shadow,
    /// Switched; the old process is stopping.
    StoppingOld { since: Instant },
    /// Rolling back; the new process is stopping.
    RollingBack { since: Instant },
}

struct InFlight {
    req: SwapRequest,
    rec: SwapRecord,
    new_index: usize,
    old_index: usize,
    seq: u64,
    started: Instant,
    start_status: SwapStatus,
    phase: Phase,
    /// The trial's shadow cycles when they last grew, and when (the candidate's progress).
    produced: (u64, Instant),
}

struct PendingRestart {
    rec: RestartRecord,
    seen: Instant,
    adoptions_before: u64,
}

/// What the supervision loop must do after [`Swapper::on_exit`].
pub enum ExitVerdict {
    /// Expected or handled (a retired estimator, a rolled-back one, a restart begun).
    Handled,
    /// Not the swapper's business: the pipeline stops.
    Fatal,
}

pub struct Swapper {
    link: SwapLink,
    cfg: LaunchConfig,
    exe: PathBuf,
    run_dir: PathBuf,
    t0_ns: u64,
    period_s: f64,
    active_generation: u32,
    newest_generation: u32,
    queue: VecDeque<SwapRequest>,
    current: Option<InFlight>,
    pending_restart: Option<PendingRestart>,
    scheduled: VecDeque<f64>,
    restarts_used: u32,
    history: FreshHistory,
    pids_written_for: u32,
    pub swaps: Vec<SwapRecord>,
    pub restarts: Vec<RestartRecord>,
}

const GRACE: Duration = Duration::from_secs(3);

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Swapper {
    /// The epoch a process joining the real-time loop paces its port creation on (None on the
    /// simulated clock, where nothing is timed).
    fn join_epoch(&self) -> Option<u64> {
        (self.cfg.pipeline.clock == backdrive_config::ClockMode::Realtime).then_some(self.t0_ns)
    }

    pub fn new(cfg: &LaunchConfig, exe: &Path, run_dir: &Path, t0_ns: u64) -> Result<Swapper, IpcError> {
        Ok(Swapper {
            link: SwapLink::open(run_dir)?,
            cfg: cfg.clone(),
            exe: exe.to_path_buf(),
            run_dir: run_dir.to_path_buf(),
            t0_ns,
            period_s: cfg.period_ns() as f64 * 1e-9,
            active_generation: FIRST_GENERATION,
            newest_generation: FIRST_GENERATION,
            queue: VecDeque::new(),
            current: None,
            pending_restart: None,
            scheduled: cfg.swap.swap_at_s.iter().copied().collect(),
            restarts_used: 0,
            history: FreshHistory::default(),
            pids_written_for: FIRST_GENERATION,
            swaps: Vec::new(),
            restarts: Vec::new(),
        })
    }

    pub fn request(&mut self, req: SwapRequest) {
        self.queue.push_back(req);
    }

    /// The estimator generation whose estimates the controller uses.
    pub fn active_generation(&self) -> u32 {
        self.active_generation
    }

    /// What `backdrive monitor` shows of the swap machinery: the active generation, one line
    /// on the swap in progress (or "idle"), and the swaps and restarts done.
    pub fn monitor_view(&self) -> backdrive_monitor::SwapView {
        let st = self.link.status();
        let state = match (&self.current, &self.pending_restart) {
            (Some(cur), _) => {
                let (from, to) = (cur.rec.old_generation, cur.rec.new_generation);
                match cur.phase {
                    Phase::Shadow if st.candidate_generation == to => format!(
                        "g{from} -> g{to}: trial, {} agreeing cycles, {} paired, {} disagreeing",
                        st.agree_cycles, st.shadow_cycles, st.disagreeing_cycles
                    ),
                    Phase::Shadow => format!("g{from} -> g{to}: starting the candidate"),
                    Phase::StoppingOld { .. } => format!("g{from} -> g{to}: switched, g{from} stopping"),
                    Phase::RollingBack { .. } => format!("g{from} -> g{to}: rolling back, g{to} stopping"),
                }
            }
            (None, Some(r)) => format!("restarting after the loss of g{}", r.rec.dead_generation),
            (None, None) if !self.queue.is_empty() => format!("{} swap request(s) queued", self.queue.len()),
            (None, None) => "idle".to_string(),
        };
        backdrive_monitor::SwapView {
            active_generation: self.active_generation,
            state,
            swaps_ok: self.swaps.iter().filter(|s| s.ok).count() as u64,
            swaps_rolled_back: self.swaps.iter().filter(|s| !s.ok).count() as u64,
            restarts: self.restarts.len() as u64,
        }
    }

    /// The controller's time (s since T0), from its status.
    pub fn controller_time_s(&self) -> f64 {
        self.link.status().header.cycle as f64 * self.period_s
    }

    fn estimator_index(&self, pipe: &Pipeline, generation: u32) -> Option<usize> {
        pipe.procs.iter().position(|p| p.id == StageId::Estimator && p.generation == generation && p.exit.is_none())
    }

    /// One step of the swap machinery; called every few milliseconds by the supervision loop.
    pub fn tick(&mut self, pipe: &mut Pipeline) {
        self.history.record(&self.link.status());
        if self.pids_written_for != self.active_generation && self.current.is_none() {
            // `pids.json` names the live processes (the active estimator after a swap or restart)
            let pids: serde_json::Map<String, serde_json::Value> = pipe
                .procs
                .iter()
                .filter(|p| p.exit.is_none() && !p.retiring)
                .map(|p| (p.id.name().to_string(), p.pid.into()))
                .collect();
            let _ = crate::runfolder::write_atomic(
                &self.run_dir.join("pids.json"),
                &serde_json::Value::Object(pids).to_string(),
            );
            self.pids_written_for = self.active_generation;
        }
        if self.scheduled.front().is_some_and(|t| self.controller_time_s() >= *t) {
            self.scheduled.pop_front();
            let sets = self.cfg.swap.set.clone();
            let bin = self.cfg.swap.bin.as_ref().map(PathBuf::from);
            self.request(SwapRequest { bin, sets, reply: None, scheduled: true });
        }
        self.tick_restart();
        if self.current.is_none() && self.pending_restart.is_none() {
            if let Some(req) = self.queue.pop_front() {
                self.begin(pipe, req);
            }
        }
        self.tick_swap(pipe);
    }

    fn begin(&mut self, pipe: &mut Pipeline, req: SwapRequest) {
        let start_status = self.link.status();
        let mut rec = SwapRecord {
            scheduled: req.scheduled,
            bin: req.bin.as_ref().map(|b| b.display().to_string()),
            set: req.sets.clone(),
            old_generation: self.active_generation,
            start_cycle: start_status.header.cycle,
            ..Default::default()
        };
        let started = Instant::now();
        let Some(old_index) = self.estimator_index(pipe, self.active_generation) else {
            return self.finish_early(req, rec, "no active estimator process to replace".into());
        };
        rec.old_pid = pipe.procs[old_index].pid;
        // What a client may ask for; the owner's own `[swap]` in launch.toml is trusted more.
        if !req.scheduled {
            if let Err(e) = check_client_sets(&req.sets) {
                return self.finish_early(req, rec, format!("refused: {e}"));
            }
        }
        let bin = match req.bin.as_deref().map(check_bin).transpose() {
            Ok(b) => b,
            Err(e) => return self.finish_early(req, rec, format!("refused: {e}")),
        };
        // The overrides are validated here too, so a bad one is reported without starting anything.
        if !req.sets.is_empty() {
            let text = std::fs::read_to_string(self.run_dir.join("launch.toml")).unwrap_or_default();
            let origin = if req.scheduled { SetOrigin::LaunchToml } else { SetOrigin::User };
            match backdrive_config::with_overrides(&text, &req.sets, "launch.toml", origin) {
                Err(e) => return self.finish_early(req, rec, format!("invalid --set: {e}")),
                // The controller's stability check includes the estimator (the observer gain L
                // is part of the sampled-data loop): a swap may not make the loop unstable.
                Ok(c) => {
                    if let Err(e) = crate::config_check::check_controller(&c, "launch.toml with --set") {
                        return self.finish_early(req, rec, format!("refused: {e}"));
                    }
                    if !req.scheduled
                        && req
                            .sets
                            .iter()
                            .any(|s| s.split_once('=').is_some_and(|(k, _)| k.trim() == "estimator.offset_map"))
                    {
                        if let Err(e) = check_client_offset_map(&c) {
                            return self.finish_early(req, rec, format!("refused: {e}"));
                        }
                    }
                }
            }
        }
        let exe = bin.unwrap_or_else(|| self.exe.clone());
        let generation = self.newest_generation + 1;
        self.newest_generation = generation;
        rec.new_generation = generation;
        let args = StageArgs {
            run_dir: self.run_dir.clone(),
            generation,
            shadow: true,
            sets: req.sets.clone(),
            join_epoch_ns: self.join_epoch(),
        };
        let timeout = Duration::from_secs_f64(self.cfg.swap.timeout_s);
        // Announced first: on the simulated clock the controller then holds the lock-step for
        // the candidate from its first sample on (in real time nothing waits).
        let seq = self.link.send(generation, !req.sets.is_empty(), 0);
        pipe.mark_swap_window(true);
        pipe.mark_ports_joining(true);
        let spawned = pipe.spawn_args(StageId::Estimator, &exe, &args, timeout);
        // Ready: every port of the new process exists (the peers have connected in their
        // slots, or will in their next send or receive).
        pipe.mark_ports_joining(false);
        let new_index = match spawned {
            Ok(i) => i,
            Err(e) => {
                pipe.mark_swap_window(false);
                self.link.send(0, false, 0);
                let _ = backdrive_rt::ipc::cleanup_dead_nodes(&self.run_dir.join("iceoryx2.toml"));
                // The estimator's own start-up error may quote a file it read: a client gets
                // the fact, the launcher's log the details.
                let reason = if req.scheduled {
                    format!("the new estimator did not start: {e}")
                } else {
                    backdrive_rt::elogln!("backdrive: swap: the new estimator did not start: {e}");
                    "the new estimator did not start (its error is in the launcher's log)".to_string()
                };
                return self.finish_early(req, rec, reason);
            }
        };
        rec.new_pid = pipe.procs[new_index].pid;
        rec.ready_after_ms = ms(started.elapsed());
        pipe.mark_swap_window(true); // the new process's own heartbeat too
        pipe.start_one(new_index, self.t0_ns);
        self.current = Some(InFlight {
            req,
            rec,
            new_index,
            old_index,
            seq,
            started,
            start_status,
            phase: Phase::Shadow,
            produced: (0, started),
        });
    }

    fn finish_early(&mut self, req: SwapRequest, mut rec: SwapRecord, reason: String) {
        rec.ok = false;
        rec.reason = Some(reason);
        rec.end_cycle = self.link.status().header.cycle;
        self.finish(req, rec);
    }

    fn finish(&mut self, req: SwapRequest, rec: SwapRecord) {
        if let Some(mut s) = req.reply {
            let _ = writeln!(s, "{}", serde_json::to_string(&rec).unwrap_or_default());
        }
        self.swaps.push(rec);
    }

    fn tick_swap(&mut self, pipe: &mut Pipeline) {
        let Some(cur) = &mut self.current else { return };
        let st = self.link.status();
        let elapsed = cur.started.elapsed();
        match cur.phase {
            Phase::Shadow => {
                let acked = st.control_seq >= cur.seq;
                if !acked {
                    self.link.resend();
                }
                let g = cur.rec.new_generation;
                let new_exit = pipe.procs[cur.new_index].exit;
                if st.switches > cur.start_status.switches && st.switch_to == g {
                    cur.rec.switch_cycle = st.switch_cycle;
                    cur.rec.shadow_cycles = st.switch_shadow_cycles;
                    cur.rec.max_abs_dtau_at_switch_nm = st.switch_abs_dtau_nm;
                    cur.rec.p999_abs_dtau_normal_nm = st.p999_abs_dtau_nm;
                    cur.rec.max_abs_diff_in_shadow_nm = st.max_abs_diff_nm;
                    cur.rec.unmatched_input_cycles = st.unmatched_input_cycles;
                    cur.rec.switch_after_ms = ms(elapsed);
                    self.active_generation = g;
                    self.link.send(0, false, 0);
                    pipe.retire(cur.old_index);
                    cur.phase = Phase::StoppingOld { since: Instant::now() };
                    return;
                }
                let on_trial = acked && st.candidate_generation == g;
                if on_trial && st.shadow_cycles != cur.produced.0 {
                    cur.produced = (st.shadow_cycles, Instant::now());
                }
                if on_trial && st.shadow_cycles > 0 && cur.rec.trial_after_ms == 0.0 {
                    cur.rec.trial_after_ms = ms(elapsed);
                }
                if on_trial {
                    cur.rec.unmatched_input_cycles = st.unmatched_input_cycles;
                }
                let reason = if let Some(how) = new_exit {
                    Some(format!("the new estimator crashed: {}", crate::supervisor::describe_exit(&how)))
                } else if on_trial && st.refused_snapshot_samples > cur.start_status.refused_snapshot_samples {
                    Some(
                        "the new estimator refused the active one's snapshot: another estimator kind or \
                         snapshot layout (its stats: swap.restore_error)"
                            .to_string(),
                    )
                } else if on_trial && st.invalid_candidate_cycles >= 3 {
                    Some(format!(
                        "the new estimator produced invalid or NaN estimates ({} cycles)",
                        st.invalid_candidate_cycles
                    ))
                } else if on_trial && st.disagreeing_cycles >= self.cfg.swap.shadow_cycles as u64 {
                    Some(format!(
                        "the new estimator disagreed beyond the tolerance in {} cycles (max |Δτ_m| {:.3e} Nm > {:.1e} Nm)",
                        st.disagreeing_cycles, st.max_abs_diff_nm, self.cfg.swap.tolerance_nm
                    ))
                } else if let Some(after) =
                    timed_out(&self.cfg, self.period_s, elapsed, cur.produced.1.elapsed(), cur.rec.start_cycle, &st)
                {
                    Some(if st.shadow_cycles == 0 || !on_trial {
                        format!("timed out after {after}: the new estimator produced no estimate")
                    } else {
                        format!(
                            "timed out after {after}: {} shadow cycles, longest agreeing run short of {} (max |Δτ_m| {:.3e} Nm)",
                            st.shadow_cycles,
                            self.cfg.swap.shadow_cycles,
                            st.max_abs_diff_nm
                        )
                    })
                } else {
                    None
                };
                if let Some(r) = reason {
                    cur.rec.shadow_cycles = if on_trial { st.shadow_cycles } else { 0 };
                    cur.rec.max_abs_diff_in_shadow_nm = if on_trial { st.max_abs_diff_nm } else { 0.0 };
                    cur.rec.reason = Some(r);
                    self.link.send(0, false, 0);
                    pipe.retire(cur.new_index);
                    cur.phase = Phase::RollingBack { since: Instant::now() };
                }
            }
            Phase::StoppingOld { since } | Phase::RollingBack { since } => {
                let rolling_back = matches!(cur.phase, Phase::RollingBack { .. });
                let idx = if rolling_back { cur.new_index } else { cur.old_index };
                if pipe.procs[idx].exit.is_none() {
                    if since.elapsed() > GRACE {
                        pipe.kill(idx);
                    }
                    return;
                }
                let cur = self.current.take().expect("checked");
                pipe.mark_swap_window(false);
                let mut rec = cur.rec;
                rec.ok = !rolling_back;
                rec.end_cycle = st.header.cycle;
                rec.cycles_without_fresh_estimate =
                    st.cycles_without_fresh_estimate - cur.start_status.cycles_without_fresh_estimate;
                rec.cycles_without_fresh_estimate_before = self.history.count_before(rec.start_cycle, rec.end_cycle);
                rec.duration_ms = ms(cur.started.elapsed());
                // A stage leaves by `exit`, without dropping its ports, and the stages do not
                // scan for dead nodes themselves (`services/rt/iceoryx2.toml`: that scan cost a
                // joining estimator tens of ms): the launcher removes the leaver's ports here,
                // off every real-time path, before the next swap may start.
                let _ = backdrive_rt::ipc::cleanup_dead_nodes(&self.run_dir.join("iceoryx2.toml"));
                self.finish(cur.req, rec);
            }
        }
    }

    /// A child exited. Decides whether it was part of a swap, a loss to bridge, or fatal.
    pub fn on_exit(&mut self, pipe: &mut Pipeline, index: usize) -> ExitVerdict {
        let p = &pipe.procs[index];
        if p.id != StageId::Estimator {
            return ExitVerdict::Fatal;
        }
        if p.retiring {
            return ExitVerdict::Handled;
        }
        let (gen, pid) = (p.generation, p.pid);
        let how = p.describe();
        if let Some(cur) = &self.current {
            if cur.new_index == index {
                return ExitVerdict::Handled; // the trial's rollback handles it
            }
        }
        if gen != self.active_generation {
            return ExitVerdict::Handled;
        }
        // The active estimator died.
        backdrive_rt::elogln!("backdrive: estimator (pid {pid}) of generation {gen}: {how}; bridging the loss");
        let _ = backdrive_rt::ipc::cleanup_dead_nodes(&self.run_dir.join("iceoryx2.toml"));
        let mut rec = RestartRecord { dead_pid: pid, how: how.clone(), dead_generation: gen, ..Default::default() };
        let adoptions_before = self.link.status().adoptions;
        let seen = Instant::now();
        // A candidate on trial takes over directly.
        if let Some(cur) = self.current.take() {
            pipe.mark_swap_window(false);
            if matches!(cur.phase, Phase::Shadow) && pipe.procs[cur.new_index].exit.is_none() {
                let g = cur.rec.new_generation;
                self.link.send(0, false, g);
                self.active_generation = g;
                rec.new_pid = cur.rec.new_pid;
                rec.new_generation = g;
                rec.adopted_candidate = true;
                let mut srec = cur.rec;
                srec.reason =
                    Some(format!("the active estimator died during the trial ({how}); the candidate was adopted"));
                self.finish(cur.req, srec);
                self.pending_restart = Some(PendingRestart { rec, seen, adoptions_before });
                return ExitVerdict::Handled;
            }
            self.current = Some(cur);
        }
        if self.cfg.swap.restart == RestartPolicy::Never || self.restarts_used >= self.cfg.swap.max_restarts {
            rec.reason = Some(if self.cfg.swap.restart == RestartPolicy::Never {
                "swap.restart = \"never\"".into()
            } else {
                format!("swap.max_restarts = {} used up", self.cfg.swap.max_restarts)
            });
            self.restarts.push(rec);
            return ExitVerdict::Fatal;
        }
        self.restarts_used += 1;
        let generation = self.newest_generation + 1;
        self.newest_generation = generation;
        // A restart bridges a loss: it starts as fast as it can (no paced port creation; its
        // peers connect to it in their cycles, while the controller holds or is safe).
        let args = StageArgs {
            run_dir: self.run_dir.clone(),
            generation,
            shadow: false,
            sets: Vec::new(),
            join_epoch_ns: None,
        };
        match pipe.spawn_args(StageId::Estimator, &self.exe.clone(), &args, Duration::from_secs(10)) {
            Ok(i) => {
                pipe.start_one(i, self.t0_ns);
                self.link.send(0, false, generation);
                self.active_generation = generation;
                rec.new_pid = pipe.procs[i].pid;
                rec.new_generation = generation;
                self.pending_restart = Some(PendingRestart { rec, seen, adoptions_before });
                ExitVerdict::Handled
            }
            Err(e) => {
                rec.reason = Some(format!("restart failed: {e}"));
                self.restarts.push(rec);
                ExitVerdict::Fatal
            }
        }
    }

    fn tick_restart(&mut self) {
        let Some(pr) = &mut self.pending_restart else { return };
        let st = self.link.status();
        if st.control_seq < self.link.msg.header.cycle {
            self.link.resend();
        }
        if st.adoptions > pr.adoptions_before && st.current_gap_cycles == 0 {
            let mut pr = self.pending_restart.take().expect("checked");
            pr.rec.ok = true;
            pr.rec.gap_cycles = st.last_gap_cycles;
            pr.rec.restart_ms = ms(pr.seen.elapsed());
            self.restarts.push(pr.rec);
        } else if pr.seen.elapsed() > Duration::from_secs(10) {
            let mut pr = self.pending_restart.take().expect("checked");
            pr.rec.reason = Some("the restarted estimator was not adopted within 10 s".into());
            self.restarts.push(pr.rec);
        }
    }

    /// Ends the run: in-flight work is reported as unfinished.
    pub fn finish_all(&mut self) {
        if let Some(cur) = self.current.take() {
            let mut rec = cur.rec;
            if rec.reason.is_none() && !matches!(cur.phase, Phase::StoppingOld { .. }) {
                rec.reason = Some("the run ended during the swap".into());
            }
            rec.ok = matches!(cur.phase, Phase::StoppingOld { .. });
            rec.duration_ms = ms(cur.started.elapsed());
            self.finish(cur.req, rec);
        }
        while let Some(req) = self.queue.pop_front() {
            let rec = SwapRecord { reason: Some("the run ended before the swap began".into()), ..Default::default() };
            self.finish(req, rec);
        }
        if let Some(pr) = self.pending_restart.take() {
            let mut rec = pr.rec;
            rec.reason = Some("the run ended before the restarted estimator was adopted".into());
            self.restarts.push(rec);
        }
    }
}

/// Whether the swap in flight has exceeded `swap.timeout_s`, as the text "<elapsed>". In real
/// time: wall time since it began. On the simulated clock: simulated time since its start
/// cycle, so a trial ends at the same cycle on any host however fast or slow the simulation
/// runs against the wall clock (the candidate is in lock-step from the announcement); a
/// candidate that produces no shadow cycle (silent, or not started: it holds the lock-step)
/// for the larger of `swap.timeout_s` and `supervision.sim_progress_timeout_s` of wall time
/// (`quiet`) is timed out too.
fn timed_out(
    cfg: &LaunchConfig,
    period_s: f64,
    elapsed: Duration,
    quiet: Duration,
    start_cycle: u64,
    st: &SwapStatus,
) -> Option<String> {
    let timeout_s = cfg.swap.timeout_s;
    if cfg.pipeline.clock == backdrive_config::ClockMode::Sim {
        let sim_s = st.header.cycle.saturating_sub(start_cycle) as f64 * period_s;
        if sim_s > timeout_s {
            Some(format!("{sim_s:.3} simulated s"))
        } else if quiet.as_secs_f64() > timeout_s.max(cfg.supervision.sim_progress_timeout_s) {
            Some(format!("{sim_s:.3} simulated s, {:.0} ms of wall time without a shadow cycle", ms(quiet)))
        } else {
            None
        }
    } else if elapsed.as_secs_f64() > timeout_s {
        Some(format!("{:.0} ms", ms(elapsed)))
    } else {
        None
    }
}

/// Fills each swap's miss counts from the run's `trace.csv` (plant-observed `MISSED` flags).
pub fn misses_from_trace(run_dir: &Path, swaps: &mut [SwapRecord]) {
    if swaps.is_empty() {
        return;
    }
    // Streamed: a long run's trace is never held in memory whole.
    let Ok(f) = std::fs::File::open(run_dir.join("trace.csv")) else { return };
    let missed: Vec<u64> = backdrive_report::trace_rows(std::io::BufReader::new(f))
        .filter_map(Result::ok)
        .filter(|r| r.flags & backdrive_types::flags::MISSED != 0)
        .map(|r| r.cycle)
        .collect();
    for s in swaps.iter_mut() {
        if s.end_cycle <= s.start_cycle {
            continue;
        }
        let len = s.end_cycle - s.start_cycle;
        let count = |a: u64, b: u64| missed.iter().filter(|&&c| c >= a && c < b).count() as u64;
        s.misses_in_window = Some(count(s.start_cycle, s.end_cycle));
        s.misses_in_window_before = Some(count(s.start_cycle.saturating_sub(len), s.start_cycle));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(cycle: u64, n: u64) -> SwapStatus {
        let mut s = SwapStatus { cycles_without_fresh_estimate: n, ..Default::default() };
        s.header.cycle = cycle;
        s
    }

    #[test]
    fn the_window_before_a_swap_is_counted_from_the_sampled_history() {
        let mut h = FreshHistory::default();
        for (c, n) in [(0, 0), (100, 2), (200, 2), (300, 5), (400, 5), (500, 9)] {
            h.record(&st(c, n));
        }
        // swap window [400, 500): the window before is [300, 400): 5 − 5 = 0
        assert_eq!(h.count_before(400, 500), Some(0));
        // [300, 500) → before [100, 300): 5 − 2 = 3
        assert_eq!(h.count_before(300, 500), Some(3));
        // no history that far back
        assert_eq!(h.count_before(100, 400), None);
    }

    #[test]
    fn only_trusted_executables_pass_the_bin_check() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("bd-bincheck-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        let file = |name: &str, mode: u32| {
            let p = dir.join(name);
            std::fs::write(&p, "#!/bin/sh\nexit 0\n").unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            p
        };
        let good = file("good", 0o755);
        assert_eq!(check_bin(&good).unwrap(), good.canonicalize().unwrap());
        let link = dir.join("link");
        std::os::unix::fs::symlink(&good, &link).unwrap();
        assert_eq!(check_bin(&link).unwrap(), good.canonicalize().unwrap(), "a symlink resolves to its target");
        let refused = |p: &Path, why: &str| {
            let e = check_bin(p).unwrap_err().to_string();
            assert!(e.contains(why), "{}: {e}", p.display());
            assert!(e.starts_with("--bin "), "{e}");
        };
        refused(Path::new("sh"), "absolute path");
        refused(Path::new("./good"), "absolute path");
        refused(&dir.join("missing"), "No such file");
        refused(&dir, "not a regular file");
        refused(&file("plain", 0o644), "not executable");
        refused(&file("world", 0o757), "world-writable");
        refused(&file("group", 0o775), "world-writable");
        // SAFETY: no preconditions.
        if unsafe { libc::geteuid() } == 0 {
            let other = file("other-owner", 0o755);
            std::os::unix::fs::chown(&other, Some(65534), Some(65534)).unwrap();
            refused(&other, "owned by uid 65534");
        }
        // a folder anyone can write to: the file could be replaced under us
        let open = dir.join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let inside = open.join("est");
        std::fs::copy(&good, &inside).unwrap();
        std::fs::set_permissions(&inside, std::fs::Permissions::from_mode(0o755)).unwrap();
        refused(&inside, "lets other users replace it");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn clients_may_not_set_scheduling_or_the_fault_hooks() {
        assert!(
            check_client_sets(&["estimator.observer_gain_per_s=60".into(), "estimator.fusion = true".into()]).is_ok()
        );
        for (set, why) in [
            ("stages.estimator.priority = 99", "scheduling"),
            ("estimator.inject_fault=abort", "fault-injection"),
            ("estimator.inject_after_cycles=1", "fault-injection"),
            ("pipeline.period_us=250", "only estimator.<parameter>"),
            ("estimator", "only estimator.<parameter>"),
        ] {
            let e = check_client_sets(&[set.into()]).unwrap_err().to_string();
            assert!(e.contains(why) && e.contains(set.split('=').next().unwrap().trim()), "{set}: {e}");
        }
    }

    /// A failing `estimator.offset_map` is answered with the key and the kind of failure,
    /// never with the file's text.
    #[test]
    fn a_bad_offset_map_is_reported_without_its_content() {
        let dir = std::env::temp_dir().join(format!("bd-offmap-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let secret = dir.join("secret");
        std::fs::write(&secret, "root:$6$topsecrethash:19000:0:99999:7:::\n").unwrap();
        let mut cfg = LaunchConfig::default();
        cfg.estimator.offset_map = Some(secret.display().to_string());
        let e = check_client_offset_map(&cfg).unwrap_err().to_string();
        assert!(e.contains("estimator.offset_map"), "{e}");
        assert!(!e.contains("topsecret") && !e.contains("root:"), "the file's text leaked: {e}");
        cfg.estimator.offset_map = Some(dir.join("missing").display().to_string());
        let e = check_client_offset_map(&cfg).unwrap_err().to_string();
        assert_eq!(e, "cannot read the offset map given in estimator.offset_map: entity not found");
        // a FIFO would block the supervision loop: refused without opening it
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.display().to_string()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        cfg.estimator.offset_map = Some(fifo.display().to_string());
        let e = check_client_offset_map(&cfg).unwrap_err().to_string();
        assert!(e.ends_with("not a regular file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn misses_are_counted_in_the_window_and_the_one_before() {
        let dir = std::env::temp_dir().join(format!("bd-misses-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let missed = backdrive_types::flags::MISSED | backdrive_types::flags::VALID;
        let f = std::fs::File::create(dir.join("trace.csv")).unwrap();
        let mut t = backdrive_report::TraceWriter::new(f).unwrap();
        for c in 0..40u64 {
            let flags = if [5, 12, 25, 26, 27].contains(&c) { missed } else { backdrive_types::flags::VALID };
            t.write(&backdrive_report::TraceRow { cycle: c, flags, ..Default::default() }).unwrap();
        }
        t.flush().unwrap();
        let mut s = vec![SwapRecord { start_cycle: 20, end_cycle: 30, ..Default::default() }];
        misses_from_trace(&dir, &mut s);
        assert_eq!((s[0].misses_in_window, s[0].misses_in_window_before), (Some(3), Some(1)));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
