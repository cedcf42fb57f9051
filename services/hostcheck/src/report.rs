//! The report: one [`Check`] per checklist item, the run-header facts, and their text and JSON
//! forms (`host.txt` and `host.json` of a run folder).

use crate::parse::{format_cpu_list, or_none};
use serde::Serialize;
use std::fmt::Write as _;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checks::ck;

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
