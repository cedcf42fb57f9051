//! A simulated-clock run through the in-process runner (`pipeline.runner = "in-process"`,
//! `backdrive launch --sim --in-process`): the run folder, `trace.csv` (the runner), the
//! stages' stats and the report, as a multi-process run writes them.
//!
//! SIGTERM, SIGINT and SIGHUP stop it in order, as they stop the multi-process launcher
//! ([`backdrive_rt::signals`]; the runner polls the flag every cycle): the report's stop reason
//! is `signal <n>`, its verdict and exit code those of the cycles run, as the launcher's.

use crate::launch::{RunOptions, RunResult};
use crate::report::{self, RunInfo};
use backdrive_config::LaunchConfig;
use backdrive_hostcheck::{check_host, HostCheckRequest};
use std::path::{Path, PathBuf};

/// Creates `out/<UTC stamp>-<pid>[-n]` (a new folder: in-process runs can start within the
/// same second) with `stats/` and the effective `launch.toml`.
fn create_run_dir(cfg: &LaunchConfig, out: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(out)?;
    let base = format!("{}-{}", crate::runfolder::utc_stamp(), std::process::id());
    let mut n = 1;
    let dir = loop {
        let name = if n == 1 { base.clone() } else { format!("{base}-{n}") };
        let d = out.join(name);
        match std::fs::create_dir(&d) {
            Ok(()) => break d,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
            Err(e) => return Err(e),
        }
    };
    std::fs::create_dir_all(dir.join("stats"))?;
    std::fs::write(dir.join("launch.toml"), cfg.to_toml())?;
    Ok(dir)
}

/// Runs `cfg` in process and writes its run folder; prints the simulated seconds per second.
pub fn run_in_process(cfg: LaunchConfig, opts: &RunOptions) -> RunResult {
    backdrive_rt::signals::install();
    let dir = match create_run_dir(&cfg, &opts.out) {
        Ok(d) => d,
        Err(e) => {
            backdrive_rt::elogln!("backdrive: cannot create the run folder under {}: {e}", opts.out.display());
            return RunResult { code: crate::exit::REFUSED, run_dir: None, report: None, stop_signal: None };
        }
    };
    let (cpus, prio) = crate::launch::rt_request(&cfg);
    let host = check_host(&HostCheckRequest { rt_cpus: &cpus, max_priority: prio });
    if !opts.quiet {
        backdrive_rt::elogln!(
            "backdrive: in process (simulated clock, {} µs period, {} s); run folder {}",
            cfg.pipeline.period_us,
            cfg.pipeline.duration_s,
            dir.display()
        );
    }
    let (stats, failure, stop_signal) = match backdrive_runner::run(&cfg, &dir) {
        Ok(r) => {
            let simulated_s = r.cycles as f64 * cfg.period_ns() as f64 * 1e-9;
            if let Some(sig) = r.stop_signal {
                backdrive_rt::elogln!(
                    "backdrive: signal {sig}: stopped after {} cycles ({simulated_s:.3} s simulated)",
                    r.cycles
                );
            }
            backdrive_rt::elogln!(
                "backdrive: simulated {simulated_s:.3} s in {:.3} s wall time ({:.0} simulated seconds per second, in process)",
                r.wall_s,
                r.sim_s_per_s
            );
            (r.stats, None, r.stop_signal)
        }
        Err(e) => (Vec::new(), Some(e.to_string()), None),
    };
    for s in &stats {
        if let Ok(text) = serde_json::to_string_pretty(s) {
            let p = dir.join("stats").join(format!("{}.json", s.stage));
            if let Err(e) = backdrive_rt::fsio::write_atomic(&p, text.as_bytes()) {
                backdrive_rt::elogln!("backdrive: cannot write {}: {e}", p.display());
            }
        }
    }
    let info = RunInfo {
        period_ns: cfg.period_ns(),
        clock: cfg.pipeline.clock,
        duration_s: cfg.pipeline.duration_s,
        host: serde_json::from_value(host.to_json()).unwrap_or_default(),
        untuned: host.untuned(),
        failure: failure.clone(),
        // as the multi-process launcher words it (`StopReason::Signal`)
        stop_reason: match (&failure, stop_signal) {
            (Some(_), _) => "in-process run failed".into(),
            (None, Some(sig)) => format!("signal {sig}"),
            (None, None) => "finished".into(),
        },
        config_file: &opts.config_label,
        restarts: Vec::new(),
    };
    let rep = report::build(&info, &stats);
    let written = backdrive_rt::fsio::write_atomic(&dir.join("report.json"), rep.to_json_pretty().as_bytes());
    if let Err(e) = &written {
        backdrive_rt::elogln!("backdrive: cannot write {}: {e}", dir.join("report.json").display());
    }
    if opts.quiet {
        backdrive_rt::elogln!("backdrive: {}", rep.verdict);
    } else {
        backdrive_rt::out!("{}", report::render(&rep));
        backdrive_rt::outln!("run folder: {}", dir.display());
    }
    let code = match failure {
        Some(f) => {
            backdrive_rt::elogln!("backdrive: in-process run stopped: {f}");
            crate::exit::PIPELINE_FAILED
        }
        None if written.is_err() => crate::exit::PIPELINE_FAILED,
        None => report::exit_code(&rep),
    };
    RunResult { code, run_dir: Some(dir), report: Some(rep), stop_signal }
}
