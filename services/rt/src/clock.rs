//! The absolute CLOCK_MONOTONIC schedule every real-time stage runs on.
//!
//! Release of cycle k for a stage with phase φ: `T0 + k·P + φ`, computed from k each time and
//! never accumulated. Sleeping is `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`, the same
//! mechanism cyclictest uses, so wake-up latencies compare 1:1.

/// CLOCK_MONOTONIC now, in ns (vDSO, no syscall on x86 with a TSC clocksource).
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time of the calling thread (`CLOCK_THREAD_CPUTIME_ID`), in ns: for a non-real-time
/// process's accounting of its own work (the recorder's write costs).
#[inline]
pub fn thread_cpu_ns() -> u64 {
    cpu_clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of the whole process (`CLOCK_PROCESS_CPUTIME_ID`), in ns.
#[inline]
pub fn process_cpu_ns() -> u64 {
    cpu_clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID)
}

fn cpu_clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Outcome of an absolute sleep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sleep {
    /// The deadline was reached.
    Reached,
    /// A signal interrupted the sleep before the deadline.
    Interrupted,
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `t_ns`.
#[inline]
pub fn sleep_until_ns(t_ns: u64) -> Sleep {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid timespec; remaining-time pointer may be null with TIMER_ABSTIME.
    let rc = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut()) };
    if rc == 0 {
        Sleep::Reached
    } else {
        Sleep::Interrupted
    }
}

/// A stage's absolute periodic schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// Epoch T0 (ns, CLOCK_MONOTONIC), chosen by the launcher and shared by all stages.
    pub t0_ns: u64,
    /// Period P (ns).
    pub period_ns: u64,
    /// The stage's phase offset φ within the period (ns).
    pub phase_ns: u64,
}

impl Schedule {
    /// Release time of cycle k: `T0 + k·P + φ`.
    #[inline]
    pub fn release_ns(&self, k: u64) -> u64 {
        self.t0_ns + k * self.period_ns + self.phase_ns
    }

    /// Scheduled start of cycle k without the phase: `T0 + k·P` (the cycle's release in headers).
    #[inline]
    pub fn cycle_start_ns(&self, k: u64) -> u64 {
        self.t0_ns + k * self.period_ns
    }

    /// The first cycle whose release is strictly after `now_ns` (the overrun policy: skip to
    /// the next release).
    #[inline]
    pub fn next_cycle_after(&self, now_ns: u64) -> u64 {
        let base = self.t0_ns + self.phase_ns;
        if now_ns < base {
            0
        } else {
            (now_ns - base) / self.period_ns + 1
        }
    }

    /// The overrun rule of every timed loop (the stages' time trigger, the plant): after
    /// cycle `k` finished at `now_ns`, the next cycle to run and how many releases were
    /// skipped. A release already past is never run late: the loop skips to the first
    /// release strictly after `now_ns` and counts each one it passed.
    #[inline]
    pub fn after_overrun(&self, k: u64, now_ns: u64) -> (u64, u64) {
        let next = k + 1;
        if self.release_ns(next) <= now_ns {
            let n = self.next_cycle_after(now_ns);
            (n, n - next)
        } else {
            (next, 0)
        }
    }
}

/// Chooses an epoch at least `lead_ns` in the future, aligned to a multiple of the period.
pub fn choose_epoch_ns(period_ns: u64, lead_ns: u64) -> u64 {
    let t = now_ns() + lead_ns;
    t.div_ceil(period_ns) * period_ns
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_are_computed_from_k() {
        let s = Schedule { t0_ns: 1_000_000, period_ns: 500_000, phase_ns: 100_000 };
        assert_eq!(s.release_ns(0), 1_100_000);
        assert_eq!(s.release_ns(3), 2_600_000);
        assert_eq!(s.cycle_start_ns(3), 2_500_000);
    }

    #[test]
    fn overrun_skips_to_the_next_release() {
        let s = Schedule { t0_ns: 0, period_ns: 500, phase_ns: 100 };
        assert_eq!(s.next_cycle_after(0), 0);
        assert_eq!(s.next_cycle_after(100), 1); // exactly at release 0: next is 1
        assert_eq!(s.next_cycle_after(650), 2); // release 1 (600) passed
        assert_eq!(s.next_cycle_after(10_099), 20);
        assert_eq!(s.next_cycle_after(10_100), 21);
    }

    #[test]
    fn absolute_sleep_reaches_the_deadline() {
        let t = now_ns() + 200_000;
        assert_eq!(sleep_until_ns(t), Sleep::Reached);
        assert!(now_ns() >= t);
    }

    #[test]
    fn epoch_is_aligned_and_ahead() {
        let now = now_ns();
        let e = choose_epoch_ns(500_000, 10_000_000);
        assert_eq!(e % 500_000, 0);
        assert!(e >= now + 10_000_000);
    }
}
