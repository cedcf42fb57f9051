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

use backdrive_bench::chain::ChainError;
use backdrive_bench::{
    ct_expected_cycles, ct_missed, excess, median, parse_cyclictest_json, parse_hgrm, plan_windows, range, ratio,
    resolve_app_quantile, set_trigger, toml_get_int, AppSource, BackdriveNotFound, Compared, CtThread,
    CyclictestJsonError, HdrSummary, Hgrm, HgrmError, PipelineReport, Quantile, ReportError, StageReport, Trigger,
    PERCENTILES,
};
use clap::{Parser, ValueEnum};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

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

#[derive(Serialize, Clone)]
struct PctRow {
    label: &'static str,
    app_us: u64,
    app_source: AppSource,
    /// The one-definition percentile bracketed from the .hgrm rows, floor µs.
    app_hgrm_bracket_us: (u64, u64),
    ct: Quantile,
    ratio: Option<f64>,
    excess_us: Option<i64>,
}

#[derive(Serialize, Clone)]
struct Counts {
    app: u64,
    ct: Option<u64>,
    ratio: Option<f64>,
}

#[derive(Serialize, Clone)]
struct Timeline {
    /// Seconds from the window's start.
    ct_start_s: f64,
    pipeline_start_s: f64,
    ct_end_s: f64,
    pipeline_end_s: f64,
}

#[derive(Serialize, Clone)]
struct Window {
    index: usize,
    trigger: Trigger,
    compared_stage: &'static str,
    cpu: i64,
    stage_priority: i64,
    ct_priority: i64,
    duration_s: u64,
    unix_start_s: u64,
    app_samples: u64,
    ct_samples: u64,
    percentiles: Vec<PctRow>,
    ge_100us: Counts,
    /// `≥ P` (the period, 500 µs by default).
    ge_period: Counts,
    period_us: u64,
    app_stage_missed_releases: u64,
    app_stage_miss_events: u64,
    plant_observed_misses: u64,
    plant_observed_miss_events: Option<u64>,
    pipeline_cycles: u64,
    ct_cycles: u64,
    ct_expected_cycles: u64,
    ct_missed_releases: i64,
    missed_ratio_stage_over_ct: Option<f64>,
    /// Plant-observed misses of the whole pipeline per cyclictest missed release, same window:
    /// the machine phase divided out (cyclictest's misses measure how bad the window was).
    plant_misses_per_ct_missed: Option<f64>,
    ct_min_us: u64,
    ct_avg_us: f64,
    ct_max_us: u64,
    app_summary_ns: Option<HdrSummary>,
    stages: BTreeMap<String, StageReport>,
    timeline: Timeline,
    pipeline_exit: Option<i32>,
    ct_exit: Option<i32>,
    run_dir: PathBuf,
    ct_json: PathBuf,
    warnings: Vec<String>,
}

#[derive(Serialize)]
struct MetricSummary {
    metric: String,
    windows: usize,
    ratio_median: Option<f64>,
    ratio_min: Option<f64>,
    ratio_max: Option<f64>,
    excess_median_us: Option<f64>,
    excess_min_us: Option<f64>,
    excess_max_us: Option<f64>,
}

#[derive(Serialize)]
struct TriggerSummary {
    trigger: Trigger,
    windows: usize,
    metrics: Vec<MetricSummary>,
    plant_observed_misses_total: u64,
    pipeline_cycles_total: u64,
    plant_observed_misses_per_1000_cycles: Option<f64>,
    ct_missed_releases_total: i64,
    /// Median and range over windows of plant-observed misses / cyclictest missed releases.
    plant_misses_per_ct_missed: MetricSummary,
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

/// Why a `jitter` run (or `jitter --chain`) stopped; printed by `main` as `jitter: <message>`.
#[derive(Debug)]
enum JitterError {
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

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JitterError + '_ {
    move |source| JitterError::Io { path: path.to_path_buf(), source }
}

fn find_backdrive(args: &Args) -> Result<PathBuf, BackdriveNotFound> {
    backdrive_bench::find_backdrive(args.backdrive.as_deref())
}

fn unix_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// Waits for `child` up to `deadline`; kills it (by its own pid) past the deadline.
fn wait_until(
    child: &mut Child,
    deadline: Instant,
    what: &str,
    warnings: &mut Vec<String>,
) -> (Option<ExitStatus>, Instant) {
    loop {
        match child.try_wait() {
            Ok(Some(st)) => return (Some(st), Instant::now()),
            Ok(None) => {}
            Err(e) => {
                warnings.push(format!("{what}: wait failed: {e}"));
                return (None, Instant::now());
            }
        }
        if Instant::now() >= deadline {
            warnings.push(format!("{what}: still running past its deadline, killed (pid {})", child.id()));
            let _ = child.kill();
            let st = child.wait().ok();
            return (st, Instant::now());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn find_run_dir(out: &Path) -> Result<PathBuf, JitterError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .map_err(io(out))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("report.json").exists())
        .collect();
    dirs.sort();
    dirs.pop().ok_or_else(|| JitterError::NoRunDir { out: out.to_path_buf() })
}

struct Plan {
    base_text: String,
    variants: BTreeMap<Trigger, PathBuf>,
    period_us: u64,
}

fn stage_core_prio(cfg: &str, c: Compared) -> (i64, i64) {
    let sec = format!("stages.{}", c.stage());
    let (dc, dp) = match c {
        Compared::Plant => (0, 85),
        Compared::SensorReader => (1, 80),
    };
    (toml_get_int(cfg, &sec, "core").unwrap_or(dc), toml_get_int(cfg, &sec, "priority").unwrap_or(dp))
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

#[allow(clippy::too_many_arguments)]
fn run_window(
    args: &Args,
    plan: &Plan,
    backdrive: &Path,
    work: &Path,
    index: usize,
    trigger: Trigger,
    compared: Compared,
    cpu: i64,
    stage_prio: i64,
) -> Result<Window, JitterError> {
    let wdir = work.join(format!("w{:02}-{}-{}", index + 1, trigger.as_str(), compared.stage()));
    let out_dir = wdir.join("run");
    std::fs::create_dir_all(&out_dir).map_err(io(&out_dir))?;
    let ct_json = wdir.join("cyclictest.json");
    let ct_prio = (stage_prio + args.ct_prio_offset).clamp(1, 99);
    let mut warnings = Vec::new();
    let file = |name: &str| {
        let p = wdir.join(name);
        File::create(&p).map_err(io(&p))
    };

    let t0 = Instant::now();
    let unix_start_s = unix_now();
    let mut ct = Command::new(&args.cyclictest)
        .args(["-m", "-p", &ct_prio.to_string(), "-i", &plan.period_us.to_string()])
        .args(["-h", &args.ct_bins.to_string(), "-q", "-D", &args.duration.to_string()])
        .args(["-a", &cpu.to_string()])
        .arg(format!("--json={}", ct_json.display()))
        .stdin(Stdio::null())
        .stdout(file("cyclictest.out")?)
        .stderr(file("cyclictest.err")?)
        .spawn()
        .map_err(JitterError::CyclictestStart)?;
    let ct_start = t0.elapsed();
    let pipe = Command::new(backdrive)
        .arg("launch")
        .arg("--config")
        .arg(&plan.variants[&trigger])
        .args(["--duration", &args.duration.to_string()])
        .arg("--out")
        .arg(&out_dir)
        .stdin(Stdio::null())
        .stdout(file("pipeline.out")?)
        .stderr(file("pipeline.err")?)
        .spawn();
    let mut pipe = match pipe {
        Ok(p) => p,
        Err(source) => {
            let _ = ct.kill();
            let _ = ct.wait();
            return Err(JitterError::BackdriveStart { exe: backdrive.to_path_buf(), source });
        }
    };
    let pipe_start = t0.elapsed();
    let deadline = Instant::now() + Duration::from_secs(args.duration + 60);
    let (ct_st, ct_end) = wait_until(&mut ct, deadline, "cyclictest", &mut warnings);
    let (pipe_st, pipe_end) = wait_until(&mut pipe, deadline, "pipeline", &mut warnings);
    let timeline = Timeline {
        ct_start_s: ct_start.as_secs_f64(),
        pipeline_start_s: pipe_start.as_secs_f64(),
        ct_end_s: (ct_end - t0).as_secs_f64(),
        pipeline_end_s: (pipe_end - t0).as_secs_f64(),
    };
    let ct_exit = ct_st.and_then(|s| s.code());
    let pipeline_exit = pipe_st.and_then(|s| s.code());
    if ct_exit != Some(0) {
        let err = std::fs::read_to_string(wdir.join("cyclictest.err")).unwrap_or_default();
        return Err(JitterError::CyclictestExit { code: ct_exit, stderr: err });
    }
    if pipeline_exit != Some(0) {
        warnings.push(format!("pipeline exited with {pipeline_exit:?} (see {})", wdir.join("pipeline.err").display()));
    }

    // cyclictest side
    let ct_text = std::fs::read_to_string(&ct_json).map_err(io(&ct_json))?;
    let ct_threads = parse_cyclictest_json(&ct_text, args.ct_bins).map_err(JitterError::CyclictestJson)?;
    let ctt: CtThread = ct_threads.into_iter().next().ok_or(JitterError::NoCtThread)?;
    if ctt.cpu.is_some_and(|c| c != cpu) {
        warnings.push(format!("cyclictest thread ran on CPU {:?}, asked for {cpu}", ctt.cpu));
    }
    let ct_expected = ct_expected_cycles(args.duration, plan.period_us);
    let ct_missed_releases = ct_missed(ct_expected, ctt.cycles);

    // pipeline side
    let run_dir = find_run_dir(&out_dir)?;
    let report_path = run_dir.join("report.json");
    let report_text = std::fs::read_to_string(&report_path).map_err(io(&report_path))?;
    let report = PipelineReport::from_json(&report_text).map_err(JitterError::Report)?;
    let stage = compared.stage();
    let sr = report.stages.get(stage).cloned().ok_or(JitterError::NoStage { stage })?;
    let hgrm_path = run_dir.join("hgrm").join(format!("{stage}.wakeup_latency.hgrm"));
    let hgrm: Hgrm = parse_hgrm(&std::fs::read_to_string(&hgrm_path).map_err(io(&hgrm_path))?, false)
        .map_err(|source| JitterError::Hgrm { path: hgrm_path.clone(), source })?;
    if let Some(w) = &sr.wakeup {
        if w.count != hgrm.total() {
            warnings.push(format!("{stage}: report count {} != hgrm count {}", w.count, hgrm.total()));
        }
    }
    if sr.core != Some(cpu) || sr.priority != Some(stage_prio) {
        warnings.push(format!(
            "{stage} ran on core {:?} prio {:?}; cyclictest used CPU {cpu}, prio from config {stage_prio}",
            sr.core, sr.priority
        ));
    }
    if !sr.rt_ok {
        warnings.push(format!("{stage}: an rt_setup step failed (see report.json)"));
    }
    for s in ["estimator", "controller", "actuator-writer"] {
        if let Some(t) = report.stages.get(s).and_then(|x| x.trigger.as_deref()) {
            if t != trigger.as_str() {
                warnings.push(format!("{s} ran with trigger {t}, asked for {}", trigger.as_str()));
            }
        }
    }
    if report.period_ns != plan.period_us * 1000 {
        warnings.push(format!("pipeline period {} ns, cyclictest interval {} µs", report.period_ns, plan.period_us));
    }

    let mut percentiles = Vec::new();
    for (label, ppm) in PERCENTILES {
        let bracket = hgrm.bracket_us(ppm).unwrap_or((0, 0));
        let (app_us, app_source) = resolve_app_quantile(sr.wakeup.and_then(|w| w.at_ppm(ppm)), bracket);
        if app_source == AppSource::HgrmUpper && sr.wakeup.is_some() {
            warnings
                .push(format!("{stage} {label}: HDR summary outside the hgrm bracket {bracket:?}, used its upper end"));
        }
        let ctq = ctt.hist.percentile(ppm).unwrap_or(Quantile::Exact(0));
        let (r, ex) = match ctq.exact() {
            Some(c) => (ratio(app_us, c), Some(excess(app_us, c))),
            None => (None, None),
        };
        percentiles.push(PctRow {
            label,
            app_us,
            app_source,
            app_hgrm_bracket_us: bracket,
            ct: ctq,
            ratio: r,
            excess_us: ex,
        });
    }
    let counts = |app: u64, ct: Option<u64>| Counts { app, ct, ratio: ct.and_then(|c| ratio(app, c)) };
    let ge_100us = counts(sr.wakeups_over_100us, ctt.hist.count_at_least(100));
    let ge_period = counts(sr.wakeups_over_period, ctt.hist.count_at_least(report.period_ns / 1000));
    let missed_ratio = if ct_missed_releases > 0 { ratio(sr.missed_releases, ct_missed_releases as u64) } else { None };

    Ok(Window {
        index: index + 1,
        trigger,
        compared_stage: stage,
        cpu,
        stage_priority: stage_prio,
        ct_priority: ct_prio,
        duration_s: args.duration,
        unix_start_s,
        app_samples: hgrm.total(),
        ct_samples: ctt.cycles,
        percentiles,
        ge_100us,
        ge_period,
        period_us: report.period_ns / 1000,
        app_stage_missed_releases: sr.missed_releases,
        app_stage_miss_events: sr.miss_events,
        plant_observed_misses: report.plant_observed_misses,
        plant_observed_miss_events: report.plant_observed_miss_events,
        pipeline_cycles: report.cycles,
        ct_cycles: ctt.cycles,
        ct_expected_cycles: ct_expected,
        ct_missed_releases,
        missed_ratio_stage_over_ct: missed_ratio,
        plant_misses_per_ct_missed: if ct_missed_releases > 0 {
            ratio(report.plant_observed_misses, ct_missed_releases as u64)
        } else {
            None
        },
        ct_min_us: ctt.min_us,
        ct_avg_us: ctt.avg_us,
        ct_max_us: ctt.max_us,
        app_summary_ns: sr.wakeup,
        stages: report.stages.clone(),
        timeline,
        pipeline_exit,
        ct_exit,
        run_dir,
        ct_json,
        warnings,
    })
}

fn fmt_ratio(r: Option<f64>) -> String {
    r.map_or("-".into(), |r| format!("{r:.2}"))
}

fn fmt_opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or("-".into(), |v| v.to_string())
}

fn print_window(w: &Window, total: usize) {
    println!();
    println!(
        "window {}/{}  trigger {}  cyclictest CPU {} prio {}  vs  {} (core {}, prio {})  {} s  samples app {} / ct {}",
        w.index,
        total,
        w.trigger.as_str(),
        w.cpu,
        w.ct_priority,
        w.compared_stage,
        w.cpu,
        w.stage_priority,
        w.duration_s,
        w.app_samples,
        w.ct_samples
    );
    println!("  {:<10} {:>9} {:>9} {:>8} {:>10}", "", "app µs", "ct µs", "app/ct", "excess µs");
    for p in &w.percentiles {
        let mark = if p.app_source == AppSource::HgrmUpper { "*" } else { " " };
        println!(
            "  {:<10} {:>8}{} {:>9} {:>8} {:>10}",
            p.label,
            p.app_us,
            mark,
            p.ct.to_string(),
            fmt_ratio(p.ratio),
            p.excess_us.map_or("-".into(), |e| format!("{e:+}"))
        );
    }
    println!(
        "  {:<10} {:>9} {:>9} {:>8}",
        "n ≥100 µs",
        w.ge_100us.app,
        fmt_opt(w.ge_100us.ct),
        fmt_ratio(w.ge_100us.ratio)
    );
    println!(
        "  {:<10} {:>9} {:>9} {:>8}",
        format!("n ≥{} µs", w.period_us),
        w.ge_period.app,
        fmt_opt(w.ge_period.ct),
        fmt_ratio(w.ge_period.ratio)
    );
    println!(
        "  missed releases: {} {} (in {} events) | cyclictest {} ({} of {} expected) | app/ct {}",
        w.compared_stage,
        w.app_stage_missed_releases,
        w.app_stage_miss_events,
        w.ct_missed_releases,
        w.ct_cycles,
        w.ct_expected_cycles,
        fmt_ratio(w.missed_ratio_stage_over_ct)
    );
    println!(
        "  plant-observed misses (whole pipeline, {} trigger): {} of {} cycles{}",
        w.trigger.as_str(),
        w.plant_observed_misses,
        w.pipeline_cycles,
        w.plant_observed_miss_events.map_or(String::new(), |e| format!(" in {e} events"))
    );
    println!(
        "  overlap: cyclictest {:.2}–{:.2} s, pipeline process {:.2}–{:.2} s (its loop starts after set-up)",
        w.timeline.ct_start_s, w.timeline.ct_end_s, w.timeline.pipeline_start_s, w.timeline.pipeline_end_s
    );
    for warn in &w.warnings {
        println!("  warning: {warn}");
    }
}

fn print_table(ws: &[Window]) {
    println!();
    println!("windows: app/ct ratio per percentile (excess µs in brackets)");
    let mut head = format!("{:>3} {:<6} {:<17}", "#", "trig", "vs (CPU)");
    for (l, _) in PERCENTILES {
        head += &format!(" {:>15}", l);
    }
    head += &format!(
        " {:>6} {:>6} {:>12} {:>9} {:>7} {:>13}",
        "≥100", "≥P", "missed st/ct", "ct-miss", "plant", "plant/ct-miss"
    );
    println!("{head}");
    for w in ws {
        let mut line =
            format!("{:>3} {:<6} {:<17}", w.index, w.trigger.as_str(), format!("{} ({})", w.compared_stage, w.cpu));
        for p in &w.percentiles {
            line += &format!(
                " {:>15}",
                format!("{} ({})", fmt_ratio(p.ratio), p.excess_us.map_or("-".into(), |e| format!("{e:+}")))
            );
        }
        line += &format!(
            " {:>6} {:>6} {:>12} {:>9} {:>7} {:>13}",
            fmt_ratio(w.ge_100us.ratio),
            fmt_ratio(w.ge_period.ratio),
            fmt_ratio(w.missed_ratio_stage_over_ct),
            w.ct_missed_releases,
            w.plant_observed_misses,
            fmt_ratio(w.plant_misses_per_ct_missed)
        );
        println!("{line}");
    }
}

fn metric(name: &str, ratios: Vec<Option<f64>>, excesses: Vec<Option<i64>>) -> MetricSummary {
    let r: Vec<f64> = ratios.into_iter().flatten().collect();
    let e: Vec<f64> = excesses.into_iter().flatten().map(|x| x as f64).collect();
    let (rmin, rmax) = range(&r).unzip();
    let (emin, emax) = range(&e).unzip();
    MetricSummary {
        metric: name.to_string(),
        windows: r.len(),
        ratio_median: median(&r),
        ratio_min: rmin,
        ratio_max: rmax,
        excess_median_us: median(&e),
        excess_min_us: emin,
        excess_max_us: emax,
    }
}

fn summarize(t: Trigger, ws: &[Window]) -> TriggerSummary {
    let ws: Vec<&Window> = ws.iter().filter(|w| w.trigger == t).collect();
    let mut metrics = Vec::new();
    for (i, (label, _)) in PERCENTILES.iter().enumerate() {
        metrics.push(metric(
            label,
            ws.iter().map(|w| w.percentiles[i].ratio).collect(),
            ws.iter().map(|w| w.percentiles[i].excess_us).collect(),
        ));
    }
    let diff = |a: u64, b: Option<u64>| b.map(|b| a as i64 - b as i64);
    metrics.push(metric(
        "n ≥100 µs",
        ws.iter().map(|w| w.ge_100us.ratio).collect(),
        ws.iter().map(|w| diff(w.ge_100us.app, w.ge_100us.ct)).collect(),
    ));
    metrics.push(metric(
        "n ≥P",
        ws.iter().map(|w| w.ge_period.ratio).collect(),
        ws.iter().map(|w| diff(w.ge_period.app, w.ge_period.ct)).collect(),
    ));
    metrics.push(metric(
        "missed (stage/ct)",
        ws.iter().map(|w| w.missed_ratio_stage_over_ct).collect(),
        ws.iter().map(|w| Some(w.app_stage_missed_releases as i64 - w.ct_missed_releases)).collect(),
    ));
    let misses: u64 = ws.iter().map(|w| w.plant_observed_misses).sum();
    let cycles: u64 = ws.iter().map(|w| w.pipeline_cycles).sum();
    TriggerSummary {
        trigger: t,
        windows: ws.len(),
        metrics,
        plant_observed_misses_total: misses,
        pipeline_cycles_total: cycles,
        plant_observed_misses_per_1000_cycles: if cycles > 0 {
            Some(misses as f64 * 1000.0 / cycles as f64)
        } else {
            None
        },
        ct_missed_releases_total: ws.iter().map(|w| w.ct_missed_releases).sum(),
        plant_misses_per_ct_missed: metric(
            "plant-observed / ct missed",
            ws.iter().map(|w| w.plant_misses_per_ct_missed).collect(),
            vec![],
        ),
    }
}

fn print_summary(sum: &[TriggerSummary]) {
    for s in sum {
        println!();
        println!(
            "summary, trigger {} ({} windows): median app/ct ratio [range], median excess app−ct [range] (µs; counts for the n rows)",
            s.trigger.as_str(),
            s.windows
        );
        for m in &s.metrics {
            let f = |x: Option<f64>, d: usize| x.map_or("-".into(), |x| format!("{x:.d$}"));
            println!(
                "  {:<18} {:>6} [{} – {}]   {:>8} [{} – {}]   (n={})",
                m.metric,
                f(m.ratio_median, 2),
                f(m.ratio_min, 2),
                f(m.ratio_max, 2),
                f(m.excess_median_us, 1),
                f(m.excess_min_us, 0),
                f(m.excess_max_us, 0),
                m.windows
            );
        }
        println!(
            "  plant-observed misses: {} in {} cycles ({} per 1000 cycles); cyclictest missed releases in the same windows: {}",
            s.plant_observed_misses_total,
            s.pipeline_cycles_total,
            s.plant_observed_misses_per_1000_cycles.map_or("-".into(), |x| format!("{x:.2}")),
            s.ct_missed_releases_total
        );
        let m = &s.plant_misses_per_ct_missed;
        let f = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.2}"));
        println!(
            "  plant-observed misses per cyclictest missed release (same window): median {} [{} – {}] (n={})",
            f(m.ratio_median),
            f(m.ratio_min),
            f(m.ratio_max),
            m.windows
        );
    }
}

fn print_sample_note(duration_s: u64, period_us: u64) {
    let n = ct_expected_cycles(duration_s, period_us);
    println!();
    println!(
        "note: a {duration_s} s window holds ~{n} wake-ups per side, so p99.9 rests on ~{} samples above it, p99.99 on ~{} \
         and max on 1 (rt-measurement.md §4.7): tail ratios are indications, the medians over windows are the figures.",
        n / 1000,
        n / 10_000
    );
}

/// Which trigger had fewer plant-observed misses (by misses per cycle; totals when the
/// window counts are equal), and in how many adjacent (time, event) pairs event had fewer.
fn verdict(sum: &[TriggerSummary], ws: &[Window]) -> (Option<String>, Option<(usize, usize)>) {
    let (Some(t), Some(e)) =
        (sum.iter().find(|s| s.trigger == Trigger::Time), sum.iter().find(|s| s.trigger == Trigger::Event))
    else {
        return (None, None);
    };
    let mut pairs = (0, 0);
    for p in ws.chunks(2) {
        if let [a, b] = p {
            if a.trigger == Trigger::Time && b.trigger == Trigger::Event {
                pairs.1 += 1;
                if b.plant_observed_misses < a.plant_observed_misses {
                    pairs.0 += 1;
                }
            }
        }
    }
    let (rt, re) = (
        t.plant_observed_misses_per_1000_cycles.unwrap_or(0.0),
        e.plant_observed_misses_per_1000_cycles.unwrap_or(0.0),
    );
    let winner = if t.windows == e.windows {
        match t.plant_observed_misses_total.cmp(&e.plant_observed_misses_total) {
            std::cmp::Ordering::Less => "time",
            std::cmp::Ordering::Greater => "event",
            std::cmp::Ordering::Equal => "neither (equal)",
        }
    } else if rt < re {
        "time"
    } else if re < rt {
        "event"
    } else {
        "neither (equal)"
    };
    let v = format!(
        "fewer plant-observed misses: {winner}  (time {} in {} windows = {rt:.2}/1000 cycles; event {} in {} windows = {re:.2}/1000 cycles; \
         event fewer in {} of {} adjacent time/event pairs; per cyclictest missed release: time {}, event {} (medians))",
        t.plant_observed_misses_total,
        t.windows,
        e.plant_observed_misses_total,
        e.windows,
        pairs.0,
        pairs.1,
        t.plant_misses_per_ct_missed.ratio_median.map_or("-".into(), |x| format!("{x:.2}")),
        e.plant_misses_per_ct_missed.ratio_median.map_or("-".into(), |x| format!("{x:.2}")),
    );
    (Some(v), Some(pairs))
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
