//! The control channel of a running `backdrive launch`: a Unix socket in the run's IPC folder
//! (`<pipeline.ipc_root>/<run-id>/control.sock`), one JSON request line and one JSON answer
//! line per connection. `backdrive swap estimator` and `backdrive monitor` (read-only:
//! `{"cmd":"status"}`, answered with the live [`Snapshot`](backdrive_monitor::Snapshot))
//! are its clients.
//!
//! What it guarantees against other local users and misbehaving clients:
//!
//! - The socket is mode 0600 in a 0700 folder, and each connection's peer (`SO_PEERCRED`)
//!   must have our effective uid; anyone else is answered `permission denied`.
//! - Requests are read off the supervision loop, by an acceptor thread: at most
//!   [`MAX_REQUEST_BYTES`] per request and [`REQUEST_TIMEOUT`] in total per request (a silent
//!   or trickling client is cut off), at most [`MAX_PENDING`] requests being read, queued or
//!   swapped at once (more are answered `busy`). [`ControlServer::poll`] never blocks.
//!
//! And its clients against a misbehaving server (or a socket that is not a launcher's): an
//! answer is read by the same bounded reader ([`crate::bounded_line`]), at most
//! [`MAX_ANSWER_BYTES`]; a longer one is refused unread ([`CallError::AnswerTooLong`]).

use crate::bounded_line::{read_line_bounded, LineError};
use crate::hotswap::SwapRequest;
use serde::{Deserialize, Serialize};
use std::io::{BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub const SOCKET_NAME: &str = "control.sock";

/// The latest live snapshot, written by the supervision loop (`status::LiveBoard`), read by
/// the request threads that answer `status`.
pub type SharedSnapshot = Arc<std::sync::Mutex<Option<backdrive_monitor::Snapshot>>>;

/// The largest request line accepted (bytes, without the newline).
pub const MAX_REQUEST_BYTES: usize = 64 * 1024;
/// The largest answer line a client reads (bytes, without the newline): 1 MiB, about 8 times
/// the largest answer a launcher sends. That is a swap's record (`hotswap::SwapRecord`),
/// which echoes the request's `bin` and `set` (together at most [`MAX_REQUEST_BYTES`]: JSON
/// re-encoding never lengthens a string) and may quote them once more in its `reason`, plus
/// under 4 KiB of fixed fields: at most ~132 KiB. A `status` answer (the monitor's
/// [`Snapshot`](backdrive_monitor::Snapshot)) is smaller: two trends of `status::TREND_LEN` =
/// 500 numbers of at most 25 bytes, one row of about 400 bytes per running process and the run
/// folder's path, ~30 KiB. (`tests::the_largest_answers_fit_the_client_bound` builds both.)
pub const MAX_ANSWER_BYTES: usize = 1 << 20;
/// The whole request must arrive within this time of the connection's accept.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(2);
/// Requests being read, waiting for the swapper or being swapped, at most.
pub const MAX_PENDING: usize = 4;
/// An answer is written within this time or dropped (a client that does not read).
const WRITE_TIMEOUT: Duration = Duration::from_millis(200);

/// A request on the control socket.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case")]
pub enum ControlRequest {
    /// Hot-swap the estimator process.
    Swap {
        stage: String,
        #[serde(default)]
        bin: Option<PathBuf>,
        #[serde(default)]
        set: Vec<String>,
    },
    /// The live view of the running pipeline (`backdrive monitor`); read-only, answered by the
    /// request's own thread from the supervision loop's latest snapshot.
    Status,
}

/// One of the [`MAX_PENDING`] places; given back on drop.
struct Permit(Arc<AtomicUsize>);

impl Permit {
    fn take(count: &Arc<AtomicUsize>) -> Option<Permit> {
        count
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < MAX_PENDING).then_some(n + 1))
            .ok()
            .map(|_| Permit(count.clone()))
    }
}

impl Drop for Permit {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The connection a request's answer goes to; holds the request's place among the
/// [`MAX_PENDING`] until it is dropped (answered).
pub struct Reply {
    stream: UnixStream,
    _permit: Permit,
}

impl Write for Reply {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}

/// The launcher's listening side: an acceptor thread reads and checks the requests; the
/// supervision loop collects the valid ones with [`poll`](Self::poll).
pub struct ControlServer {
    path: PathBuf,
    status: SharedSnapshot,
    rx: Receiver<SwapRequest>,
    stop: Arc<AtomicBool>,
    acceptor: Option<std::thread::JoinHandle<()>>,
}

/// The uid of the process at the other end of a Unix socket (`SO_PEERCRED`).
pub fn peer_uid(stream: &UnixStream) -> std::io::Result<u32> {
    let mut cred = libc::ucred { pid: 0, uid: u32::MAX, gid: u32::MAX };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: `cred` and `len` are valid for writes of the sizes given; the fd is open.
    let r = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(cred.uid)
}

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Writes `{"ok": false, "reason": …}` (best effort, bounded in time) and closes.
fn refuse(mut stream: UnixStream, reason: &str) {
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let _ = writeln!(stream, "{}", serde_json::json!({"ok": false, "reason": reason}));
}

/// Why a request line was not read ([`read_request`]); the text is the refusal's reason.
#[derive(Debug)]
enum RequestError {
    Timeout { timeout: Duration },
    Io(std::io::Error),
    TooLarge { max: usize },
    NotUtf8,
    Closed,
}

impl std::fmt::Display for RequestError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RequestError::Timeout { timeout } => {
                write!(f, "no complete request line within {} ms", timeout.as_millis())
            }
            RequestError::Io(e) => write!(f, "cannot read the request: {e}"),
            RequestError::TooLarge { max } => write!(f, "request larger than {max} bytes: refused"),
            RequestError::NotUtf8 => write!(f, "bad request: not UTF-8"),
            RequestError::Closed => write!(f, "closed before a request was sent"),
        }
    }
}

/// A socket whose reads all end by `deadline`: each waits at most the time left, and none
/// starts after it (`TimedOut`).
struct ByDeadline<'a> {
    stream: &'a UnixStream,
    deadline: Instant,
}

impl Read for ByDeadline<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        use std::io::ErrorKind::{Interrupted, TimedOut, WouldBlock};
        loop {
            let left = self.deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(TimedOut.into());
            }
            self.stream.set_read_timeout(Some(left))?;
            match (&mut &*self.stream).read(buf) {
                Err(e) if matches!(e.kind(), WouldBlock | TimedOut | Interrupted) => continue,
                r => return r,
            }
        }
    }
}

/// Reads one request line: at most `max` bytes, all of it within `timeout` of the call.
fn read_request(stream: &mut UnixStream, max: usize, timeout: Duration) -> Result<String, RequestError> {
    let mut r = BufReader::with_capacity(4096, ByDeadline { stream, deadline: Instant::now() + timeout });
    read_line_bounded(&mut r, max).map_err(|e| match e {
        LineError::TooLong { .. } => RequestError::TooLarge { max },
        LineError::NotUtf8 => RequestError::NotUtf8,
        LineError::Closed => RequestError::Closed,
        LineError::Io(e) if e.kind() == std::io::ErrorKind::TimedOut => RequestError::Timeout { timeout },
        LineError::Io(e) => RequestError::Io(e),
    })
}

/// Serves one accepted connection of ours (its own thread): reads, parses and hands a valid
/// swap request to the supervision loop; answers anything else itself.
fn serve(mut stream: UnixStream, permit: Permit, tx: Sender<SwapRequest>, status: SharedSnapshot) {
    let line = match read_request(&mut stream, MAX_REQUEST_BYTES, REQUEST_TIMEOUT) {
        Ok(l) => l,
        Err(reason) => return refuse(stream, &reason.to_string()),
    };
    match serde_json::from_str::<ControlRequest>(line.trim()) {
        Ok(ControlRequest::Swap { stage, bin, set }) if stage == "estimator" => {
            let _ = stream.set_read_timeout(None);
            let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
            let reply = Reply { stream, _permit: permit };
            // A closed channel (the server is gone) drops the request and its connection.
            let _ = tx.send(SwapRequest { bin, sets: set, reply: Some(Box::new(reply)), scheduled: false });
        }
        Ok(ControlRequest::Swap { stage, .. }) => {
            refuse(stream, &format!("only the estimator can be hot-swapped, not `{stage}`"))
        }
        Ok(ControlRequest::Status) => {
            let snap = status.lock().ok().and_then(|g| g.clone());
            let Some(snap) = snap else { return refuse(stream, "no status yet; try again") };
            let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
            let _ = writeln!(stream, "{}", serde_json::json!({"ok": true, "status": snap}));
            drop(permit);
        }
        Err(e) => refuse(stream, &format!("bad request: {e}")),
    }
}

/// Accepts until `stop`: checks the peer, takes a place, starts the connection's reader.
fn accept_loop(listener: UnixListener, tx: Sender<SwapRequest>, stop: Arc<AtomicBool>, status: SharedSnapshot) {
    let pending = Arc::new(AtomicUsize::new(0));
    let me = euid();
    while !stop.load(Ordering::Acquire) {
        let mut pfd = libc::pollfd { fd: listener.as_raw_fd(), events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd; a 50 ms timeout bounds the wait for `stop`.
        unsafe { libc::poll(&mut pfd, 1, 50) };
        loop {
            let stream = match listener.accept() {
                Ok((s, _)) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(_) => {
                    std::thread::sleep(Duration::from_millis(10)); // EMFILE and the like
                    break;
                }
            };
            if stream.set_nonblocking(false).is_err() {
                continue;
            }
            match peer_uid(&stream) {
                Ok(uid) if uid == me => {}
                _ => {
                    refuse(stream, "permission denied");
                    continue;
                }
            }
            let Some(permit) = Permit::take(&pending) else {
                refuse(stream, &format!("busy: {MAX_PENDING} requests are already in flight; try again later"));
                continue;
            };
            let (tx, status) = (tx.clone(), status.clone());
            let Ok(second) = stream.try_clone() else { continue };
            let started = std::thread::Builder::new()
                .name("control-request".into())
                .spawn(move || serve(stream, permit, tx, status));
            if started.is_err() {
                refuse(second, "busy: cannot serve the request now; try again later");
            }
        }
    }
}

impl ControlServer {
    /// Binds `<ipc_dir>/control.sock` (mode 0600) and starts the acceptor thread.
    pub fn bind(ipc_dir: &Path) -> std::io::Result<ControlServer> {
        use std::os::unix::fs::PermissionsExt;
        let path = ipc_dir.join(SOCKET_NAME);
        let _ = std::fs::remove_file(&path);
        let listener = UnixListener::bind(&path)?;
        // Whatever the umask gave it: only we may connect (the folder is 0700 as well).
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
        listener.set_nonblocking(true)?;
        let (tx, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let status = SharedSnapshot::default();
        let status2 = status.clone();
        let acceptor = std::thread::Builder::new()
            .name("control-socket".into())
            .spawn(move || accept_loop(listener, tx, stop2, status2))?;
        Ok(ControlServer { path, status, rx, stop, acceptor: Some(acceptor) })
    }

    /// Where the supervision loop puts the latest live snapshot (`status` requests read it).
    pub fn status(&self) -> SharedSnapshot {
        self.status.clone()
    }

    /// The valid swap requests that arrived since the last call (bad ones were answered
    /// already). Never blocks.
    pub fn poll(&self) -> Vec<SwapRequest> {
        self.rx.try_iter().collect()
    }
}

impl Drop for ControlServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.acceptor.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The control sockets of running launchers under `ipc_root` (the ones that accept).
pub fn find_sockets(ipc_root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(ipc_root)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path().join(SOCKET_NAME))
        .filter(|p| UnixStream::connect(p).is_ok())
        .collect();
    v.sort();
    v
}

/// Why `backdrive swap` got no answer from a launcher ([`call`]).
#[derive(Debug)]
pub enum CallError {
    Connect {
        socket: PathBuf,
        source: std::io::Error,
    },
    /// The socket is served by another user's process: the request was not sent.
    OtherUser {
        socket: PathBuf,
        uid: u32,
    },
    PeerCheck {
        socket: PathBuf,
        source: std::io::Error,
    },
    /// Setting the read timeout failed.
    Socket(std::io::Error),
    Encode(serde_json::Error),
    Send(std::io::Error),
    NoAnswer(LineError),
    /// The answer is longer than any a launcher sends: not read.
    AnswerTooLong {
        socket: PathBuf,
        max_bytes: usize,
    },
    BadAnswer {
        line: String,
        source: serde_json::Error,
    },
}

impl std::fmt::Display for CallError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CallError::Connect { socket, source } => write!(f, "cannot connect to {}: {source}", socket.display()),
            CallError::OtherUser { socket, uid } => {
                write!(f, "{} is served by uid {uid}, not by this user: not sent", socket.display())
            }
            CallError::PeerCheck { socket, source } => {
                write!(f, "{}: cannot check who serves it: {source}", socket.display())
            }
            CallError::Socket(e) => write!(f, "{e}"),
            CallError::Encode(e) => write!(f, "{e}"),
            CallError::Send(e) => write!(f, "cannot send the request: {e}"),
            CallError::NoAnswer(e) => write!(f, "no answer from the launcher: {e}"),
            CallError::AnswerTooLong { socket, max_bytes } => write!(
                f,
                "the answer on {} is longer than {max_bytes} bytes, more than any launcher sends: not read \
                 (is it a `backdrive launch` control socket?)",
                socket.display()
            ),
            CallError::BadAnswer { line, source } => write!(f, "bad answer from the launcher ({source}): {line}"),
        }
    }
}

impl std::error::Error for CallError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CallError::Connect { source, .. } | CallError::PeerCheck { source, .. } => Some(source),
            CallError::Socket(e) | CallError::Send(e) => Some(e),
            CallError::NoAnswer(e) => Some(e),
            CallError::Encode(e) | CallError::BadAnswer { source: e, .. } => Some(e),
            CallError::OtherUser { .. } | CallError::AnswerTooLong { .. } => None,
        }
    }
}

/// Why `backdrive swap` did not get its request answered; printed once by `main.rs` as
/// `backdrive swap: <message>`, exit [`SwapError::exit_code`] (2 bad arguments, 3 no
/// running launcher).
#[derive(Debug)]
pub enum SwapError {
    /// Only the estimator can be hot-swapped.
    NotSwappable { stage: String },
    /// `--bin` does not resolve.
    Bin { bin: PathBuf, source: std::io::Error },
    /// No control socket under `root` accepts.
    NoLauncher { root: PathBuf },
    /// More than one does: `--socket` must pick one.
    SeveralLaunchers { sockets: Vec<PathBuf> },
    /// The request went unanswered.
    Call(CallError),
}

impl SwapError {
    pub fn exit_code(&self) -> i32 {
        match self {
            SwapError::NotSwappable { .. } | SwapError::Bin { .. } | SwapError::SeveralLaunchers { .. } => {
                crate::exit::BAD_CONFIG
            }
            SwapError::NoLauncher { .. } | SwapError::Call(_) => crate::exit::REFUSED,
        }
    }
}

impl std::fmt::Display for SwapError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SwapError::NotSwappable { stage } => write!(f, "only the estimator can be hot-swapped (got `{stage}`)"),
            SwapError::Bin { bin, source } => write!(f, "--bin {}: {source}", bin.display()),
            SwapError::NoLauncher { root } => {
                write!(f, "no running `backdrive launch` found under {}", root.display())
            }
            SwapError::SeveralLaunchers { sockets } => {
                write!(f, "several running launchers; pick one with --socket:")?;
                for s in sockets {
                    write!(f, "\n  {}", s.display())?;
                }
                Ok(())
            }
            SwapError::Call(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for SwapError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SwapError::Bin { source, .. } => Some(source),
            SwapError::Call(e) => Some(e),
            _ => None,
        }
    }
}

/// Sends one request and waits for the answer line.
pub fn call(socket: &Path, req: &ControlRequest, timeout: Duration) -> Result<serde_json::Value, CallError> {
    let sock = || socket.to_path_buf();
    let mut s = UnixStream::connect(socket).map_err(|source| CallError::Connect { socket: sock(), source })?;
    // Only a launcher of this user (or root's) gets the request.
    match peer_uid(&s) {
        Ok(uid) if uid == euid() || uid == 0 => {}
        Ok(uid) => return Err(CallError::OtherUser { socket: sock(), uid }),
        Err(source) => return Err(CallError::PeerCheck { socket: sock(), source }),
    }
    s.set_read_timeout(Some(timeout)).map_err(CallError::Socket)?;
    let sent = writeln!(s, "{}", serde_json::to_string(req).map_err(CallError::Encode)?);
    // A refusal (permission denied, busy) may come before the request was read: the answer
    // is still there to read when the write failed.
    let line = match read_line_bounded(&mut BufReader::new(s), MAX_ANSWER_BYTES) {
        Ok(line) => line,
        Err(LineError::TooLong { max_bytes }) => return Err(CallError::AnswerTooLong { socket: sock(), max_bytes }),
        Err(e) => {
            return Err(match sent {
                Err(w) => CallError::Send(w),
                Ok(()) => CallError::NoAnswer(e),
            })
        }
    };
    serde_json::from_str(line.trim()).map_err(|source| CallError::BadAnswer { line, source })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn test_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bd-ctl-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Polls until `n` requests arrived (or 5 s).
    fn poll_for(server: &ControlServer, n: usize) -> Vec<SwapRequest> {
        let mut got = Vec::new();
        for _ in 0..1000 {
            got.extend(server.poll());
            if got.len() >= n {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        got
    }

    fn answer(s: UnixStream) -> serde_json::Value {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let line = read_line_bounded(&mut BufReader::new(s), MAX_ANSWER_BYTES).unwrap();
        serde_json::from_str(line.trim()).unwrap_or_else(|e| panic!("{e}: {line:?}"))
    }

    /// The largest answers a launcher sends fit [`MAX_ANSWER_BYTES`] with the margin its doc
    /// states: a swap record echoing a request of [`MAX_REQUEST_BYTES`] (all of it `set`) and
    /// quoting it again in its reason; a status snapshot with full trends of the longest
    /// numbers, sixteen processes and a 4096-byte run folder path.
    #[test]
    fn the_largest_answers_fit_the_client_bound() {
        let set = vec!["estimator.observer_gain_per_s=".to_string() + &"9".repeat(MAX_REQUEST_BYTES - 64)];
        let rec = crate::hotswap::SwapRecord {
            reason: Some(format!("refused: {}", set[0])),
            bin: Some("/".repeat(4096)),
            set,
            old_pid: u32::MAX,
            new_pid: u32::MAX,
            start_cycle: u64::MAX,
            end_cycle: u64::MAX,
            switch_cycle: u64::MAX,
            max_abs_dtau_at_switch_nm: -1.2345678901234567e-300,
            ..Default::default()
        };
        let swap = serde_json::to_string(&rec).unwrap();
        let longest = -1.2345678901234567e-300_f64;
        let view = backdrive_monitor::StageView {
            name: "estimator.g4294967295".into(),
            pid: u32::MAX,
            core: Some(usize::MAX),
            loop_cpu: Some(usize::MAX),
            priority: i32::MIN,
            cycles: u64::MAX,
            wakeup_last_s: Some(backdrive_monitor::Percentiles { count: u64::MAX, ..Default::default() }),
            wakeup_since_start: Some(backdrive_monitor::Percentiles { count: u64::MAX, ..Default::default() }),
            missed_releases: u64::MAX,
            stale_inputs: u64::MAX,
            state: "retiring".into(),
        };
        let snap = backdrive_monitor::Snapshot {
            run_dir: "/".repeat(4096),
            stages: vec![view; 16],
            angle_rad: vec![longest; crate::status::TREND_LEN],
            torque_nm: vec![longest; crate::status::TREND_LEN],
            ..Default::default()
        };
        let status = serde_json::json!({"ok": true, "status": snap}).to_string();
        assert!(swap.len() < 140 * 1024, "the swap answer: {} bytes", swap.len());
        assert!(status.len() < 40 * 1024, "the status answer: {} bytes", status.len());
        assert!(swap.len().max(status.len()) < MAX_ANSWER_BYTES / 7, "the bound's margin of about 8");
    }

    /// Asserts that the server's answer `v` refuses the request for a reason containing `why`.
    fn assert_refused(v: &serde_json::Value, why: &str) {
        assert_eq!(v["ok"], false, "{v}");
        assert!(v["reason"].as_str().unwrap().contains(why), "{v}");
    }

    const SWAP: &str = "{\"cmd\":\"swap\",\"stage\":\"estimator\"}\n";

    #[test]
    fn a_swap_request_travels_over_the_socket() {
        let dir = test_dir("travel");
        let server = ControlServer::bind(&dir).unwrap();
        assert_eq!(find_sockets(&dir.parent().unwrap().join("no-such-root")), Vec::<PathBuf>::new());
        let sock = dir.join(SOCKET_NAME);
        let client = std::thread::spawn(move || {
            let req = ControlRequest::Swap { stage: "estimator".into(), bin: None, set: vec!["estimator.x=1".into()] };
            call(&sock, &req, Duration::from_secs(10))
        });
        let mut got = poll_for(&server, 1);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].sets, vec!["estimator.x=1".to_string()]);
        let mut reply = got.pop().unwrap().reply.unwrap();
        writeln!(reply, "{}", serde_json::json!({"ok": true})).unwrap();
        drop(reply);
        assert_eq!(client.join().unwrap().unwrap()["ok"], true);
        drop(server);
        assert!(!dir.join(SOCKET_NAME).exists(), "the socket is removed with the server");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Under umask 000 a bound socket would be 0777: the server makes it 0600.
    /// `status` (the monitor's only request) is answered by the request's thread from the
    /// latest snapshot, never reaches the swapper, and says so while there is none yet.
    #[test]
    fn a_status_request_gets_the_latest_snapshot() {
        let dir = test_dir("status");
        let server = ControlServer::bind(&dir).unwrap();
        let sock = dir.join(SOCKET_NAME);
        let v = call(&sock, &ControlRequest::Status, Duration::from_secs(5)).unwrap();
        assert_refused(&v, "no status yet");
        let snap = backdrive_monitor::Snapshot { launcher_pid: 7, uptime_s: 1.5, ..Default::default() };
        *server.status().lock().unwrap() = Some(snap.clone());
        let v = call(&sock, &ControlRequest::Status, Duration::from_secs(5)).unwrap();
        assert_eq!(v["ok"], true, "{v}");
        let got: backdrive_monitor::Snapshot = serde_json::from_value(v["status"].clone()).unwrap();
        assert_eq!(got, snap);
        assert!(server.poll().is_empty(), "nothing reaches the swapper");
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_socket_is_mode_0600_whatever_the_umask() {
        let dir = test_dir("mode");
        // SAFETY: umask has no preconditions (process-wide: restored right after the bind).
        let old = unsafe { libc::umask(0) };
        let server = ControlServer::bind(&dir);
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let server = server.unwrap();
        let mode = std::fs::metadata(dir.join(SOCKET_NAME)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "socket mode {mode:o}");
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A client that connects and sends nothing, or trickles a byte at a time, never holds up
    /// `poll()` (the supervision loop), nor another client; the trickler is cut off after
    /// REQUEST_TIMEOUT in total.
    #[test]
    fn silent_and_trickling_clients_do_not_block_poll() {
        let dir = test_dir("silent");
        let server = ControlServer::bind(&dir).unwrap();
        let sock = dir.join(SOCKET_NAME);
        let silent = UnixStream::connect(&sock).unwrap();
        let trickler = UnixStream::connect(&sock).unwrap();
        let mut w = trickler.try_clone().unwrap();
        let t0 = Instant::now();
        std::thread::spawn(move || {
            for b in SWAP.bytes().take(SWAP.len() - 1) {
                if w.write_all(&[b]).is_err() || t0.elapsed() > Duration::from_secs(8) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(150));
            }
        });
        let reader = std::thread::spawn(move || (answer(trickler), t0.elapsed()));
        let mut worst = Duration::ZERO;
        // nothing to collect yet: each poll() returns at once
        while t0.elapsed() < Duration::from_millis(300) {
            let t = Instant::now();
            assert!(server.poll().is_empty());
            worst = worst.max(t.elapsed());
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut valid = UnixStream::connect(&sock).unwrap();
        valid.write_all(SWAP.as_bytes()).unwrap();
        let mut got = Vec::new();
        while t0.elapsed() < Duration::from_millis(1500) && got.is_empty() {
            let t = Instant::now();
            got = server.poll();
            worst = worst.max(t.elapsed());
            std::thread::sleep(Duration::from_millis(1));
        }
        // A poll() that read inline would block for the 2 s request timeout; 500 ms is far
        // above this VM's ~10 ms host stalls and far below that failure.
        assert!(worst < Duration::from_millis(500), "poll() took {worst:?} with a silent client connected");
        assert_eq!(got.len(), 1, "a valid request passes while a silent client is connected");
        let (v, after) = reader.join().unwrap();
        assert_refused(&v, "no complete request");
        assert!(after < REQUEST_TIMEOUT + Duration::from_millis(800), "trickler cut off after {after:?}");
        drop(silent);
        drop(got);
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_oversized_request_is_refused() {
        let dir = test_dir("big");
        let server = ControlServer::bind(&dir).unwrap();
        let s = UnixStream::connect(dir.join(SOCKET_NAME)).unwrap();
        let mut w = s.try_clone().unwrap();
        std::thread::spawn(move || {
            // 1 MiB with no newline; the server stops reading at 64 KiB
            let chunk = vec![b' '; 64 * 1024];
            for _ in 0..16 {
                if w.write_all(&chunk).is_err() {
                    break;
                }
            }
        });
        assert_refused(&answer(s), "larger than 65536 bytes");
        assert!(server.poll().is_empty());
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// MAX_PENDING requests (read, queued, or being swapped while their answer is open) at
    /// once; the next connection is answered "busy" right away; a place frees when a request
    /// is answered.
    #[test]
    fn more_than_max_pending_requests_are_answered_busy() {
        let dir = test_dir("busy");
        let server = ControlServer::bind(&dir).unwrap();
        let sock = dir.join(SOCKET_NAME);
        let mut clients = Vec::new();
        for _ in 0..MAX_PENDING {
            let mut c = UnixStream::connect(&sock).unwrap();
            c.write_all(SWAP.as_bytes()).unwrap();
            clients.push(c);
        }
        let mut held = poll_for(&server, MAX_PENDING);
        assert_eq!(held.len(), MAX_PENDING);
        let t = Instant::now();
        let extra = UnixStream::connect(&sock).unwrap();
        let v = answer(extra);
        assert!(v["reason"].as_str().unwrap().starts_with("busy"), "{v}");
        // Answered before reading: well under the 2 s a read of the request could take.
        assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
        // one answered: a place is free again
        drop(held.pop());
        let mut again = UnixStream::connect(&sock).unwrap();
        again.write_all(SWAP.as_bytes()).unwrap();
        assert_eq!(poll_for(&server, 1).len(), 1);
        drop(held);
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_peer_uid_is_ours() {
        let dir = test_dir("cred");
        let server = ControlServer::bind(&dir).unwrap();
        let s = UnixStream::connect(dir.join(SOCKET_NAME)).unwrap();
        assert_eq!(peer_uid(&s).unwrap(), euid(), "SO_PEERCRED names our uid");
        drop(s);
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Another user who can reach the socket (a mode as loose as under umask 000) is answered
    /// "permission denied". Needs root (to run a client as `nobody`): fails in CI without it,
    /// skipped (saying so) elsewhere.
    #[test]
    fn another_users_connection_is_denied() {
        if !crate::runfolder::tests::require_root("another_users_connection_is_denied") {
            return;
        }
        let dir = test_dir("other-user");
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        let server = ControlServer::bind(&dir).unwrap();
        let sock = dir.join(SOCKET_NAME);
        std::fs::set_permissions(&sock, std::fs::Permissions::from_mode(0o777)).unwrap();
        use std::os::unix::process::CommandExt;
        let script = "import socket,sys\ns=socket.socket(socket.AF_UNIX)\ns.connect(sys.argv[1])\n\
                      try: s.sendall(b'{\"cmd\":\"swap\",\"stage\":\"estimator\"}\\n')\nexcept OSError: pass\ns.settimeout(10)\n\
                      print(s.makefile().readline().strip())\n";
        let o = std::process::Command::new("/usr/bin/python3")
            .args(["-c", script])
            .arg(&sock)
            .uid(65534)
            .gid(65534)
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(o.status.success(), "{out}{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        assert_eq!(v, serde_json::json!({"ok": false, "reason": "permission denied"}));
        assert!(server.poll().is_empty(), "nothing reaches the swapper");
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
