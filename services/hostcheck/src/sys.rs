//! Host access: files under a root (so tests can use a fake tree), errno texts, `uname(2)`,
//! `getrlimit(2)`, and the probe that tries `mlockall`/`SCHED_FIFO`/affinity in a forked child.

use std::path::PathBuf;
use std::time::{Duration, Instant};

/// A host file that could not be read, opened or listed: its path as asked for (under the
/// root) and the error. The text is the check's reason: "<path> absent", or "<path>: <errno
/// name and text>".
#[derive(Debug)]
pub(crate) struct HostFileError {
    pub(crate) path: String,
    pub(crate) error: std::io::Error,
}

impl HostFileError {
    fn new(path: &str, error: std::io::Error) -> HostFileError {
        HostFileError { path: path.to_string(), error }
    }
}

impl std::fmt::Display for HostFileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&io_reason(&self.path, &self.error))
    }
}

impl std::error::Error for HostFileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.error)
    }
}

/// File access relative to a root ("/" in production, a temp tree in tests).
pub(crate) struct Fs {
    pub(crate) root: PathBuf,
}

impl Fs {
    pub(crate) fn real() -> Fs {
        Fs { root: PathBuf::from("/") }
    }
    fn path(&self, p: &str) -> PathBuf {
        self.root.join(p.trim_start_matches('/'))
    }
    pub(crate) fn read(&self, p: &str) -> Result<String, HostFileError> {
        std::fs::read_to_string(self.path(p)).map_err(|e| HostFileError::new(p, e))
    }
    pub(crate) fn read_trim(&self, p: &str) -> Result<String, HostFileError> {
        self.read(p).map(|s| s.trim().to_string())
    }
    pub(crate) fn open(&self, p: &str) -> Result<std::fs::File, HostFileError> {
        std::fs::File::open(self.path(p)).map_err(|e| HostFileError::new(p, e))
    }
    pub(crate) fn exists(&self, p: &str) -> bool {
        self.path(p).exists()
    }
    /// Entries as (name, is_dir), sorted by name.
    pub(crate) fn list_dir(&self, p: &str) -> Result<Vec<(String, bool)>, HostFileError> {
        let rd = std::fs::read_dir(self.path(p)).map_err(|e| HostFileError::new(p, e))?;
        let mut v: Vec<(String, bool)> = rd
            .filter_map(|e| e.ok())
            .map(|e| (e.file_name().to_string_lossy().into_owned(), e.file_type().map(|t| t.is_dir()).unwrap_or(false)))
            .collect();
        v.sort();
        Ok(v)
    }
    pub(crate) fn open_write(&self, p: &str) -> Result<(), HostFileError> {
        std::fs::OpenOptions::new().write(true).open(self.path(p)).map(drop).map_err(|e| HostFileError::new(p, e))
    }
}

fn io_reason(p: &str, e: &std::io::Error) -> String {
    match (e.kind(), e.raw_os_error()) {
        (std::io::ErrorKind::NotFound, _) => format!("{p} absent"),
        (_, Some(n)) => format!("{p}: {}", errno_text(n)),
        _ => format!("{p}: {e}"),
    }
}

pub(crate) fn errno_name(e: i32) -> &'static str {
    match e {
        libc::EPERM => "EPERM",
        libc::ENOENT => "ENOENT",
        libc::ESRCH => "ESRCH",
        libc::EINTR => "EINTR",
        libc::EIO => "EIO",
        libc::EAGAIN => "EAGAIN",
        libc::ENOMEM => "ENOMEM",
        libc::EACCES => "EACCES",
        libc::EBUSY => "EBUSY",
        libc::EINVAL => "EINVAL",
        libc::ENOSYS => "ENOSYS",
        libc::EOPNOTSUPP => "EOPNOTSUPP",
        _ => "errno",
    }
}

/// "EPERM (Operation not permitted)".
pub(crate) fn errno_text(e: i32) -> String {
    let msg = std::io::Error::from_raw_os_error(e).to_string();
    let msg = msg.split(" (os error").next().unwrap_or("").to_string();
    if errno_name(e) == "errno" {
        format!("errno {e} ({msg})")
    } else {
        format!("{} ({msg})", errno_name(e))
    }
}

pub(crate) struct Uts {
    pub(crate) sysname: String,
    pub(crate) nodename: String,
    pub(crate) release: String,
    pub(crate) version: String,
    pub(crate) machine: String,
}

pub(crate) fn uname() -> Option<Uts> {
    // SAFETY: utsname is plain old data; uname fills it with NUL-terminated strings.
    let mut u: libc::utsname = unsafe { std::mem::zeroed() };
    if unsafe { libc::uname(&mut u) } != 0 {
        return None;
    }
    let f = |a: &[libc::c_char]| {
        let bytes: Vec<u8> = a.iter().take_while(|&&c| c != 0).map(|&c| c as u8).collect();
        String::from_utf8_lossy(&bytes).into_owned()
    };
    Some(Uts {
        sysname: f(&u.sysname),
        nodename: f(&u.nodename),
        release: f(&u.release),
        version: f(&u.version),
        machine: f(&u.machine),
    })
}

/// (soft, hard) with `u64::MAX` for unlimited.
macro_rules! getrlimit {
    ($res:expr) => {{
        let mut rl = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: rl is a valid out-pointer.
        if unsafe { libc::getrlimit($res, &mut rl) } == 0 {
            let conv = |v: libc::rlim_t| {
                if v == libc::RLIM_INFINITY {
                    u64::MAX
                } else {
                    v as u64
                }
            };
            Some((conv(rl.rlim_cur), conv(rl.rlim_max)))
        } else {
            None
        }
    }};
}
pub(crate) use getrlimit;

pub(crate) fn fmt_limit(v: u64, unit: &str) -> String {
    if v == u64::MAX {
        "unlimited".into()
    } else if unit == "B" && v >= 1 << 20 && v & ((1 << 20) - 1) == 0 {
        format!("{} MiB", v >> 20)
    } else if unit == "B" && v >= 1 << 10 && v & ((1 << 10) - 1) == 0 {
        format!("{} KiB", v >> 10)
    } else {
        format!("{v} {unit}").trim_end().to_string()
    }
}

pub(crate) fn clamp_fifo_prio(p: i32) -> i32 {
    // SAFETY: plain syscalls without pointers.
    let (lo, hi) =
        unsafe { (libc::sched_get_priority_min(libc::SCHED_FIFO), libc::sched_get_priority_max(libc::SCHED_FIFO)) };
    let (lo, hi) = if lo < 0 || hi < lo { (1, 99) } else { (lo, hi) };
    p.clamp(lo, hi)
}

/// Results of the real attempts (0 = success, else errno).
#[derive(Debug, Clone, Default)]
pub(crate) struct Probe {
    pub(crate) how: String,
    pub(crate) mlock: Option<Result<(), i32>>,
    pub(crate) sched: Option<Result<(), i32>>,
    pub(crate) affinity: Option<Result<(), i32>>,
    pub(crate) note: String,
}

fn errno() -> i32 {
    match std::io::Error::last_os_error().raw_os_error() {
        Some(0) | None => i32::MAX,
        Some(e) => e,
    }
}

/// Tries mlockall, SCHED_FIFO and the RT affinity in a forked child that exits at once.
/// Falls back to a short-lived thread for the scheduler test if fork is unavailable.
pub(crate) fn run_probe(prio: i32, rt: &[usize]) -> Probe {
    const TIMEOUT_MS: i32 = 500;
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: everything the child touches is prepared before fork; the child only makes
    // async-signal-safe syscalls (mlockall, munlockall, sched_*, write, _exit).
    unsafe {
        if libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) != 0 {
            return thread_probe(prio, format!("pipe2 failed: {}", errno_text(errno())));
        }
        let param = libc::sched_param { sched_priority: prio };
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        #[allow(unused_unsafe)]
        unsafe {
            libc::CPU_ZERO(&mut set);
            for &c in rt {
                if c < libc::CPU_SETSIZE as usize {
                    libc::CPU_SET(c, &mut set);
                }
            }
        }
        let pid = libc::fork();
        if pid == 0 {
            let mut r = [0i32; 3];
            if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0 {
                libc::munlockall();
            } else {
                r[0] = errno();
            }
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
                r[1] = errno();
            }
            if !rt.is_empty() && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                r[2] = errno();
            }
            libc::write(fds[1], r.as_ptr() as *const libc::c_void, std::mem::size_of_val(&r));
            libc::_exit(0);
        }
        libc::close(fds[1]);
        if pid < 0 {
            libc::close(fds[0]);
            return thread_probe(prio, format!("fork failed: {}", errno_text(errno())));
        }
        let deadline = Instant::now() + Duration::from_millis(TIMEOUT_MS as u64);
        let mut buf = [0u8; 12];
        let mut got = 0usize;
        while got < buf.len() {
            let left = deadline.saturating_duration_since(Instant::now()).as_millis() as i32;
            let mut pfd = libc::pollfd { fd: fds[0], events: libc::POLLIN, revents: 0 };
            let pr = libc::poll(&mut pfd, 1, left);
            if pr < 0 && errno() == libc::EINTR {
                continue;
            }
            if pr <= 0 {
                break;
            }
            let n = libc::read(fds[0], buf[got..].as_mut_ptr() as *mut libc::c_void, buf.len() - got);
            if n < 0 && errno() == libc::EINTR {
                continue;
            }
            if n <= 0 {
                break;
            }
            got += n as usize;
        }
        libc::close(fds[0]);
        let mut status = 0;
        let mut note = String::new();
        if got < buf.len() {
            libc::kill(pid, libc::SIGKILL);
            note = if Instant::now() >= deadline {
                format!("probe child timed out after {TIMEOUT_MS} ms")
            } else {
                "probe child died before reporting".into()
            };
        }
        // Reap (bounded; a SIGCHLD handler elsewhere may already have reaped it).
        for _ in 0..200 {
            let w = libc::waitpid(pid, &mut status, libc::WNOHANG);
            if w != 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if got < buf.len() {
            return Probe { how: "forked child".into(), note, ..Probe::default() };
        }
        let v = |i: usize| i32::from_ne_bytes([buf[4 * i], buf[4 * i + 1], buf[4 * i + 2], buf[4 * i + 3]]);
        let res = |e: i32| if e == 0 { Ok(()) } else { Err(e) };
        Probe {
            how: "forked child".into(),
            mlock: Some(res(v(0))),
            sched: Some(res(v(1))),
            affinity: if rt.is_empty() { None } else { Some(res(v(2))) },
            note,
        }
    }
}

fn thread_probe(prio: i32, why: String) -> Probe {
    let sched = std::thread::Builder::new()
        .name("hostcheck-rt".into())
        .spawn(move || {
            let p = libc::sched_param { sched_priority: prio };
            // SAFETY: pid 0 = this short-lived thread; it exits right after.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
                Ok(())
            } else {
                Err(errno())
            }
        })
        .ok()
        .and_then(|h| h.join().ok());
    Probe { how: "short-lived thread".into(), sched, note: format!("{why}; mlockall not tried"), ..Probe::default() }
}

pub(crate) fn cpu_model(fs: &Fs) -> String {
    if let Ok(ci) = fs.read("/proc/cpuinfo") {
        for key in ["model name", "Model", "Hardware", "cpu model", "uarch", "Processor"] {
            if let Some(v) = ci.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == key && !v.trim().is_empty()).then(|| v.trim().to_string())
            }) {
                return v;
            }
        }
    }
    fs.read_trim("/proc/device-tree/model")
        .map(|s| s.trim_end_matches('\0').to_string())
        .unwrap_or_else(|_| "unknown".into())
}
