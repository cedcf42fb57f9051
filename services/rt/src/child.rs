//! The launcher ↔ stage-process protocol.
//!
//! The launcher writes the run folder (`launch.toml` as validated, `iceoryx2.toml` with the
//! run's prefix), then starts each stage as `backdrive stage <name> --run-dir DIR` with pipes
//! on stdin and stdout. The stage creates its ports, does its RT set-up, prints
//! `BACKDRIVE READY <json>` on stdout, and waits for `start <T0 ns>` on stdin; everything it
//! logs goes to stderr. On exit it writes `stats/<name>.json` and its `.hgrm` files.

use crate::config::LaunchConfig;
use crate::rtsetup::RtOutcome;
use crate::stats::StageStats;
use backdrive_types::StageId;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

pub const READY: &str = "BACKDRIVE READY";
pub const DONE: &str = "BACKDRIVE DONE";
pub const FAIL: &str = "BACKDRIVE FAIL";

/// Everything a stage process knows about its run.
pub struct RunContext {
    pub stage: StageId,
    pub run_dir: PathBuf,
    pub config: LaunchConfig,
    pub iceoryx2_toml: PathBuf,
}

impl RunContext {
    /// Reads the run folder written by the launcher.
    pub fn load(stage: StageId, run_dir: &Path) -> Result<RunContext, String> {
        let config = LaunchConfig::load(&run_dir.join("launch.toml")).map_err(|e| e.to_string())?;
        Ok(RunContext { stage, run_dir: run_dir.to_path_buf(), config, iceoryx2_toml: run_dir.join("iceoryx2.toml") })
    }

    /// Tells the launcher this process is set up.
    pub fn ready(&self, rt: &RtOutcome) {
        let line = serde_json::json!({"pid": std::process::id(), "rt": rt});
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{READY} {line}");
        let _ = out.flush();
    }

    /// Tells the launcher the stage finished its work by itself (sim: the plant ran its cycles).
    pub fn done(&self) {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{DONE}");
        let _ = out.flush();
    }

    /// Reports a start-up failure and exits with status 3.
    pub fn fail(&self, why: &str) -> ! {
        eprintln!("{}: {why}", self.stage.name());
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{FAIL} {why}");
        let _ = out.flush();
        std::process::exit(3);
    }

    /// Blocks until the launcher sends `start <T0 ns>`; `None` if it closed the pipe or a stop
    /// was requested.
    pub fn await_start(&self) -> Option<u64> {
        let stdin = std::io::stdin();
        let mut line = String::new();
        loop {
            line.clear();
            match stdin.lock().read_line(&mut line) {
                Ok(0) => return None,
                Ok(_) => {
                    if let Some(t) = line.trim().strip_prefix("start ") {
                        return t.parse().ok();
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {
                    if crate::signals::stop_requested() {
                        return None;
                    }
                }
                Err(_) => return None,
            }
        }
    }

    /// Writes `stats/<stage>.json` (called after the loop, never in it).
    pub fn write_stats(&self, stats: &StageStats, hgrm: &[(&str, &crate::histo::Histo)]) {
        let dir = self.run_dir.join("stats");
        let _ = std::fs::create_dir_all(&dir);
        let name = self.stage.name();
        if let Ok(s) = serde_json::to_string_pretty(stats) {
            let _ = std::fs::write(dir.join(format!("{name}.json")), s);
        }
        let hdir = self.run_dir.join("hgrm");
        let _ = std::fs::create_dir_all(&hdir);
        for (stem, h) in hgrm {
            let _ = std::fs::write(hdir.join(format!("{name}.{stem}.hgrm")), h.to_hgrm());
        }
    }
}

/// Process entry of a stage: installs the signal handlers, arranges to die with the launcher,
/// loads the run folder, and runs `f`.
pub fn start_stage(stage: StageId, run_dir: &Path, f: impl FnOnce(RunContext) -> std::convert::Infallible) -> ! {
    crate::signals::install();
    crate::signals::die_with_parent();
    let ctx = match RunContext::load(stage, run_dir) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{}: cannot load the run folder {}: {e}", stage.name(), run_dir.display());
            std::process::exit(2);
        }
    };
    match f(ctx) {}
}

/// `main` of a standalone stage binary: `<binary> --run-dir DIR`.
pub fn main_of(stage: StageId, f: impl FnOnce(RunContext) -> std::convert::Infallible) -> ! {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.iter().position(|a| a == "--run-dir").and_then(|i| args.get(i + 1));
    let Some(dir) = dir else {
        eprintln!("usage: {} --run-dir DIR   (normally started by `backdrive launch`)", stage.name());
        std::process::exit(2);
    };
    start_stage(stage, Path::new(dir), f)
}
