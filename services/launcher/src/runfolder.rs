//! The run folder and the run's private iceoryx2 domain.
//!
//! Each run gets `<out>/<run-id>/` (config, host report, stats, histograms, trace, report) and
//! its own iceoryx2 prefix and root path `<ipc_root>/<run-id>/`, so two pipelines on one host
//! never cross-talk. At start the launcher removes what crashed earlier runs left behind.

use backdrive_rt::config::LaunchConfig;
use std::path::{Path, PathBuf};

/// A prepared run.
pub struct RunFolder {
    pub id: String,
    pub dir: PathBuf,
    pub ipc_dir: PathBuf,
    pub iceoryx2_toml: PathBuf,
}

/// `YYYYmmdd-HHMMSS` in UTC.
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil-from-days (H. Hinnant), proleptic Gregorian.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

fn pid_alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    unsafe { libc::kill(pid, 0) == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM) }
}

/// Removes the iceoryx2 resources of earlier runs whose launcher is gone. Returns a line per
/// cleaned run.
pub fn clean_stale_runs(ipc_root: &Path) -> Vec<String> {
    let mut cleaned = Vec::new();
    let Ok(entries) = std::fs::read_dir(ipc_root) else {
        return cleaned;
    };
    for e in entries.flatten() {
        let dir = e.path();
        if e.file_name().to_string_lossy().starts_with('.') {
            continue; // a run folder being created (see `RunFolder::create`)
        }
        let pid = std::fs::read_to_string(dir.join("launcher.pid")).ok().and_then(|s| s.trim().parse::<i32>().ok());
        if pid.is_some_and(pid_alive) {
            continue;
        }
        let young = e.metadata().and_then(|m| m.modified()).ok().and_then(|t| t.elapsed().ok());
        if pid.is_none() && young.is_some_and(|a| a < std::time::Duration::from_secs(60)) {
            continue; // not ours to judge yet (written by something else, or just now)
        }
        let toml = dir.join("iceoryx2.toml");
        let nodes = if toml.exists() { backdrive_rt::ipc::cleanup_dead_nodes(&toml).unwrap_or(0) } else { 0 };
        let prefix = std::fs::read_to_string(dir.join("prefix")).unwrap_or_default();
        let mut shm = 0;
        if !prefix.trim().is_empty() {
            if let Ok(files) = std::fs::read_dir("/dev/shm") {
                for f in files.flatten() {
                    if f.file_name().to_string_lossy().starts_with(prefix.trim())
                        && std::fs::remove_file(f.path()).is_ok()
                    {
                        shm += 1;
                    }
                }
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
        cleaned.push(format!("{} ({nodes} dead nodes, {shm} shm objects)", dir.display()));
    }
    cleaned
}

impl RunFolder {
    /// Creates `<out>/<id>/` and the run's iceoryx2 domain, and writes the effective config.
    pub fn create(cfg: &LaunchConfig, out: &Path) -> std::io::Result<RunFolder> {
        let pid = std::process::id();
        let id = format!("{}-{pid}", utc_stamp());
        let dir = out.join(&id);
        std::fs::create_dir_all(dir.join("stats"))?;
        let ipc_dir = Path::new(&cfg.pipeline.ipc_root).join(&id);
        // Created under a hidden name with the pid file inside, then renamed: a concurrent
        // launcher's `clean_stale_runs` never sees it without its owner's pid.
        let staging = Path::new(&cfg.pipeline.ipc_root).join(format!(".{id}"));
        std::fs::create_dir_all(&staging)?;
        std::fs::write(staging.join("launcher.pid"), pid.to_string())?;
        std::fs::rename(&staging, &ipc_dir)?;
        let prefix = format!("bd{pid}_");
        std::fs::write(ipc_dir.join("prefix"), &prefix)?;
        let root = format!("{}/", ipc_dir.join("iox2").display());
        std::fs::create_dir_all(ipc_dir.join("iox2"))?;
        let toml_text = backdrive_rt::ipc::iceoryx2_toml(&prefix, &root);
        let iceoryx2_toml = dir.join("iceoryx2.toml");
        std::fs::write(&iceoryx2_toml, &toml_text)?;
        std::fs::write(ipc_dir.join("iceoryx2.toml"), &toml_text)?;
        std::fs::write(dir.join("launch.toml"), cfg.to_toml())?;
        Ok(RunFolder { id, dir, ipc_dir, iceoryx2_toml })
    }

    /// Removes the run's iceoryx2 domain after a clean stop.
    pub fn remove_ipc(&self) {
        let _ = backdrive_rt::ipc::cleanup_dead_nodes(&self.iceoryx2_toml);
        let _ = std::fs::remove_dir_all(&self.ipc_dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamp_shape() {
        let s = utc_stamp();
        assert_eq!(s.len(), 15);
        assert_eq!(&s[8..9], "-");
        assert!(s.starts_with("20"));
    }

    #[test]
    fn runs_of_dead_launchers_are_cleaned_and_live_ones_kept() {
        let root = std::env::temp_dir().join(format!("bd-clean-test-{}", std::process::id()));
        let dead = root.join("dead");
        let live = root.join("live");
        std::fs::create_dir_all(&dead).unwrap();
        std::fs::create_dir_all(&live).unwrap();
        std::fs::write(dead.join("launcher.pid"), "999999999").unwrap();
        std::fs::write(live.join("launcher.pid"), std::process::id().to_string()).unwrap();
        let cleaned = clean_stale_runs(&root);
        assert_eq!(cleaned.len(), 1, "{cleaned:?}");
        assert!(!dead.exists());
        assert!(live.exists());
        let _ = std::fs::remove_dir_all(&root);
    }
}

/// Writes `text` to `path` so that a reader sees the old file or the whole new one, never a
/// torn one (temporary file, fsync, rename: [`backdrive_rt::fsio::write_atomic`]).
pub fn write_atomic(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    backdrive_rt::fsio::write_atomic(path, text.as_bytes())
}
