//! The checks, one function per checklist item, named by what it checks and grouped by the
//! part of the host it looks at. Each returns a [`Check`] with its checklist id (the `id` of
//! [`CHECKS`], which `host.txt` and `host.json` show).

pub(crate) mod cpu;
pub(crate) mod isolation;
pub(crate) mod kernel;
pub(crate) mod scheduling;
pub(crate) mod system;

use crate::kconfig::KConfig;
use crate::parse::{format_cpu_list, or_none};
use crate::report::{Check, Status, CHECKS};
use crate::sys::Fs;

pub(crate) use crate::parse::sorted;

/// What every check may look at: the host (through `fs`) and what the launcher will ask for.
pub(crate) struct Ctx<'a> {
    pub(crate) fs: &'a Fs,
    pub(crate) rt: Vec<usize>,
    pub(crate) rt_given: bool,
    pub(crate) online: Option<Vec<usize>>,
    pub(crate) cmdline: String,
    pub(crate) version: Option<String>,
    pub(crate) kcfg: Result<KConfig, crate::kconfig::KConfigError>,
    pub(crate) prio: i32,
    pub(crate) requested_prio: i32,
}

impl Ctx<'_> {
    pub(crate) fn kcfg(&self, key: &str) -> Option<&str> {
        self.kcfg.as_ref().ok()?.1.get(key).map(String::as_str)
    }
    pub(crate) fn rt_str(&self) -> String {
        let s = or_none(&format_cpu_list(&self.rt));
        if self.rt_given {
            format!("RT CPUs {s}")
        } else {
            format!("no RT CPUs given, checking all online CPUs {s}")
        }
    }
}

/// A [`Check`] with the name [`CHECKS`] gives its id.
pub(crate) fn ck(id: &'static str, status: Status, value: impl Into<String>, detail: impl Into<String>) -> Check {
    let name = CHECKS.iter().find(|(i, _)| *i == id).map(|(_, n)| *n).unwrap_or("?");
    Check { id, name, status, value: value.into(), detail: detail.into() }
}

/// Elements of `want` not in `have`.
pub(crate) fn missing(want: &[usize], have: &[usize]) -> Vec<usize> {
    want.iter().copied().filter(|c| !have.contains(c)).collect()
}

/// Elements of `a` also in `b`.
pub(crate) fn common(a: &[usize], b: &[usize]) -> Vec<usize> {
    a.iter().copied().filter(|c| b.contains(c)).collect()
}
