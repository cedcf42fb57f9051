//! `backdrive`: launch the pipeline, check the host, or run one stage (internal).

#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

use backdrive_types::StageId;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "backdrive",
    version,
    about = "Real-time control pipeline for backdrivable robot joints"
)]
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
        #[arg(long)]
        run_dir: PathBuf,
    },
}

fn main() {
    let cli = Cli::parse();
    let code = match cli.cmd {
        Cmd::Launch {
            config,
            duration,
            out,
            sim,
        } => launcher::launch::launch(launcher::launch::LaunchArgs {
            config,
            duration_s: duration,
            out,
            sim,
        }),
        Cmd::CheckHost { config } => {
            let (cpus, prio) = match backdrive_rt::config::LaunchConfig::load(&config) {
                Ok(c) => launcher::launch::rt_request(&c),
                Err(e) => {
                    eprintln!("backdrive: {e}; checking all CPUs at priority 80");
                    (Vec::new(), 80)
                }
            };
            let r = launcher::hostcheck::check_host(&launcher::hostcheck::HostCheckRequest {
                rt_cpus: &cpus,
                max_priority: prio,
            });
            print!("{}", r.render());
            0
        }
        Cmd::Stage { name, run_dir } => {
            let Some(id) = StageId::from_name(&name) else {
                eprintln!("backdrive: unknown stage {name}");
                std::process::exit(2);
            };
            let run: fn(backdrive_rt::child::RunContext) -> std::convert::Infallible = match id {
                StageId::Plant => plant::run,
                StageId::SensorReader => sensor_reader::run,
                StageId::Estimator => estimator::run,
                StageId::Controller => controller::run,
                StageId::ActuatorWriter => actuator_writer::run,
                StageId::Recorder => recorder::run,
            };
            backdrive_rt::child::start_stage(id, &run_dir, run)
        }
    };
    std::process::exit(code);
}
