//! PREEMPT_RT host checklist (checks #1–#17 of `rt-host-checklist.md`).
//!
//! [`check_host`] reads procfs/sysfs, calls `uname(2)`/`getrlimit(2)`, and tries `mlockall`,
//! `sched_setscheduler(SCHED_FIFO)` and `sched_setaffinity` for real in a short-lived forked
//! child, so the calling process never keeps an RT policy or locked memory. Anything unreadable
//! or absent is [`Status::Unknown`] with the reason, never a failure and never a panic.
//!
//! Severity policy (from the checklist): `Fail` = refuse a measurement run unless overridden,
//! `Warn` = run but stamp results "untuned", `Info` = record in the run header.

use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------------------------
// Public types
// ---------------------------------------------------------------------------------------------

/// Outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    Info,
    Warn,
    Fail,
    Unknown,
}

impl Status {
    /// Fixed-width tag used by [`HostReport::render`].
    pub fn label(self) -> &'static str {
        match self {
            Status::Ok => " OK ",
            Status::Info => "INFO",
            Status::Warn => "WARN",
            Status::Fail => "FAIL",
            Status::Unknown => "UNKN",
        }
    }
}

/// One checklist item.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// Checklist number: "1", "1b", ..., "17".
    pub id: &'static str,
    pub name: &'static str,
    pub status: Status,
    /// Short value as read (e.g. "no", "none", "950000/1000000").
    pub value: String,
    /// Sources, raw values and the reason for the status.
    pub detail: String,
}

/// The whole checklist plus the run-header facts.
#[derive(Debug, Clone, Serialize)]
pub struct HostReport {
    /// From `uname -v` (corroborated by `/sys/kernel/realtime` and the kernel config).
    pub preempt_rt: Option<bool>,
    /// Like `uname -a`.
    pub uname: String,
    pub cmdline: String,
    pub cpu_model: String,
    pub virtualised: Option<bool>,
    /// CPUs checked as RT CPUs: the requested ones, or all online CPUs if none were given.
    pub rt_cpus: Vec<usize>,
    /// Priority tried with `sched_setscheduler` (request clamped to the SCHED_FIFO range).
    pub max_priority: i32,
    /// Wall time the checks took, µs.
    pub elapsed_us: u64,
    pub checks: Vec<Check>,
}

/// What the launcher is about to do.
#[derive(Debug, Clone, Copy)]
pub struct HostCheckRequest<'a> {
    /// CPUs RT stages will be pinned to (empty = unpinned; all online CPUs are checked).
    pub rt_cpus: &'a [usize],
    /// Highest SCHED_FIFO priority an RT stage will request.
    pub max_priority: i32,
}

/// Every check id, in report order, with its name.
pub const CHECKS: [(&str, &str); 21] = [
    ("1", "PREEMPT_RT kernel"),
    ("1b", "/sys/kernel/realtime"),
    ("1c", "Kernel config"),
    ("2", "Preemption mode"),
    ("3", "Isolated CPUs"),
    ("3b", "Cpuset partition"),
    ("4", "Tick/RCU offload"),
    ("5", "IRQ affinity"),
    ("6", "Kernel work placement"),
    ("7", "RT throttling"),
    ("8", "RT group scheduling"),
    ("9", "RT priority allowed"),
    ("10", "Memory locking"),
    ("10b", "RLIMIT_RTTIME"),
    ("11", "CPU frequency"),
    ("12", "Idle states"),
    ("13", "SMT"),
    ("14", "Clocksource"),
    ("15", "Memory management"),
    ("16", "Tracing"),
    ("17", "Virtualisation"),
];

impl HostReport {
    /// Checks with status `Fail`.
    pub fn failures(&self) -> impl Iterator<Item = &Check> {
        self.checks.iter().filter(|c| c.status == Status::Fail)
    }

    /// True if any check is `Fail` or `Warn`.
    pub fn untuned(&self) -> bool {
        self.checks.iter().any(|c| matches!(c.status, Status::Fail | Status::Warn))
    }

    /// The check with this id.
    pub fn get(&self, id: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.id == id)
    }

    /// Human-readable table: header lines, one line per check, a summary line.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let vm = match self.virtualised {
            Some(true) => "yes",
            Some(false) => "no",
            None => "unknown",
        };
        let _ = writeln!(s, "host:    {}", self.uname);
        let _ = writeln!(s, "cmdline: {}", self.cmdline);
        let _ = writeln!(
            s,
            "cpu:     {}; VM: {}; RT CPUs: {}; RT prio: {}",
            self.cpu_model,
            vm,
            or_none(&format_cpu_list(&self.rt_cpus)),
            self.max_priority
        );
        for c in &self.checks {
            let _ = write!(s, "[{}] {:<3} {:<21} {}", c.status.label(), c.id, c.name, c.value);
            if !c.detail.is_empty() {
                let _ = write!(s, "  ({})", c.detail);
            }
            s.push('\n');
        }
        let n = |st: Status| self.checks.iter().filter(|c| c.status == st).count();
        let verdict = if n(Status::Fail) > 0 {
            "not an RT host"
        } else if self.untuned() {
            "untuned"
        } else {
            "tuned"
        };
        let _ = writeln!(
            s,
            "=> {} fail, {} warn, {} info, {} unknown: {} ({} ms)",
            n(Status::Fail),
            n(Status::Warn),
            n(Status::Info),
            n(Status::Unknown),
            verdict,
            self.elapsed_us / 1000
        );
        s
    }

    /// The report as JSON (same field names as the struct).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
}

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
    let kcfg = load_kconfig(&fs, &release);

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
    let (c1, rt_uname) = check_1(version.as_deref());
    checks.push(c1);
    let (c1b, rt_sysfs) = check_1b(&fs);
    checks.push(c1b);
    checks.push(check_1c(&ctx));
    let kcfg_rt = ctx.kcfg.as_ref().ok().map(|k| k.1.get("CONFIG_PREEMPT_RT").map(String::as_str) == Some("y"));
    let preempt_rt = match rt_uname {
        None => rt_sysfs.filter(|&b| b).or(kcfg_rt),
        Some(b) => Some(b || rt_sysfs == Some(true) || kcfg_rt == Some(true)),
    };
    checks.push(check_2(&ctx, preempt_rt));
    let part = cpuset_partition(&ctx);
    checks.push(check_3(&ctx, &part, &probe));
    checks.push(check_3b(&ctx, &part, checks.last().map(|c| c.status)));
    checks.push(check_4(&ctx));
    checks.push(check_5(&ctx));
    checks.push(check_6(&ctx));
    checks.push(check_7(&ctx));
    checks.push(check_8(&ctx, &probe));
    checks.push(check_9(&ctx, &probe));
    checks.push(check_10(&ctx, &probe));
    checks.push(check_10b());
    checks.push(check_11(&ctx));
    checks.push(check_12(&ctx));
    checks.push(check_13(&ctx));
    checks.push(check_14(&ctx));
    checks.push(check_15(&ctx));
    checks.push(check_16(&ctx));
    let (c17, virtualised) = check_17(&ctx);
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

// ---------------------------------------------------------------------------------------------
// Pure parsers
// ---------------------------------------------------------------------------------------------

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

fn try_parse_hex_mask(s: &str) -> Option<Vec<usize>> {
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
fn preempt_mode_from_cmdline(s: &str) -> Option<&str> {
    cmdline_param(s, "preempt").filter(|v| !v.is_empty())
}

/// Text between the first `open` and the following `close`, trimmed, if non-empty.
fn bracketed(s: &str, open: char, close: char) -> Option<&str> {
    let a = s.find(open)? + open.len_utf8();
    let b = s[a..].find(close)? + a;
    let inner = s[a..b].trim();
    (!inner.is_empty()).then_some(inner)
}

/// `CapEff` from `/proc/self/status`.
fn cap_eff_from_status(status: &str) -> Option<u64> {
    let v = status_field(status, "CapEff")?;
    u64::from_str_radix(v, 16).ok()
}

/// A `Key:\tvalue` field of `/proc/<pid>/status`.
fn status_field<'a>(status: &'a str, key: &str) -> Option<&'a str> {
    status.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        (k.trim() == key).then(|| v.trim())
    })
}

/// Kernel config text to a map; "# CONFIG_X is not set" becomes "n".
fn parse_kconfig(s: &str) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    for line in s.lines() {
        let line = line.trim();
        if let Some(name) = line.strip_prefix("# ").and_then(|r| r.strip_suffix(" is not set")) {
            m.insert(name.to_string(), "n".to_string());
        } else if line.starts_with("CONFIG_") {
            if let Some((k, v)) = line.split_once('=') {
                m.insert(k.to_string(), v.trim_matches('"').to_string());
            }
        }
    }
    m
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
struct Mount {
    root: String,
    point: String,
    fstype: String,
    superopts: String,
}

/// `/proc/self/mountinfo` lines (octal escapes like `\040` decoded).
fn parse_mountinfo(s: &str) -> Vec<Mount> {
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
fn cgroup_dir(mountinfo: &str, proc_cgroup: &str, controller: Option<&str>) -> Option<(String, String)> {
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
fn parse_stat(stat: &str) -> Option<(&str, u32, u32)> {
    let a = stat.find('(')?;
    let b = stat.rfind(')')?;
    let comm = stat.get(a + 1..b)?;
    let rest: Vec<&str> = stat.get(b + 1..)?.split_whitespace().collect();
    // Fields after comm start at field 3; rt_priority is field 40, policy field 41.
    let rt_prio = rest.get(40 - 3)?.parse().ok()?;
    let policy = rest.get(41 - 3)?.parse().ok()?;
    Some((comm, policy, rt_prio))
}

// ---------------------------------------------------------------------------------------------
// gzip (for /proc/config.gz; no extra dependency)
// ---------------------------------------------------------------------------------------------

fn crc32(data: &[u8]) -> u32 {
    let mut table = [0u32; 256];
    for (i, t) in table.iter_mut().enumerate() {
        let mut c = i as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
        *t = c;
    }
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

/// Decompresses the first member of a gzip file (checks CRC32 and size).
fn gunzip(data: &[u8]) -> Result<Vec<u8>, String> {
    if data.len() < 18 || data[0] != 0x1f || data[1] != 0x8b || data[2] != 8 {
        return Err("not a gzip/deflate file".into());
    }
    let flg = data[3];
    let mut pos = 10;
    let need = |p: usize| {
        if p > data.len() {
            Err("truncated gzip header".to_string())
        } else {
            Ok(())
        }
    };
    if flg & 4 != 0 {
        need(pos + 2)?;
        pos += 2 + u16::from_le_bytes([data[pos], data[pos + 1]]) as usize;
    }
    for bit in [8u8, 16] {
        if flg & bit != 0 {
            let z = data.get(pos..).and_then(|r| r.iter().position(|&b| b == 0)).ok_or("truncated gzip header")?;
            pos += z + 1;
        }
    }
    if flg & 2 != 0 {
        pos += 2;
    }
    need(pos)?;
    let (out, used) = inflate(&data[pos..])?;
    let t = pos + used;
    let trailer = data.get(t..t + 8).ok_or("truncated gzip trailer")?;
    let crc = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
    let isize = u32::from_le_bytes([trailer[4], trailer[5], trailer[6], trailer[7]]);
    if crc != crc32(&out) || isize != out.len() as u32 {
        return Err("gzip CRC/size mismatch".into());
    }
    Ok(out)
}

struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    buf: u32,
    cnt: u32,
}

impl Bits<'_> {
    fn bits(&mut self, need: u32) -> Result<u32, String> {
        let mut val = self.buf;
        while self.cnt < need {
            let b = *self.data.get(self.pos).ok_or("deflate: unexpected end")? as u32;
            self.pos += 1;
            val |= b << self.cnt;
            self.cnt += 8;
        }
        self.buf = if need >= 32 { 0 } else { val >> need };
        self.cnt -= need;
        Ok(if need == 0 { 0 } else { val & (u32::MAX >> (32 - need)) })
    }
}

struct Huff {
    count: [u16; 16],
    symbol: Vec<u16>,
}

impl Huff {
    fn new(lengths: &[u8]) -> Result<Huff, String> {
        let mut count = [0u16; 16];
        for &l in lengths {
            count[l as usize] += 1;
        }
        let mut left: i32 = 1;
        for &c in &count[1..] {
            left = (left << 1) - c as i32;
            if left < 0 {
                return Err("deflate: over-subscribed code".into());
            }
        }
        let mut offs = [0u16; 16];
        for len in 1..15 {
            offs[len + 1] = offs[len] + count[len];
        }
        let mut symbol = vec![0u16; lengths.len()];
        for (sym, &l) in lengths.iter().enumerate() {
            if l != 0 {
                symbol[offs[l as usize] as usize] = sym as u16;
                offs[l as usize] += 1;
            }
        }
        Ok(Huff { count, symbol })
    }

    fn decode(&self, b: &mut Bits) -> Result<u16, String> {
        let (mut code, mut first, mut index) = (0i32, 0i32, 0i32);
        for len in 1..16 {
            code |= b.bits(1)? as i32;
            let count = self.count[len] as i32;
            if code - count < first {
                return Ok(self.symbol[(index + (code - first)) as usize]);
            }
            index += count;
            first = (first + count) << 1;
            code <<= 1;
        }
        Err("deflate: bad code".into())
    }
}

/// Raw DEFLATE; returns the output and the number of input bytes consumed.
fn inflate(data: &[u8]) -> Result<(Vec<u8>, usize), String> {
    const LBASE: [u16; 29] = [
        3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115, 131, 163, 195, 227,
        258,
    ];
    const LEXT: [u8; 29] = [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0];
    const DBASE: [u16; 30] = [
        1, 2, 3, 4, 5, 7, 9, 13, 17, 25, 33, 49, 65, 97, 129, 193, 257, 385, 513, 769, 1025, 1537, 2049, 3073, 4097,
        6145, 8193, 12289, 16385, 24577,
    ];
    const DEXT: [u8; 30] =
        [0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13];
    const ORDER: [usize; 19] = [16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15];
    const MAX_OUT: usize = 64 << 20;
    let mut b = Bits { data, pos: 0, buf: 0, cnt: 0 };
    let mut out: Vec<u8> = Vec::new();
    loop {
        let last = b.bits(1)?;
        match b.bits(2)? {
            0 => {
                b.buf = 0;
                b.cnt = 0;
                let h = data.get(b.pos..b.pos + 4).ok_or("deflate: truncated stored block")?;
                let len = u16::from_le_bytes([h[0], h[1]]);
                if len != !u16::from_le_bytes([h[2], h[3]]) {
                    return Err("deflate: bad stored length".into());
                }
                b.pos += 4;
                let chunk = data.get(b.pos..b.pos + len as usize).ok_or("deflate: truncated stored block")?;
                out.extend_from_slice(chunk);
                b.pos += len as usize;
            }
            t @ (1 | 2) => {
                let (lc, dc) = if t == 1 {
                    let mut l = [0u8; 288];
                    l[..144].fill(8);
                    l[144..256].fill(9);
                    l[256..280].fill(7);
                    l[280..].fill(8);
                    (Huff::new(&l)?, Huff::new(&[5u8; 30])?)
                } else {
                    let nlen = b.bits(5)? as usize + 257;
                    let ndist = b.bits(5)? as usize + 1;
                    let ncode = b.bits(4)? as usize + 4;
                    if nlen > 286 || ndist > 30 {
                        return Err("deflate: bad counts".into());
                    }
                    let mut lens = [0u8; 320];
                    for &o in ORDER.iter().take(ncode) {
                        lens[o] = b.bits(3)? as u8;
                    }
                    let cl = Huff::new(&lens[..19])?;
                    let mut lens = [0u8; 320];
                    let mut i = 0;
                    while i < nlen + ndist {
                        let sym = cl.decode(&mut b)?;
                        let (val, rep) = match sym {
                            0..=15 => (sym as u8, 1),
                            16 => {
                                if i == 0 {
                                    return Err("deflate: repeat with no length".into());
                                }
                                (lens[i - 1], 3 + b.bits(2)? as usize)
                            }
                            17 => (0, 3 + b.bits(3)? as usize),
                            _ => (0, 11 + b.bits(7)? as usize),
                        };
                        if i + rep > nlen + ndist {
                            return Err("deflate: too many lengths".into());
                        }
                        lens[i..i + rep].fill(val);
                        i += rep;
                    }
                    if lens[256] == 0 {
                        return Err("deflate: no end-of-block code".into());
                    }
                    (Huff::new(&lens[..nlen])?, Huff::new(&lens[nlen..nlen + ndist])?)
                };
                loop {
                    let sym = lc.decode(&mut b)? as usize;
                    if sym < 256 {
                        out.push(sym as u8);
                    } else if sym == 256 {
                        break;
                    } else {
                        let s = sym - 257;
                        if s >= 29 {
                            return Err("deflate: bad length symbol".into());
                        }
                        let len = LBASE[s] as usize + b.bits(LEXT[s] as u32)? as usize;
                        let ds = dc.decode(&mut b)? as usize;
                        if ds >= 30 {
                            return Err("deflate: bad distance symbol".into());
                        }
                        let dist = DBASE[ds] as usize + b.bits(DEXT[ds] as u32)? as usize;
                        if dist > out.len() {
                            return Err("deflate: distance too far".into());
                        }
                        let from = out.len() - dist;
                        for k in 0..len {
                            let byte = out[from + k];
                            out.push(byte);
                        }
                    }
                    if out.len() > MAX_OUT {
                        return Err("deflate: output too large".into());
                    }
                }
            }
            _ => return Err("deflate: bad block type".into()),
        }
        if last == 1 {
            break;
        }
    }
    Ok((out, b.pos))
}

// ---------------------------------------------------------------------------------------------
// Host access
// ---------------------------------------------------------------------------------------------

/// File access relative to a root ("/" in production, a temp tree in tests).
struct Fs {
    root: PathBuf,
}

impl Fs {
    fn real() -> Fs {
        Fs { root: PathBuf::from("/") }
    }
    fn path(&self, p: &str) -> PathBuf {
        self.root.join(p.trim_start_matches('/'))
    }
    fn read(&self, p: &str) -> Result<String, String> {
        std::fs::read_to_string(self.path(p)).map_err(|e| io_reason(p, &e))
    }
    fn read_trim(&self, p: &str) -> Result<String, String> {
        self.read(p).map(|s| s.trim().to_string())
    }
    fn read_bytes(&self, p: &str) -> Result<Vec<u8>, String> {
        std::fs::read(self.path(p)).map_err(|e| io_reason(p, &e))
    }
    fn exists(&self, p: &str) -> bool {
        self.path(p).exists()
    }
    /// Entries as (name, is_dir), sorted by name.
    fn list_dir(&self, p: &str) -> Result<Vec<(String, bool)>, String> {
        let rd = std::fs::read_dir(self.path(p)).map_err(|e| io_reason(p, &e))?;
        let mut v: Vec<(String, bool)> = rd
            .filter_map(|e| e.ok())
            .map(|e| (e.file_name().to_string_lossy().into_owned(), e.file_type().map(|t| t.is_dir()).unwrap_or(false)))
            .collect();
        v.sort();
        Ok(v)
    }
    fn open_write(&self, p: &str) -> Result<(), String> {
        std::fs::OpenOptions::new().write(true).open(self.path(p)).map(drop).map_err(|e| io_reason(p, &e))
    }
}

fn io_reason(p: &str, e: &std::io::Error) -> String {
    match (e.kind(), e.raw_os_error()) {
        (std::io::ErrorKind::NotFound, _) => format!("{p} absent"),
        (_, Some(n)) => format!("{p}: {}", errno_text(n)),
        _ => format!("{p}: {e}"),
    }
}

fn errno_name(e: i32) -> &'static str {
    match e {
        libc::EPERM => "EPERM",
        libc::ENOENT => "ENOENT",
        libc::ESRCH => "ESRCH",
        libc::EINTR => "EINTR",
        libc::EIO => "EIO",
        libc::EAGAIN => "EAGAIN",
        libc::ENOMEM => "ENOMEM",
        libc::EACCES => "EACCES",
        libc::EBUSY => "EBUSY",
        libc::EINVAL => "EINVAL",
        libc::ENOSYS => "ENOSYS",
        libc::EOPNOTSUPP => "EOPNOTSUPP",
        _ => "errno",
    }
}

/// "EPERM (Operation not permitted)".
fn errno_text(e: i32) -> String {
    let msg = std::io::Error::from_raw_os_error(e).to_string();
    let msg = msg.split(" (os error").next().unwrap_or("").to_string();
    if errno_name(e) == "errno" {
        format!("errno {e} ({msg})")
    } else {
        format!("{} ({msg})", errno_name(e))
    }
}

struct Uts {
    sysname: String,
    nodename: String,
    release: String,
    version: String,
    machine: String,
}

fn uname() -> Option<Uts> {
    // SAFETY: utsname is plain old data; uname fills it with NUL-terminated strings.
    let mut u: libc::utsname = unsafe { std::mem::zeroed() };
    if unsafe { libc::uname(&mut u) } != 0 {
        return None;
    }
    let f = |a: &[libc::c_char]| {
        let bytes: Vec<u8> = a.iter().take_while(|&&c| c != 0).map(|&c| c as u8).collect();
        String::from_utf8_lossy(&bytes).into_owned()
    };
    Some(Uts {
        sysname: f(&u.sysname),
        nodename: f(&u.nodename),
        release: f(&u.release),
        version: f(&u.version),
        machine: f(&u.machine),
    })
}

/// (soft, hard) with `u64::MAX` for unlimited.
macro_rules! getrlimit {
    ($res:expr) => {{
        let mut rl = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: rl is a valid out-pointer.
        if unsafe { libc::getrlimit($res, &mut rl) } == 0 {
            let conv = |v: libc::rlim_t| {
                if v == libc::RLIM_INFINITY {
                    u64::MAX
                } else {
                    v as u64
                }
            };
            Some((conv(rl.rlim_cur), conv(rl.rlim_max)))
        } else {
            None
        }
    }};
}

fn fmt_limit(v: u64, unit: &str) -> String {
    if v == u64::MAX {
        "unlimited".into()
    } else if unit == "B" && v >= 1 << 20 && v & ((1 << 20) - 1) == 0 {
        format!("{} MiB", v >> 20)
    } else if unit == "B" && v >= 1 << 10 && v & ((1 << 10) - 1) == 0 {
        format!("{} KiB", v >> 10)
    } else {
        format!("{v} {unit}").trim_end().to_string()
    }
}

fn clamp_fifo_prio(p: i32) -> i32 {
    // SAFETY: plain syscalls without pointers.
    let (lo, hi) =
        unsafe { (libc::sched_get_priority_min(libc::SCHED_FIFO), libc::sched_get_priority_max(libc::SCHED_FIFO)) };
    let (lo, hi) = if lo < 0 || hi < lo { (1, 99) } else { (lo, hi) };
    p.clamp(lo, hi)
}

/// Results of the real attempts (0 = success, else errno).
#[derive(Debug, Clone, Default)]
struct Probe {
    how: String,
    mlock: Option<Result<(), i32>>,
    sched: Option<Result<(), i32>>,
    affinity: Option<Result<(), i32>>,
    note: String,
}

fn errno() -> i32 {
    match std::io::Error::last_os_error().raw_os_error() {
        Some(0) | None => i32::MAX,
        Some(e) => e,
    }
}

/// Tries mlockall, SCHED_FIFO and the RT affinity in a forked child that exits at once.
/// Falls back to a short-lived thread for the scheduler test if fork is unavailable.
fn run_probe(prio: i32, rt: &[usize]) -> Probe {
    const TIMEOUT_MS: i32 = 500;
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: everything the child touches is prepared before fork; the child only makes
    // async-signal-safe syscalls (mlockall, munlockall, sched_*, write, _exit).
    unsafe {
        if libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) != 0 {
            return thread_probe(prio, format!("pipe2 failed: {}", errno_text(errno())));
        }
        let param = libc::sched_param { sched_priority: prio };
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        #[allow(unused_unsafe)]
        unsafe {
            libc::CPU_ZERO(&mut set);
            for &c in rt {
                if c < libc::CPU_SETSIZE as usize {
                    libc::CPU_SET(c, &mut set);
                }
            }
        }
        let pid = libc::fork();
        if pid == 0 {
            let mut r = [0i32; 3];
            if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0 {
                libc::munlockall();
            } else {
                r[0] = errno();
            }
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
                r[1] = errno();
            }
            if !rt.is_empty() && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                r[2] = errno();
            }
            libc::write(fds[1], r.as_ptr() as *const libc::c_void, std::mem::size_of_val(&r));
            libc::_exit(0);
        }
        libc::close(fds[1]);
        if pid < 0 {
            libc::close(fds[0]);
            return thread_probe(prio, format!("fork failed: {}", errno_text(errno())));
        }
        let deadline = Instant::now() + Duration::from_millis(TIMEOUT_MS as u64);
        let mut buf = [0u8; 12];
        let mut got = 0usize;
        while got < buf.len() {
            let left = deadline.saturating_duration_since(Instant::now()).as_millis() as i32;
            let mut pfd = libc::pollfd { fd: fds[0], events: libc::POLLIN, revents: 0 };
            let pr = libc::poll(&mut pfd, 1, left);
            if pr < 0 && errno() == libc::EINTR {
                continue;
            }
            if pr <= 0 {
                break;
            }
            let n = libc::read(fds[0], buf[got..].as_mut_ptr() as *mut libc::c_void, buf.len() - got);
            if n < 0 && errno() == libc::EINTR {
                continue;
            }
            if n <= 0 {
                break;
            }
            got += n as usize;
        }
        libc::close(fds[0]);
        let mut status = 0;
        let mut note = String::new();
        if got < buf.len() {
            libc::kill(pid, libc::SIGKILL);
            note = if Instant::now() >= deadline {
                format!("probe child timed out after {TIMEOUT_MS} ms")
            } else {
                "probe child died before reporting".into()
            };
        }
        // Reap (bounded; a SIGCHLD handler elsewhere may already have reaped it).
        for _ in 0..200 {
            let w = libc::waitpid(pid, &mut status, libc::WNOHANG);
            if w != 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if got < buf.len() {
            return Probe { how: "forked child".into(), note, ..Probe::default() };
        }
        let v = |i: usize| i32::from_ne_bytes([buf[4 * i], buf[4 * i + 1], buf[4 * i + 2], buf[4 * i + 3]]);
        let res = |e: i32| if e == 0 { Ok(()) } else { Err(e) };
        Probe {
            how: "forked child".into(),
            mlock: Some(res(v(0))),
            sched: Some(res(v(1))),
            affinity: if rt.is_empty() { None } else { Some(res(v(2))) },
            note,
        }
    }
}

fn thread_probe(prio: i32, why: String) -> Probe {
    let sched = std::thread::Builder::new()
        .name("hostcheck-rt".into())
        .spawn(move || {
            let p = libc::sched_param { sched_priority: prio };
            // SAFETY: pid 0 = this short-lived thread; it exits right after.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
                Ok(())
            } else {
                Err(errno())
            }
        })
        .ok()
        .and_then(|h| h.join().ok());
    Probe { how: "short-lived thread".into(), sched, note: format!("{why}; mlockall not tried"), ..Probe::default() }
}

type KConfig = (String, BTreeMap<String, String>);

fn load_kconfig(fs: &Fs, release: &str) -> Result<KConfig, String> {
    let gz = match fs.read_bytes("/proc/config.gz") {
        Ok(b) => match gunzip(&b) {
            Ok(text) => return Ok(("/proc/config.gz".into(), parse_kconfig(&String::from_utf8_lossy(&text)))),
            Err(e) => format!("/proc/config.gz: {e}"),
        },
        Err(e) => e,
    };
    let boot = format!("/boot/config-{release}");
    match fs.read(&boot) {
        Ok(s) => Ok((boot, parse_kconfig(&s))),
        Err(e) => Err(format!("{gz}; {e}")),
    }
}

fn cpu_model(fs: &Fs) -> String {
    if let Ok(ci) = fs.read("/proc/cpuinfo") {
        for key in ["model name", "Model", "Hardware", "cpu model", "uarch", "Processor"] {
            if let Some(v) = ci.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == key && !v.trim().is_empty()).then(|| v.trim().to_string())
            }) {
                return v;
            }
        }
    }
    fs.read_trim("/proc/device-tree/model")
        .map(|s| s.trim_end_matches('\0').to_string())
        .unwrap_or_else(|_| "unknown".into())
}

// ---------------------------------------------------------------------------------------------
// Checks
// ---------------------------------------------------------------------------------------------

struct Ctx<'a> {
    fs: &'a Fs,
    rt: Vec<usize>,
    rt_given: bool,
    online: Option<Vec<usize>>,
    cmdline: String,
    version: Option<String>,
    kcfg: Result<KConfig, String>,
    prio: i32,
    requested_prio: i32,
}

impl Ctx<'_> {
    fn kcfg(&self, key: &str) -> Option<&str> {
        self.kcfg.as_ref().ok()?.1.get(key).map(String::as_str)
    }
    fn rt_str(&self) -> String {
        let s = or_none(&format_cpu_list(&self.rt));
        if self.rt_given {
            format!("RT CPUs {s}")
        } else {
            format!("no RT CPUs given, checking all online CPUs {s}")
        }
    }
}

fn ck(id: &'static str, status: Status, value: impl Into<String>, detail: impl Into<String>) -> Check {
    let name = CHECKS.iter().find(|(i, _)| *i == id).map(|(_, n)| *n).unwrap_or("?");
    Check { id, name, status, value: value.into(), detail: detail.into() }
}

fn sorted(mut v: Vec<usize>) -> Vec<usize> {
    v.sort_unstable();
    v.dedup();
    v
}

fn or_none(s: &str) -> String {
    if s.is_empty() {
        "none".into()
    } else {
        s.to_string()
    }
}

/// Elements of `want` not in `have`.
fn missing(want: &[usize], have: &[usize]) -> Vec<usize> {
    want.iter().copied().filter(|c| !have.contains(c)).collect()
}

fn common(a: &[usize], b: &[usize]) -> Vec<usize> {
    a.iter().copied().filter(|c| b.contains(c)).collect()
}

fn check_1(version: Option<&str>) -> (Check, Option<bool>) {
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

fn check_1b(fs: &Fs) -> (Check, Option<bool>) {
    match fs.read_trim("/sys/kernel/realtime") {
        Ok(s) if s == "1" => (ck("1b", Status::Ok, "1", "/sys/kernel/realtime = 1 (-rt patch)"), Some(true)),
        Ok(s) => (ck("1b", Status::Info, s.clone(), format!("/sys/kernel/realtime = {s}, expected 1")), Some(false)),
        Err(e) => (
            ck("1b", Status::Unknown, "absent", format!("{e}; mainline PREEMPT_RT has no such file, not a failure")),
            None,
        ),
    }
}

fn check_1c(ctx: &Ctx) -> Check {
    let (src, cfg) = match &ctx.kcfg {
        Ok(k) => k,
        Err(e) => return ck("1c", Status::Unknown, "unreadable", e.clone()),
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

fn check_2(ctx: &Ctx, preempt_rt: Option<bool>) -> Check {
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
            notes.push(e.clone());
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

/// CPUs in an isolated cpuset partition covering this process, with a description.
struct Partition {
    isolated: Option<Vec<usize>>,
    desc: String,
}

fn cpuset_partition(ctx: &Ctx) -> Partition {
    let fs = ctx.fs;
    let (mi, cg) = match (fs.read("/proc/self/mountinfo"), fs.read("/proc/self/cgroup")) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => return Partition { isolated: None, desc: e },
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

fn check_3(ctx: &Ctx, part: &Partition, probe: &Probe) -> Check {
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
        Err(e) => d.push(e.clone()),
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

fn check_3b(ctx: &Ctx, part: &Partition, status3: Option<Status>) -> Check {
    let Some(iso) = &part.isolated else {
        return ck("3b", Status::Unknown, "unknown", part.desc.clone());
    };
    if !ctx.rt.is_empty() && missing(&ctx.rt, iso).is_empty() {
        return ck("3b", Status::Ok, "isolated partition", part.desc.clone());
    }
    let why = if status3 == Some(Status::Ok) { "not needed: #3 ok" } else { "not used; the gap is reported by #3" };
    ck("3b", Status::Info, "not isolated", format!("{}; {why}", part.desc))
}

fn check_4(ctx: &Ctx) -> Check {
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

fn check_5(ctx: &Ctx) -> Check {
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
        Err(e) => d.push(e),
    }
    let entries = match fs.list_dir("/proc/irq") {
        Ok(e) => e,
        Err(e) => return ck("5", Status::Unknown, "unknown", e),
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

fn check_6(ctx: &Ctx) -> Check {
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
            Err(e) => d.push(e),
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

fn check_7(ctx: &Ctx) -> Check {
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

fn check_8(ctx: &Ctx, probe: &Probe) -> Check {
    let fs = ctx.fs;
    let group = ctx.kcfg("CONFIG_RT_GROUP_SCHED");
    let mut d = vec![format!("RT_GROUP_SCHED={}", group.unwrap_or("unknown"))];
    let sched_ok = matches!(probe.sched, Some(Ok(())));
    let eperm = matches!(probe.sched, Some(Err(e)) if e == libc::EPERM);
    let (mi, cg) = match (fs.read("/proc/self/mountinfo"), fs.read("/proc/self/cgroup")) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => {
            d.push(e);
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

fn check_9(ctx: &Ctx, probe: &Probe) -> Check {
    const CAP_SYS_NICE: u32 = 23;
    let rl = getrlimit!(libc::RLIMIT_RTPRIO);
    let cap = caps(ctx).map(|c| c & (1 << CAP_SYS_NICE) != 0);
    let mut d = Vec::new();
    let prio = ctx.prio;
    if prio != ctx.requested_prio {
        d.push(format!("requested prio {} clamped to {prio}", ctx.requested_prio));
    }
    match rl {
        Some((s, h)) => d.push(format!("RLIMIT_RTPRIO {}/{}", fmt_limit(s, ""), fmt_limit(h, ""))),
        None => d.push("RLIMIT_RTPRIO unreadable".into()),
    }
    d.push(format!(
        "CAP_SYS_NICE {}",
        match cap {
            Some(true) => "yes",
            Some(false) => "no",
            None => "unknown",
        }
    ));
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

fn check_10(ctx: &Ctx, probe: &Probe) -> Check {
    const CAP_IPC_LOCK: u32 = 14;
    let rl = getrlimit!(libc::RLIMIT_MEMLOCK);
    let cap = caps(ctx).map(|c| c & (1 << CAP_IPC_LOCK) != 0);
    let unlimited = rl.is_some_and(|(s, _)| s == u64::MAX);
    let mut d = Vec::new();
    match rl {
        Some((s, h)) => d.push(format!("RLIMIT_MEMLOCK {}/{}", fmt_limit(s, "B"), fmt_limit(h, "B"))),
        None => d.push("RLIMIT_MEMLOCK unreadable".into()),
    }
    d.push(format!(
        "CAP_IPC_LOCK {}",
        match cap {
            Some(true) => "yes",
            Some(false) => "no",
            None => "unknown",
        }
    ));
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

fn check_10b() -> Check {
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

fn check_11(ctx: &Ctx) -> Check {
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

fn check_12(ctx: &Ctx) -> Check {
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
        Err(e) => e.clone(),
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

fn check_13(ctx: &Ctx) -> Check {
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

fn check_14(ctx: &Ctx) -> Check {
    let base = "/sys/devices/system/clocksource/clocksource0";
    let cur = match ctx.fs.read_trim(&format!("{base}/current_clocksource")) {
        Ok(c) => c,
        Err(e) => return ck("14", Status::Unknown, "unknown", e),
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

fn check_15(ctx: &Ctx) -> Check {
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
        Err(e) => d.push(e),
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

fn check_16(ctx: &Ctx) -> Check {
    let fs = ctx.fs;
    let mut errs = Vec::new();
    for dir in ["/sys/kernel/tracing", "/sys/kernel/debug/tracing"] {
        let on = match fs.read_trim(&format!("{dir}/tracing_on")) {
            Ok(v) => v,
            Err(e) => {
                errs.push(e);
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

fn check_17(ctx: &Ctx) -> (Check, Option<bool>) {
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
        Err(e) => d.push(e),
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
    use std::sync::atomic::{AtomicUsize, Ordering};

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
    fn status_and_kconfig_parsing() {
        let st = "Name:\tx\nCpus_allowed_list:\t0-1\nCapEff:\t000001fffeffffff\n";
        let cap = cap_eff_from_status(st).unwrap();
        assert!(cap & (1 << 23) != 0 && cap & (1 << 14) != 0);
        assert_eq!(cap_eff_from_status("CapEff:\t0000000000000000\n"), Some(0));
        assert_eq!(cap_eff_from_status("CapEff: zz"), None);
        assert_eq!(cap_eff_from_status(""), None);
        assert_eq!(status_field(st, "Cpus_allowed_list"), Some("0-1"));
        let k = parse_kconfig(
            "CONFIG_PREEMPT_RT=y\n# CONFIG_PREEMPT_NONE is not set\nCONFIG_HZ=1000\nCONFIG_X=\"a b\"\njunk\n",
        );
        assert_eq!(k.get("CONFIG_PREEMPT_RT").map(String::as_str), Some("y"));
        assert_eq!(k.get("CONFIG_PREEMPT_NONE").map(String::as_str), Some("n"));
        assert_eq!(k.get("CONFIG_HZ").map(String::as_str), Some("1000"));
        assert_eq!(k.get("CONFIG_X").map(String::as_str), Some("a b"));
        assert_eq!(k.len(), 4);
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

    /// zlib Z_FIXED (BTYPE 01) of "CONFIG_PREEMPT_RT=y\nCONFIG_PREEMPT_RT=y\nhello hello hello\n".
    const GZ_FIXED: &[u8] = &[
        0x1f, 0x8b, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x02, 0x03, 0x73, 0xf6, 0xf7, 0x73, 0xf3, 0x74, 0x8f, 0x0f,
        0x08, 0x72, 0x75, 0xf5, 0x0d, 0x08, 0x89, 0x0f, 0x0a, 0xb1, 0xad, 0xe4, 0x72, 0xc6, 0x22, 0x96, 0x91, 0x9a,
        0x93, 0x93, 0xaf, 0x80, 0x44, 0x72, 0x01, 0x00, 0xab, 0x0f, 0x95, 0x62, 0x3a, 0x00, 0x00, 0x00,
    ];
    /// zlib default (BTYPE 10, dynamic Huffman) of [`dyn_text`].
    const GZ_DYNAMIC: &[u8] = &[
        0x1f, 0x8b, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x02, 0x03, 0x6d, 0x92, 0xbb, 0x0a, 0xc2, 0x40, 0x14, 0x44,
        0xfb, 0x7c, 0xc5, 0x82, 0x3f, 0x90, 0xbd, 0x8f, 0x3c, 0x8a, 0x54, 0x21, 0x4a, 0x0a, 0x77, 0x83, 0xa4, 0x4f,
        0x65, 0x61, 0xa1, 0x16, 0x49, 0x93, 0xbf, 0x17, 0xc1, 0x46, 0x8f, 0xed, 0x30, 0x03, 0x87, 0xc3, 0xf4, 0x39,
        0x1d, 0xc7, 0xd3, 0x92, 0xa7, 0x79, 0xcc, 0x69, 0x29, 0xbb, 0x7b, 0xd1, 0x7f, 0x25, 0xb1, 0xdb, 0x7f, 0x12,
        0x41, 0xa2, 0x58, 0x19, 0x3a, 0x8e, 0xa4, 0xc2, 0xaa, 0x46, 0xa7, 0x41, 0xd2, 0x92, 0xb0, 0x44, 0x29, 0x92,
        0x3a, 0x0a, 0x87, 0xca, 0x16, 0xc1, 0xa3, 0x73, 0x58, 0xb1, 0x45, 0xf6, 0xd8, 0x70, 0xd8, 0xd2, 0x26, 0xe9,
        0x25, 0x62, 0x28, 0x94, 0x2e, 0xa4, 0x17, 0xe3, 0x90, 0xde, 0x85, 0xf4, 0x52, 0x73, 0x48, 0xf5, 0x42, 0x7a,
        0xe5, 0x61, 0x94, 0xee, 0xf5, 0xcf, 0x65, 0xf8, 0x19, 0xa5, 0x7b, 0x25, 0xbd, 0xf2, 0x36, 0x4a, 0xf7, 0x4a,
        0x7a, 0xe5, 0x73, 0x8c, 0xee, 0x8d, 0xf4, 0xc6, 0xe7, 0x18, 0xdd, 0x1b, 0xe9, 0x8d, 0xcf, 0x31, 0xba, 0x37,
        0xd2, 0x1b, 0x9f, 0x63, 0x74, 0xef, 0xa4, 0x77, 0x3e, 0xc7, 0xe9, 0xde, 0x49, 0xef, 0x7c, 0x8e, 0xd3, 0xbd,
        0x93, 0xde, 0xf9, 0x1c, 0xa7, 0x7b, 0x7f, 0xd3, 0x1f, 0xc2, 0x27, 0x9c, 0x2e, 0xc3, 0x70, 0x9e, 0xe6, 0x25,
        0xe5, 0x34, 0x84, 0xdb, 0x1a, 0x1e, 0xcf, 0x2d, 0xac, 0xd7, 0xad, 0x78, 0x01, 0x8d, 0x57, 0x29, 0x79, 0x8b,
        0x04, 0x00, 0x00,
    ];

    fn dyn_text() -> String {
        let mut s: String =
            (0..60).map(|i| format!("CONFIG_OPTION_{i}={}\n", if i % 3 != 0 { "y" } else { "m" })).collect();
        s.push_str("# CONFIG_PREEMPT_NONE is not set\n");
        s
    }

    #[test]
    fn gunzip_stored_and_errors() {
        // Hand-built stored block.
        let payload = b"CONFIG_PREEMPT_RT=y\n";
        let mut g = vec![0x1f, 0x8b, 8, 8, 0, 0, 0, 0, 0, 3];
        g.extend_from_slice(b"config\0"); // FNAME
        g.push(1); // BFINAL=1, BTYPE=00
        g.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        g.extend_from_slice(&(!(payload.len() as u16)).to_le_bytes());
        g.extend_from_slice(payload);
        g.extend_from_slice(&crc32(payload).to_le_bytes());
        g.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        assert_eq!(gunzip(&g).unwrap(), payload);
        let mut bad = g.clone();
        let n = bad.len();
        bad[n - 5] ^= 1; // corrupt CRC
        assert!(gunzip(&bad).is_err());
        assert!(gunzip(b"not gzip at all, definitely not").is_err());
        assert!(gunzip(&g[..g.len() - 3]).is_err());
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn gunzip_compressed() {
        assert_eq!(gunzip(GZ_FIXED).unwrap(), b"CONFIG_PREEMPT_RT=y\nCONFIG_PREEMPT_RT=y\nhello hello hello\n");
        let out = gunzip(GZ_DYNAMIC).unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), dyn_text());
        let k = parse_kconfig(&dyn_text());
        assert_eq!(k.get("CONFIG_OPTION_3").map(String::as_str), Some("m"));
        // Truncated or corrupted streams are errors, not panics.
        for cut in [11, 20, GZ_DYNAMIC.len() / 2, GZ_DYNAMIC.len() - 9] {
            assert!(gunzip(&GZ_DYNAMIC[..cut]).is_err(), "cut {cut}");
        }
        for i in 10..GZ_DYNAMIC.len() {
            let mut b = GZ_DYNAMIC.to_vec();
            b[i] ^= 0x55;
            let _ = gunzip(&b); // must not panic
        }
    }

    #[test]
    fn gunzip_matches_zcat_on_this_host() {
        let gz = match std::fs::read("/proc/config.gz") {
            Ok(gz) => gz,
            Err(e) => {
                backdrive_rt::elogln!("skipped: cannot read /proc/config.gz ({e}); the kernel has no IKCONFIG_PROC");
                return;
            }
        };
        let out = match std::process::Command::new("zcat").arg("/proc/config.gz").output() {
            Ok(out) => out,
            Err(e) => {
                backdrive_rt::elogln!("skipped: cannot run zcat ({e})");
                return;
            }
        };
        if !out.status.success() {
            backdrive_rt::elogln!("skipped: zcat /proc/config.gz failed ({})", out.status);
            return;
        }
        assert_eq!(gunzip(&gz).unwrap(), out.stdout);
    }

    /// [`long_text`] compressed by GNU gzip 1.x (`gzip -9 -k config-long`): FNAME header,
    /// dynamic Huffman, back-references up to 5369 bytes (the text ends with its first
    /// 1500 bytes again), beyond the 4 KiB the other streams reach.
    const GZ_GNU_LONG: &[u8] = &[
        0x1f, 0x8b, 0x08, 0x08, 0x35, 0x63, 0x22, 0x6b, 0x02, 0x03, 0x63, 0x6f, 0x6e, 0x66, 0x69, 0x67, 0x2d, 0x6c,
        0x6f, 0x6e, 0x67, 0x00, 0xed, 0x98, 0xbb, 0x6d, 0x1c, 0x41, 0x10, 0x44, 0x7d, 0x45, 0x33, 0xfd, 0xef, 0x31,
        0x68, 0x11, 0x10, 0x41, 0x40, 0x20, 0x43, 0x60, 0x04, 0x0a, 0x40, 0xd9, 0x4b, 0xa6, 0x54, 0x2f, 0x03, 0x61,
        0x4d, 0x2e, 0xae, 0x70, 0xbc, 0xde, 0xd7, 0x53, 0x55, 0xf3, 0xfa, 0xf9, 0xf1, 0xfd, 0xfd, 0xed, 0xeb, 0xc7,
        0xe7, 0xc7, 0xdb, 0xd7, 0x79, 0xf9, 0xf5, 0xed, 0xf5, 0xaf, 0xbf, 0xb7, 0xfa, 0xe5, 0xe7, 0x3f, 0x4f, 0xe6,
        0x84, 0x3c, 0xa9, 0x52, 0x55, 0xdc, 0x91, 0xcf, 0x78, 0xa6, 0x3c, 0xb9, 0x26, 0xa2, 0x9b, 0x2a, 0x9a, 0xab,
        0xa2, 0x4e, 0x55, 0xe5, 0xae, 0x7c, 0x26, 0xa2, 0xe4, 0x89, 0xad, 0x8b, 0xca, 0xaf, 0x7c, 0x64, 0x57, 0x45,
        0x13, 0x2a, 0xaa, 0x51, 0x55, 0xba, 0x4e, 0xc7, 0x27, 0x44, 0x65, 0x7e, 0xf4, 0x97, 0x8f, 0xaa, 0xd6, 0x55,
        0xd5, 0xa3, 0xaa, 0x32, 0x1d, 0x4f, 0x74, 0xea, 0xcf, 0x32, 0x53, 0xd5, 0x62, 0xec, 0x2a, 0x9a, 0x56, 0x51,
        0x1f, 0x55, 0x65, 0x95, 0xbe, 0xe2, 0xe3, 0x3a, 0xe5, 0xd4, 0xf1, 0xd8, 0x39, 0x05, 0x9e, 0x54, 0xd6, 0x57,
        0x65, 0x95, 0x0d, 0x9e, 0x02, 0x3c, 0xe9, 0x7c, 0x76, 0xc0, 0x53, 0x80, 0x27, 0x15, 0x75, 0x0c, 0x78, 0x4a,
        0xf0, 0xa4, 0xf3, 0xb1, 0x59, 0x1d, 0x7c, 0x81, 0x27, 0x15, 0x8d, 0x2f, 0x78, 0x2a, 0xf0, 0xa4, 0xd3, 0xf1,
        0xbe, 0xca, 0x93, 0x35, 0x78, 0x52, 0xd5, 0x9a, 0xaa, 0xba, 0x1b, 0x3c, 0x05, 0x78, 0xd2, 0x3d, 0xf6, 0x33,
        0x78, 0x37, 0xe0, 0x49, 0x45, 0x53, 0x03, 0x9e, 0x12, 0x3c, 0x19, 0x36, 0x72, 0xc1, 0x53, 0x91, 0x27, 0x95,
        0x6d, 0x2e, 0x78, 0x2a, 0xfc, 0xcf, 0xba, 0xc9, 0xb1, 0xca, 0x9c, 0x07, 0x76, 0x52, 0x57, 0xf2, 0x86, 0x8a,
        0x66, 0x1b, 0x3c, 0x05, 0x78, 0x52, 0xe6, 0xc2, 0x07, 0x3c, 0x71, 0x91, 0x41, 0x37, 0x0e, 0x47, 0x4f, 0xf0,
        0xa4, 0xaa, 0xb4, 0x05, 0x4f, 0x05, 0x9e, 0x94, 0x9e, 0xdb, 0x0b, 0x9e, 0x0a, 0x3c, 0xa9, 0xaa, 0x8e, 0x8e,
        0x27, 0xaa, 0xc1, 0x13, 0xbc, 0x03, 0x87, 0xe3, 0x69, 0xf0, 0x14, 0xe0, 0x49, 0x55, 0x99, 0x03, 0x9e, 0x12,
        0x3c, 0xe9, 0x78, 0xee, 0x1d, 0xe0, 0x04, 0xc7, 0xb9, 0x38, 0x52, 0x63, 0x81, 0x53, 0x01, 0x27, 0xc7, 0xd9,
        0x03, 0x9c, 0xe0, 0x38, 0x8b, 0xb3, 0xd1, 0x55, 0x95, 0xf0, 0x8e, 0xf0, 0x00, 0x4e, 0xba, 0x92, 0xb0, 0x8e,
        0x1d, 0x9c, 0x8d, 0xae, 0xa2, 0xea, 0x01, 0x4e, 0x09, 0x9c, 0x74, 0x21, 0x0d, 0xde, 0x71, 0x3b, 0x81, 0x93,
        0xaa, 0x1a, 0x3e, 0x55, 0xa7, 0x80, 0x93, 0xae, 0xb1, 0xc1, 0x3a, 0x12, 0x67, 0xe3, 0x51, 0xd1, 0xc0, 0xa6,
        0xea, 0x36, 0x70, 0x0a, 0xe0, 0xa4, 0xc8, 0x59, 0x0c, 0x70, 0x0a, 0xe0, 0x04, 0xc3, 0x59, 0x9c, 0xa8, 0x91,
        0xc0, 0x49, 0x91, 0x73, 0xd7, 0xf1, 0x4c, 0x01, 0x27, 0x18, 0xce, 0xe0, 0x68, 0xf4, 0x02, 0x4e, 0x8a, 0x5c,
        0x18, 0x5c, 0xbc, 0x75, 0x23, 0xe1, 0x1c, 0xdb, 0x38, 0x1a, 0xad, 0x81, 0x53, 0x00, 0x27, 0x9d, 0x8e, 0xd7,
        0x00, 0x27, 0x18, 0x4e, 0xc3, 0xf9, 0xcf, 0x00, 0xa7, 0x04, 0x4e, 0x3a, 0x9e, 0xc8, 0x05, 0x4e, 0xf4, 0x63,
        0xfd, 0xaa, 0xbb, 0xc0, 0x09, 0x76, 0x73, 0x55, 0x95, 0xa1, 0x6b, 0xec, 0x70, 0x0e, 0x0b, 0x1d, 0xcf, 0x5d,
        0x55, 0x2d, 0x4c, 0xaa, 0x17, 0x07, 0x6a, 0x20, 0x8c, 0xc3, 0x3a, 0xdc, 0x13, 0xaf, 0x4b, 0x71, 0x82, 0x49,
        0xcd, 0xe0, 0x68, 0x74, 0x84, 0x71, 0x38, 0x47, 0x18, 0x4c, 0xbc, 0x75, 0x23, 0x91, 0xc5, 0x1b, 0x27, 0xa3,
        0x21, 0x8b, 0x17, 0x56, 0xff, 0x20, 0x8b, 0x17, 0xb2, 0x38, 0x8c, 0xe3, 0xa2, 0xdf, 0xec, 0x41, 0x16, 0x87,
        0x49, 0x25, 0xfa, 0x4d, 0x64, 0x82, 0x26, 0x10, 0x07, 0x5b, 0xbd, 0xc8, 0xe2, 0xc9, 0x00, 0x8f, 0x2c, 0x1e,
        0x05, 0x9a, 0x90, 0xc5, 0x51, 0x70, 0xee, 0x22, 0x8a, 0xc3, 0xa3, 0x1a, 0x05, 0xa7, 0x1c, 0x51, 0x1c, 0xce,
        0xe1, 0x28, 0x38, 0x8d, 0x28, 0x0e, 0x8f, 0x1a, 0xf4, 0x9b, 0x36, 0x44, 0x71, 0x18, 0x47, 0xa0, 0xdf, 0x58,
        0x21, 0x55, 0x83, 0x26, 0x1c, 0x8c, 0x07, 0x9a, 0xc2, 0xe6, 0xa3, 0xde, 0x78, 0xc2, 0xc1, 0x61, 0x36, 0x45,
        0xd7, 0x47, 0x10, 0x87, 0x45, 0x25, 0xca, 0x4d, 0x24, 0x0c, 0x7c, 0x09, 0x1c, 0x60, 0x42, 0x10, 0x87, 0x43,
        0x15, 0xca, 0x4d, 0x06, 0x82, 0x38, 0x6c, 0xc3, 0xd0, 0x6e, 0xee, 0x22, 0x87, 0xc3, 0xa1, 0x1a, 0xed, 0xa6,
        0x1c, 0x39, 0x1c, 0xbe, 0xe1, 0xc6, 0x48, 0xad, 0x63, 0x87, 0x43, 0x0d, 0xca, 0x4d, 0x1b, 0x72, 0x38, 0x6c,
        0x23, 0x50, 0x6e, 0xac, 0xb0, 0xc4, 0x3a, 0x64, 0x74, 0x9b, 0x39, 0x88, 0xe1, 0x85, 0xc5, 0x47, 0xb7, 0xf1,
        0x84, 0x7f, 0x23, 0x85, 0xa3, 0xd9, 0xcc, 0x45, 0x0a, 0x87, 0x41, 0x25, 0x9a, 0x4d, 0x04, 0xec, 0x1b, 0xa6,
        0x11, 0xb0, 0xd4, 0x45, 0x0a, 0x87, 0x3f, 0x15, 0x9a, 0x4d, 0x3a, 0x52, 0x38, 0x4c, 0xc3, 0x50, 0x6d, 0xee,
        0x20, 0x85, 0xc3, 0x9f, 0x1a, 0xd5, 0xa6, 0x0c, 0x29, 0x1c, 0xb6, 0xe1, 0xa8, 0x36, 0x85, 0x1d, 0x86, 0x3f,
        0x0d, 0x9a, 0x4d, 0x1f, 0xa4, 0x70, 0xb8, 0x46, 0xa0, 0xd9, 0x18, 0x6e, 0xc5, 0xfe, 0xb8, 0x0f, 0xcc, 0x06,
        0xdd, 0x66, 0x0e, 0x72, 0x38, 0xee, 0xc5, 0x02, 0xdd, 0xc6, 0x71, 0x2f, 0x06, 0xdb, 0xb8, 0xa8, 0x36, 0x83,
        0x2b, 0xb8, 0x86, 0x45, 0x25, 0xaa, 0x4d, 0xe0, 0x5e, 0xcc, 0x60, 0x1b, 0xb8, 0x16, 0x5b, 0xdc, 0xc0, 0x0d,
        0x1c, 0xaa, 0x50, 0x6d, 0x12, 0xd7, 0x62, 0x0e, 0xdb, 0x30, 0x74, 0x9b, 0x8b, 0x2b, 0xb8, 0xa5, 0x43, 0xa1,
        0xdb, 0x3c, 0x17, 0x9f, 0xcf, 0xc5, 0xe7, 0x73, 0xf1, 0xf9, 0x5c, 0x7c, 0x3e, 0x17, 0x9f, 0xff, 0xc7, 0xc5,
        0xe7, 0x6f, 0x9c, 0xda, 0x35, 0x9f, 0xd5, 0x1a, 0x00, 0x00,
    ];

    fn long_text() -> String {
        let mut s = String::new();
        for i in 0..300u32 {
            s.push_str(&format!("CONFIG_LONG_{}={}\n", (i * 7919) % 1009, ["y", "m", "n"][(i * i % 3) as usize]));
        }
        let head = s[..1500].to_string();
        s + &head
    }

    #[test]
    fn gunzip_inflates_a_gnu_gzip_stream_with_long_distances() {
        let text = long_text();
        assert_eq!(text.len(), 6869);
        assert_eq!(gunzip(GZ_GNU_LONG).unwrap(), text.as_bytes());
    }

    static SEQ: AtomicUsize = AtomicUsize::new(0);

    /// Temporary fake root with files.
    struct Tree(PathBuf);
    impl Tree {
        fn new(files: &[(&str, &str)]) -> Tree {
            let root = std::env::temp_dir().join(format!(
                "hostcheck-{}-{}",
                std::process::id(),
                SEQ.fetch_add(1, Ordering::SeqCst)
            ));
            for (p, content) in files {
                let path = root.join(p.trim_start_matches('/'));
                if let Some(stripped) = p.strip_suffix('/') {
                    std::fs::create_dir_all(root.join(stripped.trim_start_matches('/'))).unwrap();
                    continue;
                }
                std::fs::create_dir_all(path.parent().unwrap()).unwrap();
                std::fs::write(path, content).unwrap();
            }
            Tree(root)
        }
        fn fs(&self) -> Fs {
            Fs { root: self.0.clone() }
        }
    }
    impl Drop for Tree {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn ctx<'a>(fs: &'a Fs, rt: &[usize], cmdline: &str) -> Ctx<'a> {
        Ctx {
            fs,
            rt: rt.to_vec(),
            rt_given: true,
            online: Some(vec![0, 1, 2, 3]),
            cmdline: cmdline.into(),
            version: Some("#1 SMP PREEMPT_DYNAMIC".into()),
            kcfg: Err("none".into()),
            prio: 80,
            requested_prio: 80,
        }
    }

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
        let c = check_5(&ctx(&fs, &[2], ""));
        assert_eq!(c.status, Status::Warn, "{c:?}");
        assert!(c.detail.contains("10 eth0") && c.detail.contains("12 nvme0q1"), "{}", c.detail);
        assert!(!c.detail.contains("ttyS0") && !c.detail.contains("13 "), "{}", c.detail);
        assert_eq!(c.value, "2 IRQs on RT CPUs");
        let c = check_5(&ctx(&fs, &[3], ""));
        assert_eq!(c.status, Status::Ok, "{c:?}");
        // default_smp_affinity "1" is CPU 0 only.
        let c = check_5(&ctx(&fs, &[0], ""));
        assert!(c.detail.contains("includes RT CPU 0") && c.detail.contains("11 ttyS0"), "{}", c.detail);
        let empty = Tree::new(&[]);
        assert_eq!(check_5(&ctx(&empty.fs(), &[1], "")).status, Status::Unknown);
    }

    #[test]
    fn isolation_fake_tree() {
        let t = Tree::new(&[
            ("/sys/devices/system/cpu/isolated", "2-3\n"),
            ("/proc/self/status", "Cpus_allowed_list:\t0-3\n"),
        ]);
        let fs = t.fs();
        let none = Partition { isolated: None, desc: String::new() };
        assert_eq!(check_3(&ctx(&fs, &[2, 3], ""), &none, &Probe::default()).status, Status::Ok);
        let c = check_3(&ctx(&fs, &[1, 2], ""), &none, &Probe::default());
        assert_eq!(c.status, Status::Warn);
        assert_eq!(c.value, "1 not isolated");
        let part = Partition { isolated: Some(vec![1]), desc: "test".into() };
        assert_eq!(check_3(&ctx(&fs, &[1, 2], ""), &part, &Probe::default()).status, Status::Ok);
        assert_eq!(check_3b(&ctx(&fs, &[1], ""), &part, None).status, Status::Ok);
        assert_eq!(check_3b(&ctx(&fs, &[2], ""), &part, None).status, Status::Info);
        assert_eq!(check_3b(&ctx(&fs, &[2], ""), &none, None).status, Status::Unknown);
        // RT CPU not online / not allowed: startup would fail.
        assert_eq!(check_3(&ctx(&fs, &[7], ""), &none, &Probe::default()).status, Status::Fail);
        let einval = Probe { how: "test".into(), affinity: Some(Err(libc::EINVAL)), ..Probe::default() };
        let c = check_3(&ctx(&fs, &[2, 3], ""), &none, &einval);
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("EINVAL"), "{}", c.detail);
        // isolated unreadable: fall back to the cmdline.
        let t2 = Tree::new(&[]);
        let fs2 = t2.fs();
        assert_eq!(check_3(&ctx(&fs2, &[2], "isolcpus=domain,2-3"), &none, &Probe::default()).status, Status::Ok);
        assert_eq!(
            check_3(&ctx(&fs2, &[2], "isolcpus=managed_irq,2-3"), &none, &Probe::default()).status,
            Status::Warn
        );
        assert_eq!(check_3(&ctx(&fs2, &[2], "quiet"), &none, &Probe::default()).status, Status::Unknown);
        // rcu_nocbs / nohz_full
        let c = check_4(&ctx(&fs2, &[2], "rcu_nocbs=2-3"));
        assert_eq!(c.status, Status::Ok, "{c:?}");
        assert_eq!(check_4(&ctx(&fs2, &[1], "rcu_nocbs=2-3")).status, Status::Info);
        assert_eq!(check_4(&ctx(&fs2, &[2], "nohz_full=2")).status, Status::Ok);
    }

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
        assert_eq!(check_11(&ctx(&fs, &[2], "")).status, Status::Ok);
        let c = check_11(&ctx(&fs, &[2, 3], ""));
        assert_eq!(c.status, Status::Warn);
        assert!(c.value.contains('3'));
        assert_eq!(check_11(&ctx(&fs, &[1], "")).status, Status::Unknown);
        // C6 reachable on cpu2, no writable cpu_dma_latency in the fake tree -> Warn.
        let c = check_12(&ctx(&fs, &[2], ""));
        assert_eq!(c.status, Status::Warn, "{c:?}");
        assert!(c.detail.contains("C6 133µs"));
        assert_eq!(check_12(&ctx(&fs, &[3], "")).status, Status::Ok);
        assert_eq!(check_13(&ctx(&fs, &[2], "")).status, Status::Warn);
        assert_eq!(check_13(&ctx(&fs, &[3], "")).status, Status::Ok);
        let empty = Tree::new(&[]);
        assert_eq!(check_13(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
        assert_eq!(check_14(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
        assert_eq!(check_16(&ctx(&empty.fs(), &[3], "")).status, Status::Unknown);
    }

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
        let c = check_8(&ctx(&fs, &[1], ""), &denied);
        assert_eq!(c.status, Status::Fail, "{c:?}");
        let t2 = Tree::new(&[
            ("/proc/self/mountinfo", mi),
            ("/proc/self/cgroup", "1:cpu:/\n"),
            ("/sys/fs/cgroup/cpu/cpu.rt_runtime_us", "950000\n"),
        ]);
        assert_eq!(check_8(&ctx(&t2.fs(), &[1], ""), &denied).status, Status::Ok);
        let empty = Tree::new(&[]);
        assert_eq!(check_8(&ctx(&empty.fs(), &[1], ""), &Probe::default()).status, Status::Unknown);
        // check_9 reports the errno text.
        let c = check_9(&ctx(&empty.fs(), &[1], ""), &denied);
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("EPERM (Operation not permitted)"), "{}", c.detail);
        let c = check_10(
            &ctx(&empty.fs(), &[1], ""),
            &Probe { how: "test".into(), mlock: Some(Err(libc::ENOMEM)), ..Probe::default() },
        );
        assert_eq!(c.status, Status::Fail);
        assert!(c.detail.contains("ENOMEM"));
    }

    #[test]
    fn preempt_mode_check() {
        let t = Tree::new(&[("/sys/kernel/debug/sched/preempt", "none voluntary (full) lazy\n")]);
        let fs = t.fs();
        assert_eq!(check_2(&ctx(&fs, &[1], ""), Some(false)).value, "full");
        let empty = Tree::new(&[]);
        let efs = empty.fs();
        let mut c = ctx(&efs, &[1], "preempt=none");
        assert_eq!(check_2(&c, Some(false)).status, Status::Fail);
        c.cmdline = "preempt=voluntary".into();
        assert_eq!(check_2(&c, Some(false)).status, Status::Warn);
        c.cmdline = String::new();
        assert_eq!(check_2(&c, Some(false)).status, Status::Unknown);
        c.kcfg = Ok(("test".into(), parse_kconfig("CONFIG_PREEMPT_DYNAMIC=y\nCONFIG_PREEMPT_NONE=y\n")));
        let r = check_2(&c, Some(false));
        assert_eq!((r.status, r.value.as_str()), (Status::Fail, "none"));
        c.version = Some("#1 SMP PREEMPT_RT".into());
        c.kcfg = Err("none".into());
        assert_eq!(check_2(&c, Some(true)).status, Status::Ok);
    }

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
        backdrive_rt::outln!("{text}");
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

    #[test]
    fn report_helpers() {
        let mk = |id, st| ck(id, st, "v", "");
        let r = HostReport {
            preempt_rt: Some(false),
            uname: "u".into(),
            cmdline: "c".into(),
            cpu_model: "m".into(),
            virtualised: None,
            rt_cpus: vec![1],
            max_priority: 80,
            elapsed_us: 0,
            checks: vec![mk("1", Status::Fail), mk("2", Status::Ok), mk("3", Status::Unknown)],
        };
        assert_eq!(r.failures().map(|c| c.id).collect::<Vec<_>>(), vec!["1"]);
        assert!(r.untuned());
        assert!(r.render().contains("[FAIL] 1   PREEMPT_RT kernel"));
        assert_eq!(r.to_json()["checks"][2]["status"], "unknown");
        let ok = HostReport { checks: vec![mk("2", Status::Ok), mk("3", Status::Unknown), mk("4", Status::Info)], ..r };
        assert!(!ok.untuned());
        assert_eq!(ok.failures().count(), 0);
    }
}
