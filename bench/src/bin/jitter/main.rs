//! `jitter`: the pipeline's wake-up latency next to cyclictest, same host, same window
//! (rt-measurement.md §4.6).
//!
//! Each window starts cyclictest (`-m -p <prio> -i <period> -h <bins> -q -D <S> -a <cpu>
//! --json`) and then `backdrive launch --config <variant> --duration S --out <tmp>`, both for
//! the same S seconds. There is no spare CPU on the 2-vCPU development VM, so cyclictest shares
//! a stage's CPU at that stage's priority (`--ct-prio-offset` to change it) and the CPU swaps:
//! the plant's CPU (core 0: cyclictest vs. the plant) and the sensor-reader's CPU (core 1:
//! cyclictest vs. the sensor-reader). With `--trigger both`, windows come in adjacent
//! (time, event) pairs on the same CPU, and the CPU swaps from pair to pair.
//!
//! Both sides go to 1 µs floor bins and one percentile definition (see `backdrive_bench`).
//! Ratios are only formed within a window. This is a benchmark: it reports, it asserts nothing
//! about timing.
//!
//! The binary's parts: `window` runs one window (cyclictest and the pipeline side by side) and
//! holds its figures, `summary` reduces the windows per trigger, `print` writes the tables,
//! `error` says why a run stopped; this file has the arguments and the two runs (`run`,
//! `run_chain`).

mod error;
mod print;
mod summary;
mod window;

use backdrive_bench::{plan_windows, set_trigger, toml_get_int, BackdriveNotFound, Trigger};
use clap::{Parser, ValueEnum};
use error::{io, JitterError};
use print::{print_sample_note, print_summary, print_table, print_window};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;
use summary::{summarize, verdict, TriggerSummary};
use window::{run_window, stage_core_prio, unix_now, Plan, Window};

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum TriggerArg {
    Time,
    Event,
    Both,
}

/// Pipeline wake-up latency vs. cyclictest in the same windows.
#[derive(Parser, Debug)]
#[command(name = "jitter")]
struct Args {
    /// Number of windows (with --trigger both: time, event, time, event, …).
    #[arg(long, default_value_t = 3)]
    windows: usize,
    /// Seconds per window (pipeline and cyclictest each).
    #[arg(long, default_value_t = 20)]
    duration: u64,
    /// Trigger of the estimator/controller/actuator-writer.
    #[arg(long, value_enum, default_value_t = TriggerArg::Both)]
    trigger: TriggerArg,
    /// Write all windows as JSON here (default: <work dir>/jitter.json).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Base launch configuration (default: the workspace's launch.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The backdrive binary (default: next to this binary, else target/release/backdrive).
    #[arg(long)]
    backdrive: Option<PathBuf>,
    /// The cyclictest binary.
    #[arg(long, default_value = "cyclictest")]
    cyclictest: PathBuf,
    /// cyclictest `-h` bins (1 µs each); later samples go to its overflow.
    #[arg(long, default_value_t = 50_000)]
    ct_bins: usize,
    /// cyclictest priority = compared stage's priority + this (0: same priority).
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    ct_prio_offset: i64,
    /// Folder for config variants, cyclictest output and run folders (default: a new one in /tmp).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Pause between windows, seconds.
    #[arg(long, default_value_t = 1.0)]
    pause: f64,
    /// The chain report instead: per variant (trigger × event transport) every stage's wake-up
    /// or hop latency, end-to-end and actuation delay, beside one cyclictest thread on every
    /// CPU the pipeline uses (`-t N -a …`), and plant-observed misses against cyclictest's
    /// skipped releases summed over those CPUs.
    #[arg(long)]
    chain: bool,
    /// --chain: the variants, in window order.
    #[arg(long, value_delimiter = ',', default_value = "time-socket,event-socket,event-semaphore")]
    variants: Vec<String>,
    /// --chain: an extra variant from a config file (`name=path`), e.g. the reduced chain with
    /// a spinning stage: `spin=configs/spin-actuator.toml`.
    #[arg(long)]
    extra: Vec<String>,
    /// --chain: cyclictest's SCHED_FIFO priority (above the pipeline's: it perturbs each stage
    /// by its own wake-ups, about 1–2 µs, rt-measurement.md §4.6).
    #[arg(long, default_value_t = 90)]
    ct_prio: i64,
}

#[derive(Serialize)]
struct Output {
    command: Vec<String>,
    work_dir: PathBuf,
    base_config: PathBuf,
    backdrive: PathBuf,
    cyclictest_version: Option<String>,
    ct_bins: usize,
    ct_prio_offset: i64,
    percentile_definition: &'static str,
    windows: Vec<Window>,
    summary: Vec<TriggerSummary>,
    fewer_plant_observed_misses: Option<String>,
    pairs_event_fewer_misses: Option<(usize, usize)>,
}

fn main() {
    let args = Args::parse();
    if args.chain {
        if let Err(e) = run_chain(&args) {
            eprintln!("jitter --chain: {e}");
            std::process::exit(1);
        }
        return;
    }
    if let Err(e) = run(&args) {
        eprintln!("jitter: {e}");
        std::process::exit(1);
    }
}

fn find_backdrive(args: &Args) -> Result<PathBuf, BackdriveNotFound> {
    backdrive_bench::find_backdrive(args.backdrive.as_deref())
}

fn run(args: &Args) -> Result<(), JitterError> {
    if args.windows == 0 || args.duration == 0 {
        return Err(JitterError::Usage);
    }
    let base_config = args.config.clone().unwrap_or_else(|| backdrive_bench::workspace_root().join("launch.toml"));
    let base_text = std::fs::read_to_string(&base_config).map_err(io(&base_config))?;
    let backdrive = find_backdrive(args).map_err(JitterError::Backdrive)?;
    let ct_version = Command::new(&args.cyclictest)
        .arg("--help")
        .output()
        .map_err(|source| JitterError::NoCyclictest { exe: args.cyclictest.clone(), source })
        .map(|o| {
            let t = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
            t.lines().find(|l| l.contains("cyclictest V")).map(|l| l.trim().to_string())
        })?;

    let work = args.work_dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("backdrive-jitter-{}-{}", unix_now(), std::process::id()))
    });
    std::fs::create_dir_all(&work).map_err(io(&work))?;

    let triggers: Vec<Trigger> = match args.trigger {
        TriggerArg::Time => vec![Trigger::Time],
        TriggerArg::Event => vec![Trigger::Event],
        TriggerArg::Both => vec![Trigger::Time, Trigger::Event],
    };
    let mut plan = Plan {
        base_text: base_text.clone(),
        variants: BTreeMap::new(),
        period_us: toml_get_int(&base_text, "pipeline", "period_us").unwrap_or(500).max(1) as u64,
    };
    for &t in &triggers {
        let p = work.join(format!("launch-{}.toml", t.as_str()));
        std::fs::write(&p, set_trigger(&base_text, t)).map_err(io(&p))?;
        plan.variants.insert(t, p);
    }
    let schedule = plan_windows(args.windows, &triggers);

    println!(
        "jitter: {} windows × {} s, trigger {}; cyclictest {} at the compared stage's priority{}; work dir {}",
        args.windows,
        args.duration,
        format!("{:?}", args.trigger).to_lowercase(),
        ct_version.as_deref().unwrap_or("(version unknown)"),
        if args.ct_prio_offset == 0 { String::new() } else { format!(" {:+}", args.ct_prio_offset) },
        work.display()
    );
    println!(
        "CPU plan: cyclictest on the plant's CPU vs. the plant, or on the sensor-reader's CPU vs. the sensor-reader \
         (no spare CPU: it shares the stage's CPU{}); with both triggers, (time, event) pairs share a CPU and the CPU \
         swaps per pair.",
        if args.ct_prio_offset == 0 {
            ", at the same SCHED_FIFO priority; rt-measurement.md §4.6 suggests a higher one: --ct-prio-offset 1"
        } else {
            ""
        }
    );

    let mut windows = Vec::new();
    for (i, &(trigger, compared)) in schedule.iter().enumerate() {
        if i > 0 && args.pause > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(args.pause));
        }
        let (cpu, prio) = stage_core_prio(&plan.base_text, compared);
        eprintln!(
            "window {}/{}: trigger {}, cyclictest on CPU {cpu} vs. {} ({} s) …",
            i + 1,
            args.windows,
            trigger.as_str(),
            compared.stage(),
            args.duration
        );
        let w = run_window(args, &plan, &backdrive, &work, i, trigger, compared, cpu, prio)?;
        print_window(&w, args.windows);
        windows.push(w);
    }

    let summary: Vec<TriggerSummary> = triggers.iter().map(|&t| summarize(t, &windows)).collect();
    print_table(&windows);
    print_summary(&summary);
    print_sample_note(args.duration, plan.period_us);
    let (verdict, pairs) = verdict(&summary, &windows);
    if let Some(v) = &verdict {
        println!("{v}");
    }

    let json_path = args.json.clone().unwrap_or_else(|| work.join("jitter.json"));
    let out = Output {
        command: std::env::args().collect(),
        work_dir: work.clone(),
        base_config,
        backdrive,
        cyclictest_version: ct_version,
        ct_bins: args.ct_bins,
        ct_prio_offset: args.ct_prio_offset,
        percentile_definition:
            "smallest v (1 µs floor bins) with cumulative count >= ceil(p*n), overflow counted above the range",
        windows,
        summary,
        fewer_plant_observed_misses: verdict,
        pairs_event_fewer_misses: pairs,
    };
    let text = serde_json::to_string_pretty(&out).map_err(JitterError::Json)?;
    std::fs::write(&json_path, text + "\n").map_err(io(&json_path))?;
    println!("json: {}", json_path.display());
    Ok(())
}

fn run_chain(args: &Args) -> Result<(), JitterError> {
    use backdrive_bench::chain;
    let base_config = args.config.clone().unwrap_or_else(|| backdrive_bench::workspace_root().join("launch.toml"));
    let base = std::fs::read_to_string(&base_config).map_err(io(&base_config))?;
    let work = args
        .work_dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("backdrive-chain-{}-{}", unix_now(), std::process::id())));
    std::fs::create_dir_all(&work).map_err(io(&work))?;
    let names: Vec<&str> = args.variants.iter().map(String::as_str).collect();
    let mut variants = chain::write_variants(&base, &work, &names).map_err(JitterError::Chain)?;
    for x in &args.extra {
        let (n, p) = x.split_once('=').ok_or_else(|| JitterError::Extra { arg: x.clone() })?;
        variants.push(chain::Variant { name: n.to_string(), config: PathBuf::from(p) });
    }
    let ca = chain::ChainArgs {
        windows: args.windows,
        duration_s: args.duration,
        ct_prio: args.ct_prio,
        ct_bins: args.ct_bins,
        cyclictest: args.cyclictest.clone(),
        backdrive: find_backdrive(args).map_err(JitterError::Backdrive)?,
        work: work.clone(),
        pause_s: args.pause,
    };
    println!(
        "jitter --chain: {} windows × {} s × {} variants; cyclictest -p {} with one thread per pipeline CPU; work dir {}",
        args.windows,
        args.duration,
        variants.len(),
        args.ct_prio,
        work.display()
    );
    let all = chain::run(&ca, &variants).map_err(JitterError::Chain)?;
    let json = args.json.clone().unwrap_or_else(|| work.join("chain.json"));
    chain::write_json(&json, &all, &variants).map_err(JitterError::Chain)?;
    println!("json: {}", json.display());
    Ok(())
}
