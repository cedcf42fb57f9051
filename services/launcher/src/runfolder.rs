//! The run folder and the run's private iceoryx2 domain.
//!
//! Each run gets `<out>/<run-id>/` (config, host report, stats, histograms, trace, report) and
//! its own iceoryx2 prefix and root path `<ipc_root>/<run-id>/`, so two pipelines on one host
//! never cross-talk. At start the launcher removes what crashed earlier runs left behind.

use backdrive_config::LaunchConfig;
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

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The `/dev/shm` name prefix of the iceoryx2 domain of the launcher with process id `pid`.
pub fn shm_prefix(pid: u32) -> String {
    format!("bd{pid}_")
}

/// The largest process id Linux hands out (`PID_MAX_LIMIT` on 64-bit: 2^22): a name with a
/// larger one was not made by a launcher.
const PID_MAX_LIMIT: u32 = 1 << 22;

/// The launcher pid of a `/dev/shm` name of the form [`shm_prefix`] makes, `bd<pid>_…`
/// (decimal without a leading zero, 1 ≤ pid ≤ [`PID_MAX_LIMIT`]); None for any other name.
pub fn shm_name_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix("bd")?;
    let end = rest.find(|c: char| !c.is_ascii_digit())?;
    if end == 0 || end > 7 || rest.starts_with('0') || rest.as_bytes()[end] != b'_' {
        return None;
    }
    let pid: u32 = rest[..end].parse().ok()?;
    (pid <= PID_MAX_LIMIT).then_some(pid)
}

/// Whether process `pid` certainly does not exist: `kill(pid, 0)` fails with ESRCH. Success
/// or EPERM (a process of another user) is a live process, and so is any other answer.
fn pid_gone(pid: u32) -> bool {
    let Ok(p) = libc::pid_t::try_from(pid) else { return false };
    // SAFETY: signal 0 only checks for existence.
    p > 0 && unsafe { libc::kill(p, 0) } == -1 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
}

/// Removes the orphaned objects in `shm_dir` (`/dev/shm`): those a launcher left behind when it
/// died with no run folder to clean after it (a folder removed by hand, a crash during its
/// start). An entry goes only when all of these hold, so no live pipeline's object and no
/// other user's is ever touched:
///
/// - its name is the project's, `bd<pid>_…` ([`shm_name_pid`]);
/// - it is a regular file (`lstat`: a symbolic link is neither followed nor removed) owned by
///   our effective uid (as root: by root only);
/// - `<pid>` is dead ([`pid_gone`]: ESRCH); a live pid keeps it, whoever runs it, so a reused
///   pid errs on the safe side (the object stays until that process is gone too).
///
/// (In a sticky `/dev/shm` nobody else can replace our file between the check and the
/// unlink.) Returns one line per dead launcher whose objects were removed.
pub fn sweep_orphaned_shm(shm_dir: &Path) -> Vec<String> {
    use std::os::unix::fs::MetadataExt;
    let me = euid();
    let mut removed = std::collections::BTreeMap::<u32, usize>::new();
    for f in std::fs::read_dir(shm_dir).into_iter().flatten().flatten() {
        let Some(pid) = f.file_name().to_str().and_then(shm_name_pid) else { continue };
        let Ok(m) = std::fs::symlink_metadata(f.path()) else { continue };
        if !m.file_type().is_file() || m.uid() != me || !pid_gone(pid) {
            continue;
        }
        if std::fs::remove_file(f.path()).is_ok() {
            *removed.entry(pid).or_default() += 1;
        }
    }
    removed
        .into_iter()
        .map(|(pid, n)| {
            format!(
                "{n} objects {}/{}* (launcher pid {pid} is gone, no run folder)",
                shm_dir.display(),
                shm_prefix(pid)
            )
        })
        .collect()
}

/// Why `pipeline.ipc_root` is refused ([`prepare_ipc_root`]); every message names the path.
#[derive(Debug)]
pub enum IpcRootError {
    NotAbsolute {
        root: PathBuf,
    },
    Create {
        root: PathBuf,
        source: std::io::Error,
    },
    /// Reading its metadata failed.
    Io {
        root: PathBuf,
        source: std::io::Error,
    },
    Symlink {
        root: PathBuf,
    },
    NotADirectory {
        root: PathBuf,
    },
    OtherOwner {
        root: PathBuf,
        uid: u32,
        me: u32,
    },
    /// Group or world permission bits are set.
    OpenMode {
        root: PathBuf,
        mode: u32,
    },
    /// Reading its parent's metadata failed.
    ParentIo {
        root: PathBuf,
        source: std::io::Error,
    },
    /// Its parent lets other users rename it.
    UnsafeParent {
        root: PathBuf,
        parent: PathBuf,
        uid: u32,
        mode: u32,
    },
}

impl std::fmt::Display for IpcRootError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use IpcRootError as E;
        match self {
            E::NotAbsolute { root } => write!(f, "pipeline.ipc_root `{}` must be an absolute path", root.display()),
            E::Create { root, source } => {
                write!(f, "pipeline.ipc_root `{}`: cannot create it: {source}", root.display())
            }
            E::Io { root, source } => write!(f, "pipeline.ipc_root `{}`: {source}", root.display()),
            E::Symlink { root } => {
                write!(f, "pipeline.ipc_root `{}` is a symbolic link: refusing to use it", root.display())
            }
            E::NotADirectory { root } => write!(f, "pipeline.ipc_root `{}` is not a directory", root.display()),
            E::OtherOwner { root, uid, me } => write!(
                f,
                "pipeline.ipc_root `{}` is owned by uid {uid}, not by this user (uid {me}): refusing to use it",
                root.display()
            ),
            E::OpenMode { root, mode } => {
                let show = root.display();
                write!(
                    f,
                    "pipeline.ipc_root `{show}` has mode {mode:04o}: other users can reach it; refusing to use it \
                     (`chmod 700 {show}`)"
                )
            }
            E::ParentIo { root, source } => write!(f, "pipeline.ipc_root `{}`: its parent: {source}", root.display()),
            E::UnsafeParent { root, parent, uid, mode } => write!(
                f,
                "pipeline.ipc_root `{}`: its parent {} (uid {uid}, mode {mode:04o}) lets other users replace it",
                root.display(),
                parent.display()
            ),
        }
    }
}

impl std::error::Error for IpcRootError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            IpcRootError::Create { source, .. }
            | IpcRootError::Io { source, .. }
            | IpcRootError::ParentIo { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Creates `pipeline.ipc_root` (mode 0700) if it is missing and checks that only we can use
/// it: a real directory (not a symlink), owned by our effective uid, with no group or world
/// permission bits, in a parent that nobody else can rename it in (owned by root or us, and
/// not group/world-writable unless sticky, as `/tmp`). Refuses with a message naming the path.
pub fn prepare_ipc_root(root: &Path) -> Result<(), IpcRootError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    let r = || root.to_path_buf();
    if !root.is_absolute() {
        return Err(IpcRootError::NotAbsolute { root: r() });
    }
    match std::fs::symlink_metadata(root) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(root)
                .map_err(|source| IpcRootError::Create { root: r(), source })?;
        }
        Err(source) => return Err(IpcRootError::Io { root: r(), source }),
        Ok(_) => {}
    }
    let m = std::fs::symlink_metadata(root).map_err(|source| IpcRootError::Io { root: r(), source })?;
    if m.file_type().is_symlink() {
        return Err(IpcRootError::Symlink { root: r() });
    }
    if !m.is_dir() {
        return Err(IpcRootError::NotADirectory { root: r() });
    }
    let me = euid();
    if m.uid() != me {
        return Err(IpcRootError::OtherOwner { root: r(), uid: m.uid(), me });
    }
    if m.mode() & 0o077 != 0 {
        return Err(IpcRootError::OpenMode { root: r(), mode: m.mode() & 0o7777 });
    }
    if let Some(parent) = root.parent() {
        let pm = std::fs::metadata(parent).map_err(|source| IpcRootError::ParentIo { root: r(), source })?;
        let shared_writable = pm.mode() & 0o022 != 0 && pm.mode() & 0o1000 == 0;
        if (pm.uid() != 0 && pm.uid() != me) || shared_writable {
            return Err(IpcRootError::UnsafeParent {
                root: r(),
                parent: parent.to_path_buf(),
                uid: pm.uid(),
                mode: pm.mode() & 0o7777,
            });
        }
    }
    Ok(())
}

/// Removes the regular files in `/dev/shm` whose name starts with exactly `prefix` and that
/// are owned by us (an object someone else owns is never touched). Returns how many.
fn remove_shm_objects(prefix: &str) -> usize {
    use std::os::unix::fs::MetadataExt;
    let me = euid();
    let mut n = 0;
    let Ok(files) = std::fs::read_dir("/dev/shm") else { return 0 };
    for f in files.flatten() {
        if !f.file_name().to_string_lossy().starts_with(prefix) {
            continue;
        }
        let ours = std::fs::symlink_metadata(f.path()).is_ok_and(|m| m.is_file() && m.uid() == me);
        if ours && std::fs::remove_file(f.path()).is_ok() {
            n += 1;
        }
    }
    n
}

/// Removes the iceoryx2 resources of earlier runs whose launcher is gone. Returns a line per
/// cleaned run.
///
/// Only a folder that is a real directory owned by us is considered. What is deleted in
/// `/dev/shm` follows from the dead launcher's pid (`launcher.pid`): the objects named
/// `bd<pid>_…` that we own. The folder's `prefix` file is not trusted: a folder whose
/// `prefix` names anything else is left alone, and so is its iceoryx2 configuration (the dead
/// nodes are cleaned with one rebuilt from the pid). The launcher then sweeps what no run
/// folder names ([`sweep_orphaned_shm`]).
pub fn clean_stale_runs(ipc_root: &Path) -> Vec<String> {
    use std::os::unix::fs::MetadataExt;
    let mut cleaned = Vec::new();
    let Ok(entries) = std::fs::read_dir(ipc_root) else {
        return cleaned;
    };
    let me = euid();
    for e in entries.flatten() {
        let dir = e.path();
        // A run folder being created (see `RunFolder::create`): its launcher's pid file is
        // written first; one whose launcher died before the rename is cleaned like the others.
        let staging = e.file_name().to_string_lossy().starts_with('.');
        let Ok(meta) = std::fs::symlink_metadata(&dir) else { continue };
        if !meta.is_dir() || meta.uid() != me {
            continue; // not a run folder of ours
        }
        let pid = std::fs::read_to_string(dir.join("launcher.pid"))
            .ok()
            .and_then(|s| s.trim().parse::<i32>().ok())
            .filter(|p| *p > 0);
        if pid.is_some_and(pid_alive) || (staging && pid.is_none()) {
            continue;
        }
        let young = meta.modified().ok().and_then(|t| t.elapsed().ok());
        if pid.is_none() && young.is_some_and(|a| a < std::time::Duration::from_secs(60)) {
            continue; // not ours to judge yet (written by something else, or just now)
        }
        let (mut nodes, mut shm) = (0, 0);
        if let Some(pid) = pid {
            let prefix = shm_prefix(pid as u32);
            match std::fs::read_to_string(dir.join("prefix")) {
                Ok(p) if p.trim() != prefix => continue, // tampered with or not ours: leave it
                _ => {}
            }
            let toml = dir.join("iceoryx2.toml");
            let root = format!("{}/", dir.join("iox2").display());
            if dir.join("iox2").is_dir()
                && std::fs::write(&toml, backdrive_rt::ipc::iceoryx2_toml(&prefix, &root)).is_ok()
            {
                nodes = backdrive_rt::ipc::cleanup_dead_nodes(&toml).unwrap_or(0);
            }
            shm = remove_shm_objects(&prefix);
        }
        let _ = std::fs::remove_dir_all(&dir);
        cleaned.push(format!("{} ({nodes} dead nodes, {shm} shm objects)", dir.display()));
    }
    cleaned
}

/// Sets the process's umask to also mask group and world bits, for the run (the launcher's
/// files and folders, the stage processes it starts, iceoryx2's files); restores it on drop.
pub struct UmaskGuard(libc::mode_t);

impl UmaskGuard {
    pub fn private() -> UmaskGuard {
        // SAFETY: umask has no preconditions and cannot fail.
        let old = unsafe { libc::umask(0o077) };
        // SAFETY: as above.
        unsafe { libc::umask(old | 0o077) };
        UmaskGuard(old)
    }
}

impl Drop for UmaskGuard {
    fn drop(&mut self) {
        // SAFETY: as above.
        unsafe { libc::umask(self.0) };
    }
}

/// Writes a new file with mode 0600 (whatever the umask).
fn write_private(path: &Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let mut f = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).open(path)?;
    f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    f.write_all(text.as_bytes())
}

/// Creates a directory with mode 0700 (whatever the umask).
fn mkdir_private(path: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
    std::fs::DirBuilder::new().mode(0o700).create(path)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o700))
}

impl RunFolder {
    /// Creates `<out>/<id>/` and the run's iceoryx2 domain, and writes the effective config.
    /// The domain's folder `<ipc_root>/<id>/` and everything the launcher puts in it are
    /// private (0700 folders, 0600 files); `ipc_root` must have passed [`prepare_ipc_root`].
    /// Objects in `/dev/shm` that already carry this run's prefix are removed when they are
    /// ours (an earlier run of this process, or of a dead one with the same pid) and refused
    /// when they are not.
    pub fn create(cfg: &LaunchConfig, out: &Path) -> std::io::Result<RunFolder> {
        use std::os::unix::fs::MetadataExt;
        let pid = std::process::id();
        let id = format!("{}-{pid}", utc_stamp());
        let dir = out.join(&id);
        std::fs::create_dir_all(dir.join("stats"))?;
        let prefix = shm_prefix(pid);
        remove_shm_objects(&prefix);
        if let Some(f) = std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
            .find(|f| f.file_name().to_string_lossy().starts_with(&prefix))
        {
            let owner = f.metadata().map(|m| m.uid()).unwrap_or(u32::MAX);
            return Err(std::io::Error::other(format!(
                "{} (uid {owner}) carries this run's iceoryx2 prefix `{prefix}` and is not ours: refusing to share it",
                f.path().display()
            )));
        }
        let ipc_dir = Path::new(&cfg.pipeline.ipc_root).join(&id);
        // Created under a hidden name with the pid file inside, then renamed: a concurrent
        // launcher's `clean_stale_runs` never sees it without its owner's pid.
        let staging = Path::new(&cfg.pipeline.ipc_root).join(format!(".{id}"));
        mkdir_private(&staging)?;
        write_private(&staging.join("launcher.pid"), &pid.to_string())?;
        std::fs::rename(&staging, &ipc_dir)?;
        write_private(&ipc_dir.join("prefix"), &prefix)?;
        let root = format!("{}/", ipc_dir.join("iox2").display());
        mkdir_private(&ipc_dir.join("iox2"))?;
        let toml_text = backdrive_rt::ipc::iceoryx2_toml(&prefix, &root);
        let iceoryx2_toml = dir.join("iceoryx2.toml");
        std::fs::write(&iceoryx2_toml, &toml_text)?;
        write_private(&ipc_dir.join("iceoryx2.toml"), &toml_text)?;
        std::fs::write(dir.join("launch.toml"), cfg.to_toml())?;
        Ok(RunFolder { id, dir, ipc_dir, iceoryx2_toml })
    }

    /// Takes the group and world bits off this run's `/dev/shm` objects: iceoryx2 creates its
    /// global management segment (`…node.<version>.global_mgmt`) mode 0666 on purpose (nodes
    /// of other users may join a domain), which a backdrive run never needs. Called once the
    /// stages run; returns how many objects were changed.
    pub fn restrict_shm_modes(&self) -> usize {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let prefix = shm_prefix(std::process::id());
        let me = euid();
        let mut n = 0;
        for f in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
            if !f.file_name().to_string_lossy().starts_with(&prefix) {
                continue;
            }
            let Ok(m) = std::fs::symlink_metadata(f.path()) else { continue };
            if m.is_file()
                && m.uid() == me
                && m.mode() & 0o077 != 0
                && std::fs::set_permissions(f.path(), std::fs::Permissions::from_mode(m.mode() & 0o700)).is_ok()
            {
                n += 1;
            }
        }
        n
    }

    /// Removes the run's iceoryx2 domain after a clean stop: the dead nodes' resources, every
    /// `/dev/shm` object of ours with this run's exact prefix (iceoryx2's persistent global
    /// management segment `bd<pid>_…node.<version>.global_mgmt` has no owner and would stay
    /// behind), and the domain's folder.
    pub fn remove_ipc(&self) {
        let _ = backdrive_rt::ipc::cleanup_dead_nodes(&self.iceoryx2_toml);
        remove_shm_objects(&shm_prefix(std::process::id()));
        let _ = std::fs::remove_dir_all(&self.ipc_dir);
    }
}

/// Writes `text` to `path` so that a reader sees the old file or the whole new one, never a
/// torn one (temporary file, fsync, rename: [`backdrive_rt::fsio::write_atomic`]).
pub fn write_atomic(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    backdrive_rt::fsio::write_atomic(path, text.as_bytes())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A test's precondition (`ok`; `what`: the test and why it cannot run), with the rule of
    /// the workspace's `tests/support` (`require`, which a unit test cannot use): in CI (`CI`
    /// set and not `0`/`false`, as `.ci/run` does, as root) a missing precondition fails the
    /// test with the reason; elsewhere it returns false and says `SKIP` on the real stderr,
    /// past libtest's capture. For the launcher's unit tests (`control`, `runfolder`).
    pub(crate) fn require(ok: bool, what: &str) -> bool {
        if ok {
            return true;
        }
        let in_ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "0" && v != "false");
        assert!(!in_ci, "cannot run in CI: {what}");
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), "SKIP {what}");
        false
    }

    /// Whether this process runs as root, the precondition of the tests that make another
    /// user's object (through [`require`]: `what` names the part that needs it).
    pub(crate) fn require_root(what: &str) -> bool {
        // SAFETY: geteuid has no preconditions and cannot fail.
        require(unsafe { libc::geteuid() } == 0, &format!("{what}: needs root to act as another user"))
    }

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

    fn shm_object(name: &str) -> PathBuf {
        let p = Path::new("/dev/shm").join(name);
        std::fs::write(&p, "x").unwrap();
        p
    }

    /// What is deleted follows from the dead launcher's pid, not from the folder's `prefix`
    /// file, and only objects we own go.
    #[test]
    fn stale_cleanup_deletes_only_the_dead_launchers_own_shm_objects() {
        let me = std::process::id();
        let root = std::env::temp_dir().join(format!("bd-clean-shm-{me}"));
        let _ = std::fs::remove_dir_all(&root);
        // pid 999999999 is above any pid_max: never alive
        let prefix = shm_prefix(999_999_999);
        let foreign = shm_object(&format!("bdforeign{me}_object"));
        let lying = root.join("lying");
        std::fs::create_dir_all(&lying).unwrap();
        std::fs::write(lying.join("launcher.pid"), "999999999").unwrap();
        std::fs::write(lying.join("prefix"), format!("bdforeign{me}_")).unwrap();
        let cleaned = clean_stale_runs(&root);
        assert!(foreign.exists(), "an object the prefix file named was deleted");
        assert!(cleaned.is_empty() && lying.exists(), "a folder whose prefix file disagrees is left alone");
        std::fs::remove_dir_all(&lying).unwrap();
        // a folder without a prefix file: the objects `bd<pid>_…` we own go, others stay
        let dead = root.join("dead");
        std::fs::create_dir_all(&dead).unwrap();
        std::fs::write(dead.join("launcher.pid"), "999999999").unwrap();
        let ours = shm_object(&format!("{prefix}t{me}_ours"));
        // the objects of launcher pid 9999999990 start with the same digits: not the dead one's
        let similar = shm_object(&format!("bd9999999990_t{me}_other"));
        let root_user = require_root("runs_of_dead_launchers_are_cleaned_and_live_ones_kept, another user's object");
        let theirs = shm_object(&format!("{prefix}t{me}_theirs"));
        if root_user {
            std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
        }
        let cleaned = clean_stale_runs(&root);
        assert_eq!(cleaned.len(), 1, "{cleaned:?}");
        assert!(!ours.exists() && !dead.exists());
        assert!(similar.exists(), "a longer pid with the same digits is another launcher");
        if root_user {
            assert!(theirs.exists(), "an object another user owns is never deleted");
        }
        for p in [&foreign, &similar, &theirs] {
            let _ = std::fs::remove_file(p);
        }
        let _ = std::fs::remove_dir_all(&root);
    }

    /// A pid that certainly does not exist: a child of ours, spawned and reaped.
    fn dead_pid() -> u32 {
        let mut c = std::process::Command::new("true").spawn().unwrap();
        let pid = c.id();
        c.wait().unwrap();
        pid
    }

    /// An orphaned `/dev/shm/bd<pid>_…` object (no run folder names it) goes at start-up when
    /// its pid is dead and we own it, and only then: a live pid's (a child of ours; pid 1's,
    /// alive whoever owns it), another user's, a symbolic link or a folder with a dead pid's
    /// name, and names not of the form `bd<pid>_` stay. (Not this process's own pid: tests in
    /// this binary create run folders, which clear that prefix.)
    #[test]
    fn orphaned_shm_objects_of_dead_launchers_are_swept_safely() {
        use std::os::unix::fs::MetadataExt;
        let me = std::process::id();
        let root = std::env::temp_dir().join(format!("bd-sweep-{me}"));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dead = dead_pid();
        let orphan = shm_object(&format!("bd{dead}_t{me}_orphan"));
        let orphan_hb = shm_object(&format!("bd{dead}_hb_t{me}"));
        let mut alive = std::process::Command::new("sleep").arg("60").spawn().unwrap();
        let live = shm_object(&format!("bd{}_t{me}_live", alive.id()));
        let init = shm_object(&format!("bd1_t{me}_init"));
        let zero = shm_object(&format!("bd0{dead}_t{me}_leading_zero"));
        let no_sep = shm_object(&format!("bd{dead}t{me}_no_separator"));
        let huge = shm_object(&format!("bd99999999_t{me}_not_a_pid"));
        let target = root.join("target");
        std::fs::write(&target, "x").unwrap();
        let link = Path::new("/dev/shm").join(format!("bd{dead}_t{me}_link"));
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let folder = Path::new("/dev/shm").join(format!("bd{dead}_t{me}_folder"));
        let _ = std::fs::remove_dir_all(&folder);
        std::fs::create_dir(&folder).unwrap();
        let root_user = require_root("orphaned_shm_objects_of_dead_launchers_are_swept_safely, another user's object");
        let theirs = shm_object(&format!("bd{dead}_t{me}_theirs"));
        if root_user {
            std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
        }
        // a run folder whose launcher died while creating it (before its rename), and one
        // being created (its pid file not written yet)
        let dead_creating = dead_pid();
        let staging_dead = root.join(format!(".20250101-000000-{dead_creating}"));
        std::fs::create_dir_all(&staging_dead).unwrap();
        std::fs::write(staging_dead.join("launcher.pid"), dead_creating.to_string()).unwrap();
        let staging_new = root.join(".20250101-000000-1");
        std::fs::create_dir_all(&staging_new).unwrap();
        // what `backdrive launch` does at start-up
        let cleaned = clean_stale_runs(&root);
        assert!(!staging_dead.exists(), "{cleaned:?}");
        assert!(staging_new.exists(), "a folder being created is left to its launcher");
        let cleaned = sweep_orphaned_shm(Path::new("/dev/shm"));
        let _ = alive.kill();
        let _ = alive.wait();
        assert!(!orphan.exists() && !orphan_hb.exists(), "a dead launcher's objects go: {cleaned:?}");
        assert!(cleaned.iter().any(|c| c.contains(&format!("launcher pid {dead} "))), "{cleaned:?}");
        for (p, why) in [
            (&live, "a live launcher's"),
            (&init, "pid 1's"),
            (&zero, "a name with a leading zero"),
            (&no_sep, "a name without `_` after the pid"),
            (&huge, "a pid above PID_MAX_LIMIT"),
            (&folder, "a folder"),
        ] {
            assert!(p.exists(), "{why} object was removed: {}", p.display());
        }
        assert!(std::fs::symlink_metadata(&link).is_ok_and(|m| m.file_type().is_symlink()), "the link stays");
        assert!(target.exists(), "a link is never followed");
        if root_user {
            assert!(theirs.exists(), "another user's object is never removed");
            assert_eq!(std::fs::metadata(&theirs).unwrap().uid(), 65534);
        }
        for p in [&live, &init, &zero, &no_sep, &huge, &link, &theirs] {
            let _ = std::fs::remove_file(p);
        }
        let _ = std::fs::remove_dir(&folder);
        let _ = std::fs::remove_dir_all(&root);
    }

    /// A run folder of another user under ipc_root is not ours to clean (needs root to make one).
    #[test]
    fn stale_cleanup_skips_folders_of_other_users() {
        if !require_root("stale_cleanup_skips_folders_of_other_users") {
            return;
        }
        let root = std::env::temp_dir().join(format!("bd-clean-owner-{}", std::process::id()));
        let dead = root.join("theirs");
        std::fs::create_dir_all(&dead).unwrap();
        std::fs::write(dead.join("launcher.pid"), "999999999").unwrap();
        std::os::unix::fs::chown(&dead, Some(65534), Some(65534)).unwrap();
        assert!(clean_stale_runs(&root).is_empty());
        assert!(dead.exists());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn only_a_private_ipc_root_of_ours_is_used() {
        use std::os::unix::fs::PermissionsExt;
        let base = std::env::temp_dir().join(format!("bd-ipcroot-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(&base).unwrap();
        std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o755)).unwrap();
        // missing: created 0700
        let fresh = base.join("fresh");
        prepare_ipc_root(&fresh).unwrap();
        assert_eq!(std::fs::metadata(&fresh).unwrap().permissions().mode() & 0o777, 0o700);
        prepare_ipc_root(&fresh).unwrap();
        for mode in [0o777, 0o755, 0o711, 0o1777] {
            std::fs::set_permissions(&fresh, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = prepare_ipc_root(&fresh).unwrap_err().to_string();
            assert!(e.contains("other users can reach it") && e.contains(&fresh.display().to_string()), "{e}");
        }
        std::fs::set_permissions(&fresh, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = base.join("link");
        std::os::unix::fs::symlink(&fresh, &link).unwrap();
        assert!(prepare_ipc_root(&link).unwrap_err().to_string().contains("symbolic link"));
        let file = base.join("file");
        std::fs::write(&file, "").unwrap();
        assert!(prepare_ipc_root(&file).unwrap_err().to_string().contains("not a directory"));
        assert!(prepare_ipc_root(Path::new("relative/ipc")).unwrap_err().to_string().contains("absolute"));
        // SAFETY: no preconditions.
        if unsafe { libc::geteuid() } == 0 {
            let theirs = base.join("theirs");
            std::fs::create_dir(&theirs).unwrap();
            std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o700)).unwrap();
            std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
            assert!(prepare_ipc_root(&theirs).unwrap_err().to_string().contains("owned by uid 65534"));
        }
        // a parent anyone may write to (and not sticky) lets them swap the folder
        let open = base.join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        assert!(prepare_ipc_root(&open.join("ipc")).unwrap_err().to_string().contains("lets other users replace it"));
        let _ = std::fs::remove_dir_all(&base);
    }

    /// The run's domain folder and the launcher's files in it are private whatever the umask.
    #[test]
    fn the_run_domain_is_private() {
        use std::os::unix::fs::PermissionsExt;
        let base = std::env::temp_dir().join(format!("bd-private-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let ipc_root = base.join("ipc");
        prepare_ipc_root(&ipc_root).unwrap();
        let mut cfg = LaunchConfig::default();
        cfg.pipeline.ipc_root = ipc_root.display().to_string();
        // SAFETY: umask has no preconditions (process-wide: restored right after).
        let old = unsafe { libc::umask(0) };
        let run = RunFolder::create(&cfg, &base.join("out"));
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let run = run.unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&run.ipc_dir), 0o700);
        assert_eq!(mode(&run.ipc_dir.join("iox2")), 0o700);
        for f in ["launcher.pid", "prefix", "iceoryx2.toml"] {
            assert_eq!(mode(&run.ipc_dir.join(f)), 0o600, "{f}");
        }
        run.remove_ipc();
        assert!(!run.ipc_dir.exists());
        let _ = std::fs::remove_dir_all(&base);
    }
}
