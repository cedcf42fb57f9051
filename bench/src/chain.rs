//! `jitter --chain`: the control chain's latency per trigger and event transport, beside a
//! cyclictest thread on every CPU the pipeline uses, in the same windows (issue: "close the
//! loop in tens of microseconds").
//!
//! Per window and variant it runs `cyclictest -m -p <ct-prio> -i <period> -t N -a <cpus> -h
//! <bins> -q -D S --json` and `backdrive launch --config <variant> --duration S` at once, then
//! reads, from the run's `report.json`:
//! * every stage's wake-up latency (for an event- or spin-triggered stage: upstream publish →
//!   its wake, the hop), beside cyclictest's thread on the same CPU, with the ratio;
//! * end-to-end (sensor read → actuator write) and the actuation delay (sensor sample at
//!   T0 + k·P → command applied by the drive, `plant.drive_latency_us` included);
//! * plant-observed misses against cyclictest's skipped releases summed over its threads.
//!
//! Variants run in the same order in every window, so each sees the same machine phases.
//! This is a benchmark: it prints figures and ratios and asserts nothing.

use crate::{
    ct_expected_cycles, ct_missed, parse_cyclictest_json, CtThread, CyclictestJsonError, HdrSummary, PipelineReport,
    ReportError,
};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Why a variant's configuration text was not made ([`variant_text`]).
#[derive(Debug)]
pub enum VariantTextError {
    Parse(toml::de::Error),
    NotATable,
    PipelineNotATable,
    Serialize(toml::ser::Error),
}

impl std::fmt::Display for VariantTextError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            VariantTextError::Parse(e) => write!(f, "{e}"),
            VariantTextError::NotATable => write!(f, "not a table"),
            VariantTextError::PipelineNotATable => write!(f, "[pipeline] is not a table"),
            VariantTextError::Serialize(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for VariantTextError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            VariantTextError::Parse(e) => Some(e),
            VariantTextError::Serialize(e) => Some(e),
            _ => None,
        }
    }
}

/// Why a chain measurement stopped ([`run`], [`write_json`], [`write_variants`]).
#[derive(Debug)]
pub enum ChainError {
    /// A file or folder (read, created or written).
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A window's log file could not be created.
    Log(std::io::Error),
    /// cyclictest did not start.
    Cyclictest {
        exe: PathBuf,
        source: std::io::Error,
    },
    /// `backdrive launch` did not run.
    Backdrive {
        exe: PathBuf,
        source: std::io::Error,
    },
    /// cyclictest failed or did not finish (None: killed past its deadline).
    CyclictestFailed {
        status: Option<std::process::ExitStatus>,
    },
    CyclictestJson(CyclictestJsonError),
    /// The run's output folder could not be listed.
    ReadDir(std::io::Error),
    NoReport {
        out: PathBuf,
    },
    ReadReport(std::io::Error),
    Report(ReportError),
    Json(serde_json::Error),
    UnknownVariant {
        name: String,
    },
    VariantText(VariantTextError),
}

impl std::fmt::Display for ChainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use ChainError as E;
        match self {
            E::Io { path, source } => write!(f, "{}: {source}", path.display()),
            E::Log(e) | E::ReadDir(e) | E::ReadReport(e) => write!(f, "{e}"),
            E::Cyclictest { exe, source } => write!(f, "{}: {source} (apt-get install -y rt-tests)", exe.display()),
            E::Backdrive { exe, source } => write!(f, "{}: {source}", exe.display()),
            E::CyclictestFailed { status } => write!(f, "cyclictest failed: {status:?}"),
            E::CyclictestJson(e) => write!(f, "{e}"),
            E::NoReport { out } => write!(f, "no report.json under {}", out.display()),
            E::Report(e) => write!(f, "{e}"),
            E::Json(e) => write!(f, "{e}"),
            E::UnknownVariant { name } => {
                write!(f, "unknown variant {name} (time-socket, event-socket, event-semaphore)")
            }
            E::VariantText(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ChainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        use ChainError as E;
        match self {
            E::Io { source, .. } | E::Cyclictest { source, .. } | E::Backdrive { source, .. } => Some(source),
            E::Log(e) | E::ReadDir(e) | E::ReadReport(e) => Some(e),
            E::CyclictestJson(e) => Some(e),
            E::Report(e) => Some(e),
            E::Json(e) => Some(e),
            E::VariantText(e) => Some(e),
            E::CyclictestFailed { .. } | E::NoReport { .. } | E::UnknownVariant { .. } => None,
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ChainError + '_ {
    move |source| ChainError::Io { path: path.to_path_buf(), source }
}

/// One configuration variant of the chain.
#[derive(Debug, Clone, Serialize)]
pub struct Variant {
    pub name: String,
    pub config: PathBuf,
}

/// Settings of a chain measurement.
#[derive(Debug, Clone)]
pub struct ChainArgs {
    pub windows: usize,
    pub duration_s: u64,
    pub ct_prio: i64,
    pub ct_bins: usize,
    pub cyclictest: PathBuf,
    pub backdrive: PathBuf,
    pub work: PathBuf,
    pub pause_s: f64,
}

/// A percentile triple (µs): p50, p99, p99.9.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct P3 {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
}

impl P3 {
    fn of_summary(s: &HdrSummary) -> P3 {
        P3 { p50: s.p50 as f64 / 1e3, p99: s.p99 as f64 / 1e3, p999: s.p999 as f64 / 1e3 }
    }
    fn of_ct(t: &CtThread) -> P3 {
        let q = |ppm| t.hist.percentile(ppm).map_or(0.0, |q| q.value() as f64);
        P3 { p50: q(500_000), p99: q(990_000), p999: q(999_000) }
    }
    fn ratio(&self, ct: &P3) -> P3 {
        let r = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        P3 { p50: r(self.p50, ct.p50), p99: r(self.p99, ct.p99), p999: r(self.p999, ct.p999) }
    }
}

/// One stage in one window.
#[derive(Debug, Clone, Serialize)]
pub struct StageRow {
    pub stage: String,
    pub trigger: String,
    pub cpu: Option<i64>,
    /// Wake-up latency (µs); the hop for event/spin stages.
    pub wakeup_us: P3,
    /// cyclictest on the same CPU, same window.
    pub ct_us: Option<P3>,
    pub ratio: Option<P3>,
    pub missed_releases: u64,
    pub deadline_wakes: u64,
}

/// One variant in one window.
#[derive(Debug, Clone, Serialize)]
pub struct ChainWindow {
    pub window: usize,
    pub variant: String,
    pub stages: Vec<StageRow>,
    pub end_to_end_us: Option<P3>,
    pub actuation_delay_us: Option<P3>,
    pub actuation_delay_assumed_us: Option<u64>,
    pub plant_observed_misses: u64,
    pub cycles: u64,
    pub ct_skipped_releases_sum: i64,
    pub ct_threads: usize,
    pub run_dir: PathBuf,
    pub warnings: Vec<String>,
}

/// The CPUs the pipeline's stages are pinned to, from a launch.toml.
pub fn pipeline_cpus(config_text: &str) -> Vec<i64> {
    let v: toml::Value = toml::from_str(config_text).unwrap_or(toml::Value::Table(Default::default()));
    let mut cpus: Vec<i64> = v
        .get("stages")
        .and_then(|s| s.as_table())
        .map(|t| t.values().filter_map(|s| s.get("core").and_then(|c| c.as_integer())).collect())
        .unwrap_or_default();
    cpus.sort();
    cpus.dedup();
    cpus
}

/// A variant of `base` with `pipeline.trigger` and `pipeline.event_transport` set (per-stage
/// trigger overrides removed).
pub fn variant_text(base: &str, trigger: &str, transport: &str) -> Result<String, VariantTextError> {
    let mut v: toml::Value = toml::from_str(base).map_err(VariantTextError::Parse)?;
    let t = v.as_table_mut().ok_or(VariantTextError::NotATable)?;
    let p = t.entry("pipeline").or_insert(toml::Value::Table(Default::default()));
    let p = p.as_table_mut().ok_or(VariantTextError::PipelineNotATable)?;
    p.insert("trigger".into(), toml::Value::String(trigger.into()));
    p.insert("event_transport".into(), toml::Value::String(transport.into()));
    if let Some(st) = t.get_mut("stages").and_then(|s| s.as_table_mut()) {
        for (_, s) in st.iter_mut() {
            if let Some(s) = s.as_table_mut() {
                s.remove("trigger");
                if trigger == "time" {
                    s.remove("phase_us"); // the time trigger's own default phases
                }
            }
        }
    }
    toml::to_string(&v).map_err(VariantTextError::Serialize)
}

/// Runs the measurement and prints it; returns every window.
pub fn run(args: &ChainArgs, variants: &[Variant]) -> Result<Vec<ChainWindow>, ChainError> {
    let mut all = Vec::new();
    for w in 0..args.windows {
        for v in variants {
            if !all.is_empty() && args.pause_s > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(args.pause_s));
            }
            eprintln!("window {}/{}: {} ({} s) …", w + 1, args.windows, v.name, args.duration_s);
            let cw = run_window(args, w, v)?;
            print_window(&cw);
            all.push(cw);
        }
    }
    print_summary(&all, variants);
    Ok(all)
}

fn run_window(args: &ChainArgs, w: usize, v: &Variant) -> Result<ChainWindow, ChainError> {
    let text = std::fs::read_to_string(&v.config).map_err(io(&v.config))?;
    let cpus = pipeline_cpus(&text);
    let period_us = toml::from_str::<toml::Value>(&text)
        .ok()
        .and_then(|t| t.get("pipeline")?.get("period_us")?.as_integer())
        .unwrap_or(500) as u64;
    let dir = args.work.join(format!("w{:02}-{}", w + 1, v.name));
    let out = dir.join("run");
    std::fs::create_dir_all(&out).map_err(io(&out))?;
    let ct_json = dir.join("cyclictest.json");
    let cpu_list = cpus.iter().map(i64::to_string).collect::<Vec<_>>().join(",");
    let mut warnings = Vec::new();
    let mut ct = Command::new(&args.cyclictest)
        .args(["-m", "-p", &args.ct_prio.to_string(), "-i", &period_us.to_string()])
        .args(["-t", &cpus.len().max(1).to_string(), "-a", &cpu_list])
        .args(["-h", &args.ct_bins.to_string(), "-q", "-D", &args.duration_s.to_string()])
        .arg(format!("--json={}", ct_json.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|source| ChainError::Cyclictest { exe: args.cyclictest.clone(), source })?;
    let pipe = Command::new(&args.backdrive)
        .arg("launch")
        .arg("--config")
        .arg(&v.config)
        .args(["--duration", &args.duration_s.to_string()])
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(dir.join("pipeline.out")).map_err(ChainError::Log)?)
        .stderr(std::fs::File::create(dir.join("pipeline.err")).map_err(ChainError::Log)?)
        .status();
    let deadline = Instant::now() + Duration::from_secs(args.duration_s + 60);
    let ct_status = loop {
        if let Ok(Some(s)) = ct.try_wait() {
            break Some(s);
        }
        if Instant::now() > deadline {
            let _ = ct.kill();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    match pipe {
        Ok(s) if s.success() => {}
        Ok(s) => warnings.push(format!("pipeline exited with {s} (see {})", dir.join("pipeline.err").display())),
        Err(source) => return Err(ChainError::Backdrive { exe: args.backdrive.clone(), source }),
    }
    if ct_status.is_none_or(|s| !s.success()) {
        return Err(ChainError::CyclictestFailed { status: ct_status });
    }
    let ct_threads = parse_cyclictest_json(&std::fs::read_to_string(&ct_json).map_err(io(&ct_json))?, args.ct_bins)
        .map_err(ChainError::CyclictestJson)?;
    let expected = ct_expected_cycles(args.duration_s, period_us);
    let ct_skipped: i64 = ct_threads.iter().map(|t| ct_missed(expected, t.cycles)).sum();
    let run_dir = std::fs::read_dir(&out)
        .map_err(ChainError::ReadDir)?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.join("report.json").exists())
        .ok_or_else(|| ChainError::NoReport { out: out.clone() })?;
    let rep = PipelineReport::from_json(
        &std::fs::read_to_string(run_dir.join("report.json")).map_err(ChainError::ReadReport)?,
    )
    .map_err(ChainError::Report)?;
    let mut stages = Vec::new();
    for name in ["sensor-reader", "estimator", "controller", "actuator-writer", "plant"] {
        let Some(st) = rep.stages.get(name) else { continue };
        let Some(wk) = st.wakeup.filter(|w| w.count > 0) else { continue };
        let ct = st.core.and_then(|c| ct_threads.iter().find(|t| t.cpu == Some(c))).map(P3::of_ct);
        let wakeup_us = P3::of_summary(&wk);
        stages.push(StageRow {
            stage: name.into(),
            trigger: st.trigger.clone().unwrap_or_else(|| "?".into()),
            cpu: st.core,
            wakeup_us,
            ratio: ct.map(|c| wakeup_us.ratio(&c)),
            ct_us: ct,
            missed_releases: st.missed_releases,
            deadline_wakes: st.deadline_wakes,
        });
    }
    Ok(ChainWindow {
        window: w + 1,
        variant: v.name.clone(),
        stages,
        end_to_end_us: rep.end_to_end.map(|s| P3::of_summary(&s)),
        actuation_delay_us: rep.actuation_delay.map(|s| P3::of_summary(&s)),
        actuation_delay_assumed_us: rep.actuation_delay_assumed_us,
        plant_observed_misses: rep.plant_observed_misses,
        cycles: rep.cycles,
        ct_skipped_releases_sum: ct_skipped,
        ct_threads: ct_threads.len(),
        run_dir,
        warnings,
    })
}

fn p3(p: &P3) -> String {
    format!("{:>7.1} {:>7.1} {:>7.1}", p.p50, p.p99, p.p999)
}

fn r3(p: &Option<P3>) -> String {
    match p {
        Some(r) => format!("{:>5.2} {:>5.2} {:>5.2}", r.p50, r.p99, r.p999),
        None => format!("{:>17}", "-"),
    }
}

fn print_window(w: &ChainWindow) {
    println!(
        "\n[window {} · {}] (µs: p50 p99 p99.9; ratio = stage / cyclictest on the same CPU, same window)",
        w.window, w.variant
    );
    println!(
        "{:<16} {:<6} {:>3}  {:>23}  {:>23}  {:>17}",
        "stage", "trig", "cpu", "wake-up / hop", "cyclictest", "ratio"
    );
    for s in &w.stages {
        println!(
            "{:<16} {:<6} {:>3}  {}  {}  {}",
            s.stage,
            s.trigger,
            s.cpu.map_or("-".into(), |c| c.to_string()),
            p3(&s.wakeup_us),
            s.ct_us.as_ref().map_or(format!("{:>23}", "-"), p3),
            r3(&s.ratio)
        );
    }
    if let Some(e) = &w.end_to_end_us {
        println!("{:<27}  {}", "end-to-end sensor→actuator", p3(e));
    }
    if let Some(a) = &w.actuation_delay_us {
        println!("{:<27}  {}   (assumed {:?} µs)", "actuation delay", p3(a), w.actuation_delay_assumed_us);
    }
    println!(
        "plant-observed misses {} of {} cycles; cyclictest skipped releases {} (sum over {} threads); ratio {}",
        w.plant_observed_misses,
        w.cycles,
        w.ct_skipped_releases_sum,
        w.ct_threads,
        if w.ct_skipped_releases_sum > 0 {
            format!("{:.2}", w.plant_observed_misses as f64 / w.ct_skipped_releases_sum as f64)
        } else {
            "-".into()
        }
    );
    for x in &w.warnings {
        println!("warning: {x}");
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.retain(|x| x.is_finite());
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn print_summary(all: &[ChainWindow], variants: &[Variant]) {
    println!("\nsummary: medians over windows (µs: p50 p99 p99.9)");
    for v in variants {
        let ws: Vec<&ChainWindow> = all.iter().filter(|w| w.variant == v.name).collect();
        if ws.is_empty() {
            continue;
        }
        let med3 = |f: &dyn Fn(&ChainWindow) -> Option<P3>| {
            let xs: Vec<P3> = ws.iter().filter_map(|w| f(w)).collect();
            P3 {
                p50: median(xs.iter().map(|p| p.p50).collect()),
                p99: median(xs.iter().map(|p| p.p99).collect()),
                p999: median(xs.iter().map(|p| p.p999).collect()),
            }
        };
        println!("{}:", v.name);
        let mut names: Vec<String> = ws[0].stages.iter().map(|s| s.stage.clone()).collect();
        names.dedup();
        for n in names {
            let row = |w: &ChainWindow| w.stages.iter().find(|s| s.stage == n).cloned();
            let wk = med3(&|w| row(w).map(|s| s.wakeup_us));
            let ra = med3(&|w| row(w).and_then(|s| s.ratio));
            let trig = row(ws[0]).map(|s| s.trigger).unwrap_or_default();
            println!("  {:<16} {:<6} {}   ratio to cyclictest {}", n, trig, p3(&wk), r3(&Some(ra)));
        }
        println!("  {:<23} {}", "end-to-end", p3(&med3(&|w| w.end_to_end_us)));
        println!("  {:<23} {}", "actuation delay", p3(&med3(&|w| w.actuation_delay_us)));
        let misses: u64 = ws.iter().map(|w| w.plant_observed_misses).sum();
        let cycles: u64 = ws.iter().map(|w| w.cycles).sum();
        let ct: i64 = ws.iter().map(|w| w.ct_skipped_releases_sum).sum();
        println!("  plant-observed misses {misses} of {cycles} cycles; cyclictest skipped releases (all CPUs) {ct}");
    }
}

/// Writes every window as JSON.
pub fn write_json(path: &Path, all: &[ChainWindow], variants: &[Variant]) -> Result<(), ChainError> {
    #[derive(Serialize)]
    struct Out<'a> {
        variants: &'a [Variant],
        windows: &'a [ChainWindow],
    }
    let text = serde_json::to_string_pretty(&Out { variants, windows: all }).map_err(ChainError::Json)?;
    std::fs::write(path, text + "\n").map_err(io(path))
}

/// Per-variant map name → config file written into `work` from `base`.
pub fn write_variants(base: &str, work: &Path, names: &[&str]) -> Result<Vec<Variant>, ChainError> {
    let mut out = Vec::new();
    let table: BTreeMap<&str, (&str, &str)> = [
        ("time-socket", ("time", "socket")),
        ("event-socket", ("event", "socket")),
        ("event-semaphore", ("event", "semaphore")),
    ]
    .into_iter()
    .collect();
    for n in names {
        let (t, tr) = table.get(n).ok_or_else(|| ChainError::UnknownVariant { name: n.to_string() })?;
        let p = work.join(format!("launch-{n}.toml"));
        std::fs::write(&p, variant_text(base, t, tr).map_err(ChainError::VariantText)?).map_err(io(&p))?;
        out.push(Variant { name: n.to_string(), config: p });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_set_the_trigger_and_transport_and_keep_the_rest() {
        let base = "[pipeline]\nperiod_us = 500\ntrigger = \"event\"\n[stages.controller]\ncore = 1\nphase_us = 300\ntrigger = \"spin\"\n";
        let v: toml::Value = toml::from_str(&variant_text(base, "time", "socket").unwrap()).unwrap();
        assert_eq!(v["pipeline"]["trigger"].as_str(), Some("time"));
        assert_eq!(v["pipeline"]["event_transport"].as_str(), Some("socket"));
        assert_eq!(v["pipeline"]["period_us"].as_integer(), Some(500));
        assert!(v["stages"]["controller"].get("trigger").is_none());
        assert!(v["stages"]["controller"].get("phase_us").is_none(), "time trigger: default phases");
        let v: toml::Value = toml::from_str(&variant_text(base, "event", "semaphore").unwrap()).unwrap();
        assert_eq!(v["stages"]["controller"]["phase_us"].as_integer(), Some(300));
        assert_eq!(pipeline_cpus("[stages.a]\ncore = 1\n[stages.b]\ncore = 0\n[stages.c]\ncore = 1\n"), vec![0, 1]);
    }
}
