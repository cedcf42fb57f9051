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

    type Writer = fn(&Path, &[u8]) -> std::io::Result<()>;
    const WRITERS: [(&str, Writer); 2] = [("write_atomic", write_atomic), ("write_replacing", write_replacing)];

    fn scratch(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("bd-fsio-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn entries(dir: &Path) -> Vec<std::ffi::OsString> {
        let mut v: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().map(|e| e.file_name()).collect();
        v.sort();
        v
    }

    /// The replacement is a new file renamed over the old one: the path's inode changes, and a
    /// reader that opened the old file before the write still reads the old content, whole
    /// (an in-place rewrite, `fs::write`, truncates that very file under the reader).
    #[test]
    fn the_old_file_stays_intact_under_an_open_reader_and_the_inode_changes() {
        use std::io::Read;
        use std::os::unix::fs::MetadataExt;
        for (name, write) in WRITERS {
            let dir = scratch(&format!("inode-{name}"));
            let p = dir.join("report.json");
            let old = vec![b'o'; 100_000];
            write(&p, &old).unwrap();
            let ino_old = std::fs::metadata(&p).unwrap().ino();
            let mut reader = std::fs::File::open(&p).unwrap();
            write(&p, b"{\"new\": 1}").unwrap();
            assert_ne!(std::fs::metadata(&p).unwrap().ino(), ino_old, "{name}: replaced in place");
            let mut seen = Vec::new();
            reader.read_to_end(&mut seen).unwrap();
            assert!(seen == old, "{name}: the open old file changed ({} bytes)", seen.len());
            assert_eq!(std::fs::read(&p).unwrap(), b"{\"new\": 1}", "{name}");
            assert_eq!(entries(&dir), vec![std::ffi::OsString::from("report.json")], "{name}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    /// A reader polling the path while it is rewritten between two contents of different
    /// sizes sees one of them whole every time, never a torn or partial file.
    #[test]
    fn a_concurrent_reader_never_sees_a_torn_file() {
        for (name, write) in WRITERS {
            let dir = scratch(&format!("torn-{name}"));
            let p = dir.join("stats.json");
            let (a, b) = (vec![b'a'; 300_000], vec![b'b'; 600_000]);
            write(&p, &a).unwrap();
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let reader = {
                let (p, a, b, stop) = (p.clone(), a.clone(), b.clone(), stop.clone());
                std::thread::spawn(move || {
                    let mut reads = 0u32;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) || reads < 50 {
                        let seen = std::fs::read(&p).expect("the path always exists");
                        assert!(seen == a || seen == b, "torn read: {} bytes", seen.len());
                        reads += 1;
                    }
                    reads
                })
            };
            for i in 0..200 {
                write(&p, if i % 2 == 0 { &b } else { &a }).unwrap();
            }
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            assert!(reader.join().is_ok(), "{name}: the reader saw a torn file");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    const CHILD_DIR: &str = "BD_FSIO_TEST_CHILD_DIR";

    /// A write cut short (here by RLIMIT_FSIZE: the file-size limit of a full disk or quota,
    /// EFBIG after the first 4 KiB) returns the error and leaves the old file untouched and no
    /// temporary. Runs in a child process (the limit is per process).
    #[test]
    fn a_write_cut_short_returns_the_error_and_leaves_the_old_file() {
        let new = vec![b'n'; 64 * 1024];
        if let Some(dir) = std::env::var_os(CHILD_DIR) {
            let dir = std::path::PathBuf::from(dir);
            // SAFETY: plain libc calls on this (child) process; SIGXFSZ ignored so that the
            // write returns EFBIG instead of killing the process.
            unsafe {
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                let lim = libc::rlimit { rlim_cur: 4096, rlim_max: libc::RLIM_INFINITY };
                let mut old = lim;
                libc::getrlimit(libc::RLIMIT_FSIZE, &mut old);
                let lim = libc::rlimit { rlim_max: old.rlim_max, ..lim };
                assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0);
            }
            for (name, write) in WRITERS {
                let e = write(&dir.join(format!("{name}.json")), &new).unwrap_err();
                assert_eq!(e.raw_os_error(), Some(libc::EFBIG), "{name}: {e}");
            }
            return;
        }
        let dir = scratch("cut");
        let old = b"{\"old\": true}".to_vec();
        for (name, write) in WRITERS {
            write(&dir.join(format!("{name}.json")), &old).unwrap();
        }
        let before = entries(&dir);
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "fsio::tests::a_write_cut_short_returns_the_error_and_leaves_the_old_file"])
            .args(["--nocapture", "--test-threads=1"])
            .env(CHILD_DIR, &dir)
            .output()
            .unwrap();
        let log = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && log.contains("1 passed"), "child: {log}");
        for (name, _) in WRITERS {
            assert_eq!(std::fs::read(dir.join(format!("{name}.json"))).unwrap(), old, "{name}");
        }
        assert_eq!(entries(&dir), before, "a temporary was left");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
