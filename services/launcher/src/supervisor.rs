//! Starting, supervising and stopping the stage processes.
//!
//! Start: in dependency order, each with a readiness handshake (`BACKDRIVE READY` on its
//! stdout) before the next; then one shared epoch T0 for all (`start <T0>` on stdin).
//! Supervision: children are reaped as soon as they exit (so iceoryx2 sees dead nodes).
//! Stop: actuator-writer first (it writes a final zero command, which the plant applies), then
//! upstream to downstream, the plant, and the recorder last so it drains the trace.

use backdrive_rt::child::{DONE, FAIL, READY};
use backdrive_types::StageId;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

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
        Pipeline { procs: Vec::new(), rx, tx, done: Vec::new(), exited: Vec::new() }
    }

    /// Starts `id` and waits for its readiness (or failure) up to `timeout`.
    pub fn spawn(
        &mut self,
        id: StageId,
        exe: &std::path::Path,
        run_dir: &std::path::Path,
        timeout: Duration,
    ) -> Result<(), String> {
        let args = backdrive_rt::child::StageArgs {
            run_dir: run_dir.to_path_buf(),
            generation: backdrive_rt::child::FIRST_GENERATION,
            shadow: false,
            sets: Vec::new(),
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
    ) -> Result<usize, String> {
        use std::os::unix::process::CommandExt;
        let generation = args.generation;
        let mut child = Command::new(exe)
            .args(["stage", id.name()])
            .args(args.to_args())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which then
            // stops the stages in the safe order.
            .process_group(0)
            .spawn()
            .map_err(|e| format!("cannot start {} ({}): {e}", id.name(), exe.display()))?;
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
                    eprintln!("{}: {line}", id.name());
                    continue;
                };
                if tx.send(msg).is_err() {
                    break;
                }
            }
        });
        let stdin = child.stdin.take();
        self.procs.push(Proc { id, generation, retiring: false, child, pid, stdin, exit: None, ready: None });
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
                Ok(Line::Fail(who, why)) if who == id => break format!("{} failed to start: {why}", who.name()),
                Ok(Line::Fail(..)) => {}
                Ok(Line::Done(who)) => self.done.push(who),
                Err(_) => {}
            }
            self.reap();
            if let Some(st) = self.procs[me].exit {
                break format!("{} (pid {pid}) exited during start-up: {}", id.name(), describe_exit(&st));
            }
            if Instant::now() > deadline {
                break format!("{} did not become ready within {:?}", id.name(), timeout);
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

    /// Sends one child the shared epoch (a process started into a running pipeline).
    pub fn start_one(&mut self, index: usize, t0_ns: u64) {
        if let Some(s) = self.procs[index].stdin.as_mut() {
            let _ = writeln!(s, "start {t0_ns}");
            let _ = s.flush();
        }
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
                    out.push((p.id, p.pid, describe_exit(&st)));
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
                        eprintln!(
                            "backdrive: {} (pid {}) ignored SIGTERM for {grace:?}; sending SIGKILL",
                            id.name(),
                            p.pid
                        );
                        let _ = p.child.kill();
                        p.exit = p.child.wait().ok();
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            if id == StageId::ActuatorWriter {
                std::thread::sleep(settle);
            }
        }
    }
}

impl Default for Pipeline {
    fn default() -> Self {
        Self::new()
    }
}
