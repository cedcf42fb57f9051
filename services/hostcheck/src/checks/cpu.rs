//! The CPUs' timing: frequency (#11), idle states (#12), SMT (#13), clocksource (#14).

use super::{ck, common, Ctx};
use crate::parse::{format_cpu_list, or_none, parse_cpu_list};
use crate::report::{Check, Status};

/// #11 CPU frequency: performance governor, fixed frequency, no turbo on the RT CPUs.
pub(crate) fn check_cpu_frequency(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut per = Vec::new();
    let mut not_perf = Vec::new();
    let mut varying = Vec::new();
    let mut absent = Vec::new();
    for c in &ctx.rt {
        let base = format!("/sys/devices/system/cpu/cpu{c}/cpufreq");
        let Ok(gov) = fs.read_trim(&format!("{base}/scaling_governor")) else {
            absent.push(*c);
            continue;
        };
        let r = |f: &str| fs.read_trim(&format!("{base}/{f}")).unwrap_or_else(|_| "?".into());
        let (lo, hi) = (r("scaling_min_freq"), r("scaling_max_freq"));
        per.push(format!("cpu{c} {gov} {lo}-{hi} kHz (cur {})", r("scaling_cur_freq")));
        if gov != "performance" {
            not_perf.push(*c);
        } else if lo != hi {
            varying.push(*c);
        }
    }
    if per.is_empty() {
        return ck("11", Status::Unknown, "unknown", "no cpufreq on the RT CPUs (host/firmware controls frequency)");
    }
    let turbo = match (
        fs.read_trim("/sys/devices/system/cpu/intel_pstate/no_turbo"),
        fs.read_trim("/sys/devices/system/cpu/cpufreq/boost"),
    ) {
        (Ok(v), _) => Some(format!("intel_pstate/no_turbo {v}"))
            .filter(|_| v != "1")
            .map(|s| (s, true))
            .or(Some(("no_turbo 1".into(), false))),
        (_, Ok(v)) => Some((format!("cpufreq/boost {v}"), v == "1")),
        _ => None,
    };
    let mut d = per;
    if !absent.is_empty() {
        d.push(format!("no cpufreq on {}", format_cpu_list(&absent)));
    }
    if let Some((t, _)) = &turbo {
        d.push(t.clone());
    }
    if !not_perf.is_empty() {
        return ck("11", Status::Warn, format!("not performance on {}", format_cpu_list(&not_perf)), d.join("; "));
    }
    if !varying.is_empty() || turbo.as_ref().is_some_and(|(_, on)| *on) {
        d.push("frequency may still vary (min != max or turbo on)".into());
        return ck("11", Status::Info, "performance, varying", d.join("; "));
    }
    ck("11", Status::Ok, "performance", d.join("; "))
}

/// #12 Idle states: no deep C-state reachable on the RT CPUs, or `/dev/cpu_dma_latency` usable.
pub(crate) fn check_idle_states(ctx: &Ctx) -> Check {
    const DEEP_US: u64 = 10;
    let fs = ctx.fs;
    let driver = fs.read_trim("/sys/devices/system/cpu/cpuidle/current_driver").ok();
    let governor = fs
        .read_trim("/sys/devices/system/cpu/cpuidle/current_governor")
        .or_else(|_| fs.read_trim("/sys/devices/system/cpu/cpuidle/current_governor_ro"))
        .ok();
    let dma = fs.open_write("/dev/cpu_dma_latency");
    let mut d = vec![format!(
        "cpuidle driver {}, governor {}",
        driver.as_deref().unwrap_or("unknown"),
        governor.as_deref().unwrap_or("unknown")
    )];
    let mut deep = Vec::new();
    let mut any_states = false;
    for c in &ctx.rt {
        let base = format!("/sys/devices/system/cpu/cpu{c}");
        let qos = fs.read_trim(&format!("{base}/power/pm_qos_resume_latency_us")).ok();
        // "0" = no constraint; "n/a" = 0 µs allowed; N = states above N µs excluded.
        let limit: Option<u64> = match qos.as_deref() {
            Some("n/a") => Some(0),
            Some(v) => v.parse().ok().filter(|&n| n > 0),
            None => None,
        };
        let mut states = Vec::new();
        let mut worst = 0u64;
        let entries = fs.list_dir(&format!("{base}/cpuidle")).unwrap_or_default();
        for (s, _) in entries.iter().filter(|(n, _)| n.starts_with("state")) {
            let r = |f: &str| fs.read_trim(&format!("{base}/cpuidle/{s}/{f}")).ok();
            let name = r("name").unwrap_or_else(|| s.clone());
            let lat: u64 = r("latency").and_then(|v| v.parse().ok()).unwrap_or(0);
            let disabled = r("disable").as_deref() == Some("1");
            states.push(format!("{name} {lat}µs{}", if disabled { " (off)" } else { "" }));
            if !disabled && limit.map_or(true, |l| lat <= l) {
                worst = worst.max(lat);
            }
        }
        if !states.is_empty() {
            any_states = true;
            d.push(format!(
                "cpu{c}: {}{}",
                states.join(", "),
                qos.as_ref().map(|q| format!(", pm_qos_resume_latency_us {q}")).unwrap_or_default()
            ));
        }
        if worst > DEEP_US {
            deep.push(format!("cpu{c} {worst}µs"));
        }
    }
    d.push(match &dma {
        Ok(()) => "/dev/cpu_dma_latency writable (hold it open with 0 for the run)".to_string(),
        Err(e) => e.to_string(),
    });
    if !any_states {
        return match driver.as_deref() {
            Some(drv) => ck("12", Status::Ok, format!("no cpuidle states (driver {drv})"), d.join("; ")),
            None => ck("12", Status::Unknown, "unknown", d.join("; ")),
        };
    }
    if deep.is_empty() {
        return ck("12", Status::Ok, format!("max exit latency ≤ {DEEP_US} µs"), d.join("; "));
    }
    d.insert(1, format!("deep states reachable: {}", deep.join(", ")));
    if dma.is_ok() {
        ck("12", Status::Info, "deep states; cpu_dma_latency usable", d.join("; "))
    } else {
        ck("12", Status::Warn, "deep states reachable", d.join("; "))
    }
}

/// #13 SMT: the RT CPUs' hyper-thread siblings (and no two RT CPUs on one core).
pub(crate) fn check_smt(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let control = fs.read_trim("/sys/devices/system/cpu/smt/control").ok();
    let active = fs.read_trim("/sys/devices/system/cpu/smt/active").ok();
    let mut d = vec![format!(
        "smt/control {}, smt/active {}",
        control.as_deref().unwrap_or("unreadable"),
        active.as_deref().unwrap_or("unreadable")
    )];
    let mut shared = Vec::new();
    let mut rt_pairs = Vec::new();
    let mut read_any = false;
    for c in &ctx.rt {
        let Ok(s) = fs.read_trim(&format!("/sys/devices/system/cpu/cpu{c}/topology/thread_siblings_list")) else {
            continue;
        };
        read_any = true;
        let sib: Vec<usize> = parse_cpu_list(&s).into_iter().filter(|x| x != c).collect();
        if !sib.is_empty() {
            shared.push(format!("cpu{c}+{}", format_cpu_list(&sib)));
            if !common(&sib, &ctx.rt).is_empty() {
                rt_pairs.push(*c);
            }
        }
    }
    let off = matches!(control.as_deref(), Some("off" | "forceoff" | "notsupported" | "notimplemented"))
        || active.as_deref() == Some("0");
    if control.is_none() && active.is_none() && !read_any {
        return ck("13", Status::Unknown, "unknown", d.join("; "));
    }
    if shared.is_empty() {
        return ck("13", Status::Ok, control.clone().unwrap_or_else(|| "no siblings".into()), d.join("; "));
    }
    d.push(format!("RT CPUs with siblings: {}", shared.join(", ")));
    if !rt_pairs.is_empty() {
        d.push("two RT CPUs share a core".into());
    } else {
        d.push("keep the siblings idle/offline".into());
    }
    let st = if off && rt_pairs.is_empty() { Status::Info } else { Status::Warn };
    ck("13", st, control.unwrap_or_else(|| "siblings".into()), d.join("; "))
}

/// #14 Clocksource: `tsc` or `arch_sys_counter` (clock_gettime without a syscall).
pub(crate) fn check_clocksource(ctx: &Ctx) -> Check {
    let base = "/sys/devices/system/clocksource/clocksource0";
    let cur = match ctx.fs.read_trim(&format!("{base}/current_clocksource")) {
        Ok(c) => c,
        Err(e) => return ck("14", Status::Unknown, "unknown", e.to_string()),
    };
    let avail = ctx.fs.read_trim(&format!("{base}/available_clocksource")).unwrap_or_default();
    let d = format!("available: {}", or_none(&avail));
    let st = match cur.as_str() {
        "tsc" | "arch_sys_counter" => Status::Ok,
        "hpet" | "acpi_pm" | "jiffies" | "refined-jiffies" | "pit" => Status::Warn,
        _ => Status::Info,
    };
    let d = match st {
        Status::Warn => format!("{d}; slow clock_gettime syscalls plus jitter"),
        Status::Info => format!("{d}; not tsc/arch_sys_counter"),
        _ => d,
    };
    ck("14", st, cur, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ctx, Tree};

    #[test]
    fn cpufreq_idle_smt_fake_tree() {
        let t = Tree::new(&[
            ("/sys/devices/system/cpu/cpu2/cpufreq/scaling_governor", "performance\n"),
            ("/sys/devices/system/cpu/cpu2/cpufreq/scaling_min_freq", "3000000\n"),
            ("/sys/devices/system/cpu/cpu2/cpufreq/scaling_max_freq", "3000000\n"),
            ("/sys/devices/system/cpu/intel_pstate/no_turbo", "1\n"),
            ("/sys/devices/system/cpu/cpu3/cpufreq/scaling_governor", "powersave\n"),
            ("/sys/devices/system/cpu/cpuidle/current_driver", "intel_idle\n"),
            ("/sys/devices/system/cpu/cpu2/cpuidle/state0/name", "POLL\n"),
            ("/sys/devices/system/cpu/cpu2/cpuidle/state0/latency", "0\n"),
            ("/sys/devices/system/cpu/cpu2/cpuidle/state1/name", "C6\n"),
            ("/sys/devices/system/cpu/cpu2/cpuidle/state1/latency", "133\n"),
            ("/sys/devices/system/cpu/cpu2/cpuidle/state1/disable", "0\n"),
            ("/sys/devices/system/cpu/cpu3/cpuidle/state1/name", "C6\n"),
            ("/sys/devices/system/cpu/cpu3/cpuidle/state1/latency", "133\n"),
            ("/sys/devices/system/cpu/cpu3/cpuidle/state1/disable", "1\n"),
            ("/sys/devices/system/cpu/smt/control", "on\n"),
            ("/sys/devices/system/cpu/smt/active", "1\n"),
            ("/sys/devices/system/cpu/cpu2/topology/thread_siblings_list", "2,6\n"),
            ("/sys/devices/system/cpu/cpu3/topology/thread_siblings_list", "3\n"),
        ]);
        let fs = t.fs();
        assert_eq!(check_cpu_frequency(&ctx(&fs, &[2], "")).status, Status::Ok);
        let c = check_cpu_frequency(&ctx(&fs, &[2, 3], ""));
        assert_eq!(c.status, Status::Warn);
        assert!(c.value.contains('3'));
        assert_eq!(check_cpu_frequency(&ctx(&fs, &[1], "")).status, Status::Unknown);
        // C6 reachable on cpu2, no writable cpu_dma_latency in the fake tree -> Warn.
        let c = check_idle_states(&ctx(&fs, &[2], ""));
        assert_eq!(c.status, Status::Warn, "{c:?}");
        assert!(c.detail.contains("C6 133µs"));
        assert_eq!(check_idle_states(&ctx(&fs, &[3], "")).status, Status::Ok);
        assert_eq!(check_smt(&ctx(&fs, &[2], "")).status, Status::Warn);
        assert_eq!(check_smt(&ctx(&fs, &[3], "")).status, Status::Ok);
        let empty = Tree::new(&[]);
        assert_eq!(check_smt(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
        assert_eq!(check_clocksource(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
    }
}
