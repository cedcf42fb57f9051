//! The real-time set-up really happens: while a run is live, the kernel's view of each stage
//! process (scheduling policy and priority, CPU affinity, locked memory, the held
//! `/dev/cpu_dma_latency`) matches `launch.toml`; and `rt_policy = "strict"` refuses to start
//! on a kernel without PREEMPT_RT (exit 3). Reads `/proc` and `sched_*` of other processes:
//! nothing here measures time.

use backdrive_e2e::*;
use std::time::Duration;

/// (stage, core, SCHED_FIFO priority) as the shipped `launch.toml` sets them.
const SHIPPED: [(&str, usize, i32); 5] = [
    ("plant", 0, 85),
    ("sensor-reader", 1, 76),
    ("estimator", 1, 77),
    ("controller", 1, 78),
    ("actuator-writer", 1, 79),
];

const SCHED_FIFO: i32 = 1;

#[repr(C)]
struct SchedParam {
    priority: i32,
}

extern "C" {
    fn sched_getscheduler(pid: i32) -> i32;
    fn sched_getparam(pid: i32, param: *mut SchedParam) -> i32;
    fn sched_getaffinity(pid: i32, size: usize, mask: *mut u64) -> i32;
    fn sched_setscheduler(pid: i32, policy: i32, param: *const SchedParam) -> i32;
}

/// Whether this host lets a thread use SCHED_FIFO at `priority` (root, CAP_SYS_NICE or
/// RLIMIT_RTPRIO, and RT runtime in this cgroup): tried for real on a thread of this test
/// process (`sched_setscheduler(0, …)` sets the calling thread only), which then ends. The
/// stages are started from this process's cgroup and limits, so what it may, they may.
fn fifo_allowed(priority: i32) -> bool {
    std::thread::spawn(move || {
        // SAFETY: sets the policy of the calling thread from a local; nothing else is touched.
        unsafe { sched_setscheduler(0, SCHED_FIFO, &SchedParam { priority }) == 0 }
    })
    .join()
    .unwrap()
}

/// Whether this kernel is PREEMPT_RT, from the kernel's own records as the launcher's host
/// check reads them: the `PREEMPT_RT` token of its version (`uname -v`) or the -rt patch's
/// `/sys/kernel/realtime` = 1.
fn kernel_is_preempt_rt() -> bool {
    let v = std::fs::read_to_string("/proc/sys/kernel/version").unwrap_or_default();
    let sysfs = std::fs::read_to_string("/sys/kernel/realtime").is_ok_and(|s| s.trim() == "1");
    sysfs || v.split_whitespace().any(|w| w == "PREEMPT_RT")
}

#[test]
fn every_stage_runs_with_the_scheduling_affinity_and_locked_memory_it_was_given() {
    let top = SHIPPED.iter().map(|s| s.2).max().unwrap();
    if !require(fifo_allowed(top), &format!("rt_setup: this host does not allow SCHED_FIFO at priority {top}")) {
        return;
    }
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("rt-setup", "");
    let (child, pids) = launch_in_background(&cfg, &out, "3");
    std::thread::sleep(Duration::from_millis(500));
    for (stage, core, prio) in SHIPPED {
        let pid = pid_of(&pids, stage);
        // SAFETY: read-only queries of another process into locals.
        let (policy, mut param, mut mask) =
            (unsafe { sched_getscheduler(pid) }, SchedParam { priority: -1 }, [0u64; 16]);
        assert_eq!(unsafe { sched_getparam(pid, &mut param) }, 0, "{stage}");
        assert_eq!(unsafe { sched_getaffinity(pid, std::mem::size_of_val(&mask), mask.as_mut_ptr()) } >= 0, true);
        assert_eq!(policy, SCHED_FIFO, "{stage} (pid {pid}) is not SCHED_FIFO");
        assert_eq!(param.priority, prio, "{stage} priority");
        let cpus: Vec<usize> = (0..1024).filter(|c| mask[c / 64] & (1 << (c % 64)) != 0).collect();
        assert_eq!(cpus, vec![core], "{stage} affinity");
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
        let locked_kb: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmLck:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0);
        // mlockall(MCL_CURRENT | MCL_FUTURE) with the 256 KiB stack prefault: at least that much.
        assert!(locked_kb >= 256, "{stage}: only {locked_kb} kB locked");
        let holds_dma_latency = std::fs::read_dir(format!("/proc/{pid}/fd"))
            .unwrap()
            .flatten()
            .any(|e| std::fs::read_link(e.path()).is_ok_and(|l| l == std::path::Path::new("/dev/cpu_dma_latency")));
        if std::path::Path::new("/dev/cpu_dma_latency").exists() {
            assert!(holds_dma_latency, "{stage} does not hold /dev/cpu_dma_latency open");
        }
    }
    let o = child.wait_with_output().unwrap();
    assert!(matches!(o.status.code(), Some(0)), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `rt_policy = "strict"` on this kernel, which is not PREEMPT_RT: refused, exit 3, nothing
/// started. On a PREEMPT_RT host that refusal cannot be provoked: there the test checks the
/// other side, that strict does not refuse for the kernel (it may still refuse for another
/// failed host check, exit 3 naming it).
#[test]
fn strict_policy_refuses_a_kernel_without_preempt_rt() {
    let _slot = real_time_slot();
    let rt_kernel = kernel_is_preempt_rt();
    let dir = tmpdir("rt-strict");
    let cfg = config(&dir, &[("rt_policy = \"warn\"", "rt_policy = \"strict\"")], "");
    let out = dir.join("out");
    let (o, run) = launch(&cfg, &out, &["--duration", "1"]);
    let refused_for_the_kernel = text(&o).contains("refusing to start on a kernel without PREEMPT_RT");
    if rt_kernel {
        assert!(!refused_for_the_kernel, "a PREEMPT_RT kernel refused as one without: {}", text(&o));
    } else {
        exited_with(&o, 3);
        assert!(refused_for_the_kernel, "{}", text(&o));
        assert!(run.is_none(), "no run folder for a refused start");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
