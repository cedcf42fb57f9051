//! Test support: a fake root directory for [`Fs`] and a check context on it.

use crate::checks::Ctx;
use crate::sys::Fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

static SEQ: AtomicUsize = AtomicUsize::new(0);

/// Temporary fake root with files; a path ending in `/` is an empty directory.
pub(crate) struct Tree(PathBuf);

impl Tree {
    pub(crate) fn new(files: &[(&str, &str)]) -> Tree {
        let root = std::env::temp_dir().join(format!(
            "hostcheck-{}-{}",
            std::process::id(),
            SEQ.fetch_add(1, Ordering::SeqCst)
        ));
        std::fs::create_dir_all(&root).unwrap();
        let t = Tree(root);
        for (p, content) in files {
            if let Some(stripped) = p.strip_suffix('/') {
                std::fs::create_dir_all(t.0.join(stripped.trim_start_matches('/'))).unwrap();
                continue;
            }
            t.write(p, content.as_bytes());
        }
        t
    }

    /// Writes (or replaces) one file, creating its directories.
    pub(crate) fn write(&self, p: &str, content: &[u8]) {
        let path = self.0.join(p.trim_start_matches('/'));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, content).unwrap();
    }

    pub(crate) fn fs(&self) -> Fs {
        Fs { root: self.0.clone() }
    }
}

impl Drop for Tree {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A kernel config that could be read from neither source (both absent).
pub(crate) fn no_kconfig() -> crate::kconfig::KConfigError {
    let absent = |path: &str| crate::sys::HostFileError {
        path: path.into(),
        error: std::io::Error::from(std::io::ErrorKind::NotFound),
    };
    crate::kconfig::KConfigError {
        proc_config: crate::kconfig::ProcConfigError::Open(absent("/proc/config.gz")),
        boot_config: absent("/boot/config-test"),
    }
}

/// A context on `fs` with these RT CPUs, online CPUs 0-3, no kernel config, priority 80.
pub(crate) fn ctx<'a>(fs: &'a Fs, rt: &[usize], cmdline: &str) -> Ctx<'a> {
    Ctx {
        fs,
        rt: rt.to_vec(),
        rt_given: true,
        online: Some(vec![0, 1, 2, 3]),
        cmdline: cmdline.into(),
        version: Some("#1 SMP PREEMPT_DYNAMIC".into()),
        kcfg: Err(no_kconfig()),
        prio: 80,
        requested_prio: 80,
    }
}
