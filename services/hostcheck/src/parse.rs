//! Pure parsers (and formatters) of the kernel's text formats: CPU lists and masks, the command
//! line, `/proc/<pid>/status` and `stat`, cgroup and mount tables. No I/O here.

/// True if the UTS version has the whole token `PREEMPT_RT` (mainline) or `PREEMPT RT` (old -rt).
pub fn has_preempt_rt_token(version: &str) -> bool {
    let toks: Vec<&str> = version.split_whitespace().collect();
    toks.contains(&"PREEMPT_RT") || toks.windows(2).any(|w| w[0] == "PREEMPT" && w[1] == "RT")
}

/// Parses a kernel CPU list ("0-3,5", "0-7:2/4"); malformed tokens are skipped.
pub fn parse_cpu_list(s: &str) -> Vec<usize> {
    const MAX_CPU: usize = 1 << 16;
    let mut out = Vec::new();
    for tok in s.trim().split(',').map(str::trim).filter(|t| !t.is_empty()) {
        let (range, group) = match tok.split_once(':') {
            Some((r, g)) => (r, Some(g)),
            None => (tok, None),
        };
        let (a, b) = match range.split_once('-') {
            Some((a, b)) => (a.trim().parse::<usize>(), b.trim().parse::<usize>()),
            None => (range.trim().parse::<usize>(), range.trim().parse::<usize>()),
        };
        let (Ok(a), Ok(b)) = (a, b) else { continue };
        if a > b || b >= MAX_CPU {
            continue;
        }
        let (used, size) = match group {
            None => (1, 1),
            Some(g) => match g.split_once('/').map(|(u, s)| (u.parse::<usize>(), s.parse::<usize>())) {
                Some((Ok(u), Ok(sz))) if u >= 1 && sz >= 1 && u <= sz => (u, sz),
                _ => continue,
            },
        };
        for c in a..=b {
            if (c - a) % size < used {
                out.push(c);
            }
        }
    }
    sorted(out)
}

/// Formats CPUs as a kernel CPU list ("0-3,5"); empty input gives "".
pub fn format_cpu_list(cpus: &[usize]) -> String {
    let v = sorted(cpus.to_vec());
    let mut parts = Vec::new();
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1] == v[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { v[i].to_string() } else { format!("{}-{}", v[i], v[j]) });
        i = j + 1;
    }
    parts.join(",")
}

/// Parses a kernel hex CPU mask ("3", "ff,ffffffff": comma-separated 32-bit groups, most
/// significant first) into CPU numbers (bit `1<<cpu`). Malformed input gives an empty list.
pub fn parse_hex_mask(s: &str) -> Vec<usize> {
    try_parse_hex_mask(s).unwrap_or_default()
}

pub(crate) fn try_parse_hex_mask(s: &str) -> Option<Vec<usize>> {
    let s = s.trim();
    if s.is_empty() {
        return None;
    }
    let groups: Vec<&str> = s.split(',').collect();
    let mut out = Vec::new();
    for (gi, g) in groups.iter().rev().enumerate() {
        if g.is_empty() || g.len() > 8 {
            return None;
        }
        let v = u32::from_str_radix(g, 16).ok()?;
        for bit in 0..32 {
            if v & (1u32 << bit) != 0 {
                out.push(gi * 32 + bit);
            }
        }
    }
    Some(sorted(out))
}

/// The current mode from `/sys/kernel/debug/sched/preempt`: the word in parentheses,
/// e.g. "full" from "none voluntary (full) lazy".
pub fn preempt_mode_from_debugfs(s: &str) -> Option<&str> {
    bracketed(s, '(', ')')
}

/// Parsed `isolcpus=` boot parameter.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct IsolCpus {
    /// Leading flags such as "managed_irq", "domain", "nohz".
    pub flags: Vec<String>,
    pub cpus: Vec<usize>,
}

impl IsolCpus {
    /// Scheduler-domain isolation applies: no flags, or the `domain` flag (kernel default).
    pub fn domain(&self) -> bool {
        self.flags.is_empty() || self.flags.iter().any(|f| f == "domain")
    }
}

/// `isolcpus=[flag,...,]<cpu-list>` from a kernel command line (last occurrence wins).
/// Leading alphabetic tokens are flags, as in the kernel's parser.
pub fn isolcpus_from_cmdline(s: &str) -> Option<IsolCpus> {
    let v = cmdline_param(s, "isolcpus")?;
    let mut flags = Vec::new();
    let mut rest: Vec<&str> = Vec::new();
    for tok in v.split(',') {
        if rest.is_empty() && tok.chars().next().is_some_and(|c| c.is_ascii_alphabetic()) {
            flags.push(tok.to_string());
        } else {
            rest.push(tok);
        }
    }
    Some(IsolCpus { flags, cpus: parse_cpu_list(&rest.join(",")) })
}

/// Value of a kernel boot parameter (last occurrence; `""` for a bare flag); stops at `--`.
/// Treats `-` and `_` in names as equal, like the kernel.
pub fn cmdline_param<'a>(cmdline: &'a str, key: &str) -> Option<&'a str> {
    let norm = |s: &str| s.replace('-', "_");
    let key = norm(key);
    let mut found = None;
    for tok in cmdline.split_whitespace() {
        if tok == "--" {
            break;
        }
        let (name, val) = match tok.split_once('=') {
            Some((n, v)) => (n, v.trim_matches('"')),
            None => (tok, ""),
        };
        if norm(name) == key {
            found = Some(val);
        }
    }
    found
}

/// Preemption mode from `preempt=` on the command line.
pub(crate) fn preempt_mode_from_cmdline(s: &str) -> Option<&str> {
    cmdline_param(s, "preempt").filter(|v| !v.is_empty())
}

/// Text between the first `open` and the following `close`, trimmed, if non-empty.
pub(crate) fn bracketed(s: &str, open: char, close: char) -> Option<&str> {
    let a = s.find(open)? + open.len_utf8();
    let b = s[a..].find(close)? + a;
    let inner = s[a..b].trim();
    (!inner.is_empty()).then_some(inner)
}

/// `CapEff` from `/proc/self/status`.
pub(crate) fn cap_eff_from_status(status: &str) -> Option<u64> {
    let v = status_field(status, "CapEff")?;
    u64::from_str_radix(v, 16).ok()
}

/// A `Key:\tvalue` field of `/proc/<pid>/status`.
pub(crate) fn status_field<'a>(status: &'a str, key: &str) -> Option<&'a str> {
    status.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        (k.trim() == key).then(|| v.trim())
    })
}

/// Cgroup path of a v1 controller (`Some("cpu")`) or the v2 path (`None`) from `/proc/self/cgroup`.
fn cgroup_path(proc_cgroup: &str, controller: Option<&str>) -> Option<String> {
    for line in proc_cgroup.lines() {
        let mut it = line.splitn(3, ':');
        let (Some(id), Some(ctrls), Some(path)) = (it.next(), it.next(), it.next()) else {
            continue;
        };
        match controller {
            None if id == "0" && ctrls.is_empty() => return Some(path.to_string()),
            Some(c) if ctrls.split(',').any(|x| x == c) => return Some(path.to_string()),
            _ => {}
        }
    }
    None
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Mount {
    pub(crate) root: String,
    pub(crate) point: String,
    pub(crate) fstype: String,
    pub(crate) superopts: String,
}

/// `/proc/self/mountinfo` lines (octal escapes like `\040` decoded).
pub(crate) fn parse_mountinfo(s: &str) -> Vec<Mount> {
    let unescape = |f: &str| {
        let b = f.as_bytes();
        let mut out = Vec::with_capacity(b.len());
        let mut i = 0;
        while i < b.len() {
            if b[i] == b'\\' && i + 3 < b.len() && b[i + 1..i + 4].iter().all(|c| (b'0'..=b'7').contains(c)) {
                out.push((b[i + 1] - b'0') * 64 + (b[i + 2] - b'0') * 8 + (b[i + 3] - b'0'));
                i += 4;
            } else {
                out.push(b[i]);
                i += 1;
            }
        }
        String::from_utf8_lossy(&out).into_owned()
    };
    let mut v = Vec::new();
    for line in s.lines() {
        let f: Vec<&str> = line.split(' ').collect();
        let Some(sep) = f.iter().position(|x| *x == "-") else {
            continue;
        };
        if sep < 6 || f.len() < sep + 4 {
            continue;
        }
        v.push(Mount {
            root: unescape(f[3]),
            point: unescape(f[4]),
            fstype: f[sep + 1].to_string(),
            superopts: f[sep + 3].to_string(),
        });
    }
    v
}

/// Directory of this process's cgroup for a v1 controller (or v2 if `None`).
pub(crate) fn cgroup_dir(mountinfo: &str, proc_cgroup: &str, controller: Option<&str>) -> Option<(String, String)> {
    let path = cgroup_path(proc_cgroup, controller)?;
    let m = parse_mountinfo(mountinfo).into_iter().find(|m| match controller {
        None => m.fstype == "cgroup2",
        Some(c) => m.fstype == "cgroup" && m.superopts.split(',').any(|o| o == c),
    })?;
    let rel = if m.root != "/" && path.starts_with(&m.root) { &path[m.root.len()..] } else { &path[..] };
    let dir = format!("{}/{}", m.point.trim_end_matches('/'), rel.trim_start_matches('/'));
    Some((dir.trim_end_matches('/').to_string(), path))
}

/// (comm, policy, rt_priority) from `/proc/<pid>/stat`.
pub(crate) fn parse_stat(stat: &str) -> Option<(&str, u32, u32)> {
    let a = stat.find('(')?;
    let b = stat.rfind(')')?;
    let comm = stat.get(a + 1..b)?;
    let rest: Vec<&str> = stat.get(b + 1..)?.split_whitespace().collect();
    // Fields after comm start at field 3; rt_priority is field 40, policy field 41.
    let rt_prio = rest.get(40 - 3)?.parse().ok()?;
    let policy = rest.get(41 - 3)?.parse().ok()?;
    Some((comm, policy, rt_prio))
}

/// Sorted, without duplicates.
pub(crate) fn sorted(mut v: Vec<usize>) -> Vec<usize> {
    v.sort_unstable();
    v.dedup();
    v
}

/// "none" for an empty string.
pub(crate) fn or_none(s: &str) -> String {
    if s.is_empty() {
        "none".into()
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preempt_rt_token() {
        assert!(has_preempt_rt_token("#1 SMP PREEMPT_RT Fri Jan 10 12:00:00 UTC 2025"));
        assert!(has_preempt_rt_token("#1 SMP PREEMPT_DYNAMIC PREEMPT_RT"));
        assert!(has_preempt_rt_token("#1 SMP PREEMPT RT Tue Mar 3 2015"));
        assert!(has_preempt_rt_token("PREEMPT_RT"));
        assert!(!has_preempt_rt_token("#1 SMP PREEMPT_DYNAMIC @0"));
        assert!(!has_preempt_rt_token("#1 SMP PREEMPT Mon"));
        assert!(!has_preempt_rt_token("#1 SMP PREEMPT_RTX"));
        assert!(!has_preempt_rt_token("#1 SMP NOPREEMPT_RT"));
        assert!(!has_preempt_rt_token("#1 SMP PREEMPT RTC"));
        assert!(!has_preempt_rt_token(""));
    }

    #[test]
    fn cpu_list_parsing() {
        assert_eq!(parse_cpu_list("0-3,5"), vec![0, 1, 2, 3, 5]);
        assert_eq!(parse_cpu_list("7\n"), vec![7]);
        assert_eq!(parse_cpu_list(" 2-3 , 1 "), vec![1, 2, 3]);
        assert_eq!(parse_cpu_list("0-7:2/4"), vec![0, 1, 4, 5]);
        assert_eq!(parse_cpu_list("5,5,1-2"), vec![1, 2, 5]);
        assert!(parse_cpu_list("").is_empty());
        assert!(parse_cpu_list("\n").is_empty());
        assert!(parse_cpu_list("(null)").is_empty());
        assert!(parse_cpu_list("3-1").is_empty());
        assert_eq!(parse_cpu_list("x,2,1-y"), vec![2]);
        assert!(parse_cpu_list("0-99999999").is_empty());
        assert_eq!(format_cpu_list(&[5, 0, 1, 2, 3, 9, 10]), "0-3,5,9-10");
        assert_eq!(format_cpu_list(&[]), "");
        assert_eq!(parse_cpu_list(&format_cpu_list(&[0, 2, 3, 4, 8])), vec![0, 2, 3, 4, 8]);
    }

    #[test]
    fn hex_mask_parsing() {
        assert_eq!(parse_hex_mask("3\n"), vec![0, 1]);
        assert_eq!(parse_hex_mask("2"), vec![1]);
        assert_eq!(parse_hex_mask("0"), Vec::<usize>::new());
        assert_eq!(parse_hex_mask("ff,ffffffff"), (0..40).collect::<Vec<_>>());
        assert_eq!(parse_hex_mask("00000001,00000000"), vec![32]);
        assert_eq!(parse_hex_mask("80000000"), vec![31]);
        assert_eq!(parse_hex_mask("1,00000000,00000004"), vec![2, 64]);
        // 1<<cpu, not the CPU number: mask "4" is CPU 2 only, not CPUs 4 or 0-2.
        assert_eq!(parse_hex_mask("4"), vec![2]);
        assert!(parse_hex_mask("").is_empty());
        assert!(parse_hex_mask("xyz").is_empty());
        assert!(parse_hex_mask("1ffffffff").is_empty()); // group wider than 32 bits
        assert!(parse_hex_mask("ff,,ff").is_empty());
    }

    #[test]
    fn preempt_mode_parsing() {
        assert_eq!(preempt_mode_from_debugfs("none voluntary (full) lazy\n"), Some("full"));
        assert_eq!(preempt_mode_from_debugfs("(none) voluntary full"), Some("none"));
        assert_eq!(preempt_mode_from_debugfs("none voluntary full lazy"), None);
        assert_eq!(preempt_mode_from_debugfs("()"), None);
        assert_eq!(preempt_mode_from_debugfs(""), None);
        assert_eq!(preempt_mode_from_cmdline("quiet preempt=full ro"), Some("full"));
        assert_eq!(preempt_mode_from_cmdline("quiet -- preempt=full"), None);
        assert_eq!(preempt_mode_from_cmdline("preempt="), None);
    }

    #[test]
    fn isolcpus_parsing() {
        let i = isolcpus_from_cmdline("ro isolcpus=managed_irq,domain,2-3 quiet").unwrap();
        assert_eq!(i.flags, vec!["managed_irq", "domain"]);
        assert_eq!(i.cpus, vec![2, 3]);
        assert!(i.domain());
        let i = isolcpus_from_cmdline("isolcpus=1,3-4").unwrap();
        assert!(i.flags.is_empty() && i.domain());
        assert_eq!(i.cpus, vec![1, 3, 4]);
        let i = isolcpus_from_cmdline("isolcpus=managed_irq,2").unwrap();
        assert!(!i.domain());
        assert_eq!(i.cpus, vec![2]);
        let i = isolcpus_from_cmdline("isolcpus=nohz,domain,5").unwrap();
        assert_eq!(i.cpus, vec![5]);
        assert_eq!(isolcpus_from_cmdline("isolcpus=1 isolcpus=2").unwrap().cpus, vec![2]);
        assert!(isolcpus_from_cmdline("quiet nohz_full=2-3").is_none());
        assert!(isolcpus_from_cmdline("init=/x -- isolcpus=2").is_none());
        assert!(isolcpus_from_cmdline("").is_none());
    }

    #[test]
    fn cmdline_params() {
        let c = "BOOT_IMAGE=/vmlinuz rcu-nocbs=2-3 nowatchdog irqaffinity=0 quiet -- nohz_full=2";
        assert_eq!(cmdline_param(c, "rcu_nocbs"), Some("2-3"));
        assert_eq!(cmdline_param(c, "nowatchdog"), Some(""));
        assert_eq!(cmdline_param(c, "irqaffinity"), Some("0"));
        assert_eq!(cmdline_param(c, "nohz_full"), None);
        assert_eq!(cmdline_param(c, "watchdog"), None);
        assert_eq!(cmdline_param("a=\"x\"", "a"), Some("x"));
    }

    #[test]
    fn status_parsing() {
        let st = "Name:\tx\nCpus_allowed_list:\t0-1\nCapEff:\t000001fffeffffff\n";
        let cap = cap_eff_from_status(st).unwrap();
        assert!(cap & (1 << 23) != 0 && cap & (1 << 14) != 0);
        assert_eq!(cap_eff_from_status("CapEff:\t0000000000000000\n"), Some(0));
        assert_eq!(cap_eff_from_status("CapEff: zz"), None);
        assert_eq!(cap_eff_from_status(""), None);
        assert_eq!(status_field(st, "Cpus_allowed_list"), Some("0-1"));
    }

    #[test]
    fn stat_parsing() {
        let mut f: Vec<String> = (3..=52).map(|i| i.to_string()).collect();
        f[40 - 3] = "50".into();
        f[41 - 3] = "1".into();
        let line = format!("123 (irq/26-tty S0) {}", f.join(" "));
        assert_eq!(parse_stat(&line), Some(("irq/26-tty S0", 1, 50)));
        assert_eq!(parse_stat("123 (x) S 1"), None);
        assert_eq!(parse_stat("garbage"), None);
    }

    #[test]
    fn cgroup_parsing() {
        let cg = "12:cpu,cpuacct:/user.slice\n4:cpuset:/\n0::/user.slice/session-1.scope\n";
        assert_eq!(cgroup_path(cg, Some("cpu")).as_deref(), Some("/user.slice"));
        assert_eq!(cgroup_path(cg, Some("cpuacct")).as_deref(), Some("/user.slice"));
        assert_eq!(cgroup_path(cg, Some("cpuset")).as_deref(), Some("/"));
        assert_eq!(cgroup_path(cg, None).as_deref(), Some("/user.slice/session-1.scope"));
        assert_eq!(cgroup_path("0::/a\n", Some("cpu")), None);
        let mi = "33 32 0:30 / /sys/fs/cgroup/cpu,cpuacct rw,relatime shared:9 - cgroup cgroup rw,cpu,cpuacct\n\
                  35 32 0:32 /docker/abc /sys/fs/cgroup/cpuset rw - cgroup cgroup rw,cpuset\n\
                  42 32 0:39 / /sys/fs/cgroup/my\\040dir rw - cgroup2 cgroup2 rw\n";
        let m = parse_mountinfo(mi);
        assert_eq!(m.len(), 3);
        assert_eq!(m[2].point, "/sys/fs/cgroup/my dir");
        assert_eq!(
            cgroup_dir(mi, cg, Some("cpu")),
            Some(("/sys/fs/cgroup/cpu,cpuacct/user.slice".to_string(), "/user.slice".to_string()))
        );
        assert_eq!(cgroup_dir(mi, "3:cpuset:/docker/abc/x\n", Some("cpuset")).unwrap().0, "/sys/fs/cgroup/cpuset/x");
        assert_eq!(cgroup_dir(mi, cg, None).unwrap().0, "/sys/fs/cgroup/my dir/user.slice/session-1.scope");
        assert_eq!(cgroup_dir(mi, cg, Some("memory")), None);
    }
}
