//! `backdrive monitor`: finds the running launcher's control socket, polls it with `status`
//! requests (the same framing, limits and peer check as `backdrive swap`), and runs the
//! terminal UI of [`backdrive_monitor`] on the answers, or prints headless frames.

use crate::control::{self, CallError, ControlRequest};
use backdrive_monitor::Snapshot;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How long one `status` request may take before the poll counts as failed.
pub const STATUS_TIMEOUT: Duration = Duration::from_secs(2);

/// Why `backdrive monitor` stopped without the user's `q`; printed once by `main.rs` as
/// `backdrive monitor: <message>`, exit [`MonitorError::exit_code`].
#[derive(Debug)]
pub enum MonitorError {
    /// No control socket under `root` accepts.
    NoLauncher { root: PathBuf },
    /// More than one does: `--socket` must pick one.
    SeveralLaunchers { sockets: Vec<PathBuf> },
    /// A poll failed (headless frames): the launch ended, or it refused the request.
    Lost { why: String },
    /// The terminal could not be set up or drawn on.
    Terminal(std::io::Error),
}

impl MonitorError {
    pub fn exit_code(&self) -> i32 {
        match self {
            MonitorError::SeveralLaunchers { .. } => crate::exit::BAD_CONFIG,
            MonitorError::NoLauncher { .. } | MonitorError::Lost { .. } => crate::exit::REFUSED,
            MonitorError::Terminal(_) => crate::exit::PIPELINE_FAILED,
        }
    }
}

impl std::fmt::Display for MonitorError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MonitorError::NoLauncher { root } => {
                write!(f, "no running `backdrive launch` found under {}", root.display())
            }
            MonitorError::SeveralLaunchers { sockets } => {
                write!(f, "several running launchers; pick one with --socket:")?;
                for s in sockets {
                    write!(f, "\n  {}", s.display())?;
                }
                Ok(())
            }
            MonitorError::Lost { why } => write!(f, "{why}"),
            MonitorError::Terminal(e) => {
                write!(f, "cannot use this terminal ({e}); `--frames N` prints frames without one")
            }
        }
    }
}

impl std::error::Error for MonitorError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            MonitorError::Terminal(e) => Some(e),
            _ => None,
        }
    }
}

/// One `status` request: the snapshot, or a one-line reason (the launch ended, a refusal).
pub fn fetch(socket: &Path) -> Result<Snapshot, String> {
    let v = control::call(socket, &ControlRequest::Status, STATUS_TIMEOUT).map_err(|e| match e {
        CallError::Connect { .. } => format!("the launch is not running any more: {e}"),
        CallError::NoAnswer(_) | CallError::BadAnswer { .. } => format!("the launch stopped answering: {e}"),
        e => e.to_string(),
    })?;
    if v["ok"] != serde_json::Value::Bool(true) {
        return Err(format!("the launcher refused the status request: {}", v["reason"].as_str().unwrap_or("?")));
    }
    serde_json::from_value(v["status"].clone()).map_err(|e| format!("bad status from the launcher: {e}"))
}

/// The socket to watch: `--socket`, else the one running launcher under `ipc_root`.
pub fn pick_socket(socket: Option<PathBuf>, ipc_root: &Path) -> Result<PathBuf, MonitorError> {
    if let Some(s) = socket {
        return Ok(s);
    }
    let mut found = control::find_sockets(ipc_root);
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(MonitorError::NoLauncher { root: ipc_root.to_path_buf() }),
        _ => Err(MonitorError::SeveralLaunchers { sockets: found }),
    }
}

/// What `backdrive monitor` was asked for.
pub struct MonitorArgs {
    pub socket: PathBuf,
    /// Headless: print this many frames and exit (None: the interactive UI).
    pub frames: Option<u32>,
    pub interval: Duration,
    pub size: (u16, u16),
}

/// Moves the calling process onto the CPUs the launcher `pid` may run on (the housekeeping
/// CPU of a real-time run: the launcher pins itself there), so the monitor's own work never
/// lands on a real-time stage's core. Best effort: false when it could not.
pub fn follow_launcher_affinity(pid: u32) -> bool {
    // SAFETY: a zeroed cpu_set_t filled by the kernel and passed back with its size.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        let size = std::mem::size_of::<libc::cpu_set_t>();
        libc::sched_getaffinity(pid as libc::pid_t, size, &mut set) == 0 && libc::sched_setaffinity(0, size, &set) == 0
    }
}

/// Runs the monitor until `q` (interactive) or the last frame (headless).
pub fn run(args: &MonitorArgs) -> Result<(), MonitorError> {
    let socket = args.socket.clone();
    let mut placed = false;
    let poll = || {
        let s = fetch(&socket)?;
        if !placed {
            placed = follow_launcher_affinity(s.launcher_pid);
        }
        Ok(s)
    };
    match args.frames {
        None => backdrive_monitor::run_tui(poll, args.interval).map_err(MonitorError::Terminal),
        Some(n) => {
            let mut out = std::io::stdout().lock();
            backdrive_monitor::run_frames(poll, n, args.interval, args.size, &mut out)
                .map_err(|why| MonitorError::Lost { why })
        }
    }
}
