//! `backdrive`: launch the pipeline, check the host, or run one stage (internal).

#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

use backdrive_types::StageId;
use clap::{Parser, Subcommand};
use launcher::control::SwapError;
use launcher::error::LaunchError;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "backdrive", version, about = "Real-time control pipeline for backdrivable robot joints")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Launch the pipeline and print its jitter report.
    Launch {
        /// Launch configuration.
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
        /// Run length in seconds (overrides pipeline.duration_s).
        #[arg(long)]
        duration: Option<f64>,
        /// Folder for the run folder (default: pipeline.out_dir, "runs").
        #[arg(long)]
        out: Option<PathBuf>,
        /// Simulated clock: the plant drives time; deterministic.
        #[arg(long)]
        sim: bool,
        /// With the simulated clock: run the same stages and plant in this one process, in
        /// the same lock-step, without IPC (`pipeline.runner = "in-process"`): the same
        /// trace.csv, much faster.
        #[arg(long)]
        in_process: bool,
        /// No run.mcap (`pipeline.mcap = false`): for sweeps; trace.csv and inputs.csv are
        /// still written.
        #[arg(long)]
        no_mcap: bool,
        /// At the end, draw the run's latency percentiles to RUN/latency.png (as `backdrive
        /// plot latency RUN`).
        #[arg(long)]
        plot: bool,
    },
    /// Figures of a finished run.
    Plot {
        #[command(subcommand)]
        what: PlotWhat,
    },
    /// Run one of the papers' experiments through the pipeline on the simulated clock.
    Scenario {
        /// a1-step, a2-triangle, a3-inertia, a4-blow.
        name: String,
        /// Base configuration.
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
        /// Output folder: writes OUT/<name>/<variant>.csv, summary.json and a PNG.
        #[arg(long, default_value = "scenarios")]
        out: PathBuf,
        /// No friction, noise, quantisation or sensor imperfections.
        #[arg(long)]
        ideal: bool,
        /// Also run the variants on the real-time pipeline (real processes, real clock, the
        /// loopback plant) and print its figures beside the simulated run's; writes
        /// OUT/<name>-realtime/summary.json.
        #[arg(long)]
        realtime: bool,
        /// Run through the real processes on the simulated clock instead of the in-process
        /// runner (`pipeline.runner = "processes"`).
        #[arg(long)]
        processes: bool,
    },
    /// Calibration procedures run through the pipeline.
    Calibrate {
        #[command(subcommand)]
        what: Calibration,
    },
    /// Identification procedures run through the pipeline.
    Identify {
        #[command(subcommand)]
        what: Identification,
    },
    /// Hot-swap a process of a running `backdrive launch` (make-before-break, bumpless);
    /// prints the outcome; exits non-zero if it was rolled back.
    Swap {
        /// The stage to replace: `estimator`.
        stage: String,
        /// The new binary (a `backdrive` or a standalone `estimator` build); default: the
        /// running launcher's own. The launcher starts only a regular executable file owned by
        /// root or its own user, not group- or world-writable, in a folder that is not either.
        #[arg(long)]
        bin: Option<PathBuf>,
        /// A changed estimator parameter, e.g. `--set estimator.observer_gain_per_s=60`
        /// (`estimator.*` only; not `stages.*` nor the fault-injection hooks).
        #[arg(long = "set")]
        sets: Vec<String>,
        /// The launcher's control socket; default: the one running launcher under
        /// `pipeline.ipc_root` of `--config`.
        #[arg(long)]
        socket: Option<PathBuf>,
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
        /// Replay this run folder through the candidate (its `--set`) first and refuse the
        /// swap when the commands leave the replay's tolerance.
        #[arg(long)]
        preflight: Option<PathBuf>,
        /// The preflight replay's tolerance (default: `backdrive replay`'s).
        #[arg(long)]
        tolerance: Option<f64>,
    },
    /// Replay a recorded run's estimator inputs through this build's estimator (in process),
    /// then the controller on the replayed estimates; writes RUN/replay/<UTC time>.json and a
    /// PNG. Exit 0 completed, 1 the commands differ by more than --tolerance, 2 bad arguments.
    Replay {
        /// The run folder.
        run: PathBuf,
        /// A changed estimator parameter, e.g. `--set estimator.observer_gain_per_s=60`.
        #[arg(long = "set")]
        sets: Vec<String>,
        /// The largest command difference (Nm, or V for joint B) accepted (default 1e-3).
        #[arg(long)]
        tolerance: Option<f64>,
        /// Another build's `backdrive` (or estimator) binary, run as the estimator process on
        /// the simulated clock and fed the recording (needs run.mcap); a build of another
        /// sample layout is refused (exit 2).
        #[arg(long)]
        bin: Option<PathBuf>,
    },
    /// Watch a running `backdrive launch` (read-only terminal UI; `q` quits): per stage its
    /// pid, core, priority, cycles, wake-up p50/p99/max over the last second and since start,
    /// misses and stale inputs; the plant's observed misses and watchdog trips; the estimator
    /// generation and any swap in progress; trends of joint angle and motor torque.
    Monitor {
        /// The launcher's control socket; default: the one running launcher under
        /// `pipeline.ipc_root` of `--config`.
        #[arg(long)]
        socket: Option<PathBuf>,
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
        /// Headless: print this many frames as text (one per interval) and exit, without a
        /// terminal UI.
        #[arg(long)]
        frames: Option<u32>,
        /// Poll (and redraw) interval, ms.
        #[arg(long, default_value_t = 250, value_parser = clap::value_parser!(u64).range(20..=60_000))]
        interval_ms: u64,
        /// Size of a headless frame (columns x rows).
        #[arg(long, default_value_t = 150)]
        width: u16,
        #[arg(long, default_value_t = 32)]
        height: u16,
    },
    /// Print the PREEMPT_RT host checklist.
    CheckHost {
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
    },
    /// Run one stage process (started by `launch`).
    #[command(hide = true)]
    Stage {
        name: String,
        #[command(flatten)]
        args: backdrive_rt::child::StageArgs,
    },
}

#[derive(Subcommand)]
enum PlotWhat {
    /// Every stage's wake-up latency, response time and the end-to-end latency as percentile
    /// plots (x: percentile on a log(1/(1-p)) axis, y: µs), from RUN/hgrm/*.hgrm; cyclictest's
    /// distribution on the wake-up axes when its JSON is there (bench/jitter) or given.
    Latency {
        /// The run folder (runs/<id>).
        run: PathBuf,
        /// The PNG to write (default: RUN/latency.png).
        #[arg(long)]
        out: Option<PathBuf>,
        /// cyclictest's `--json` output (default: cyclictest.json in RUN or its two parents).
        #[arg(long)]
        cyclictest: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum Calibration {
    /// Paper 001 IV.B: known torques in both directions on the optical sensor; least-squares
    /// τ = a·e + b (eq. 11), written for the estimator (`joint_b.torque_calibration`).
    TorqueSensor {
        #[arg(long, default_value = "configs/joint-b.toml")]
        config: PathBuf,
        #[arg(long, default_value = "calibration/torque-sensor-joint-b.cal")]
        out: PathBuf,
        /// Largest known torque (Nm).
        #[arg(long, default_value_t = 2.0)]
        max_nm: f64,
        /// Time per torque level (s).
        #[arg(long, default_value_t = 0.5)]
        dwell_s: f64,
        /// Run through the real processes on the simulated clock instead of the in-process
        /// runner (`pipeline.runner = "processes"`).
        #[arg(long)]
        processes: bool,
    },
    /// Paper 000 II.E Exp. 2: a slow joint-angle sweep; writes the angle-dependent torque
    /// offset map the estimator loads (`estimator.offset_map`).
    TorqueOffset {
        #[arg(long, default_value = "launch.toml")]
        config: PathBuf,
        /// The map file to write.
        #[arg(long, default_value = "calibration/torque-offset.map")]
        out: PathBuf,
        /// Sweep length (s): one triangle period, both directions.
        #[arg(long, default_value_t = 40.0)]
        sweep_s: f64,
        /// Link amplitude of the sweep (rad).
        #[arg(long, default_value_t = 1.2)]
        amplitude_rad: f64,
        /// Run through the real processes on the simulated clock instead of the in-process
        /// runner (`pipeline.runner = "processes"`).
        #[arg(long)]
        processes: bool,
    },
}

#[derive(Subcommand)]
enum Identification {
    /// Paper 001 IV.A: the duty sweep on the joint-B plant; fits e_M = E_c sgn(ω) + E_v ω
    /// (eq. 4) and writes the feed-forward model (`joint_b.friction_model`) and a plot.
    Friction {
        #[arg(long, default_value = "configs/joint-b.toml")]
        config: PathBuf,
        #[arg(long, default_value = "calibration/friction-joint-b.model")]
        out: PathBuf,
        /// Time per duty step (s); the paper recorded 2 s per step.
        #[arg(long, default_value_t = 0.1)]
        dwell_s: f64,
        #[arg(long, default_value_t = 64.0)]
        max_duty_pct: f64,
        /// Run through the real processes on the simulated clock instead of the in-process
        /// runner (`pipeline.runner = "processes"`).
        #[arg(long)]
        processes: bool,
    },
}

fn load(config: &std::path::Path) -> Result<backdrive_config::LaunchConfig, LaunchError> {
    Ok(backdrive_config::LaunchConfig::load(config)?)
}

/// The config of a scenario, calibration or identification: the in-process runner unless
/// `--processes`.
fn load_sim(config: &std::path::Path, processes: bool) -> Result<backdrive_config::LaunchConfig, LaunchError> {
    let mut cfg = load(config)?;
    cfg.pipeline.runner =
        if processes { backdrive_config::Runner::Processes } else { backdrive_config::Runner::InProcess };
    Ok(cfg)
}

/// A calibration's or identification's config: as [`load_sim`], without `run.mcap` (their
/// product is a model file fitted from `trace.csv`; the MCAP writer would cost more than the
/// loop).
fn load_fit(config: &std::path::Path, processes: bool) -> Result<backdrive_config::LaunchConfig, LaunchError> {
    let mut cfg = load_sim(config, processes)?;
    cfg.pipeline.mcap = false;
    Ok(cfg)
}

/// `backdrive swap`: exit 0 swapped, 1 rolled back; errors: 2 bad arguments, 3 no running
/// launcher.
fn swap(
    stage: String,
    bin: Option<PathBuf>,
    sets: Vec<String>,
    socket: Option<PathBuf>,
    config: &std::path::Path,
) -> Result<i32, SwapError> {
    use launcher::control;
    if stage != "estimator" {
        return Err(SwapError::NotSwappable { stage });
    }
    let bin = bin.map(|b| b.canonicalize().map_err(|source| SwapError::Bin { bin: b, source })).transpose()?;
    let cfg = backdrive_config::LaunchConfig::load(config).unwrap_or_default();
    let socket = match socket {
        Some(s) => s,
        None => {
            let root = std::path::Path::new(&cfg.pipeline.ipc_root);
            let mut found = control::find_sockets(root);
            match found.len() {
                1 => found.remove(0),
                0 => return Err(SwapError::NoLauncher { root: root.to_path_buf() }),
                _ => return Err(SwapError::SeveralLaunchers { sockets: found }),
            }
        }
    };
    let req = control::ControlRequest::Swap { stage, bin, set: sets };
    let timeout = std::time::Duration::from_secs_f64(cfg.swap.timeout_s * 4.0 + 30.0);
    let v = control::call(&socket, &req, timeout).map_err(SwapError::Call)?;
    // The answer: the swap's record, or the control socket's refusal of the request before
    // any swap began (`ok`, `reason`: busy, too large, permission denied).
    #[derive(serde::Deserialize)]
    struct Refusal {
        ok: bool,
        reason: Option<String>,
    }
    let (line, ok) = match serde_json::from_value::<launcher::hotswap::SwapRecord>(v.clone()) {
        Ok(rec) => (launcher::report::swap_line(&rec), rec.ok),
        Err(e) => match serde_json::from_value::<Refusal>(v.clone()) {
            Ok(r) => (format!("refused: {}", r.reason.as_deref().unwrap_or("?")), r.ok),
            Err(_) => (format!("bad answer from the launcher: {e}"), false),
        },
    };
    backdrive_rt::outln!("{line}");
    backdrive_rt::outln!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    Ok(if ok { launcher::exit::OK } else { launcher::exit::PIPELINE_FAILED })
}

/// Runs the command: its exit code, or its error (printed and mapped to its code by `main`).
fn run(cmd: Cmd) -> Result<i32, LaunchError> {
    const OK: i32 = launcher::exit::OK;
    Ok(match cmd {
        Cmd::Launch { config, duration, out, sim, in_process, no_mcap, plot } => {
            // The offset map, calibration and friction model are part of the configuration.
            backdrive_config::set_file_check(estimator::check_files);
            launcher::launch::launch(launcher::config_check::LaunchArgs {
                config,
                duration_s: duration,
                out,
                sim,
                in_process,
                no_mcap,
                plot,
            })?
        }
        Cmd::Plot { what: PlotWhat::Latency { run, out, cyclictest } } => {
            let p = launcher::latency_plot::plot_latency(&run, out.as_deref(), cyclictest.as_deref())?;
            backdrive_rt::outln!("{}", p.png.display());
            OK
        }
        Cmd::Scenario { name, config, out, ideal, realtime, processes } => {
            launcher::scenario::run(&name, &load_sim(&config, processes)?, &out, ideal, realtime)?;
            OK
        }
        Cmd::Calibrate { what: Calibration::TorqueOffset { config, out, sweep_s, amplitude_rad, processes } } => {
            launcher::calibrate::torque_offset(&load_fit(&config, processes)?, &out, sweep_s, amplitude_rad)?;
            OK
        }
        Cmd::Calibrate { what: Calibration::TorqueSensor { config, out, max_nm, dwell_s, processes } } => {
            launcher::identify::torque_sensor(&load_fit(&config, processes)?, &out, max_nm, dwell_s)?;
            OK
        }
        Cmd::Identify { what: Identification::Friction { config, out, dwell_s, max_duty_pct, processes } } => {
            let ident = backdrive_config::IdentifyConfig { dwell_s, max_duty_pct, ..Default::default() };
            launcher::identify::friction(&load_fit(&config, processes)?, &out, ident)?;
            OK
        }
        Cmd::Swap { stage, bin, sets, socket, config, preflight, tolerance } => {
            // A user's --set: refused here (exit 2) before a preflight or the launcher sees it.
            backdrive_config::check_sets(&sets, backdrive_config::SetOrigin::User).map_err(|e| {
                backdrive_config::ConfigError {
                    file: "--set".into(),
                    line: None,
                    key: e.key().into(),
                    message: e.reason().into(),
                }
            })?;
            if let Some(run) = preflight {
                if bin.is_some() {
                    backdrive_rt::elogln!(
                        "backdrive swap: warning: the preflight replays this build's estimator with the --set \
                         changes, not --bin's"
                    );
                }
                let (r, code) = launcher::replay::run(&run, &sets, tolerance, None).map_err(LaunchError::Replay)?;
                if code != OK {
                    return Err(LaunchError::PreflightRefused {
                        run,
                        max_abs_command: r.max_abs_command,
                        tolerance: r.tolerance,
                    });
                }
            }
            swap(stage, bin, sets, socket, &config)?
        }
        Cmd::Replay { run, sets, tolerance, bin } => {
            launcher::replay::run(&run, &sets, tolerance, bin.as_deref()).map_err(LaunchError::Replay)?.1
        }
        Cmd::Monitor { socket, config, frames, interval_ms, width, height } => {
            let cfg = backdrive_config::LaunchConfig::load(&config).unwrap_or_default();
            let socket = launcher::monitor::pick_socket(socket, std::path::Path::new(&cfg.pipeline.ipc_root))?;
            let interval = std::time::Duration::from_millis(interval_ms);
            launcher::monitor::run(&launcher::monitor::MonitorArgs {
                socket,
                frames,
                interval,
                size: (width, height),
            })?;
            OK
        }
        Cmd::CheckHost { config } => {
            // A broken config still gets the checklist, for all CPUs (a warning, not an error).
            let (cpus, prio) = match backdrive_config::LaunchConfig::load(&config) {
                Ok(c) => launcher::launch::rt_request(&c),
                Err(e) => {
                    backdrive_rt::elogln!("backdrive: {e}; checking all CPUs at priority 80");
                    (Vec::new(), 80)
                }
            };
            let r = backdrive_hostcheck::check_host(&backdrive_hostcheck::HostCheckRequest {
                rt_cpus: &cpus,
                max_priority: prio,
            });
            backdrive_rt::out!("{}", r.render());
            OK
        }
        Cmd::Stage { name, args } => {
            let Some(id) = StageId::from_name(&name) else {
                return Err(LaunchError::UnknownStage { name });
            };
            let run: fn(backdrive_rt::child::RunContext) -> std::convert::Infallible = match id {
                StageId::Plant => backdrive_ethercat::process::run,
                StageId::SensorReader => sensor_reader::run,
                StageId::Estimator => estimator::run,
                StageId::Controller => controller::run,
                StageId::ActuatorWriter => actuator_writer::run,
                StageId::Recorder => recorder::run,
            };
            backdrive_rt::child::start_stage(id, &args, run)
        }
    })
}

fn main() {
    let cli = Cli::parse();
    if !matches!(cli.cmd, Cmd::Stage { .. }) {
        // Only the stage processes need the locked O(1) pool; the launcher's own work
        // (reports, traces, plots) uses the system allocator.
        backdrive_rt::alloc::use_system_allocator();
    }
    // The one place a command's error is printed and mapped to its exit code.
    let code = run(cli.cmd).unwrap_or_else(|e| {
        backdrive_rt::elogln!("{e}");
        e.exit_code()
    });
    std::process::exit(code);
}
