//! Starting, supervising and stopping the stage processes.
//!
//! Start: in dependency order, each with a readiness handshake (`BACKDRIVE READY` on its
//! stdout) before the next; then one shared epoch T0 for all (`start <T0>` on stdin).
//! Supervision: children are reaped as soon as they exit (so iceoryx2 sees dead nodes).
//! Stop: actuator-writer first (it writes a final zero command, which the plant applies), then
//! upstream to downstream, the plant, and the recorder last so it drains the trace.

use backdrive_rt::child::{DONE, FAIL, READY};
use backdrive_rt::heartbeat::{Health, Heartbeat, Watch};
use backdrive_types::StageId;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Why a stage process did not start ([`Pipeline::spawn`], [`Pipeline::spawn_args`]).
#[derive(Debug)]
pub enum SpawnError {
    /// Its heartbeat's shared memory object could not be created.
    Heartbeat { path: std::path::PathBuf, source: std::io::Error },
    /// The process could not be started from `exe`.
    Exec { stage: StageId, exe: std::path::PathBuf, source: std::io::Error },
    /// It reported a start-up failure (`BACKDRIVE FAIL <why>`).
    Failed { stage: StageId, why: String },
    /// It exited before it reported ready.
    Exited { stage: StageId, pid: u32, status: std::process::ExitStatus },
    /// It did not report ready within `timeout` (then it was killed).
    NotReady { stage: StageId, timeout: Duration },
}

impl std::fmt::Display for SpawnError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SpawnError::Heartbeat { path, source } => write!(f, "cannot create {}: {source}", path.display()),
            SpawnError::Exec { stage, exe, source } => {
                write!(f, "cannot start {} ({}): {source}", stage.name(), exe.display())
            }
            SpawnError::Failed { stage, why } => write!(f, "{} failed to start: {why}", stage.name()),
            SpawnError::Exited { stage, pid, status } => {
                write!(f, "{} (pid {pid}) exited during start-up: {}", stage.name(), describe_exit(status))
            }
            SpawnError::NotReady { stage, timeout } => {
                write!(f, "{} did not become ready within {timeout:?}", stage.name())
            }
        }
    }
}

impl std::error::Error for SpawnError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SpawnError::Heartbeat { source, .. } | SpawnError::Exec { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// The hang bound of the recorder (non-real-time, not on the command path), wall time.
pub const RECORDER_HANG_NS: u64 = 2_000_000_000;

/// Start-up order.
pub const START_ORDER: [StageId; 6] = [
    StageId::Recorder,
    StageId::Plant,
    StageId::SensorReader,
    StageId::Estimator,
    StageId::Controller,
    StageId::ActuatorWriter,
];

/// Stop order: the motor is made safe first.
pub const STOP_ORDER: [StageId; 6] = [
    StageId::ActuatorWriter,
    StageId::Controller,
    StageId::Estimator,
    StageId::SensorReader,
    StageId::Plant,
    StageId::Recorder,
];

pub struct Proc {
    pub id: StageId,
    /// Estimator generation (1 for every other stage).
    pub generation: u32,
    /// Being stopped on purpose (an estimator replaced by a hot-swap, or rolled back): its
    /// exit is expected.
    pub retiring: bool,
    pub child: Child,
    pub pid: u32,
    stdin: Option<ChildStdin>,
    pub exit: Option<std::process::ExitStatus>,
    /// The JSON after `BACKDRIVE READY`.
    pub ready: Option<serde_json::Value>,
    /// Its heartbeat (the launcher's read side), when the pipeline has a heartbeat prefix.
    pub heartbeat: Option<Heartbeat>,
    /// The judgement of the heartbeat, from the `start` sent to the process.
    pub watch: Option<Watch>,
    /// Why the launcher killed it (hung, unsound), when it did.
    pub hung: Option<String>,
    /// It ignored SIGTERM at the stop and was killed.
    pub killed_at_stop: bool,
}

impl Proc {
    /// How it ended: the launcher's reason for killing it, else its exit status.
    pub fn describe(&self) -> String {
        match (&self.hung, &self.exit) {
            (Some(h), _) => h.clone(),
            (None, Some(s)) => describe_exit(s),
            (None, None) => "running".into(),
        }
    }

    /// The name its stats and heartbeat carry (`estimator.g3`).
    pub fn stats_name(&self) -> String {
        backdrive_rt::child::stats_name(self.id, self.generation)
    }
}

/// A message from a child's stdout.
enum Line {
    Ready(StageId, serde_json::Value),
    Done(StageId),
    Fail(StageId, String),
}

pub struct Pipeline {
    pub procs: Vec<Proc>,
    rx: mpsc::Receiver<Line>,
    tx: mpsc::Sender<Line>,
    /// Stages that reported `BACKDRIVE DONE`.
    pub done: Vec<StageId>,
    /// Exits reaped and not yet taken by [`Pipeline::take_exits`]: (index into `procs`).
    exited: Vec<usize>,
    /// `bd<launcher pid>_`: the run's shared-memory prefix, under which each process gets a
    /// heartbeat object. None: no heartbeats (no hang supervision).
    heartbeat_prefix: Option<String>,
    /// Where a process started into the running pipeline (hot-swap, restart) runs from its
    /// exec on, at SCHED_OTHER, until it moves to its own core (`pipeline.join_startup`).
    /// None: wherever the launcher may run.
    join_cpu: Option<usize>,
}

/// Why the pipeline stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopReason {
    /// `--duration` elapsed (real time) or the plant ran its cycles (sim).
    Finished,
    /// SIGINT/SIGTERM to the launcher.
    Signal(i32),
    /// A child exited on its own: its name, pid and how it ended.
    ChildDied { stage: StageId, pid: u32, how: String },
    /// A child stopped cycling (or, the estimator, stayed unsound) and was killed.
    ChildHung { stage: StageId, pid: u32, how: String },
}

/// "exit status 3" / "killed by signal 9 (SIGKILL)".
pub fn describe_exit(s: &std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    if let Some(sig) = s.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGBUS => " (SIGBUS)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        format!("exit status {}", s.code().unwrap_or(-1))
    }
}

impl Pipeline {
    pub fn new() -> Self {
        let (tx, rx) = mpsc::channel();
        Pipeline {
            procs: Vec::new(),
            rx,
            tx,
            done: Vec::new(),
            exited: Vec::new(),
            heartbeat_prefix: None,
            join_cpu: None,
        }
    }

    /// Starts every process that joins the running pipeline on `cpu` at SCHED_OTHER.
    pub fn with_join_cpu(mut self, cpu: Option<usize>) -> Self {
        self.join_cpu = cpu;
        self
    }

    /// Gives every process started from now on a heartbeat object under `prefix`.
    pub fn with_heartbeats(mut self, prefix: &str) -> Self {
        self.heartbeat_prefix = Some(prefix.to_string());
        self
    }

    /// Starts `id` and waits for its readiness (or failure) up to `timeout`.
    pub fn spawn(
        &mut self,
        id: StageId,
        exe: &std::path::Path,
        run_dir: &std::path::Path,
        timeout: Duration,
    ) -> Result<(), SpawnError> {
        let args = backdrive_rt::child::StageArgs {
            run_dir: run_dir.to_path_buf(),
            generation: backdrive_rt::child::FIRST_GENERATION,
            shadow: false,
            sets: Vec::new(),
            join_epoch_ns: None,
        };
        self.spawn_args(id, exe, &args, timeout).map(|_| ())
    }

    /// Starts `exe stage <id> <args>` and waits for its readiness; returns its index in
    /// `procs`. On failure the process is killed and reaped.
    pub fn spawn_args(
        &mut self,
        id: StageId,
        exe: &std::path::Path,
        args: &backdrive_rt::child::StageArgs,
        timeout: Duration,
    ) -> Result<usize, SpawnError> {
        use std::os::unix::process::CommandExt;
        let generation = args.generation;
        let stats_name = backdrive_rt::child::stats_name(id, generation);
        let heartbeat = match &self.heartbeat_prefix {
            Some(prefix) => {
                let path = Heartbeat::path_for(prefix, &stats_name);
                let _ = std::fs::remove_file(&path); // a restarted generation's leftover
                Some(Heartbeat::create(&path).map_err(|source| SpawnError::Heartbeat { path: path.clone(), source })?)
            }
            None => None,
        };
        let mut cmd = Command::new(exe);
        let joining = args.generation != backdrive_rt::child::FIRST_GENERATION || args.shadow;
        if let (true, Some(cpu)) = (joining, self.join_cpu) {
            // The child inherits the spawning thread's CPU affinity and policy: place this
            // thread (the launcher's, already on the housekeeping CPU once the pipeline runs),
            // not the child. No `pre_exec` closure, so std spawns with `posix_spawn`
            // (clone(CLONE_VM | CLONE_VFORK)) instead of `fork`: a fork copies the launcher's
            // page tables and its exec tears the copy down again, long non-preemptible kernel
            // work on the housekeeping CPU that held the plant off for 450 µs (ftrace).
            place_calling_thread(cpu);
        }
        if let Some(h) = &heartbeat {
            cmd.env(backdrive_rt::heartbeat::ENV_PATH, h.path());
        }
        let mut child = cmd
            .env(backdrive_rt::heartbeat::ENV_PARENT_PID, std::process::id().to_string())
            .args(["stage", id.name()])
            .args(args.to_args())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which then
            // stops the stages in the safe order.
            .process_group(0)
            .spawn()
            .map_err(|e| {
                if let Some(h) = &heartbeat {
                    h.unlink();
                }
                SpawnError::Exec { stage: id, exe: exe.to_path_buf(), source: e }
            })?;
        let pid = child.id();
        let stdout = child.stdout.take().expect("piped");
        let tx = self.tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let msg = if let Some(rest) = line.strip_prefix(READY) {
                    Line::Ready(id, serde_json::from_str(rest.trim()).unwrap_or(serde_json::Value::Null))
                } else if line.starts_with(DONE) {
                    Line::Done(id)
                } else if let Some(rest) = line.strip_prefix(FAIL) {
                    Line::Fail(id, rest.trim().to_string())
                } else {
                    backdrive_rt::elogln!("{}: {line}", id.name());
                    continue;
                };
                if tx.send(msg).is_err() {
                    break;
                }
            }
        });
        let stdin = child.stdin.take();
        self.procs.push(Proc {
            id,
            generation,
            retiring: false,
            child,
            pid,
            stdin,
            exit: None,
            ready: None,
            heartbeat,
            watch: None,
            hung: None,
            killed_at_stop: false,
        });
        let me = self.procs.len() - 1;
        let deadline = Instant::now() + timeout;
        let err = loop {
            match self.rx.recv_timeout(Duration::from_millis(5)) {
                Ok(Line::Ready(who, v)) => {
                    if let Some(p) = self.procs.iter_mut().rev().find(|p| p.id == who) {
                        p.ready = Some(v);
                    }
                    if who == id {
                        return Ok(me);
                    }
                }
                Ok(Line::Fail(who, why)) if who == id => break SpawnError::Failed { stage: who, why },
                Ok(Line::Fail(..)) => {}
                Ok(Line::Done(who)) => self.done.push(who),
                Err(_) => {}
            }
            self.reap();
            if let Some(st) = self.procs[me].exit {
                break SpawnError::Exited { stage: id, pid, status: st };
            }
            if Instant::now() > deadline {
                break SpawnError::NotReady { stage: id, timeout };
            }
        };
        let p = &mut self.procs[me];
        if p.exit.is_none() {
            p.retiring = true;
            let _ = p.child.kill();
            p.exit = p.child.wait().ok();
        }
        self.exited.retain(|&i| i != me);
        Err(err)
    }

    /// Marks (or ends) a hot-swap window in every live process's heartbeat: each stage then
    /// records the compute time of its cycles in the window apart from the others.
    pub fn mark_swap_window(&self, on: bool) {
        for p in self.procs.iter().filter(|p| p.exit.is_none()) {
            if let Some(h) = &p.heartbeat {
                h.set_swap_window(on);
            }
        }
    }

    /// Tells every live stage that a joining process is creating its ports (from its start
    /// until it is ready), or that it is done: the window of their connection slots.
    pub fn mark_ports_joining(&self, on: bool) {
        for p in self.procs.iter().filter(|p| p.exit.is_none()) {
            if let Some(h) = &p.heartbeat {
                h.set_ports_joining(on);
            }
        }
    }

    /// Sends one child the shared epoch (a process started into a running pipeline).
    pub fn start_one(&mut self, index: usize, t0_ns: u64) {
        let p = &mut self.procs[index];
        p.watch = Some(Watch::new(backdrive_rt::clock::now_ns().max(t0_ns)));
        if let Some(s) = p.stdin.as_mut() {
            let _ = writeln!(s, "start {t0_ns}");
            let _ = s.flush();
        }
    }

    /// Reads every live process's heartbeat at `now_ns` (CLOCK_MONOTONIC). The longest
    /// silent process whose cycle counter stalled beyond `limit_ns` (real time: hang_cycles ×
    /// period; `u64::MAX` on the simulated clock), or the active estimator generation
    /// (`unsound_gen`) when it ran `limit_cycles` cycles of valid input without a sound
    /// estimate. Returns its index and why.
    pub fn check_heartbeats(
        &mut self,
        now_ns: u64,
        limit_ns: u64,
        limit_cycles: u64,
        unsound_gen: Option<u32>,
    ) -> Option<(usize, String)> {
        let mut worst: Option<(usize, u64, String)> = None;
        for (i, p) in self.procs.iter_mut().enumerate() {
            let (Some(hb), Some(w)) = (&p.heartbeat, &mut p.watch) else { continue };
            if p.exit.is_some() || p.retiring || p.hung.is_some() {
                continue;
            }
            // The recorder runs at SCHED_OTHER and drains in batches: a slow recorder loses
            // no command, so it gets a looser bound than the real-time stages.
            let limit_ns = if p.id == StageId::Recorder { limit_ns.max(RECORDER_HANG_NS) } else { limit_ns };
            let why = match w.observe(hb.read(), now_ns, limit_ns, limit_cycles) {
                Health::Alive => continue,
                Health::Hung { for_ns, at } => (
                    for_ns,
                    match at {
                        0 => format!("hung: no cycle in {} ms since its start", for_ns / 1_000_000),
                        c => format!("hung: no cycle for {} ms after cycle {}", for_ns / 1_000_000, c - 1),
                    },
                ),
                Health::Unsound { cycles } if p.id == StageId::Estimator && unsound_gen == Some(p.generation) => {
                    (0, format!("unsound: no valid, finite estimate published in {cycles} cycles of valid input"))
                }
                Health::Unsound { .. } => continue,
            };
            if worst.as_ref().is_none_or(|(_, f, _)| why.0 > *f) {
                worst = Some((i, why.0, why.1));
            }
        }
        worst.map(|(i, _, why)| (i, why))
    }

    /// Simulated clock: when no process advanced for `limit_ns`, the one that stalls the
    /// lock-step — stopped (SIGSTOP), else spinning (running, CPU time growing), else the
    /// longest silent — with why.
    pub fn check_progress(&mut self, now_ns: u64, limit_ns: u64) -> Option<(usize, String)> {
        let mut newest = 0;
        let mut any = false;
        for p in self.procs.iter_mut() {
            let (Some(hb), Some(w)) = (&p.heartbeat, &mut p.watch) else { continue };
            if p.exit.is_some() || p.retiring {
                continue;
            }
            w.observe(hb.read(), now_ns, u64::MAX, u64::MAX);
            newest = newest.max(w.advanced_ns());
            any = true;
        }
        if !any || now_ns.saturating_sub(newest) <= limit_ns {
            return None;
        }
        let live: Vec<usize> = (0..self.procs.len())
            .filter(|&i| self.procs[i].exit.is_none() && !self.procs[i].retiring && self.procs[i].watch.is_some())
            .collect();
        let state = |i: usize| proc_state(self.procs[i].pid);
        let secs = now_ns.saturating_sub(newest) as f64 * 1e-9;
        let pick = live
            .iter()
            .copied()
            .find(|&i| matches!(state(i), Some(('T' | 't', _))))
            .map(|i| (i, "stopped (SIGSTOP or a debugger)"))
            .or_else(|| live.iter().copied().find(|&i| matches!(state(i), Some(('R', _)))).map(|i| (i, "spinning")))
            .or_else(|| {
                // It ran its last cycle but published nothing sound (a silent estimator): its
                // downstream waits for it.
                live.iter()
                    .copied()
                    .find(|&i| self.procs[i].heartbeat.as_ref().is_some_and(|h| matches!(h.read(), (c, s) if c > s)))
                    .map(|i| (i, "silent (its last cycle published nothing sound)"))
            })
            .or_else(|| {
                live.iter()
                    .copied()
                    .min_by_key(|&i| self.procs[i].watch.as_ref().map_or(0, |w| w.advanced_ns()))
                    .map(|i| (i, "the longest silent"))
            })?;
        let at = self.procs[pick.0].watch.as_ref().map_or(0, |w| w.cycles());
        Some((
            pick.0,
            format!(
                "hung: no process advanced for {secs:.1} s of wall time (simulated clock); this one is {} at cycle {}",
                pick.1,
                at.saturating_sub(1)
            ),
        ))
    }

    /// Kills a process the supervision judged hung or unsound; its exit is then handled like
    /// any other death (the estimator is restarted, any other stage stops the pipeline).
    pub fn kill_hung(&mut self, index: usize, why: String) {
        let p = &mut self.procs[index];
        p.hung = Some(why);
        let _ = p.child.kill();
    }

    /// Asks a child to stop (SIGTERM) and marks its exit as expected.
    pub fn retire(&mut self, index: usize) {
        let p = &mut self.procs[index];
        p.retiring = true;
        if p.exit.is_none() {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(p.pid as i32, libc::SIGTERM) };
        }
    }

    /// Kills a child that ignored [`Pipeline::retire`].
    pub fn kill(&mut self, index: usize) {
        let p = &mut self.procs[index];
        p.retiring = true;
        if p.exit.is_none() {
            let _ = p.child.kill();
        }
    }

    /// The exits reaped since the last call (indices into `procs`).
    pub fn take_exits(&mut self) -> Vec<usize> {
        self.reap();
        std::mem::take(&mut self.exited)
    }

    /// Messages from the children (DONE lines) since the last call.
    pub fn pump(&mut self) {
        while let Ok(l) = self.rx.try_recv() {
            if let Line::Done(who) = l {
                self.done.push(who);
            }
        }
    }

    /// Sends every child the shared epoch.
    pub fn start(&mut self, t0_ns: u64) {
        for p in &mut self.procs {
            p.watch = Some(Watch::new(backdrive_rt::clock::now_ns().max(t0_ns)));
            if let Some(s) = p.stdin.as_mut() {
                let _ = writeln!(s, "start {t0_ns}");
                let _ = s.flush();
            }
        }
    }

    /// Reaps exited children; returns (stage, pid, how) for each newly exited one (they are
    /// also queued for [`Pipeline::take_exits`]).
    pub fn reap(&mut self) -> Vec<(StageId, u32, String)> {
        let mut out = Vec::new();
        for (i, p) in self.procs.iter_mut().enumerate() {
            if p.exit.is_none() {
                if let Ok(Some(st)) = p.child.try_wait() {
                    p.exit = Some(st);
                    out.push((p.id, p.pid, p.describe()));
                    self.exited.push(i);
                }
            }
        }
        out
    }

    /// Stops the children in [`STOP_ORDER`]: SIGTERM, then SIGKILL after `grace`.
    /// After the actuator-writer the plant gets `settle` to apply the final zero.
    pub fn stop(&mut self, grace: Duration, settle: Duration) {
        for id in STOP_ORDER {
            for p in self.procs.iter_mut().filter(|p| p.id == id && p.exit.is_none()) {
                // SAFETY: signalling our own child.
                unsafe { libc::kill(p.pid as i32, libc::SIGTERM) };
                let deadline = Instant::now() + grace;
                loop {
                    if let Ok(Some(st)) = p.child.try_wait() {
                        p.exit = Some(st);
                        break;
                    }
                    if Instant::now() > deadline {
                        backdrive_rt::elogln!(
                            "backdrive: {} (pid {}) ignored SIGTERM for {grace:?}; sending SIGKILL",
                            id.name(),
                            p.pid
                        );
                        let _ = p.child.kill();
                        p.exit = p.child.wait().ok();
                        p.killed_at_stop = true;
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            if id == StageId::ActuatorWriter {
                std::thread::sleep(settle);
            }
        }
        for p in &self.procs {
            if let Some(h) = &p.heartbeat {
                h.unlink();
            }
        }
    }

    /// The processes that ignored SIGTERM at the stop and were killed.
    pub fn killed_at_stop(&self) -> impl Iterator<Item = &Proc> {
        self.procs.iter().filter(|p| p.killed_at_stop)
    }
}

/// State letter and CPU ticks (utime + stime) of a process, from `/proc/<pid>/stat`.
fn proc_state(pid: u32) -> Option<(char, u64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name may hold spaces and parentheses: fields start after the last ')'.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let state = f.first()?.chars().next()?;
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((state, ticks))
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        for p in &self.procs {
            if let Some(h) = &p.heartbeat {
                h.unlink();
            }
        }
    }
}

impl Default for Pipeline {
    fn default() -> Self {
        Self::new()
    }
}

/// Pins the calling thread to `cpu` at SCHED_OTHER (what a process started from it inherits).
/// Best effort: a failure leaves the thread where it was, and the child's stats tell where it
/// did its start-up (`startup_cpu`).
fn place_calling_thread(cpu: usize) {
    // SAFETY: a zeroed cpu_set_t with one CPU set, passed with its size, and a valid
    // sched_param, for the calling thread (0).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        let sp = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &sp);
    }
}
