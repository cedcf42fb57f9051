//! Heartbeats: each stage process's cycle counter in shared memory, read by the launcher.
//!
//! The launcher creates one small `/dev/shm` object per process before it starts it
//! (`/dev/shm/bd<launcher pid>_hb_<stats name>`, mode 0600, the run's own prefix, so the
//! stale-run clean-up removes it with the rest) and passes its path in the environment
//! ([`ENV_PATH`]). The process maps it at start-up and stores, once per cycle, the cycle it
//! finished and the last cycle whose output was sound (its own output valid while its input
//! was). Both are plain atomic stores into memory locked with the rest of the process: no
//! system call, no allocation, no lock on the real-time path.
//!
//! The launcher maps the same object read-only and declares a process **hung** when its cycle
//! counter does not advance for `supervision.hang_cycles` periods (real time), or when no
//! process advances for `supervision.sim_progress_timeout_s` of wall time (simulated clock),
//! and an estimator **unsound** when its sound-cycle counter lags its cycle counter by
//! `supervision.hang_cycles` cycles.

use core::sync::atomic::{AtomicU64, Ordering};
use std::path::{Path, PathBuf};

/// Environment variable naming the heartbeat object of a stage process.
pub const ENV_PATH: &str = "BACKDRIVE_HEARTBEAT";
/// Environment variable with the launcher's pid: a stage started by a launcher that already
/// died exits at once (`PR_SET_PDEATHSIG` does not fire for a parent that is already gone).
pub const ENV_PARENT_PID: &str = "BACKDRIVE_LAUNCHER_PID";

/// The shared words of one process.
#[repr(C, align(64))]
pub struct Beat {
    /// 1 + the last cycle the process finished (0: no cycle yet).
    pub cycles: AtomicU64,
    /// 1 + the last cycle whose output was sound (0: none yet).
    pub sound: AtomicU64,
    /// Pid of the writer.
    pub pid: AtomicU64,
    /// Written by the launcher, bits [`SWAP_WINDOW`] and [`PORTS_JOINING`]: a hot-swap is in
    /// flight (from the candidate's start to the old process's exit), so each stage can tell
    /// its cycles in a swap window from the others (`compute_in_swaps_ns`); and a joining
    /// process is creating its ports (its start until it is ready), so the running stages
    /// connect to them in their connection slot (`pipeline.join_connect = "slot"`).
    pub marks: AtomicU64,
    /// The live view `backdrive monitor` shows (a few stores per cycle, [`crate::live`]).
    pub live: crate::live::Live,
}

/// [`Beat::marks`] bit: a hot-swap is in flight.
pub const SWAP_WINDOW: u64 = 1;
/// [`Beat::marks`] bit: a joining process is creating its ports.
pub const PORTS_JOINING: u64 = 2;

const LEN: usize = 4096;
const _: () = assert!(core::mem::size_of::<Beat>() <= LEN, "the heartbeat page holds the live view");

/// The longest a started process may take to its first cycle (wall time).
pub const STARTUP_GRACE_NS: u64 = 2_000_000_000;

/// A mapped heartbeat object (writer or reader side).
pub struct Heartbeat {
    ptr: *mut Beat,
    path: PathBuf,
}

// SAFETY: the mapping is only accessed through atomics.
unsafe impl Send for Heartbeat {}

fn map(path: &Path, create: bool) -> std::io::Result<Heartbeat> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut o = std::fs::OpenOptions::new();
    o.read(true).write(true).custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC);
    if create {
        o.create_new(true).mode(0o600);
    }
    let f = o.open(path)?;
    if create {
        f.set_len(LEN as u64)?;
    } else if f.metadata()?.len() < LEN as u64 {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, "heartbeat object too short"));
    }
    use std::os::fd::AsRawFd;
    // SAFETY: a fresh shared mapping of a file we hold open; unmapped in Drop.
    let p = unsafe {
        libc::mmap(core::ptr::null_mut(), LEN, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_SHARED, f.as_raw_fd(), 0)
    };
    if p == libc::MAP_FAILED {
        return Err(std::io::Error::last_os_error());
    }
    Ok(Heartbeat { ptr: p.cast(), path: path.to_path_buf() })
}

impl Heartbeat {
    /// The object of the process named `stats_name` of the launcher with `prefix` (`bd<pid>_`).
    pub fn path_for(prefix: &str, stats_name: &str) -> PathBuf {
        PathBuf::from(format!("/dev/shm/{prefix}hb_{stats_name}"))
    }

    /// Launcher side: creates the object (it must not exist yet) and maps it.
    pub fn create(path: &Path) -> std::io::Result<Heartbeat> {
        map(path, true)
    }

    /// Process side: maps the object the launcher created.
    pub fn open(path: &Path) -> std::io::Result<Heartbeat> {
        map(path, false)
    }

    /// Process side: the object named by [`ENV_PATH`], if the launcher gave one. Call before
    /// `mlockall`, so the mapping is locked with the rest of the process.
    pub fn from_env() -> Option<Heartbeat> {
        let p = std::env::var_os(ENV_PATH)?;
        match Self::open(Path::new(&p)) {
            Ok(h) => {
                h.beat().pid.store(std::process::id() as u64, Ordering::Relaxed);
                Some(h)
            }
            Err(e) => {
                crate::elogln!(
                    "warning: heartbeat {} unavailable ({e}): the launcher cannot see a hang",
                    p.to_string_lossy()
                );
                None
            }
        }
    }

    #[inline]
    fn beat(&self) -> &Beat {
        // SAFETY: the mapping is LEN ≥ size_of::<Beat>() bytes, page aligned, live until Drop.
        unsafe { &*self.ptr }
    }

    /// Real-time path: cycle `k` finished; `sound` whether its output was sound.
    #[inline]
    pub fn cycle_done(&self, k: u64, sound: bool) {
        let b = self.beat();
        b.cycles.store(k + 1, Ordering::Release);
        if sound {
            b.sound.store(k + 1, Ordering::Release);
        }
    }

    /// The live view's words (the stage writes them, the launcher reads them).
    #[inline]
    pub fn live(&self) -> &crate::live::Live {
        &self.beat().live
    }

    /// Reader side: a copy of the live view, stamped `at_ns`.
    pub fn read_live(&self, at_ns: u64) -> crate::live::LiveReading {
        let b = self.beat();
        b.live.read(b.cycles.load(Ordering::Acquire), at_ns)
    }

    /// Reader side: the writer's pid (0 before it mapped the object).
    pub fn pid(&self) -> u64 {
        self.beat().pid.load(Ordering::Relaxed)
    }

    /// Launcher side: marks (or ends) a swap window.
    pub fn set_swap_window(&self, on: bool) {
        self.set_bit(SWAP_WINDOW, on);
    }

    /// Launcher side: marks (or ends) the start-up of a joining process (its ports appear).
    pub fn set_ports_joining(&self, on: bool) {
        self.set_bit(PORTS_JOINING, on);
    }

    fn set_bit(&self, bit: u64, on: bool) {
        let w = &self.beat().marks;
        if on {
            w.fetch_or(bit, Ordering::Relaxed);
        } else {
            w.fetch_and(!bit, Ordering::Relaxed);
        }
    }

    /// Stage side: whether a swap window is marked (one relaxed load: allocation-free).
    #[inline]
    pub fn in_swap_window(&self) -> bool {
        self.beat().marks.load(Ordering::Relaxed) & SWAP_WINDOW != 0
    }

    /// Stage side: whether a joining process is creating its ports (one relaxed load).
    #[inline]
    pub fn ports_joining(&self) -> bool {
        self.beat().marks.load(Ordering::Relaxed) & PORTS_JOINING != 0
    }

    /// Reader side: (cycles, sound) as last stored.
    pub fn read(&self) -> (u64, u64) {
        let b = self.beat();
        (b.cycles.load(Ordering::Acquire), b.sound.load(Ordering::Acquire))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Launcher side: removes the object (the mapping stays valid until drop).
    pub fn unlink(&self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        // SAFETY: unmapping our own mapping once.
        unsafe { libc::munmap(self.ptr.cast(), LEN) };
    }
}

/// The launcher's judgement of one process's heartbeat.
#[derive(Debug, Clone, Default)]
pub struct Watch {
    last: (u64, u64),
    /// Wall time (ns, any monotonic origin) when the cycle counter last advanced.
    advanced_ns: u64,
}

/// What a [`Watch`] concluded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Health {
    Alive,
    /// No cycle for this long (ns) of wall time since cycle counter value `at` (1 + cycle).
    Hung {
        for_ns: u64,
        at: u64,
    },
    /// This many cycles in a row ran without a sound output (counted in cycles, so the
    /// judgement is the same on the simulated clock).
    Unsound {
        cycles: u64,
    },
}

impl Watch {
    /// Starts watching at `now_ns` (the process's start, or the run's T0).
    pub fn new(now_ns: u64) -> Self {
        Watch { last: (0, 0), advanced_ns: now_ns }
    }

    /// Updates with a reading at `now_ns`. Hung: the cycle counter did not advance for more
    /// than `limit_ns` of wall time; unsound: more than `limit_cycles` cycles since the last
    /// sound one.
    pub fn observe(&mut self, reading: (u64, u64), now_ns: u64, limit_ns: u64, limit_cycles: u64) -> Health {
        if reading.0 != self.last.0 {
            self.advanced_ns = now_ns;
        }
        self.last = reading;
        let silent = now_ns.saturating_sub(self.advanced_ns);
        // Before its first cycle a process connects to its peers (memory mapping, page
        // faults): a start-up allowance, not a hang.
        let limit_ns = if reading.0 == 0 { limit_ns.max(STARTUP_GRACE_NS) } else { limit_ns };
        if silent > limit_ns {
            return Health::Hung { for_ns: silent, at: reading.0 };
        }
        let unsound = reading.0.saturating_sub(reading.1);
        if unsound > limit_cycles {
            return Health::Unsound { cycles: unsound };
        }
        Health::Alive
    }

    /// 1 + the last cycle seen.
    pub fn cycles(&self) -> u64 {
        self.last.0
    }

    /// Wall time (ns) of the last advance.
    pub fn advanced_ns(&self) -> u64 {
        self.advanced_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_writer_and_a_reader_share_the_counters() {
        let p = std::env::temp_dir().join(format!("bd-hb-test-{}", std::process::id()));
        let _ = std::fs::remove_file(&p);
        let r = Heartbeat::create(&p).unwrap();
        assert!(Heartbeat::create(&p).is_err(), "an existing object is never reused");
        let w = Heartbeat::open(&p).unwrap();
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&p).unwrap().permissions().mode() & 0o777, 0o600);
        assert_eq!(r.read(), (0, 0));
        w.cycle_done(41, true);
        w.cycle_done(42, false);
        assert_eq!(r.read(), (43, 42));
        r.unlink();
        assert!(!p.exists());
    }

    #[test]
    fn a_counter_that_stops_is_hung_after_the_limit_and_not_before() {
        let ms = 1_000_000;
        let mut w = Watch::new(0);
        let c = u64::MAX;
        assert_eq!(w.observe((0, 0), 10 * ms, 50 * ms, c), Health::Alive, "not started yet, within the limit");
        assert_eq!(w.observe((5, 5), 20 * ms, 50 * ms, c), Health::Alive);
        assert_eq!(w.observe((5, 5), 70 * ms, 50 * ms, c), Health::Alive, "exactly 50 ms: still alive");
        assert_eq!(w.observe((5, 5), 71 * ms, 50 * ms, c), Health::Hung { for_ns: 51 * ms, at: 5 });
        assert_eq!(w.observe((6, 6), 72 * ms, 50 * ms, c), Health::Alive, "it moved again");
        let mut never = Watch::new(0);
        assert_eq!(never.observe((0, 0), 51 * ms, 50 * ms, c), Health::Alive, "start-up allowance");
        let late = STARTUP_GRACE_NS + 1;
        assert_eq!(never.observe((0, 0), late, 50 * ms, c), Health::Hung { for_ns: late, at: 0 }, "never started");
    }

    #[test]
    fn cycles_without_sound_output_are_unsound() {
        let mut w = Watch::new(0);
        for k in 1..=51 {
            assert_eq!(w.observe((k, 1), k, u64::MAX, 50), Health::Alive, "k = {k}");
        }
        assert_eq!(w.observe((52, 1), 52, u64::MAX, 50), Health::Unsound { cycles: 51 });
        assert_eq!(w.observe((53, 53), 53, u64::MAX, 50), Health::Alive, "sound again");
    }
}
