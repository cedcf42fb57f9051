//! Keeping the RT CPUs to the RT stages: isolation (#3, #3b), tick/RCU offload (#4), IRQs (#5),
//! kernel work (#6).

use super::{ck, common, missing, sorted, Ctx};
use crate::parse::{
    cgroup_dir, cmdline_param, format_cpu_list, isolcpus_from_cmdline, or_none, parse_cpu_list, parse_hex_mask,
    parse_mountinfo, parse_stat, status_field, try_parse_hex_mask,
};
use crate::report::{Check, Status};
use crate::sys::{errno_text, Fs, Probe};

/// CPUs in an isolated cpuset partition covering this process, with a description.
pub(crate) struct Partition {
    isolated: Option<Vec<usize>>,
    desc: String,
}

pub(crate) fn read_cpuset_partition(ctx: &Ctx) -> Partition {
    let fs = ctx.fs;
    let (mi, cg) = match (fs.read("/proc/self/mountinfo"), fs.read("/proc/self/cgroup")) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => return Partition { isolated: None, desc: e.to_string() },
    };
    let mut descs = Vec::new();
    let mut isolated: Option<Vec<usize>> = None;
    // cgroup v2: own partition, and the root's list of all isolated-partition CPUs.
    if let Some((dir, path)) = cgroup_dir(&mi, &cg, None) {
        let root =
            parse_mountinfo(&mi).into_iter().find(|m| m.fstype == "cgroup2").map(|m| m.point).unwrap_or_default();
        if let Ok(s) = fs.read_trim(&format!("{}/cpuset.cpus.isolated", root.trim_end_matches('/'))) {
            let v = parse_cpu_list(&s);
            descs.push(format!("v2 cpuset.cpus.isolated={}", or_none(&s)));
            isolated = Some(v);
        }
        match fs.read_trim(&format!("{dir}/cpuset.cpus.partition")) {
            Ok(p) => {
                let eff = fs.read_trim(&format!("{dir}/cpuset.cpus.effective")).unwrap_or_default();
                descs.push(format!("v2 {path}: partition={p} cpus={eff}"));
                if p.starts_with("isolated") && !p.contains("invalid") {
                    let mut v = isolated.take().unwrap_or_default();
                    v.extend(parse_cpu_list(&eff));
                    isolated = Some(sorted(v));
                }
            }
            Err(_) if path == "/" => descs.push("v2 root cgroup".into()),
            Err(_) => descs.push(format!("v2 {path}: no cpuset.cpus.partition")),
        }
    }
    // cgroup v1 cpuset: cpu_exclusive=1 and sched_load_balance=0.
    if let Some((dir, path)) = cgroup_dir(&mi, &cg, Some("cpuset")) {
        let r = |f: &str| fs.read_trim(&format!("{dir}/{f}")).ok();
        if let (Some(ex), Some(lb), Some(cpus)) =
            (r("cpuset.cpu_exclusive"), r("cpuset.sched_load_balance"), r("cpuset.cpus"))
        {
            descs.push(format!("v1 cpuset {path}: cpu_exclusive={ex} sched_load_balance={lb} cpus={cpus}"));
            let v = if ex == "1" && lb == "0" { parse_cpu_list(&cpus) } else { Vec::new() };
            isolated = Some(sorted(isolated.unwrap_or_default().into_iter().chain(v).collect()));
        } else {
            descs.push(format!("v1 cpuset {path}: files unreadable"));
        }
    }
    if descs.is_empty() {
        descs.push("no cpuset controller found".into());
    }
    Partition { isolated, desc: descs.join("; ") }
}

/// #3 Isolated CPUs: the RT CPUs are usable by this process and isolated from the scheduler.
pub(crate) fn check_isolated_cpus(ctx: &Ctx, part: &Partition, probe: &Probe) -> Check {
    let fs = ctx.fs;
    let mut d = vec![ctx.rt_str()];
    // RT CPUs must exist, be online and be allowed for this process.
    let allowed =
        fs.read("/proc/self/status").ok().and_then(|s| status_field(&s, "Cpus_allowed_list").map(parse_cpu_list));
    let mut bad = Vec::new();
    if let Some(on) = &ctx.online {
        let m = missing(&ctx.rt, on);
        if !m.is_empty() {
            bad.push(format!("RT CPUs {} not online", format_cpu_list(&m)));
        }
    }
    if let Some(al) = &allowed {
        let m = missing(&ctx.rt, al);
        if !m.is_empty() {
            bad.push(format!(
                "RT CPUs {} not in this process's Cpus_allowed_list {}",
                format_cpu_list(&m),
                format_cpu_list(al)
            ));
        }
    }
    if let Some(Err(e)) = probe.affinity {
        bad.push(format!("sched_setaffinity({}) in a {}: {}", format_cpu_list(&ctx.rt), probe.how, errno_text(e)));
    }
    let iso = isolcpus_from_cmdline(&ctx.cmdline);
    let isolated = fs.read("/sys/devices/system/cpu/isolated");
    match &isolated {
        Ok(s) => d.push(format!("isolated={}", or_none(s.trim()))),
        Err(e) => d.push(e.to_string()),
    }
    match &iso {
        Some(i) => d.push(format!(
            "isolcpus={}{}{}",
            if i.flags.is_empty() { String::new() } else { format!("{},", i.flags.join(",")) },
            format_cpu_list(&i.cpus),
            if i.domain() { "" } else { " (no domain flag: not isolated from the scheduler)" }
        )),
        None => d.push("no isolcpus=".into()),
    }
    if ctx.rt_given && !bad.is_empty() {
        d.extend(bad);
        return ck("3", Status::Fail, "RT CPUs unavailable", d.join("; "));
    }
    let have: Option<Vec<usize>> = match (&isolated, &iso) {
        (Ok(s), _) => Some(parse_cpu_list(s)),
        (Err(_), Some(i)) => Some(if i.domain() { i.cpus.clone() } else { Vec::new() }),
        (Err(_), None) => None,
    };
    let Some(have) = have else {
        return ck("3", Status::Unknown, "unknown", d.join("; "));
    };
    let miss = missing(&ctx.rt, &have);
    if miss.is_empty() && !ctx.rt.is_empty() {
        return ck("3", Status::Ok, format!("{} isolated", format_cpu_list(&ctx.rt)), d.join("; "));
    }
    if let Some(p) = &part.isolated {
        if !miss.is_empty() && missing(&miss, p).is_empty() {
            d.push("covered by an isolated cpuset partition (#3b)".into());
            return ck("3", Status::Ok, "via cpuset", d.join("; "));
        }
    }
    d.push(format!("not isolated: {}", or_none(&format_cpu_list(&miss))));
    ck("3", Status::Warn, format!("{} not isolated", or_none(&format_cpu_list(&miss))), d.join("; "))
}

/// #3b Cpuset partition: the RT CPUs are in an isolated cpuset partition.
pub(crate) fn check_cpuset_partition(ctx: &Ctx, part: &Partition, isolated_cpus_status: Option<Status>) -> Check {
    let Some(iso) = &part.isolated else {
        return ck("3b", Status::Unknown, "unknown", part.desc.clone());
    };
    if !ctx.rt.is_empty() && missing(&ctx.rt, iso).is_empty() {
        return ck("3b", Status::Ok, "isolated partition", part.desc.clone());
    }
    let why = if isolated_cpus_status == Some(Status::Ok) {
        "not needed: #3 ok"
    } else {
        "not used; the gap is reported by #3"
    };
    ck("3b", Status::Info, "not isolated", format!("{}; {why}", part.desc))
}

/// #4 Tick/RCU offload: RCU callbacks offloaded from the RT CPUs (`rcu_nocbs=`, `nohz_full=`).
pub(crate) fn check_tick_rcu_offload(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut d = Vec::new();
    let nohz_file = fs.read_trim("/sys/devices/system/cpu/nohz_full");
    let mut nohz: Vec<usize> = match &nohz_file {
        Ok(s) => {
            d.push(format!("nohz_full={}", or_none(s)));
            parse_cpu_list(s)
        }
        Err(_) => {
            d.push("nohz_full absent (no CONFIG_NO_HZ_FULL)".into());
            cmdline_param(&ctx.cmdline, "nohz_full").map(parse_cpu_list).unwrap_or_default()
        }
    };
    if let Some(i) = isolcpus_from_cmdline(&ctx.cmdline).filter(|i| i.flags.iter().any(|f| f == "nohz")) {
        nohz = sorted(nohz.into_iter().chain(i.cpus).collect());
    }
    let nocbs = match cmdline_param(&ctx.cmdline, "rcu_nocbs") {
        Some(v) => {
            d.push(format!("rcu_nocbs={}", if v.is_empty() { "(none initially)" } else { v }));
            parse_cpu_list(v)
        }
        None => {
            d.push("no rcu_nocbs=".into());
            Vec::new()
        }
    };
    let covered = sorted(nocbs.iter().chain(nohz.iter()).copied().collect());
    let miss = missing(&ctx.rt, &covered);
    d.push("nohz_full optional: avoid NO_HZ modes for ~100 µs periodic loops".into());
    let value =
        format!("rcu_nocbs {}, nohz_full {}", or_none(&format_cpu_list(&nocbs)), or_none(&format_cpu_list(&nohz)));
    if miss.is_empty() && !ctx.rt.is_empty() {
        ck("4", Status::Ok, value, d.join("; "))
    } else {
        d.insert(0, format!("RCU callbacks not offloaded from {}", or_none(&format_cpu_list(&miss))));
        ck("4", Status::Info, value, d.join("; "))
    }
}

fn read_affinity(fs: &Fs, dir: &str) -> Option<Vec<usize>> {
    for f in ["effective_affinity_list", "smp_affinity_list"] {
        if let Ok(s) = fs.read(&format!("{dir}/{f}")) {
            return Some(parse_cpu_list(&s));
        }
    }
    fs.read(&format!("{dir}/smp_affinity")).ok().and_then(|s| try_parse_hex_mask(&s))
}

/// #5 IRQ affinity: no device IRQ and no high-priority IRQ thread on the RT CPUs.
pub(crate) fn check_irq_affinity(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut d = Vec::new();
    let mut warn = false;
    match fs.read_trim("/proc/irq/default_smp_affinity") {
        Ok(s) => {
            let cpus = parse_hex_mask(&s);
            let hit = common(&ctx.rt, &cpus);
            warn |= !hit.is_empty();
            d.push(format!(
                "default_smp_affinity {s} (CPUs {}){}",
                or_none(&format_cpu_list(&cpus)),
                if hit.is_empty() { String::new() } else { format!(" includes RT CPU {}", format_cpu_list(&hit)) }
            ));
        }
        Err(e) => d.push(e.to_string()),
    }
    let entries = match fs.list_dir("/proc/irq") {
        Ok(e) => e,
        Err(e) => return ck("5", Status::Unknown, "unknown", e.to_string()),
    };
    let mut irqs: Vec<(u32, String)> =
        entries.into_iter().filter(|(_, dir)| *dir).filter_map(|(n, _)| n.parse().ok().map(|i| (i, n))).collect();
    irqs.sort();
    let mut hits = Vec::new();
    let mut unreadable = 0;
    for (_, n) in &irqs {
        let dir = format!("/proc/irq/{n}");
        let actions: Vec<String> =
            fs.list_dir(&dir).unwrap_or_default().into_iter().filter(|(_, is_dir)| *is_dir).map(|(a, _)| a).collect();
        if actions.is_empty() {
            continue;
        }
        match read_affinity(fs, &dir) {
            Some(aff) if !common(&ctx.rt, &aff).is_empty() => {
                hits.push(format!("{n} {}→{}", actions.join(","), format_cpu_list(&aff)))
            }
            Some(_) => {}
            None => unreadable += 1,
        }
    }
    warn |= !hits.is_empty();
    if hits.is_empty() {
        d.push("no device IRQ has an RT CPU in its effective affinity".into());
    } else {
        let shown: Vec<&str> = hits.iter().take(16).map(String::as_str).collect();
        let more =
            if hits.len() > shown.len() { format!(" +{} more", hits.len() - shown.len()) } else { String::new() };
        d.push(format!("IRQs on RT CPUs: {}{more}", shown.join(", ")));
    }
    if unreadable > 0 {
        d.push(format!("{unreadable} IRQ affinities unreadable"));
    }
    match cmdline_param(&ctx.cmdline, "irqaffinity") {
        Some(v) => d.push(format!("irqaffinity={v}")),
        None => d.push("no irqaffinity=".into()),
    }
    // Threaded IRQ handlers (irq/NN-name kthreads) that may run on RT CPUs at >= RT prio.
    let mut threads = 0;
    let mut strong = Vec::new();
    for (pid, _) in fs
        .list_dir("/proc")
        .unwrap_or_default()
        .into_iter()
        .filter(|(n, d)| *d && n.bytes().all(|b| b.is_ascii_digit()))
    {
        let Ok(stat) = fs.read(&format!("/proc/{pid}/stat")) else {
            continue;
        };
        let Some((comm, policy, prio)) = parse_stat(&stat) else {
            continue;
        };
        if !comm.starts_with("irq/") {
            continue;
        }
        let Some(allowed) = fs
            .read(&format!("/proc/{pid}/status"))
            .ok()
            .and_then(|s| status_field(&s, "Cpus_allowed_list").map(parse_cpu_list))
        else {
            continue;
        };
        if common(&ctx.rt, &allowed).is_empty() {
            continue;
        }
        threads += 1;
        if (policy == libc::SCHED_FIFO as u32 || policy == libc::SCHED_RR as u32) && prio as i32 >= ctx.prio {
            strong.push(format!("{comm}@{prio}"));
        }
    }
    d.push(format!("{threads} IRQ threads may run on RT CPUs, {} at prio >= {}", strong.len(), ctx.prio));
    if !strong.is_empty() {
        warn = true;
        d.push(format!("high-prio IRQ threads: {}", strong.iter().take(8).cloned().collect::<Vec<_>>().join(" ")));
    }
    let value =
        if hits.is_empty() { "no IRQs on RT CPUs".to_string() } else { format!("{} IRQs on RT CPUs", hits.len()) };
    ck("5", if warn { Status::Warn } else { Status::Ok }, value, format!("{}; {}", ctx.rt_str(), d.join("; ")))
}

/// #6 Kernel work placement: workqueues, vmstat and watchdogs off the RT CPUs.
pub(crate) fn check_kernel_work_placement(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut bad = Vec::new();
    let mut d = Vec::new();
    let mut read_any = false;
    for (label, p) in [
        ("workqueue cpumask", "/sys/devices/virtual/workqueue/cpumask"),
        ("writeback cpumask", "/sys/bus/workqueue/devices/writeback/cpumask"),
    ] {
        match fs.read_trim(p) {
            Ok(s) => {
                read_any = true;
                let hit = common(&ctx.rt, &parse_hex_mask(&s));
                d.push(format!("{label} {s}"));
                if !hit.is_empty() {
                    bad.push(format!(
                        "{} on RT CPU {}",
                        label.split(' ').next().unwrap_or(label),
                        format_cpu_list(&hit)
                    ));
                }
            }
            Err(e) => d.push(e.to_string()),
        }
    }
    let num = |p: &str| fs.read_trim(p).ok().and_then(|s| s.parse::<i64>().ok());
    if let Some(v) = num("/proc/sys/kernel/timer_migration") {
        read_any = true;
        d.push(format!("timer_migration {v}"));
    }
    match num("/proc/sys/vm/stat_interval") {
        Some(v) => {
            read_any = true;
            d.push(format!("vm.stat_interval {v}"));
            if v < 10 {
                bad.push(format!("stat_interval {v}"));
            }
        }
        None => d.push("vm.stat_interval unreadable".into()),
    }
    let nowd = cmdline_param(&ctx.cmdline, "nowatchdog").is_some();
    for (label, p) in [("watchdog", "/proc/sys/kernel/watchdog"), ("nmi_watchdog", "/proc/sys/kernel/nmi_watchdog")] {
        if let Some(v) = num(p) {
            read_any = true;
            d.push(format!("{label} {v}"));
            if v != 0 && !nowd {
                bad.push(format!("{label} on"));
            }
        }
    }
    if nowd {
        d.push("nowatchdog on cmdline".into());
    }
    if !read_any {
        return ck("6", Status::Unknown, "unknown", d.join("; "));
    }
    if bad.is_empty() {
        ck("6", Status::Ok, "ok", d.join("; "))
    } else {
        ck("6", Status::Info, bad.join(", "), d.join("; "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ctx, Tree};

    #[test]
    fn irq_affinity_fake_tree() {
        let t = Tree::new(&[
            ("/proc/irq/default_smp_affinity", "1\n"),
            ("/proc/irq/10/effective_affinity_list", "2\n"),
            ("/proc/irq/10/eth0/", ""),
            ("/proc/irq/11/effective_affinity_list", "0\n"),
            ("/proc/irq/11/ttyS0/", ""),
            ("/proc/irq/12/smp_affinity", "4\n"),
            ("/proc/irq/12/nvme0q1/", ""),
            ("/proc/irq/13/effective_affinity_list", "2\n"), // no action: unused
        ]);
        let fs = t.fs();
        let c = check_irq_affinity(&ctx(&fs, &[2], ""));
        assert_eq!(c.status, Status::Warn, "{c:?}");
        assert!(c.detail.contains("10 eth0") && c.detail.contains("12 nvme0q1"), "{}", c.detail);
        assert!(!c.detail.contains("ttyS0") && !c.detail.contains("13 "), "{}", c.detail);
        assert_eq!(c.value, "2 IRQs on RT CPUs");
        let c = check_irq_affinity(&ctx(&fs, &[3], ""));
        assert_eq!(c.status, Status::Ok, "{c:?}");
        // default_smp_affinity "1" is CPU 0 only.
        let c = check_irq_affinity(&ctx(&fs, &[0], ""));
        assert!(c.detail.contains("includes RT CPU 0") && c.detail.contains("11 ttyS0"), "{}", c.detail);
        let empty = Tree::new(&[]);
        assert_eq!(check_irq_affinity(&ctx(&empty.fs(), &[1], "")).status, Status::Unknown);
    }

    #[test]
    fn isolation_fake_tree() {
        let t = Tree::new(&[
            ("/sys/devices/system/cpu/isolated", "2-3\n"),
            ("/proc/self/status", "Cpus_allowed_list:\t0-3\n"),
        ]);
        let fs = t.fs();
        let none = Partition { isolated: None, desc: String::new() };
        assert_eq!(check_isolated_cpus(&ctx(&fs, &[2, 3], ""), &none, &Probe::default()).status, Status::Ok);
        let c = check_isolated_cpus(&ctx(&fs, &[1, 2], ""), &none, &Probe::default());
        assert_eq!(c.status, Status::Warn);
        assert_eq!(c.value, "1 not isolated");
        let part = Partition { isolated: Some(vec![1]), desc: "test".into() };
        assert_eq!(check_isolated_cpus(&ctx(&fs, &[1, 2], ""), &part, &Probe::default()).status, Status::Ok);
        assert_eq!(check_cpuset_partition(&ctx(&fs, &[1], ""), &part, None).status, Status::Ok);
        assert_eq!(check_cpuset_partition(&ctx(&fs, &[2], ""), &part, None).status, Status::Info);
        assert_eq!(check_cpuset_partition(&ctx(&fs, &[2], ""), &none, None).status, Status::Unknown);
        // RT CPU not online / not allowed: startup would fail.
        assert_eq!(check_isolated_cpus(&ctx(&fs, &[7], ""), &none, &Probe::default()).status, Status::Fail);
        let einval = Probe { how: "test".into(), affinity: Some(Err(libc::EINVAL)), ..Probe::default() };
        let c = check_isolated_cpus(&ctx(&fs, &[2, 3], ""), &none, &einval);
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("EINVAL"), "{}", c.detail);
        // isolated unreadable: fall back to the cmdline.
        let t2 = Tree::new(&[]);
        let fs2 = t2.fs();
        assert_eq!(
            check_isolated_cpus(&ctx(&fs2, &[2], "isolcpus=domain,2-3"), &none, &Probe::default()).status,
            Status::Ok
        );
        assert_eq!(
            check_isolated_cpus(&ctx(&fs2, &[2], "isolcpus=managed_irq,2-3"), &none, &Probe::default()).status,
            Status::Warn
        );
        assert_eq!(check_isolated_cpus(&ctx(&fs2, &[2], "quiet"), &none, &Probe::default()).status, Status::Unknown);
        // rcu_nocbs / nohz_full
        let c = check_tick_rcu_offload(&ctx(&fs2, &[2], "rcu_nocbs=2-3"));
        assert_eq!(c.status, Status::Ok, "{c:?}");
        assert_eq!(check_tick_rcu_offload(&ctx(&fs2, &[1], "rcu_nocbs=2-3")).status, Status::Info);
        assert_eq!(check_tick_rcu_offload(&ctx(&fs2, &[2], "nohz_full=2")).status, Status::Ok);
    }
}
