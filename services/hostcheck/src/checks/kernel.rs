//! The kernel itself: PREEMPT_RT (#1, #1b), its build configuration (#1c), the preemption mode (#2).

use super::{ck, Ctx};
use crate::parse::{has_preempt_rt_token, preempt_mode_from_cmdline, preempt_mode_from_debugfs};
use crate::report::{Check, Status};
use crate::sys::Fs;
use std::fmt::Write as _;

/// #1 PREEMPT_RT kernel: the whole `PREEMPT_RT` token in `uname -v`; also what it found.
pub(crate) fn check_preempt_rt_kernel(version: Option<&str>) -> (Check, Option<bool>) {
    match version {
        None => (ck("1", Status::Unknown, "unknown", "uname(2) and /proc/sys/kernel/version unavailable"), None),
        Some(v) => {
            let rt = has_preempt_rt_token(v);
            let why = if rt { "" } else { "; no PREEMPT_RT token" };
            let c = ck(
                "1",
                if rt { Status::Ok } else { Status::Fail },
                if rt { "yes" } else { "no" },
                format!("uname -v: {v}{why}"),
            );
            (c, Some(rt))
        }
    }
}

/// #1b `/sys/kernel/realtime` = 1 (the -rt patch only; mainline PREEMPT_RT has no such file).
pub(crate) fn check_sys_kernel_realtime(fs: &Fs) -> (Check, Option<bool>) {
    match fs.read_trim("/sys/kernel/realtime") {
        Ok(s) if s == "1" => (ck("1b", Status::Ok, "1", "/sys/kernel/realtime = 1 (-rt patch)"), Some(true)),
        Ok(s) => (ck("1b", Status::Info, s.clone(), format!("/sys/kernel/realtime = {s}, expected 1")), Some(false)),
        Err(e) => (
            ck("1b", Status::Unknown, "absent", format!("{e}; mainline PREEMPT_RT has no such file, not a failure")),
            None,
        ),
    }
}

/// #1c Kernel config: `CONFIG_PREEMPT_RT=y` and no latency-hurting debug options.
pub(crate) fn check_kernel_config(ctx: &Ctx) -> Check {
    let (src, cfg) = match &ctx.kcfg {
        Ok(k) => k,
        Err(e) => return ck("1c", Status::Unknown, "unreadable", e.to_string()),
    };
    let y = |k: &str| cfg.get(k).map(String::as_str) == Some("y");
    let rt = y("CONFIG_PREEMPT_RT");
    const DEBUG: [&str; 7] = [
        "CONFIG_IRQSOFF_TRACER",
        "CONFIG_PREEMPT_TRACER",
        "CONFIG_LOCKUP_DETECTOR",
        "CONFIG_PROVE_LOCKING",
        "CONFIG_DEBUG_PREEMPT",
        "CONFIG_LOCKDEP",
        "CONFIG_KASAN",
    ];
    let on: Vec<&str> = DEBUG.iter().copied().filter(|k| y(k)).map(|k| &k[7..]).collect();
    let g = |k: &str| cfg.get(k).cloned().unwrap_or_else(|| "unset".into());
    let mut d = format!("{src}: PREEMPT_RT={}", g("CONFIG_PREEMPT_RT"));
    if !on.is_empty() {
        let _ = write!(d, "; debug options on: {}", on.join(" "));
    }
    let _ = write!(
        d,
        "; PREEMPT_DYNAMIC={} HZ={} NO_HZ_FULL={} RT_GROUP_SCHED={}",
        g("CONFIG_PREEMPT_DYNAMIC"),
        g("CONFIG_HZ"),
        g("CONFIG_NO_HZ_FULL"),
        g("CONFIG_RT_GROUP_SCHED")
    );
    let status = if rt && on.is_empty() { Status::Ok } else { Status::Warn };
    let value = match (rt, on.is_empty()) {
        (true, true) => "PREEMPT_RT=y".to_string(),
        (true, false) => format!("PREEMPT_RT=y, {} debug opts", on.len()),
        (false, _) => "PREEMPT_RT not set".to_string(),
    };
    ck("1c", status, value, d)
}

/// Kconfig preemption choice (the boot default on PREEMPT_DYNAMIC kernels).
fn kconfig_preempt_choice(ctx: &Ctx) -> Option<&'static str> {
    let y = |k: &str| ctx.kcfg(k) == Some("y");
    if y("CONFIG_PREEMPT_RT") {
        Some("full")
    } else if y("CONFIG_PREEMPT_LAZY") {
        Some("lazy")
    } else if y("CONFIG_PREEMPT") {
        Some("full")
    } else if y("CONFIG_PREEMPT_VOLUNTARY") {
        Some("voluntary")
    } else if y("CONFIG_PREEMPT_NONE") {
        Some("none")
    } else {
        None
    }
}

/// #2 Preemption mode: debugfs, then `preempt=`, PREEMPT_RT, or the Kconfig choice.
pub(crate) fn check_preemption_mode(ctx: &Ctx, preempt_rt: Option<bool>) -> Check {
    let toks: Vec<&str> = ctx.version.as_deref().unwrap_or("").split_whitespace().collect();
    let dynamic = toks.contains(&"PREEMPT_DYNAMIC") || ctx.kcfg("CONFIG_PREEMPT_DYNAMIC") == Some("y");
    let dbg = ctx.fs.read("/sys/kernel/debug/sched/preempt");
    let mut notes = Vec::new();
    let found: Option<(String, String)> = match &dbg {
        Ok(s) => match preempt_mode_from_debugfs(s) {
            Some(m) => Some((m.to_string(), format!("debugfs: {}", s.trim()))),
            None => {
                notes.push(format!("debugfs unparsable: {}", s.trim()));
                None
            }
        },
        Err(e) => {
            notes.push(e.to_string());
            None
        }
    };
    let found = found
        .or_else(|| {
            let m = preempt_mode_from_cmdline(&ctx.cmdline).filter(|_| dynamic)?;
            Some((m.to_string(), "cmdline preempt=".into()))
        })
        .or_else(|| (preempt_rt == Some(true)).then(|| ("full".to_string(), "PREEMPT_RT kernel".to_string())))
        .or_else(|| {
            let choice = kconfig_preempt_choice(ctx);
            if dynamic {
                choice.map(|c| {
                    (c.to_string(), "Kconfig boot default, no preempt= (runtime switch not visible)".to_string())
                })
            } else if toks.contains(&"PREEMPT") {
                Some(("full".into(), "static build, uname -v has PREEMPT".into()))
            } else if ctx.version.is_some() && (toks.contains(&"SMP") || choice.is_some()) {
                Some((choice.unwrap_or("none/voluntary").to_string(), "static build".into()))
            } else {
                None
            }
        });
    let Some((mode, src)) = found else {
        return ck("2", Status::Unknown, "unknown", notes.join("; "));
    };
    let status = match mode.as_str() {
        "none" => Status::Fail,
        "voluntary" | "none/voluntary" => Status::Warn,
        "full" | "lazy" => Status::Ok,
        _ => Status::Info,
    };
    let mut d = src;
    if !notes.is_empty() {
        let _ = write!(d, "; {}", notes.join("; "));
    }
    if status == Status::Fail {
        d.push_str("; kernel code not preemptible");
    }
    ck("2", status, mode, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kconfig::parse_kconfig;
    use crate::testing::{ctx, Tree};

    #[test]
    fn preempt_mode_check() {
        let t = Tree::new(&[("/sys/kernel/debug/sched/preempt", "none voluntary (full) lazy\n")]);
        let fs = t.fs();
        assert_eq!(check_preemption_mode(&ctx(&fs, &[1], ""), Some(false)).value, "full");
        let empty = Tree::new(&[]);
        let efs = empty.fs();
        let mut c = ctx(&efs, &[1], "preempt=none");
        assert_eq!(check_preemption_mode(&c, Some(false)).status, Status::Fail);
        c.cmdline = "preempt=voluntary".into();
        assert_eq!(check_preemption_mode(&c, Some(false)).status, Status::Warn);
        c.cmdline = String::new();
        assert_eq!(check_preemption_mode(&c, Some(false)).status, Status::Unknown);
        c.kcfg = Ok(("test".into(), parse_kconfig("CONFIG_PREEMPT_DYNAMIC=y\nCONFIG_PREEMPT_NONE=y\n")));
        let r = check_preemption_mode(&c, Some(false));
        assert_eq!((r.status, r.value.as_str()), (Status::Fail, "none"));
        c.version = Some("#1 SMP PREEMPT_RT".into());
        c.kcfg = Err(crate::testing::no_kconfig());
        assert_eq!(check_preemption_mode(&c, Some(true)).status, Status::Ok);
    }
}
