//! Files a reader must never see half-written (`report.json`, `pids.json`, stage stats): a
//! temporary file in the same folder, written, `fsync`ed and renamed over the target, then the
//! folder `fsync`ed ([`write_atomic`]; [`write_replacing`] skips the fsyncs, for the stats a
//! stage writes as it exits). A reader sees the old content or the whole new one; a crash or a full
//! disk leaves the old file (or none) and the error is returned, never ignored.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (see the module docs).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_renamed(path, bytes, true)
}

/// [`write_atomic`] without the `fsync`s: a reader still sees the old content or the whole new
/// one (the rename is atomic), but a power loss right after may lose the file. For a stage's
/// stats and histograms, written as it exits: under the suite's parallel disk writes one fsync
/// on ext4 took up to 2 s, and a stage writing seven files outlived the launcher's 3 s stop
/// grace and was killed (the test's verdict said so, truthfully).
pub fn write_replacing(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_renamed(path, bytes, false)
}

fn write_renamed(path: &Path, bytes: &[u8], durable: bool) -> std::io::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        if durable {
            f.sync_all()?;
        }
        drop(f);
        std::fs::rename(&tmp, path)?;
        // The rename itself is durable once the folder is synced (best effort).
        if durable {
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both writers, with and without the fsyncs.
    #[test]
    fn replaces_the_whole_file_and_leaves_no_temporary() {
        for (i, write) in
            [write_atomic as fn(&Path, &[u8]) -> std::io::Result<()>, write_replacing].into_iter().enumerate()
        {
            let dir = std::env::temp_dir().join(format!("bd-fsio-{}-{i}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let p = dir.join("report.json");
            write(&p, b"{\"old\": true, \"padding\": \"xxxxxxxxxxxxxxxxxxxxxxxx\"}").unwrap();
            write(&p, b"{}").unwrap();
            assert_eq!(std::fs::read(&p).unwrap(), b"{}", "writer {i}");
            let left: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.file_name()).collect();
            assert_eq!(left.len(), 1, "writer {i}: {left:?}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn an_unwritable_target_is_an_error_and_leaves_nothing() {
        let p = Path::new("/proc/backdrive-cannot-write-here/report.json");
        assert!(write_atomic(p, b"{}").is_err());
        assert!(write_replacing(p, b"{}").is_err());
    }
}
