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
}

/// Whether this host lets a process use SCHED_FIFO (root or CAP_SYS_NICE or RLIMIT_RTPRIO):
/// the launcher's own host check says so in `host.json`.
fn fifo_allowed(run: &std::path::Path) -> bool {
    let h: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("host.json")).unwrap_or_default()).unwrap_or_default();
    h.to_string().contains("sched_setscheduler(SCHED_FIFO") && h.to_string().contains("in a forked child: ok")
}

#[test]
fn every_stage_runs_with_the_scheduling_affinity_and_locked_memory_it_was_given() {
    let (dir, cfg, out) = fresh_run("rt-setup", "");
    let (child, pids) = launch_in_background(&cfg, &out, "3");
    std::thread::sleep(Duration::from_millis(500));
    let run = run_dir(&out).unwrap();
    if !fifo_allowed(&run) {
        eprintln!("skipped: this host does not allow SCHED_FIFO (see {}/host.txt)", run.display());
        let _ = child.wait_with_output();
        return;
    }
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
/// started. (On a PREEMPT_RT host the refusal cannot be provoked this way: skipped.)
#[test]
fn strict_policy_refuses_a_kernel_without_preempt_rt() {
    let uname = std::process::Command::new("uname").arg("-v").output().map(|o| o.stdout).unwrap_or_default();
    if String::from_utf8_lossy(&uname).contains("PREEMPT_RT") {
        eprintln!("skipped: this kernel is PREEMPT_RT");
        return;
    }
    let dir = tmpdir("rt-strict");
    let cfg = config(&dir, &[("rt_policy = \"warn\"", "rt_policy = \"strict\"")], "");
    let out = dir.join("out");
    let (o, run) = launch(&cfg, &out, &["--duration", "1"]);
    exited_with(&o, 3);
    assert!(text(&o).contains("refusing to start on a kernel without PREEMPT_RT"), "{}", text(&o));
    assert!(run.is_none(), "no run folder for a refused start");
    let _ = std::fs::remove_dir_all(&dir);
}
