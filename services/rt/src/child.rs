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

use crate::rtsetup::RtOutcome;
use crate::stats::StageStats;
use backdrive_config::LaunchConfig;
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
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct StageArgs {
    /// The run folder the launcher prepared (launch.toml, iceoryx2.toml, stats/).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// The estimator generation this process publishes (hot-swaps and restarts count up).
    #[arg(long, default_value_t = FIRST_GENERATION, value_parser = clap::value_parser!(u32).range(1..))]
    pub generation: u32,
    /// Started by a hot-swap: take over the active estimator's state, run in shadow.
    #[arg(long)]
    pub shadow: bool,
    /// `key=value` overrides of the run's `launch.toml` (estimator keys only).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Joining a running real-time pipeline of epoch T0 (CLOCK_MONOTONIC ns): create each
    /// port in a cycle's connection slot (see `backdrive_rt::stage::JoinPace`).
    #[arg(long, value_name = "T0_NS")]
    pub join_epoch_ns: Option<u64>,
}

/// A standalone stage binary's command line: the stage arguments and nothing else (an
/// unknown argument is an error, not ignored).
#[derive(clap::Parser)]
#[command(about = "one backdrive stage process (normally started by `backdrive launch`)")]
struct StageCli {
    #[command(flatten)]
    args: StageArgs,
}

impl StageArgs {
    /// Parses a stage's arguments (`--run-dir DIR [--generation G] [--shadow] [--set K=V]…`,
    /// after the program name); unknown arguments are errors.
    pub fn parse_from(argv: impl IntoIterator<Item = String>) -> Result<StageArgs, clap::Error> {
        use clap::Parser;
        StageCli::try_parse_from(argv).map(|c| c.args)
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
        if let Some(t0) = self.join_epoch_ns {
            v.extend(["--join-epoch-ns".into(), t0.to_string()]);
        }
        v
    }
}

/// Why a stage cannot load its run folder ([`RunContext::load_args`]).
#[derive(Debug)]
pub enum LoadArgsError {
    /// `launch.toml` of the run folder could not be read.
    Read { path: PathBuf, error: std::io::Error },
    /// `launch.toml`, with the `--set` overrides, is not a valid configuration.
    Config(backdrive_config::ConfigError),
}

impl std::fmt::Display for LoadArgsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LoadArgsError::Read { path, error } => write!(f, "{}: {error}", path.display()),
            LoadArgsError::Config(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for LoadArgsError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LoadArgsError::Read { error, .. } => Some(error),
            LoadArgsError::Config(e) => Some(e),
        }
    }
}

impl From<backdrive_config::ConfigError> for LoadArgsError {
    fn from(e: backdrive_config::ConfigError) -> Self {
        LoadArgsError::Config(e)
    }
}

/// A standalone stage binary was started as `stage <name>` for another stage
/// ([`standalone_args`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WrongStageError {
    /// The stage this binary runs.
    pub this: StageId,
    /// The stage named on the command line (`None`: `stage` with no name).
    pub named: Option<String>,
}

impl std::fmt::Display for WrongStageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "this binary runs the {} stage, not {}", self.this.name(), self.named.as_deref().unwrap_or("(none)"))
    }
}

impl std::error::Error for WrongStageError {}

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
    /// The epoch of the running pipeline it joins (see [`StageArgs::join_epoch_ns`]).
    pub join_epoch_ns: Option<u64>,
}

impl RunContext {
    /// Reads the run folder written by the launcher, with the overrides of `args`.
    pub fn load_args(stage: StageId, args: &StageArgs) -> Result<RunContext, LoadArgsError> {
        let run_dir = &args.run_dir;
        let path = run_dir.join("launch.toml");
        let config = if args.sets.is_empty() {
            LaunchConfig::load(&path)?
        } else {
            let text =
                std::fs::read_to_string(&path).map_err(|error| LoadArgsError::Read { path: path.clone(), error })?;
            // the launcher's: `[swap] set` or a client's, checked as a user's before the start
            backdrive_config::with_overrides(
                &text,
                &args.sets,
                &path.display().to_string(),
                backdrive_config::SetOrigin::LaunchToml,
            )?
        };
        Ok(RunContext {
            stage,
            run_dir: run_dir.to_path_buf(),
            config,
            iceoryx2_toml: run_dir.join("iceoryx2.toml"),
            generation: args.generation,
            shadow: args.shadow,
            join_epoch_ns: args.join_epoch_ns,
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
            // no fsync: the stop's grace period must not wait for the disk (`write_replacing`)
            if let Err(e) = crate::fsio::write_replacing(&p, bytes) {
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

/// A standalone stage binary's arguments after the program name: the launcher starts every
/// stage binary as `<binary> stage <name> <stage args>` (the same words it gives its own
/// `backdrive`), so a leading `stage <name>` naming this stage is taken off; one naming
/// another stage is an error.
pub fn standalone_args(stage: StageId, mut args: Vec<String>) -> Result<Vec<String>, WrongStageError> {
    if args.first().map(String::as_str) == Some("stage") {
        match args.get(1) {
            Some(n) if n == stage.name() => {
                args.drain(..2);
            }
            other => return Err(WrongStageError { this: stage, named: other.cloned() }),
        }
    }
    Ok(args)
}

/// `main` of a standalone stage binary: `<binary> [stage <name>] --run-dir DIR …`.
pub fn main_of(stage: StageId, f: impl FnOnce(RunContext) -> std::convert::Infallible) -> ! {
    let args = match standalone_args(stage, std::env::args().skip(1).collect()) {
        Ok(a) => a,
        Err(e) => {
            crate::elogln!("{}: {e}", stage.name());
            std::process::exit(2);
        }
    };
    let argv = std::iter::once(stage.name().to_string()).chain(args);
    match StageArgs::parse_from(argv) {
        Ok(a) => start_stage(stage, &a, f),
        Err(e) => {
            // clap's own message and usage (help and version exit 0, errors 2)
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            std::process::exit(code);
        }
    }
}

#[cfg(test)]
mod args_tests {
    use super::*;

    fn words(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn stage_arguments_round_trip_and_unknown_ones_are_errors() {
        let a = StageArgs {
            run_dir: "/tmp/run".into(),
            generation: 3,
            shadow: true,
            sets: vec!["estimator.observer_gain_per_s=60".into()],
            join_epoch_ns: Some(123_456_789),
        };
        let argv = std::iter::once("estimator".to_string()).chain(a.to_args());
        assert_eq!(StageArgs::parse_from(argv).unwrap(), a);
        let defaults = StageArgs::parse_from(words("x --run-dir /r")).unwrap();
        assert_eq!((defaults.generation, defaults.shadow, defaults.sets.len()), (FIRST_GENERATION, false, 0));
        for bad in ["x", "x --run-dir /r --bogus", "x --run-dir /r stray", "x --run-dir /r --generation 0"] {
            assert!(StageArgs::parse_from(words(bad)).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_standalone_binary_takes_its_own_stage_word_only() {
        let est = StageId::Estimator;
        assert_eq!(standalone_args(est, words("stage estimator --run-dir /r")).unwrap(), words("--run-dir /r"));
        assert_eq!(standalone_args(est, words("--run-dir /r")).unwrap(), words("--run-dir /r"));
        let e = standalone_args(est, words("stage controller --run-dir /r")).unwrap_err();
        assert_eq!(e, WrongStageError { this: est, named: Some("controller".into()) });
        assert_eq!(e.to_string(), "this binary runs the estimator stage, not controller");
    }
}
