//! The rest of the system: memory management (#15), tracing (#16), virtualisation (#17).

use super::{ck, Ctx};
use crate::parse::bracketed;
use crate::report::{Check, Status};
use std::fmt::Write as _;

/// #15 Memory management: transparent huge pages, NUMA balancing, swap.
pub(crate) fn check_memory_management(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut d = Vec::new();
    let mut bad = Vec::new();
    let mut read_any = false;
    let thp_of = |f: &str| {
        fs.read_trim(&format!("/sys/kernel/mm/transparent_hugepage/{f}"))
            .ok()
            .map(|s| bracketed(&s, '[', ']').unwrap_or(&s).to_string())
    };
    let thp = thp_of("enabled");
    match &thp {
        Some(t) => {
            read_any = true;
            d.push(format!("THP {t} (defrag {})", thp_of("defrag").unwrap_or_else(|| "?".into())));
            if t == "always" {
                bad.push("THP always".to_string());
            }
        }
        None => d.push("THP unreadable".into()),
    }
    match fs.read_trim("/proc/sys/kernel/numa_balancing") {
        Ok(v) => {
            read_any = true;
            d.push(format!("numa_balancing {v}"));
            if v != "0" {
                bad.push(format!("numa_balancing {v}"));
            }
        }
        Err(_) => d.push("numa_balancing n/a".into()),
    }
    match fs.read("/proc/swaps") {
        Ok(s) => {
            read_any = true;
            let dev: Vec<&str> = s.lines().skip(1).filter_map(|l| l.split_whitespace().next()).collect();
            if dev.is_empty() {
                d.push("no swap".into());
            } else {
                d.push(format!("swap on {}", dev.join(",")));
                bad.push("swap on (mlock everything)".into());
            }
        }
        Err(e) => d.push(e.to_string()),
    }
    if let Ok(v) = fs.read_trim("/proc/sys/vm/swappiness") {
        d.push(format!("swappiness {v}"));
    }
    if !read_any {
        return ck("15", Status::Unknown, "unknown", d.join("; "));
    }
    let value = match (&thp, bad.is_empty()) {
        (Some(t), true) => format!("THP {t}, ok"),
        (None, true) => "ok".into(),
        (_, false) => bad.join(", "),
    };
    ck("15", if bad.is_empty() { Status::Ok } else { Status::Info }, value, d.join("; "))
}

/// #16 Tracing: no tracer and no trace events on.
pub(crate) fn check_tracing(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut errs = Vec::new();
    for dir in ["/sys/kernel/tracing", "/sys/kernel/debug/tracing"] {
        let on = match fs.read_trim(&format!("{dir}/tracing_on")) {
            Ok(v) => v,
            Err(e) => {
                errs.push(e.to_string());
                continue;
            }
        };
        let tracer = fs.read_trim(&format!("{dir}/current_tracer")).unwrap_or_else(|_| "?".into());
        let events: Vec<String> =
            fs.read(&format!("{dir}/set_event")).unwrap_or_default().lines().map(str::to_string).collect();
        let mut d = format!("{dir}: tracing_on {on}, current_tracer {tracer}, {} events enabled", events.len());
        if !events.is_empty() {
            let _ = write!(d, " ({})", events.iter().take(5).cloned().collect::<Vec<_>>().join(" "));
        }
        let ok = tracer == "nop" && (on == "0" || events.is_empty());
        return ck("16", if ok { Status::Ok } else { Status::Info }, format!("{on}/{tracer}"), d);
    }
    ck("16", Status::Unknown, "unknown", format!("tracefs not mounted: {}", errs.join("; ")))
}

#[cfg(any(target_arch = "x86_64", target_arch = "x86"))]
fn hypervisor_vendor() -> Option<String> {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::__cpuid;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::__cpuid;
    // SAFETY: cpuid is always available on x86_64; only called when the hypervisor flag is set,
    // which guarantees leaf 0x40000000 is defined.
    #[allow(unused_unsafe)]
    let r = unsafe { __cpuid(0x4000_0000) };
    let mut b = Vec::with_capacity(12);
    for w in [r.ebx, r.ecx, r.edx] {
        b.extend_from_slice(&w.to_le_bytes());
    }
    let s: String = String::from_utf8_lossy(&b).trim_matches(|c: char| c == '\0' || c.is_whitespace()).to_string();
    let known = [
        ("KVMKVMKVM", "KVM"),
        ("Microsoft Hv", "Hyper-V"),
        ("VMwareVMware", "VMware"),
        ("XenVMMXenVMM", "Xen"),
        ("TCGTCGTCGTCG", "QEMU TCG"),
        ("ACRNACRNACRN", "ACRN"),
        ("bhyve bhyve", "bhyve"),
        ("VBoxVBoxVBox", "VirtualBox"),
    ];
    let name = known.iter().find(|(sig, _)| s.starts_with(sig)).map(|(_, n)| n.to_string());
    name.or_else(|| (!s.is_empty() && s.chars().all(|c| c.is_ascii_graphic() || c == ' ')).then_some(s))
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "x86")))]
fn hypervisor_vendor() -> Option<String> {
    None
}

/// #17 Virtualisation: evidence of a hypervisor; also whether there is one.
pub(crate) fn check_virtualisation(ctx: &Ctx) -> (Check, Option<bool>) {
    let fs = ctx.fs;
    let mut evidence = Vec::new();
    let mut d = Vec::new();
    let mut bare_metal_hint = false;
    match fs.read("/proc/cpuinfo") {
        Ok(ci) => {
            let flags = ci.lines().find(|l| l.starts_with("flags"));
            if let Some(f) = flags {
                if f.split_whitespace().any(|t| t == "hypervisor") {
                    let vendor = hypervisor_vendor();
                    evidence.push(format!(
                        "cpuinfo flag hypervisor{}",
                        vendor.map(|v| format!(" (CPUID: {v})")).unwrap_or_default()
                    ));
                } else {
                    bare_metal_hint = true;
                    d.push("no hypervisor flag in cpuinfo".into());
                }
            }
        }
        Err(e) => d.push(e.to_string()),
    }
    if let Ok(t) = fs.read_trim("/sys/hypervisor/type") {
        evidence.push(format!("/sys/hypervisor/type {t}"));
    } else {
        d.push("/sys/hypervisor/type absent".into());
    }
    if fs.exists("/proc/device-tree/hypervisor") {
        evidence.push("/proc/device-tree/hypervisor present".into());
    }
    let dmi: Vec<String> = ["sys_vendor", "product_name"]
        .iter()
        .filter_map(|f| fs.read_trim(&format!("/sys/class/dmi/id/{f}")).ok())
        .collect();
    if !dmi.is_empty() {
        let s = dmi.join(" ");
        let vmish = [
            "QEMU",
            "KVM",
            "VMware",
            "VirtualBox",
            "innotek",
            "Xen",
            "Virtual Machine",
            "Amazon EC2",
            "Google Compute Engine",
            "Bochs",
            "Parallels",
            "BHYVE",
            "Firecracker",
        ];
        if vmish.iter().any(|v| s.contains(v)) {
            evidence.push(format!("DMI {s}"));
        } else {
            d.push(format!("DMI {s}"));
        }
    }
    for (p, what) in [("/.dockerenv", "docker"), ("/run/.containerenv", "podman")] {
        if fs.exists(p) {
            d.push(format!("inside a {what} container"));
        }
    }
    if !evidence.is_empty() {
        let mut all = evidence;
        all.push("VM: results bounded by host".into());
        all.extend(d);
        return (ck("17", Status::Warn, "VM", all.join("; ")), Some(true));
    }
    if bare_metal_hint {
        return (ck("17", Status::Ok, "bare metal", d.join("; ")), Some(false));
    }
    (ck("17", Status::Unknown, "unknown", d.join("; ")), None)
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ctx, Tree};

    #[test]
    fn tracing_without_tracefs_is_unknown() {
        let empty = Tree::new(&[]);
        assert_eq!(check_tracing(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
    }
}
