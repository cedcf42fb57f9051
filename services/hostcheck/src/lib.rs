//! PREEMPT_RT host checklist (checks #1–#17 of `rt-host-checklist.md`).
//!
//! [`check_host`] reads procfs/sysfs, calls `uname(2)`/`getrlimit(2)`, and tries `mlockall`,
//! `sched_setscheduler(SCHED_FIFO)` and `sched_setaffinity` for real in a short-lived forked
//! child, so the calling process never keeps an RT policy or locked memory. Anything unreadable
//! or absent is [`Status::Unknown`] with the reason, never a failure and never a panic.
//!
//! Severity policy (from the checklist): `Fail` = refuse a measurement run unless overridden,
//! `Warn` = run but stamp results "untuned", `Info` = record in the run header.
//!
//! Layout: `report` the public types and the rendering, `parse` the pure parsers of kernel
//! text formats, `kconfig` the kernel config (`/proc/config.gz` via flate2, or
//! `/boot/config-<release>`), `sys` the host access (files, syscalls, the forked probe), and
//! `checks` the checks themselves, grouped by what they look at.

mod checks;
mod kconfig;
mod parse;
mod report;
mod sys;
#[cfg(test)]
mod testing;

pub use parse::{
    cmdline_param, format_cpu_list, has_preempt_rt_token, isolcpus_from_cmdline, parse_cpu_list, parse_hex_mask,
    preempt_mode_from_debugfs, IsolCpus,
};
pub use report::{Check, HostCheckRequest, HostReport, Status, CHECKS};

use checks::cpu::{check_clocksource, check_cpu_frequency, check_idle_states, check_smt};
use checks::isolation::{
    check_cpuset_partition, check_irq_affinity, check_isolated_cpus, check_kernel_work_placement,
    check_tick_rcu_offload, read_cpuset_partition,
};
use checks::kernel::{check_kernel_config, check_preempt_rt_kernel, check_preemption_mode, check_sys_kernel_realtime};
use checks::scheduling::{
    check_memory_locking, check_rlimit_rttime, check_rt_group_scheduling, check_rt_priority_allowed,
    check_rt_throttling,
};
use checks::system::{check_memory_management, check_tracing, check_virtualisation};
use checks::{sorted, Ctx};
use std::time::Instant;
use sys::{clamp_fifo_prio, cpu_model, run_probe, uname, Fs};

/// Runs every check. Takes a few ms; never leaves the process with SCHED_FIFO or locked memory.
pub fn check_host(req: &HostCheckRequest) -> HostReport {
    let start = Instant::now();
    let fs = Fs::real();
    let uts = uname();
    let version = uts.as_ref().map(|u| u.version.clone()).or_else(|| fs.read_trim("/proc/sys/kernel/version").ok());
    let release = uts
        .as_ref()
        .map(|u| u.release.clone())
        .or_else(|| fs.read_trim("/proc/sys/kernel/osrelease").ok())
        .unwrap_or_default();
    let cmdline = fs.read_trim("/proc/cmdline").unwrap_or_default();
    let kcfg = kconfig::load_kconfig(&fs, &release);

    let online = fs.read("/sys/devices/system/cpu/online").ok().map(|s| parse_cpu_list(&s));
    let rt_given = !req.rt_cpus.is_empty();
    let rt = if rt_given { sorted(req.rt_cpus.to_vec()) } else { online.clone().unwrap_or_default() };
    let prio = clamp_fifo_prio(req.max_priority);
    let probe = run_probe(prio, &rt);

    let ctx = Ctx {
        fs: &fs,
        rt,
        rt_given,
        online,
        cmdline,
        version: version.clone(),
        kcfg,
        prio,
        requested_prio: req.max_priority,
    };
    let mut checks = Vec::with_capacity(CHECKS.len());
    let (c1, rt_uname) = check_preempt_rt_kernel(version.as_deref());
    checks.push(c1);
    let (c1b, rt_sysfs) = check_sys_kernel_realtime(&fs);
    checks.push(c1b);
    checks.push(check_kernel_config(&ctx));
    let kcfg_rt = ctx.kcfg.as_ref().ok().map(|k| k.1.get("CONFIG_PREEMPT_RT").map(String::as_str) == Some("y"));
    let preempt_rt = match rt_uname {
        None => rt_sysfs.filter(|&b| b).or(kcfg_rt),
        Some(b) => Some(b || rt_sysfs == Some(true) || kcfg_rt == Some(true)),
    };
    checks.push(check_preemption_mode(&ctx, preempt_rt));
    let part = read_cpuset_partition(&ctx);
    checks.push(check_isolated_cpus(&ctx, &part, &probe));
    checks.push(check_cpuset_partition(&ctx, &part, checks.last().map(|c| c.status)));
    checks.push(check_tick_rcu_offload(&ctx));
    checks.push(check_irq_affinity(&ctx));
    checks.push(check_kernel_work_placement(&ctx));
    checks.push(check_rt_throttling(&ctx));
    checks.push(check_rt_group_scheduling(&ctx, &probe));
    checks.push(check_rt_priority_allowed(&ctx, &probe));
    checks.push(check_memory_locking(&ctx, &probe));
    checks.push(check_rlimit_rttime());
    checks.push(check_cpu_frequency(&ctx));
    checks.push(check_idle_states(&ctx));
    checks.push(check_smt(&ctx));
    checks.push(check_clocksource(&ctx));
    checks.push(check_memory_management(&ctx));
    checks.push(check_tracing(&ctx));
    let (c17, virtualised) = check_virtualisation(&ctx);
    checks.push(c17);

    let uname_a = match &uts {
        Some(u) => format!("{} {} {} {} {}", u.sysname, u.nodename, u.release, u.version, u.machine),
        None => format!("Linux ? {} {}", release, version.unwrap_or_default()),
    };
    HostReport {
        preempt_rt,
        uname: uname_a,
        cmdline: ctx.cmdline.clone(),
        cpu_model: cpu_model(&fs),
        virtualised,
        rt_cpus: ctx.rt.clone(),
        max_priority: prio,
        elapsed_us: start.elapsed().as_micros() as u64,
        checks,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parse::status_field;

    fn policy() -> i32 {
        // SAFETY: plain query of the calling thread.
        unsafe { libc::sched_getscheduler(0) }
    }

    fn vm_locked_kb() -> Option<u64> {
        let s = std::fs::read_to_string("/proc/self/status").ok()?;
        status_field(&s, "VmLck")?.split_whitespace().next()?.parse().ok()
    }

    #[test]
    fn runs_on_this_host() {
        let before = policy();
        let rt = [1usize];
        let r = check_host(&HostCheckRequest { rt_cpus: &rt, max_priority: 80 });
        for (id, name) in CHECKS {
            let c = r.get(id).unwrap_or_else(|| panic!("check {id} missing"));
            assert_eq!(c.name, name);
        }
        assert_eq!(r.checks.len(), CHECKS.len());
        let ids: Vec<&str> = r.checks.iter().map(|c| c.id).collect();
        assert_eq!(ids, CHECKS.iter().map(|c| c.0).collect::<Vec<_>>());
        // The run time is reported (not bounded here: it depends on the host's load).
        assert!(r.render().contains(&format!("({} ms)", r.elapsed_us / 1000)));
        assert_eq!(policy(), before, "scheduling policy changed");
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
        assert_eq!(vm_locked_kb().unwrap_or(0), 0, "memory left locked");
        assert!(!r.uname.is_empty());
        // The probe really ran.
        let c9 = r.get("9").unwrap();
        assert!(c9.detail.contains("sched_setscheduler(SCHED_FIFO, 80)"), "{}", c9.detail);
        let text = r.render();
        for (id, _) in CHECKS {
            assert!(
                text.lines().any(|l| l.get(7..).and_then(|r| r.split_whitespace().next()) == Some(id)),
                "render lacks {id}:\n{text}"
            );
        }
        let j = r.to_json();
        assert_eq!(j["checks"].as_array().unwrap().len(), CHECKS.len());
        assert!(j["checks"][0]["status"].is_string());
        println!("{text}");
    }

    #[test]
    fn empty_request_and_odd_priority() {
        let r = check_host(&HostCheckRequest { rt_cpus: &[], max_priority: 1000 });
        assert_eq!(r.checks.len(), CHECKS.len());
        assert!(r.max_priority <= 99);
        assert!(r.get("3").unwrap().detail.contains("no RT CPUs given"));
        let r = check_host(&HostCheckRequest { rt_cpus: &[4095], max_priority: -5 });
        assert_eq!(r.checks.len(), CHECKS.len());
        assert_eq!(r.max_priority, 1);
        assert_eq!(r.get("3").unwrap().status, Status::Fail);
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
    }
}
