//! What an RT stage may do: RT throttling (#7), RT group scheduling (#8), SCHED_FIFO (#9),
//! memory locking (#10), RLIMIT_RTTIME (#10b).

use super::{ck, Ctx};
use crate::parse::{cap_eff_from_status, cgroup_dir};
use crate::report::{Check, Status};
use crate::sys::{errno_name, errno_text, fmt_limit, getrlimit, Probe};
use std::fmt::Write as _;

/// #7 RT throttling: `sched_rt_runtime_us`/`sched_rt_period_us` (and the fair server).
pub(crate) fn check_rt_throttling(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let rd = |p: &str| fs.read_trim(p).ok().and_then(|s| s.parse::<i64>().ok());
    let (Some(rt), Some(per)) = (rd("/proc/sys/kernel/sched_rt_runtime_us"), rd("/proc/sys/kernel/sched_rt_period_us"))
    else {
        return ck("7", Status::Unknown, "unknown", "/proc/sys/kernel/sched_rt_{runtime,period}_us unreadable");
    };
    let mut d = format!("sched_rt_runtime_us {rt}, sched_rt_period_us {per}");
    let mut fair = Vec::new();
    for c in &ctx.rt {
        let base = format!("/sys/kernel/debug/sched/fair_server/cpu{c}");
        if let (Ok(r), Ok(p)) = (fs.read_trim(&format!("{base}/runtime")), fs.read_trim(&format!("{base}/period"))) {
            fair.push(format!("cpu{c} {r}/{p} ns"));
        }
    }
    if fair.is_empty() {
        d.push_str("; fair_server: debugfs unavailable");
    } else {
        let _ = write!(d, "; fair_server {}", fair.join(", "));
    }
    d.push_str("; never busy-poll at SCHED_FIFO");
    let value = format!("{rt}/{per}");
    let status = match rt {
        -1 => {
            d.push_str("; unthrottled: a runaway RT loop can hang its CPU");
            Status::Info
        }
        0 => {
            d.push_str("; runtime 0: RT tasks get no CPU time");
            Status::Fail
        }
        r if r > 0 && r <= per => Status::Ok,
        _ => Status::Info,
    };
    ck("7", status, value, d)
}

/// #8 RT group scheduling: this process's cgroup has RT runtime.
pub(crate) fn check_rt_group_scheduling(ctx: &Ctx, probe: &Probe) -> Check {
    let fs = ctx.fs;
    let group = ctx.kcfg("CONFIG_RT_GROUP_SCHED");
    let mut d = vec![format!("RT_GROUP_SCHED={}", group.unwrap_or("unknown"))];
    let sched_ok = matches!(probe.sched, Some(Ok(())));
    let eperm = matches!(probe.sched, Some(Err(e)) if e == libc::EPERM);
    let (mi, cg) = match (fs.read("/proc/self/mountinfo"), fs.read("/proc/self/cgroup")) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => {
            d.push(e.to_string());
            return if sched_ok {
                ck("8", Status::Ok, "SCHED_FIFO works", d.join("; "))
            } else {
                ck("8", Status::Unknown, "unknown", d.join("; "))
            };
        }
    };
    if let Some((dir, path)) = cgroup_dir(&mi, &cg, Some("cpu")).or_else(|| cgroup_dir(&mi, &cg, None)) {
        let file = format!("{dir}/cpu.rt_runtime_us");
        match fs.read_trim(&file).map(|s| s.parse::<i64>()) {
            Ok(Ok(v)) => {
                d.push(format!("cgroup {path}: cpu.rt_runtime_us {v}"));
                if v == 0 && path != "/" {
                    d.push("sched_setscheduler(SCHED_FIFO) fails with EPERM in this cgroup".into());
                    return ck("8", Status::Fail, format!("{path}: rt_runtime 0"), d.join("; "));
                }
                let value = if path == "/" { "root cgroup".to_string() } else { format!("{v} µs") };
                return ck("8", Status::Ok, value, d.join("; "));
            }
            _ if path == "/" => {
                d.push("root cgroup".into());
                return ck("8", Status::Ok, "root cgroup", d.join("; "));
            }
            _ => d.push(format!("cgroup {path}: no cpu.rt_runtime_us")),
        }
    } else {
        d.push("cpu cgroup not found".into());
    }
    if group == Some("n") || sched_ok {
        let v = if sched_ok { "SCHED_FIFO works" } else { "no RT group sched" };
        return ck("8", Status::Ok, v, d.join("; "));
    }
    if eperm && group == Some("y") {
        d.push("SCHED_FIFO got EPERM; the cgroup may have no RT runtime".into());
        return ck("8", Status::Warn, "suspect", d.join("; "));
    }
    ck("8", Status::Unknown, "unknown", d.join("; "))
}

fn caps(ctx: &Ctx) -> Option<u64> {
    ctx.fs.read("/proc/self/status").ok().and_then(|s| cap_eff_from_status(&s))
}

/// A resource limit for a check's detail: `"<name> <soft>/<hard>"` (in `unit`, see
/// [`fmt_limit`]), or `"<name> unreadable"`.
fn limit_detail(name: &str, soft_hard: Option<(u64, u64)>, unit: &str) -> String {
    match soft_hard {
        Some((s, h)) => format!("{name} {}/{}", fmt_limit(s, unit), fmt_limit(h, unit)),
        None => format!("{name} unreadable"),
    }
}

/// Whether the process has a capability, for a check's detail: `"<name> yes|no|unknown"`.
fn capability_detail(name: &str, has: Option<bool>) -> String {
    let answer = match has {
        Some(true) => "yes",
        Some(false) => "no",
        None => "unknown",
    };
    format!("{name} {answer}")
}

/// #9 RT priority allowed: SCHED_FIFO at the requested priority, tried for real.
pub(crate) fn check_rt_priority_allowed(ctx: &Ctx, probe: &Probe) -> Check {
    const CAP_SYS_NICE: u32 = 23;
    let rl = getrlimit!(libc::RLIMIT_RTPRIO);
    let cap = caps(ctx).map(|c| c & (1 << CAP_SYS_NICE) != 0);
    let mut d = Vec::new();
    let prio = ctx.prio;
    if prio != ctx.requested_prio {
        d.push(format!("requested prio {} clamped to {prio}", ctx.requested_prio));
    }
    d.push(limit_detail("RLIMIT_RTPRIO", rl, ""));
    d.push(capability_detail("CAP_SYS_NICE", cap));
    let predicted = cap == Some(true) || rl.is_some_and(|(s, _)| s >= prio as u64);
    match probe.sched {
        Some(Ok(())) => {
            d.insert(0, format!("sched_setscheduler(SCHED_FIFO, {prio}) in a {}: ok", probe.how));
            ck("9", Status::Ok, format!("yes (FIFO {prio})"), d.join("; "))
        }
        Some(Err(e)) => {
            d.insert(0, format!("sched_setscheduler(SCHED_FIFO, {prio}) in a {}: {}", probe.how, errno_text(e)));
            if e == libc::EPERM {
                d.push("needs RLIMIT_RTPRIO >= prio or CAP_SYS_NICE (and cgroup RT runtime > 0)".into());
            }
            ck("9", Status::Fail, format!("no ({})", errno_name(e)), d.join("; "))
        }
        None => {
            d.insert(0, format!("sched_setscheduler not tried: {}", probe.note));
            if predicted {
                ck("9", Status::Ok, "yes (predicted)", d.join("; "))
            } else if rl.is_some() && cap.is_some() {
                ck("9", Status::Fail, "no (predicted)", d.join("; "))
            } else {
                ck("9", Status::Unknown, "unknown", d.join("; "))
            }
        }
    }
}

/// #10 Memory locking: `mlockall`, tried for real, and RLIMIT_MEMLOCK / CAP_IPC_LOCK.
pub(crate) fn check_memory_locking(ctx: &Ctx, probe: &Probe) -> Check {
    const CAP_IPC_LOCK: u32 = 14;
    let rl = getrlimit!(libc::RLIMIT_MEMLOCK);
    let cap = caps(ctx).map(|c| c & (1 << CAP_IPC_LOCK) != 0);
    let unlimited = rl.is_some_and(|(s, _)| s == u64::MAX);
    let mut d = Vec::new();
    d.push(limit_detail("RLIMIT_MEMLOCK", rl, "B"));
    d.push(capability_detail("CAP_IPC_LOCK", cap));
    let enough = unlimited || cap == Some(true);
    match probe.mlock {
        Some(Ok(())) => {
            d.insert(0, format!("mlockall(MCL_CURRENT|MCL_FUTURE) in a {}: ok", probe.how));
            if enough {
                ck("10", Status::Ok, "yes", d.join("; "))
            } else {
                d.push("limit is finite: stages with larger working sets (incl. shm) may fail".into());
                ck("10", Status::Warn, "yes, limited", d.join("; "))
            }
        }
        Some(Err(e)) => {
            d.insert(0, format!("mlockall(MCL_CURRENT|MCL_FUTURE) in a {}: {}", probe.how, errno_text(e)));
            d.push("raise RLIMIT_MEMLOCK (ulimit -l unlimited) or grant CAP_IPC_LOCK".into());
            ck("10", Status::Fail, format!("no ({})", errno_name(e)), d.join("; "))
        }
        None => {
            d.insert(0, format!("mlockall not tried: {}", probe.note));
            if enough {
                ck("10", Status::Ok, "yes (predicted)", d.join("; "))
            } else if rl.is_some() {
                ck("10", Status::Warn, "limited (predicted)", d.join("; "))
            } else {
                ck("10", Status::Unknown, "unknown", d.join("; "))
            }
        }
    }
}

/// #10b RLIMIT_RTTIME: how much RT CPU time without blocking before SIGXCPU.
pub(crate) fn check_rlimit_rttime() -> Check {
    match getrlimit!(libc::RLIMIT_RTTIME) {
        None => ck("10b", Status::Unknown, "unknown", "getrlimit(RLIMIT_RTTIME) failed"),
        Some((s, h)) if s == u64::MAX => {
            ck("10b", Status::Ok, "unlimited", format!("RLIMIT_RTTIME unlimited/{}", fmt_limit(h, "µs")))
        }
        Some((s, h)) => ck(
            "10b",
            Status::Info,
            fmt_limit(s, "µs"),
            format!(
                "RLIMIT_RTTIME {}/{}: SIGXCPU (then SIGKILL) after that much RT CPU time without blocking",
                fmt_limit(s, "µs"),
                fmt_limit(h, "µs")
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ctx, Tree};

    #[test]
    fn rt_group_fake_tree() {
        let mi = "33 32 0:30 / /sys/fs/cgroup/cpu rw - cgroup cgroup rw,cpu\n";
        let t = Tree::new(&[
            ("/proc/self/mountinfo", mi),
            ("/proc/self/cgroup", "1:cpu:/rt\n0::/\n"),
            ("/sys/fs/cgroup/cpu/rt/cpu.rt_runtime_us", "0\n"),
        ]);
        let fs = t.fs();
        let denied = Probe { how: "test".into(), sched: Some(Err(libc::EPERM)), ..Probe::default() };
        let c = check_rt_group_scheduling(&ctx(&fs, &[1], ""), &denied);
        assert_eq!(c.status, Status::Fail, "{c:?}");
        let t2 = Tree::new(&[
            ("/proc/self/mountinfo", mi),
            ("/proc/self/cgroup", "1:cpu:/\n"),
            ("/sys/fs/cgroup/cpu/cpu.rt_runtime_us", "950000\n"),
        ]);
        assert_eq!(check_rt_group_scheduling(&ctx(&t2.fs(), &[1], ""), &denied).status, Status::Ok);
        let empty = Tree::new(&[]);
        assert_eq!(check_rt_group_scheduling(&ctx(&empty.fs(), &[1], ""), &Probe::default()).status, Status::Unknown);
        // check_rt_priority_allowed reports the errno text.
        let c = check_rt_priority_allowed(&ctx(&empty.fs(), &[1], ""), &denied);
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("EPERM (Operation not permitted)"), "{}", c.detail);
        let c = check_memory_locking(
            &ctx(&empty.fs(), &[1], ""),
            &Probe { how: "test".into(), mlock: Some(Err(libc::ENOMEM)), ..Probe::default() },
        );
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("ENOMEM"));
    }
}
