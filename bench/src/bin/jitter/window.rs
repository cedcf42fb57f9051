//! One window: cyclictest and the pipeline side by side on one CPU, and its figures.

use crate::error::{io, JitterError};
use crate::Args;
use backdrive_bench::{
    ct_expected_cycles, ct_missed, excess, parse_cyclictest_json, parse_hgrm, ratio, resolve_app_quantile,
    toml_get_int, AppSource, Compared, CtThread, HdrSummary, Hgrm, PipelineReport, Quantile, StageReport, Trigger,
    PERCENTILES,
};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(Serialize, Clone)]
pub(crate) struct PctRow {
    pub(crate) label: &'static str,
    pub(crate) app_us: u64,
    pub(crate) app_source: AppSource,
    /// The one-definition percentile bracketed from the .hgrm rows, floor µs.
    pub(crate) app_hgrm_bracket_us: (u64, u64),
    pub(crate) ct: Quantile,
    pub(crate) ratio: Option<f64>,
    pub(crate) excess_us: Option<i64>,
}

#[derive(Serialize, Clone)]
pub(crate) struct Counts {
    pub(crate) app: u64,
    pub(crate) ct: Option<u64>,
    pub(crate) ratio: Option<f64>,
}

#[derive(Serialize, Clone)]
pub(crate) struct Timeline {
    /// Seconds from the window's start.
    pub(crate) ct_start_s: f64,
    pub(crate) pipeline_start_s: f64,
    pub(crate) ct_end_s: f64,
    pub(crate) pipeline_end_s: f64,
}

#[derive(Serialize, Clone)]
pub(crate) struct Window {
    pub(crate) index: usize,
    pub(crate) trigger: Trigger,
    pub(crate) compared_stage: &'static str,
    pub(crate) cpu: i64,
    pub(crate) stage_priority: i64,
    pub(crate) ct_priority: i64,
    pub(crate) duration_s: u64,
    pub(crate) unix_start_s: u64,
    pub(crate) app_samples: u64,
    pub(crate) ct_samples: u64,
    pub(crate) percentiles: Vec<PctRow>,
    pub(crate) ge_100us: Counts,
    /// `≥ P` (the period, 500 µs by default).
    pub(crate) ge_period: Counts,
    pub(crate) period_us: u64,
    pub(crate) app_stage_missed_releases: u64,
    pub(crate) app_stage_miss_events: u64,
    pub(crate) plant_observed_misses: u64,
    pub(crate) plant_observed_miss_events: Option<u64>,
    pub(crate) pipeline_cycles: u64,
    pub(crate) ct_cycles: u64,
    pub(crate) ct_expected_cycles: u64,
    pub(crate) ct_missed_releases: i64,
    pub(crate) missed_ratio_stage_over_ct: Option<f64>,
    /// Plant-observed misses of the whole pipeline per cyclictest missed release, same window:
    /// the machine phase divided out (cyclictest's misses measure how bad the window was).
    pub(crate) plant_misses_per_ct_missed: Option<f64>,
    pub(crate) ct_min_us: u64,
    pub(crate) ct_avg_us: f64,
    pub(crate) ct_max_us: u64,
    pub(crate) app_summary_ns: Option<HdrSummary>,
    pub(crate) stages: BTreeMap<String, StageReport>,
    pub(crate) timeline: Timeline,
    pub(crate) pipeline_exit: Option<i32>,
    pub(crate) ct_exit: Option<i32>,
    pub(crate) run_dir: PathBuf,
    pub(crate) ct_json: PathBuf,
    pub(crate) warnings: Vec<String>,
}

pub(crate) fn unix_now() -> u64 {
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

pub(crate) struct Plan {
    pub(crate) base_text: String,
    pub(crate) variants: BTreeMap<Trigger, PathBuf>,
    pub(crate) period_us: u64,
}

pub(crate) fn stage_core_prio(cfg: &str, c: Compared) -> (i64, i64) {
    let sec = format!("stages.{}", c.stage());
    let (dc, dp) = match c {
        Compared::Plant => (0, 85),
        Compared::SensorReader => (1, 80),
    };
    (toml_get_int(cfg, &sec, "core").unwrap_or(dc), toml_get_int(cfg, &sec, "priority").unwrap_or(dp))
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn run_window(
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
