//! Why a `jitter` run stopped.

use backdrive_bench::chain::ChainError;
use backdrive_bench::{BackdriveNotFound, CyclictestJsonError, HgrmError, ReportError};
use std::path::{Path, PathBuf};

/// Why a `jitter` run (or `jitter --chain`) stopped; printed by `main` as `jitter: <message>`.
#[derive(Debug)]
pub(crate) enum JitterError {
    /// `--windows` or `--duration` is 0.
    Usage,
    /// A file or folder (read, created or written).
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    Backdrive(BackdriveNotFound),
    /// `cyclictest --help` did not run.
    NoCyclictest {
        exe: PathBuf,
        source: std::io::Error,
    },
    /// cyclictest did not start.
    CyclictestStart(std::io::Error),
    /// `backdrive launch` did not start.
    BackdriveStart {
        exe: PathBuf,
        source: std::io::Error,
    },
    /// cyclictest exited with `code` (None: killed or by a signal), its stderr.
    CyclictestExit {
        code: Option<i32>,
        stderr: String,
    },
    CyclictestJson(CyclictestJsonError),
    NoCtThread,
    NoRunDir {
        out: PathBuf,
    },
    Report(ReportError),
    NoStage {
        stage: &'static str,
    },
    Hgrm {
        path: PathBuf,
        source: HgrmError,
    },
    Json(serde_json::Error),
    /// An `--extra` that is not `name=path`.
    Extra {
        arg: String,
    },
    Chain(ChainError),
}

impl std::fmt::Display for JitterError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use JitterError as E;
        match self {
            E::Usage => write!(f, "--windows and --duration must be > 0"),
            E::Io { path, source } => write!(f, "{}: {source}", path.display()),
            E::Backdrive(e) => write!(f, "{e}"),
            E::NoCyclictest { exe, source } => write!(f, "{}: {source} (apt-get install -y rt-tests)", exe.display()),
            E::CyclictestStart(e) => write!(f, "cyclictest: {e}"),
            E::BackdriveStart { exe, source } => write!(f, "{}: {source}", exe.display()),
            E::CyclictestExit { code, stderr } => write!(f, "cyclictest exited with {code:?}: {}", stderr.trim()),
            E::CyclictestJson(e) => write!(f, "{e}"),
            E::NoCtThread => write!(f, "cyclictest json: no thread"),
            E::NoRunDir { out } => write!(f, "no run folder with report.json under {}", out.display()),
            E::Report(e) => write!(f, "{e}"),
            E::NoStage { stage } => write!(f, "report.json: no stage {stage}"),
            E::Hgrm { path, source } => write!(f, "{}: {source}", path.display()),
            E::Json(e) => write!(f, "{e}"),
            E::Extra { arg } => write!(f, "--extra {arg}: expected name=path"),
            E::Chain(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for JitterError {}

/// The `map_err` of an I/O error on `path`: [`JitterError::Io`].
pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JitterError + '_ {
    move |source| JitterError::Io { path: path.to_path_buf(), source }
}
