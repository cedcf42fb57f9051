//! The launcher ↔ stage-process protocol.
//!
//! The launcher writes the run folder (`launch.toml` as validated, `iceoryx2.toml` with the
//! run's prefix), then starts each stage as `backdrive stage <name> --run-dir DIR` with pipes
//! on stdin and stdout. The stage creates its ports, does its RT set-up, prints
//! `BACKDRIVE READY <json>` on stdout, and waits for `start <T0 ns>` on stdin; everything it
//! logs goes to stderr. On exit it writes `stats/<name>.json` and its `.hgrm` files.
//!
//! Command line of a stage (the `backdrive` binary and a standalone stage binary alike, so a
//! hot-swap may start either): `<bin> stage <name> --run-dir DIR [--generation G] [--shadow]
//! [--set KEY=VALUE]…`. A stage with a generation other than the run's first writes its
//! stats as `stats/<name>.g<G>.json`.

use crate::config::LaunchConfig;
use crate::rtsetup::RtOutcome;
use crate::stats::StageStats;
use backdrive_types::StageId;
use std::io::{BufRead, Write};
use std::path::PathBuf;

pub const READY: &str = "BACKDRIVE READY";
pub const DONE: &str = "BACKDRIVE DONE";
pub const FAIL: &str = "BACKDRIVE FAIL";

/// The first generation of a run's estimator (a hot-swap or restart starts the next one).
pub const FIRST_GENERATION: u32 = 1;

/// `estimator` or `estimator.g3`: the name of a process's stats and heartbeat files.
pub fn stats_name(stage: StageId, generation: u32) -> String {
    if generation == FIRST_GENERATION {
        stage.name().to_string()
    } else {
        format!("{}.g{generation}", stage.name())
    }
}

/// A stage process's command-line arguments.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageArgs {
    pub run_dir: PathBuf,
    pub generation: u32,
    /// Started by a hot-swap: take over the active estimator's state, run in shadow.
    pub shadow: bool,
    /// `key=value` overrides of the run's `launch.toml` (estimator keys only).
    pub sets: Vec<String>,
}

impl StageArgs {
    /// Parses `--run-dir DIR [--generation G] [--shadow] [--set K=V]…` (other words ignored).
    pub fn parse(args: &[String]) -> Result<StageArgs, String> {
        let mut a =
            StageArgs { run_dir: PathBuf::new(), generation: FIRST_GENERATION, shadow: false, sets: Vec::new() };
        let mut it = args.iter();
        let mut have_dir = false;
        while let Some(w) = it.next() {
            match w.as_str() {
                "--run-dir" => {
                    a.run_dir = PathBuf::from(it.next().ok_or("--run-dir needs a folder")?);
                    have_dir = true;
                }
                "--generation" => {
                    a.generation = it
                        .next()
                        .and_then(|g| g.parse().ok())
                        .filter(|g| *g >= 1)
                        .ok_or("--generation needs a number ≥ 1")?
                }
                "--shadow" => a.shadow = true,
                "--set" => a.sets.push(it.next().ok_or("--set needs key=value")?.clone()),
                _ => {}
            }
        }
        if !have_dir {
            return Err("--run-dir DIR is required".into());
        }
        Ok(a)
    }

    /// The arguments as given to a stage binary (after `stage <name>`).
    pub fn to_args(&self) -> Vec<String> {
        let mut v = vec!["--run-dir".into(), self.run_dir.display().to_string()];
        v.extend(["--generation".into(), self.generation.to_string()]);
        if self.shadow {
            v.push("--shadow".into());
        }
        for s in &self.sets {
            v.extend(["--set".into(), s.clone()]);
        }
        v
    }
}

/// Everything a stage process knows about its run.
pub struct RunContext {
    pub stage: StageId,
    pub run_dir: PathBuf,
    pub config: LaunchConfig,
    pub iceoryx2_toml: PathBuf,
    /// The estimator generation this process publishes (1 for every other stage).
    pub generation: u32,
    /// Started by a hot-swap (see [`StageArgs::shadow`]).
    pub shadow: bool,
}

impl RunContext {
    /// Reads the run folder written by the launcher, with the overrides of `args`.
    pub fn load_args(stage: StageId, args: &StageArgs) -> Result<RunContext, String> {
        let run_dir = &args.run_dir;
        let path = run_dir.join("launch.toml");
        let config = if args.sets.is_empty() {
            LaunchConfig::load(&path).map_err(|e| e.to_string())?
        } else {
            let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            crate::config::with_overrides(&text, &args.sets, &path.display().to_string()).map_err(|e| e.to_string())?
        };
        Ok(RunContext {
            stage,
            run_dir: run_dir.to_path_buf(),
            config,
            iceoryx2_toml: run_dir.join("iceoryx2.toml"),
            generation: args.generation,
            shadow: args.shadow,
        })
    }

    /// `estimator` or `estimator.g3`: the name of this process's stats files.
    pub fn stats_name(&self) -> String {
        stats_name(self.stage, self.generation)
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
        crate::elogln!("{}: {why}", self.stage.name());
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
        let name = self.stats_name();
        // A failed write is reported (the launcher then finds the stats missing and says so).
        let write = |p: std::path::PathBuf, bytes: &[u8]| {
            if let Err(e) = crate::fsio::write_atomic(&p, bytes) {
                crate::elogln!("{}: cannot write {}: {e}", self.stage.name(), p.display());
            }
        };
        if let Ok(s) = serde_json::to_string_pretty(stats) {
            write(dir.join(format!("{name}.json")), s.as_bytes());
        }
        let hdir = self.run_dir.join("hgrm");
        let _ = std::fs::create_dir_all(&hdir);
        for (stem, h) in hgrm {
            write(hdir.join(format!("{name}.{stem}.hgrm")), h.to_hgrm().as_bytes());
        }
    }
}

/// Process entry of a stage: installs the signal handlers, arranges to die with the launcher,
/// loads the run folder, and runs `f`.
pub fn start_stage(stage: StageId, args: &StageArgs, f: impl FnOnce(RunContext) -> std::convert::Infallible) -> ! {
    crate::signals::install();
    crate::signals::die_with_parent();
    let ctx = match RunContext::load_args(stage, args) {
        Ok(c) => c,
        Err(e) => {
            crate::elogln!("{}: cannot load the run folder {}: {e}", stage.name(), args.run_dir.display());
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{FAIL} {e}");
            let _ = out.flush();
            std::process::exit(2);
        }
    };
    match f(ctx) {}
}

/// `main` of a standalone stage binary: `<binary> --run-dir DIR`.
pub fn main_of(stage: StageId, f: impl FnOnce(RunContext) -> std::convert::Infallible) -> ! {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match StageArgs::parse(&args) {
        Ok(a) => start_stage(stage, &a, f),
        Err(e) => {
            crate::elogln!(
                "{}: {e}\nusage: {} [stage {}] --run-dir DIR [--generation G] [--shadow] [--set KEY=VALUE]…   \
                 (normally started by `backdrive launch`)",
                stage.name(),
                stage.name(),
                stage.name()
            );
            std::process::exit(2);
        }
    }
}
