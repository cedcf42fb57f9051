//! `backdrive launch`: the whole run, from `launch.toml` to the report.

use crate::config_check::{effective_config, EffectiveConfigError, LaunchArgs};
use crate::control::ControlServer;
use crate::exit;
use crate::hotswap::{ExitVerdict, Swapper};
use crate::report::{self, RunInfo};
use crate::runfolder::{clean_stale_runs, RunFolder};
use crate::supervisor::{Pipeline, StopReason, START_ORDER};
use backdrive_config::{ClockMode, LaunchConfig, RtPolicy};
use backdrive_hostcheck::{check_host, HostCheckRequest};
use backdrive_types::StageId;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The CPUs and top priority the host check tests.
pub fn rt_request(cfg: &LaunchConfig) -> (Vec<usize>, i32) {
    let mut cpus: Vec<usize> = StageId::RT.iter().filter_map(|id| cfg.stages.get(*id).core).collect();
    cpus.sort_unstable();
    cpus.dedup();
    let prio = StageId::RT.iter().filter_map(|id| cfg.stages.get(*id).priority).max().unwrap_or(80);
    (cpus, prio)
}

/// `backdrive launch`: the run's exit code (its verdict; the run reports itself), or the
/// configuration's error before anything started.
pub fn launch(args: LaunchArgs) -> Result<i32, EffectiveConfigError> {
    let cfg = effective_config(&args)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(&cfg.pipeline.out_dir));
    let opts = RunOptions { out, config_label: args.config.display().to_string(), quiet: false, progress: false };
    let r = run_pipeline(cfg, &opts);
    if let (true, Some(dir)) = (args.plot, &r.run_dir) {
        // A figure that cannot be drawn does not change the run's verdict: it is said, and the
        // exit code stays the run's.
        match crate::latency_plot::plot_latency(dir, None, None) {
            Ok(p) => backdrive_rt::outln!("latency plot: {}", p.png.display()),
            Err(e) => backdrive_rt::elogln!("backdrive: no latency plot: {e}"),
        }
    }
    Ok(r.code)
}

/// A progress bar of a simulated-clock run, from the recorder's `trace.csv` (one row per
/// cycle), read incrementally by the launcher.
struct Progress {
    path: PathBuf,
    total: u64,
    offset: u64,
    rows: u64,
    last: Instant,
}

impl Progress {
    fn new(path: PathBuf, total: u64) -> Self {
        Progress { path, total: total.max(1), offset: 0, rows: 0, last: Instant::now() }
    }

    fn tick(&mut self, duration_s: f64) {
        use std::io::{Read, Seek, SeekFrom};
        if self.last.elapsed() < Duration::from_millis(250) {
            return;
        }
        self.last = Instant::now();
        let Ok(mut f) = std::fs::File::open(&self.path) else { return };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return;
        }
        let mut buf = Vec::new();
        if f.read_to_end(&mut buf).is_ok() {
            self.offset += buf.len() as u64;
            self.rows += buf.iter().filter(|&&b| b == b'\n').count() as u64;
        }
        let done = self.rows.saturating_sub(1).min(self.total);
        let frac = done as f64 / self.total as f64;
        let width = 40;
        let filled = (frac * width as f64) as usize;
        backdrive_rt::elog!(
            "\r[{}{}] {:5.1} %  {:.1} / {:.1} s simulated",
            "#".repeat(filled),
            ".".repeat(width - filled),
            100.0 * frac,
            frac * duration_s,
            duration_s
        );
    }
}

/// The bounds of the heartbeat supervision (`[supervision]`).
pub struct HangLimits {
    /// Real time: the longest a process may go without a cycle (hang_cycles × period).
    pub silent_ns: u64,
    /// Cycles of valid input without a sound estimate before the active estimator is killed.
    pub unsound_cycles: u64,
    /// Simulated clock: the longest the whole pipeline may go without progress.
    pub sim_progress_ns: Option<u64>,
}

impl HangLimits {
    pub fn of(cfg: &LaunchConfig) -> Self {
        let sv = &cfg.supervision;
        let sim = cfg.pipeline.clock == ClockMode::Sim;
        HangLimits {
            silent_ns: if sim { u64::MAX } else { sv.hang_cycles as u64 * cfg.period_ns() },
            unsound_cycles: sv.hang_cycles as u64,
            sim_progress_ns: sim.then(|| (sv.sim_progress_timeout_s * 1e9) as u64),
        }
    }
}

/// Supervision of a running pipeline: reaps children (an estimator's exit goes to the
/// swapper: swap, rollback or restart), watches their heartbeats (a hung or unsound process
/// is killed, then handled as a dead one), serves the control socket, samples the live view
/// for `backdrive monitor`, drives swaps, and stops on a signal, the end of the run or a fatal
/// exit.
#[allow(clippy::too_many_arguments)]
fn supervise_run(
    pipe: &mut Pipeline,
    swapper: &mut Option<Swapper>,
    server: Option<&ControlServer>,
    board: &mut Option<crate::status::LiveBoard>,
    until: Option<Instant>,
    wait_done: &[StageId],
    limits: &HangLimits,
    tick: &mut dyn FnMut(),
) -> StopReason {
    loop {
        tick();
        pipe.pump();
        for i in pipe.take_exits() {
            let verdict = match swapper.as_mut() {
                Some(sw) => sw.on_exit(pipe, i),
                None if pipe.procs[i].retiring => ExitVerdict::Handled,
                None => ExitVerdict::Fatal,
            };
            if let ExitVerdict::Fatal = verdict {
                let p = &pipe.procs[i];
                let (stage, pid, how) = (p.id, p.pid, p.describe());
                return if p.hung.is_some() {
                    StopReason::ChildHung { stage, pid, how }
                } else {
                    StopReason::ChildDied { stage, pid, how }
                };
            }
        }
        let now = backdrive_rt::clock::now_ns();
        let active = swapper.as_ref().map(|s| s.active_generation());
        let judged = limits
            .sim_progress_ns
            .and_then(|limit| pipe.check_progress(now, limit))
            .or_else(|| pipe.check_heartbeats(now, limits.silent_ns, limits.unsound_cycles, active));
        if let Some((i, why)) = judged {
            let p = &pipe.procs[i];
            backdrive_rt::elogln!("backdrive: {} (pid {}) {why}; killing it", p.stats_name(), p.pid);
            pipe.kill_hung(i, why);
        }
        if let Some(sw) = swapper.as_mut() {
            if let Some(srv) = server {
                for r in srv.poll() {
                    sw.request(r);
                }
            }
            sw.tick(pipe);
        }
        if let Some(b) = board.as_mut() {
            b.tick(pipe, swapper.as_ref());
        }
        if backdrive_rt::signals::stop_requested() {
            return StopReason::Signal(backdrive_rt::signals::last_signal());
        }
        if !wait_done.is_empty() && wait_done.iter().all(|s| pipe.done.contains(s)) {
            return StopReason::Finished;
        }
        if until.is_some_and(|u| Instant::now() >= u) {
            return StopReason::Finished;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// How [`run_pipeline`] reports.
pub struct RunOptions {
    /// Show a progress bar (simulated clock).
    pub progress: bool,
    /// Parent of the run folder.
    pub out: PathBuf,
    /// The config's name in the report.
    pub config_label: String,
    /// Print only a one-line summary instead of the host check and the report table.
    pub quiet: bool,
}

pub struct RunResult {
    pub code: i32,
    pub run_dir: Option<PathBuf>,
    pub report: Option<backdrive_report::Report>,
    /// The signal (SIGTERM, SIGINT, SIGHUP) that stopped the run before its end, if one did:
    /// the run stopped in order and reported, but it is not the whole run.
    pub stop_signal: Option<i32>,
}

impl RunResult {
    /// The run folder of a run that completed: exit 0 and not stopped by a signal. What a
    /// command made of runs (a scenario, a calibration, an identification) may build on.
    pub fn completed_dir(&self) -> Option<&std::path::Path> {
        self.run_dir.as_deref().filter(|_| self.code == exit::OK && self.stop_signal.is_none())
    }

    /// The exit code of a command whose run did not complete: the run's, or 128 + the signal
    /// for a run stopped by one (the shell's convention), or PIPELINE_FAILED.
    pub fn failed_code(&self) -> i32 {
        match (self.code, self.stop_signal) {
            (exit::OK, Some(sig)) => 128 + sig,
            (code, _) => exit::of_failed_run(code),
        }
    }
}

/// Runs the pipeline with a validated configuration and writes its run folder.
pub fn run_pipeline(cfg: LaunchConfig, opts: &RunOptions) -> RunResult {
    if cfg.pipeline.clock == ClockMode::Sim && cfg.pipeline.runner == backdrive_config::Runner::InProcess {
        return crate::inproc::run_in_process(cfg, opts);
    }
    let fail = |code| RunResult { code, run_dir: None, report: None, stop_signal: None };
    backdrive_rt::signals::install();
    let realtime = cfg.pipeline.clock == ClockMode::Realtime;
    let (cpus, prio) = rt_request(&cfg);
    let host = check_host(&HostCheckRequest { rt_cpus: &cpus, max_priority: prio });
    if realtime && !opts.quiet {
        backdrive_rt::elog!("{}", host.render());
    }
    if realtime && cfg.pipeline.rt_policy == RtPolicy::Strict {
        if host.preempt_rt != Some(true) {
            backdrive_rt::elogln!(
                "backdrive: rt_policy = \"strict\": refusing to start on a kernel without PREEMPT_RT ({})",
                host.uname
            );
            return fail(exit::REFUSED);
        }
        if let Some(f) = host.failures().next() {
            backdrive_rt::elogln!(
                "backdrive: rt_policy = \"strict\": refusing to start: [{}] {}: {} ({})",
                f.id,
                f.name,
                f.value,
                f.detail
            );
            return fail(exit::REFUSED);
        }
    }
    // Everything the run creates is private to this user (stages and iceoryx2 inherit it).
    let _umask = crate::runfolder::UmaskGuard::private();
    if let Err(e) = crate::runfolder::prepare_ipc_root(std::path::Path::new(&cfg.pipeline.ipc_root)) {
        backdrive_rt::elogln!("backdrive: {e}");
        return fail(exit::REFUSED);
    }
    for c in clean_stale_runs(std::path::Path::new(&cfg.pipeline.ipc_root)) {
        backdrive_rt::elogln!("backdrive: removed stale iceoryx2 resources of an earlier run: {c}");
    }
    for c in crate::runfolder::sweep_orphaned_shm(std::path::Path::new("/dev/shm")) {
        backdrive_rt::elogln!("backdrive: removed orphaned shared memory of an earlier run: {c}");
    }
    let out = &opts.out;
    let run = match RunFolder::create(&cfg, out) {
        Ok(r) => r,
        Err(e) => {
            backdrive_rt::elogln!("backdrive: cannot create the run folder under {}: {e}", out.display());
            return fail(exit::REFUSED);
        }
    };
    let _ = std::fs::write(run.dir.join("host.txt"), host.render());
    let _ =
        std::fs::write(run.dir.join("host.json"), serde_json::to_string_pretty(&host.to_json()).unwrap_or_default());
    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("backdrive"));
    let join_cpu = (cfg.pipeline.join_startup == backdrive_config::JoinStartup::Housekeeping
        && cfg.pipeline.clock == backdrive_config::ClockMode::Realtime)
        .then_some(cfg.stages.recorder.core)
        .flatten();
    let mut pipe = Pipeline::new().with_heartbeats(&format!("bd{}_", std::process::id())).with_join_cpu(join_cpu);
    let limits = HangLimits::of(&cfg);
    let mut swapper: Option<Swapper> = None;
    let mut failure = None;
    let mut t0_ns = 0u64;
    for id in START_ORDER {
        if let Err(e) = pipe.spawn(id, &exe, &run.dir, Duration::from_secs(30)) {
            failure = Some(e);
            break;
        }
    }
    let reason = if let Some(f) = &failure {
        backdrive_rt::elogln!("backdrive: {f}; stopping");
        StopReason::ChildDied { stage: StageId::Recorder, pid: 0, how: f.to_string() }
    } else {
        let period = cfg.period_ns();
        let t0 = backdrive_rt::clock::choose_epoch_ns(period, 50_000_000);
        t0_ns = t0;
        pipe.start(t0);
        if let (true, Some(core)) = (realtime, cfg.stages.recorder.core) {
            // The launcher's own work from here on (supervision, reports, and the forks of a
            // hot-swap or restart) stays on the housekeeping CPU, off the real-time core.
            pin_every_thread_to(core);
        }
        match Swapper::new(&cfg, &exe, &run.dir, t0) {
            Ok(s) => swapper = Some(s),
            Err(e) => backdrive_rt::elogln!("backdrive: warning: estimator hot-swap unavailable in this run: {e}"),
        }
        run.restrict_shm_modes();
        let server = match ControlServer::bind(&run.ipc_dir) {
            Ok(s) => Some(s),
            Err(e) => {
                backdrive_rt::elogln!(
                    "backdrive: warning: no control socket (`backdrive swap` will not reach this run): {e}"
                );
                None
            }
        };
        let mut board = server.as_ref().map(|s| crate::status::LiveBoard::new(&cfg, &run.dir, s.status()));
        let pids: serde_json::Map<String, serde_json::Value> =
            pipe.procs.iter().map(|p| (p.id.name().to_string(), p.pid.into())).collect();
        let _ =
            crate::runfolder::write_atomic(&run.dir.join("pids.json"), &serde_json::Value::Object(pids).to_string());
        let start = Instant::now();
        let mode = if realtime { "real time" } else { "simulated clock" };
        if !opts.quiet {
            backdrive_rt::elogln!(
                "backdrive: {} stages running ({mode}, {} µs period, {} s); run folder {}",
                pipe.procs.len(),
                cfg.pipeline.period_us,
                cfg.pipeline.duration_s,
                run.dir.display()
            );
        }
        let reason = if realtime {
            let until = Instant::now() + Duration::from_millis(50) + Duration::from_secs_f64(cfg.pipeline.duration_s);
            supervise_run(&mut pipe, &mut swapper, server.as_ref(), &mut board, Some(until), &[], &limits, &mut || {})
        } else {
            let mut bar = Progress::new(
                run.dir.join("trace.csv"),
                (cfg.pipeline.duration_s * 1e9 / cfg.period_ns() as f64) as u64,
            );
            let mut tick = || {
                if opts.progress {
                    bar.tick(cfg.pipeline.duration_s)
                }
            };
            // Finished when the plant ran its cycles and the recorder wrote the last of them
            // (it says DONE then): the stop never cuts the trace short, however slowly a
            // loaded machine drains the truth queue.
            let wait_done = [StageId::Plant, StageId::Recorder];
            let r = supervise_run(
                &mut pipe,
                &mut swapper,
                server.as_ref(),
                &mut board,
                None,
                &wait_done,
                &limits,
                &mut tick,
            );
            if opts.progress {
                backdrive_rt::elogln!();
            }
            r
        };
        if !realtime && reason == StopReason::Finished && !opts.quiet {
            let wall = start.elapsed().as_secs_f64();
            backdrive_rt::elogln!(
                "backdrive: simulated {} s in {wall:.2} s wall time ({:.2} simulated seconds per second)",
                cfg.pipeline.duration_s,
                cfg.pipeline.duration_s / wall
            );
        }
        reason
    };
    let settle = Duration::from_nanos(cfg.period_ns() * 20);
    pipe.stop(Duration::from_secs(3), settle);
    let (failure, stop_reason) = match &reason {
        StopReason::Finished => (None, "finished".to_string()),
        StopReason::Signal(s) => (None, format!("signal {s}")),
        StopReason::ChildDied { stage, pid, how } if *pid != 0 => {
            (Some(format!("{} (pid {pid}) died: {how}", stage.name())), format!("{} died", stage.name()))
        }
        StopReason::ChildDied { how, .. } => (Some(how.clone()), "start-up failed".to_string()),
        StopReason::ChildHung { stage, pid, how } => {
            (Some(format!("{} (pid {pid}) {how}; killed", stage.name())), format!("{} hung", stage.name()))
        }
    };
    // A stage that had to be SIGKILLed at the stop did not stop in order (the actuator-writer
    // may not have written its final zero): the run is not OK.
    let killed: Vec<String> = pipe
        .killed_at_stop()
        .map(|p| format!("{} (pid {}) ignored SIGTERM and was killed at the stop", p.stats_name(), p.pid))
        .collect();
    let failure = match (failure, killed.is_empty()) {
        (f, true) => f,
        (None, false) => Some(killed.join("; ")),
        (Some(f), false) => Some(format!("{f}; {}", killed.join("; "))),
    };
    let (mut swaps, restarts) = match swapper.as_mut() {
        Some(sw) => {
            sw.finish_all();
            (std::mem::take(&mut sw.swaps), std::mem::take(&mut sw.restarts))
        }
        None => (Vec::new(), Vec::new()),
    };
    drop(swapper);
    crate::hotswap::misses_from_trace(&run.dir, &mut swaps);
    let stats = report::load_stats(&run.dir);
    // The recorder writes its stats after the trace's last row: without them the trace may
    // end early (or mid-row), and the run is not OK.
    let recorder_started = pipe.procs.iter().any(|p| p.id == StageId::Recorder);
    let failure = if recorder_started && !stats.iter().any(|s| s.stage == StageId::Recorder.name()) {
        // (recorder::cadence: its rows reach the kernel every FLUSH_EVERY_NS of run time)
        let lost = format!(
            "the recorder wrote no stats (it did not finish): trace.csv, inputs.csv and run.mcap may end early, by \
             up to {} ms of run time before the last cycle it took, and without what was still queued for it",
            recorder::cadence::FLUSH_EVERY_NS / 1_000_000
        );
        Some(failure.map_or(lost.clone(), |f| format!("{f}; {lost}")))
    } else {
        failure
    };
    let info = RunInfo {
        period_ns: cfg.period_ns(),
        clock: cfg.pipeline.clock,
        duration_s: cfg.pipeline.duration_s,
        host: serde_json::from_value(host.to_json()).unwrap_or_default(),
        untuned: host.untuned() || stats.iter().any(|s| !s.rt.failures().is_empty()),
        failure: failure.clone(),
        stop_reason,
        config_file: &opts.config_label,
        restarts: restarts
            .iter()
            .map(|r| format!("generation {} (pid {}) {}", r.dead_generation, r.dead_pid, r.how))
            .collect(),
    };
    let mut rep = report::build(&info, &stats);
    rep.swaps = swaps;
    rep.restarts = restarts;
    rep.estimator_generations = report::estimator_generations(&run.dir);
    // The run's epoch T0 (CLOCK_MONOTONIC ns; cycle k is released at T0 + k·P): a fault's
    // instant maps to its cycle (bench faults).
    rep.t0_ns = t0_ns;
    let report_written =
        backdrive_rt::fsio::write_atomic(&run.dir.join("report.json"), rep.to_json_pretty().as_bytes());
    if let Err(e) = &report_written {
        backdrive_rt::elogln!("backdrive: cannot write {}: {e}", run.dir.join("report.json").display());
    }
    if opts.quiet {
        backdrive_rt::elogln!("backdrive: {}", rep.verdict);
    } else {
        backdrive_rt::out!("{}", report::render(&rep));
        backdrive_rt::outln!("run folder: {}", run.dir.display());
    }
    run.remove_ipc();
    let code = match (&reason, failure) {
        (_, Some(f)) => {
            backdrive_rt::elogln!("backdrive: pipeline stopped: {f}");
            if matches!(reason, StopReason::ChildDied { pid: 0, .. }) {
                exit::REFUSED
            } else {
                exit::PIPELINE_FAILED
            }
        }
        _ if report_written.is_err() => exit::PIPELINE_FAILED,
        _ => report::exit_code(&rep),
    };
    let stop_signal = match reason {
        StopReason::Signal(s) => Some(s),
        _ => None,
    };
    RunResult { code, run_dir: Some(run.dir.clone()), report: Some(rep), stop_signal }
}

/// Pins every thread of the launcher process to `core` (threads it creates later inherit it).
/// Best effort: a refused call leaves that thread where it was.
fn pin_every_thread_to(core: usize) {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return };
    for t in tasks.flatten() {
        let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<libc::pid_t>().ok()) else { continue };
        // SAFETY: a zeroed cpu_set_t with one CPU set, passed with its size, for a thread of
        // this process.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(core, &mut set);
            libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set);
        }
    }
}
