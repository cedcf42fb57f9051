//! `swap`: long series of estimator hot-swaps on the running pipeline (real time), with
//! cyclictest beside each as the host's noise reference. By default three series (issue 11's
//! honest measurement): without load, with one busy-loop process, and to changed parameters
//! (L = 30 → 60); `--series` picks others (`L45` for L = 30 → 45). For each it prints the swap
//! durations and where their time goes, the switch step against the p99.9 step of normal
//! running, the cycles without a fresh estimate and the plant-observed misses in the swap
//! windows against the same-length windows before them (with a 95 % bootstrap interval of the
//! mean per-swap difference), and each peer's compute p99.9 inside the swap windows against
//! outside them. A benchmark: it reports, it asserts nothing.

use backdrive_report::{Report, SwapRecord};
use backdrive_types::StageId;
use clap::Parser;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Parser, Debug)]
#[command(name = "swap")]
struct Args {
    /// Base launch configuration.
    #[arg(long, default_value = "launch.toml")]
    config: PathBuf,
    /// Swaps per series.
    #[arg(long, default_value_t = 40)]
    swaps: usize,
    /// Seconds between swap starts.
    #[arg(long, default_value_t = 0.5)]
    interval_s: f64,
    /// Each swap starts a pseudo-random 0 … this many seconds after its slot (default
    /// `interval_s` − 0.3 s, at least 0), so that the swap windows and the windows before them
    /// sample every phase of periodic host activity alike. On the development VM the host
    /// stalls a vCPU for ~6 ms at a fixed phase of a 100 ms grid (ftrace); swaps every exact
    /// 0.5 s would put that phase at the same point of every swap.
    #[arg(long)]
    dither_s: Option<f64>,
    /// Seed of the dither (the same seed gives the same schedule).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The series to run, in order: `idle` (no load), `load` (one busy-loop process), `L60` and
    /// `L45` (changed parameters, no load), or `custom` (`--load` and `--set`).
    #[arg(long, value_delimiter = ',', default_value = "idle,load,L60")]
    series: Vec<String>,
    /// `custom` series: `key=value` overrides every swap applies.
    #[arg(long = "set")]
    sets: Vec<String>,
    /// `custom` series: busy-loop processes (SCHED_OTHER) running during it.
    #[arg(long, default_value_t = 0)]
    load: usize,
    /// Run cyclictest on this CPU beside the pipeline (skipped if not installed).
    #[arg(long, default_value_t = 1)]
    ct_cpu: usize,
    /// The backdrive binary (default: next to this binary, else target/release/backdrive).
    #[arg(long)]
    backdrive: Option<PathBuf>,
}

fn find_backdrive(a: &Args) -> Result<PathBuf, backdrive_bench::BackdriveNotFound> {
    backdrive_bench::find_backdrive(a.backdrive.as_deref())
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

/// One series: its name, busy-loop processes and the swaps' overrides.
struct Series {
    name: String,
    load: usize,
    sets: Vec<String>,
}

fn series_of(a: &Args, name: &str) -> Option<Series> {
    let l = |v: &str| vec![format!("estimator.observer_gain_per_s={v}")];
    let (load, sets) = match name {
        "idle" => (0, vec![]),
        "load" => (1, vec![]),
        "L60" => (0, l("60")),
        "L45" => (0, l("45")),
        "custom" => (a.load, a.sets.clone()),
        _ => return None,
    };
    Some(Series { name: name.to_string(), load, sets })
}

fn main() {
    let a = Args::parse();
    let exe = find_backdrive(&a).unwrap_or_else(|e| {
        eprintln!("swap: {e}");
        std::process::exit(2)
    });
    let base = std::fs::read_to_string(&a.config).unwrap_or_else(|e| {
        eprintln!("swap: {}: {e}", a.config.display());
        std::process::exit(2)
    });
    if base.contains("[swap]") {
        eprintln!("swap: {} already has a [swap] table; use one without", a.config.display());
        std::process::exit(2);
    }
    let series: Vec<Series> = a
        .series
        .iter()
        .map(|n| {
            series_of(&a, n).unwrap_or_else(|| {
                eprintln!("swap: unknown series {n:?} (idle, load, L60, L45, custom)");
                std::process::exit(2)
            })
        })
        .collect();
    let mut failed = false;
    for s in &series {
        failed |= !run_series(&a, &exe, &base, s);
    }
    if failed {
        std::process::exit(1);
    }
}

/// Runs one series and prints its figures; false if the run failed.
fn run_series(a: &Args, exe: &std::path::Path, base: &str, series: &Series) -> bool {
    let stamp = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("backdrive-bench-swap-{stamp}-{}-{}", std::process::id(), series.name));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let dither_s = a.dither_s.unwrap_or((a.interval_s - 0.3).max(0.0));
    let mut rng = a.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = move || {
        // xorshift64*: a fixed, seedable schedule without another dependency
        rng ^= rng >> 12;
        rng ^= rng << 25;
        rng ^= rng >> 27;
        (rng.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let at: Vec<String> =
        (0..a.swaps).map(|i| format!("{:.4}", 0.5 + a.interval_s * i as f64 + dither_s * uniform())).collect();
    let sets: Vec<String> = series.sets.iter().map(|s| format!("{s:?}")).collect();
    let duration = 0.5 + a.interval_s * a.swaps as f64 + 1.0;
    let cfg = dir.join("launch.toml");
    std::fs::write(&cfg, format!("{base}\n[swap]\nswap_at_s = [{}]\nset = [{}]\n", at.join(", "), sets.join(", ")))
        .expect("write config");

    let mut load: Vec<std::process::Child> = (0..series.load)
        .filter_map(|_| Command::new("sh").args(["-c", "while :; do :; done"]).stdout(Stdio::null()).spawn().ok())
        .collect();
    let ct_json = dir.join("cyclictest.json");
    let ct = Command::new("cyclictest")
        .args(["-m", "-p", "80", "-i", "500", "-q", "-h", "20000", "-a"])
        .arg(a.ct_cpu.to_string())
        .arg("-D")
        .arg(format!("{}", duration.ceil() as u64))
        .arg(format!("--json={}", ct_json.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok();
    println!(
        "== series {}: {} swaps every {} s (each dithered 0 … {dither_s:.2} s, seed {}) for {duration:.1} s, {} busy-loop processes, set [{}], cyclictest {}",
        series.name,
        a.swaps,
        a.interval_s,
        a.seed,
        series.load,
        series.sets.join(", "),
        if ct.is_some() { "beside it" } else { "not installed" }
    );
    let out = dir.join("out");
    let st = Command::new(exe)
        .current_dir(backdrive_bench::workspace_root())
        .arg("launch")
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .arg("--duration")
        .arg(format!("{duration:.1}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    for l in &mut load {
        let _ = l.kill();
        let _ = l.wait();
    }
    let ct_max = ct.and_then(|mut c| {
        let _ = c.wait();
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&ct_json).ok()?).ok()?;
        v["thread"]["0"]["max"].as_u64()
    });
    if !st.as_ref().is_ok_and(|s| s.success()) {
        println!("swap: the run failed ({st:?}); run folder under {}", out.display());
        return false;
    }
    let run = std::fs::read_dir(&out).ok().and_then(|d| d.flatten().map(|e| e.path()).max()).expect("run folder");
    let rep = Report::load(&run).expect("report.json");
    report_series(&rep, &run, a, ct_max);
    true
}

/// Where in the swaps the plant-observed misses and the commands from a stale estimate
/// (`cmd_cycle` ≠ `cycle` in `trace.csv`) fall: per phase of the swap (start → ready → first
/// judged trial cycle → switch → old exited), summed over the ok swaps, with each phase's
/// rate per 1000 cycles against the same-length windows before the swaps.
fn misses_by_phase(rep: &Report, run: &std::path::Path, ok: &[&SwapRecord]) {
    let Ok(f) = std::fs::File::open(run.join("trace.csv")) else { return };
    let (mut missed, mut stale, mut held) = (Vec::new(), Vec::new(), Vec::new());
    use backdrive_types::flags;
    for r in backdrive_report::trace_rows(std::io::BufReader::new(f)).flatten() {
        if r.flags & flags::MISSED != 0 {
            missed.push(r.cycle);
        }
        if r.cmd_cycle != r.cycle {
            stale.push(r.cycle);
        } else if r.cmd_flags & (flags::FALLBACK | flags::SAFE_OUTPUT) != 0 {
            // on time, but held or safe: no valid estimate of this cycle (typically an invalid
            // sensor sample, the plant's registers late)
            held.push(r.cycle);
        }
    }
    let per_ms = 1e6 / rep.period_ns.max(1) as f64;
    const PHASES: [&str; 5] =
        ["before (same length)", "start → ready", "ready → trial", "trial → switch", "switch → exited"];
    let mut cycles = [0u64; 5];
    let (mut m, mut s, mut h) = ([0u64; 5], [0u64; 5], [0u64; 5]);
    for w in ok {
        let at = |ms: f64| w.start_cycle + (ms * per_ms).round() as u64;
        let len = w.end_cycle.saturating_sub(w.start_cycle);
        let b = [
            w.start_cycle.saturating_sub(len),
            w.start_cycle,
            at(w.ready_after_ms).min(w.switch_cycle),
            at(w.trial_after_ms).min(w.switch_cycle),
            w.switch_cycle,
            w.end_cycle.max(w.switch_cycle),
        ];
        for p in 0..5 {
            let (lo, hi) = (b[p], b[p + 1].max(b[p]));
            cycles[p] += hi - lo;
            m[p] += missed.iter().filter(|&&c| c >= lo && c < hi).count() as u64;
            s[p] += stale.iter().filter(|&&c| c >= lo && c < hi).count() as u64;
            h[p] += held.iter().filter(|&&c| c >= lo && c < hi).count() as u64;
        }
    }
    println!("where they fall (summed over the ok swaps; per 1000 cycles of the phase):");
    for p in 0..5 {
        let rate =
            |n: u64| if cycles[p] > 0 { format!("{:.2}", 1000.0 * n as f64 / cycles[p] as f64) } else { "n/a".into() };
        println!(
            "  {:<22} {:>7} cycles   plant misses {:>4} ({:>6})   stale-estimate commands {:>4} ({:>6})   held on time {:>4} ({:>6})",
            PHASES[p],
            cycles[p],
            m[p],
            rate(m[p]),
            s[p],
            rate(s[p]),
            h[p],
            rate(h[p])
        );
    }
}

fn report_series(rep: &Report, run: &std::path::Path, a: &Args, ct_max: Option<u64>) {
    let swaps = &rep.swaps;
    let ok: Vec<&SwapRecord> = rep.ok_swaps().collect();
    let mut dur: Vec<f64> = ok.iter().map(|w| w.duration_ms).collect();
    let mut ready: Vec<f64> = ok.iter().map(|w| w.ready_after_ms).collect();
    let mut trial: Vec<f64> = ok.iter().map(|w| w.trial_after_ms).collect();
    let mut sw: Vec<f64> = ok.iter().map(|w| w.switch_after_ms).collect();
    let mut stop: Vec<f64> = ok.iter().map(|w| w.duration_ms - w.switch_after_ms).collect();
    let mut step: Vec<f64> = ok.iter().map(|w| w.max_abs_dtau_at_switch_nm).collect();
    let mut p999: Vec<f64> = ok.iter().map(|w| w.p999_abs_dtau_normal_nm).collect();
    let bumpless = ok.iter().filter(|w| w.max_abs_dtau_at_switch_nm <= w.p999_abs_dtau_normal_nm).count();
    println!(
        "{} of {} swaps ok ({:.0} %), run folder {}",
        ok.len(),
        swaps.len(),
        100.0 * ok.len() as f64 / swaps.len().max(1) as f64,
        run.display()
    );
    for w in swaps.iter().filter(|w| !w.ok) {
        println!("  rolled back: {}", w.reason.as_deref().unwrap_or("?"));
    }
    let row = |name: &str, v: &mut Vec<f64>, unit: &str, scale: f64| {
        println!(
            "{name:<38} p50 {:>10.3}  p90 {:>10.3}  p99 {:>10.3}  max {:>10.3}  {unit}",
            pct(v, 0.5) * scale,
            pct(v, 0.9) * scale,
            pct(v, 0.99) * scale,
            pct(v, 1.0) * scale
        );
    };
    row("swap duration (start → old exited)", &mut dur, "ms", 1.0);
    row("  start → new process ready", &mut ready, "ms", 1.0);
    row("  start → first judged trial cycle", &mut trial, "ms", 1.0);
    row("  start → switch", &mut sw, "ms", 1.0);
    row("  switch → old process exited", &mut stop, "ms", 1.0);
    row("|Δτ_m| at the switch cycle", &mut step, "mNm", 1e3);
    row("p99.9 |Δτ_m| of normal running", &mut p999, "mNm", 1e3);
    println!(
        "bumpless (step ≤ normal p99.9): {bumpless} of {}; ratio of median step to median p99.9: {:.3}",
        ok.len(),
        pct(&mut step, 0.5) / pct(&mut p999, 0.5)
    );
    let unmatched: u64 = ok.iter().map(|w| w.unmatched_input_cycles).sum();
    println!("trial cycles not judged (the two estimates from different inputs): {unmatched}");
    // paired per swap: in the window against the same-length window before it
    let paired = |f: fn(&SwapRecord) -> Option<(u64, u64)>, what: &str| {
        let pairs: Vec<(u64, u64)> = ok.iter().filter_map(|w| f(w)).collect();
        let (i, b): (u64, u64) = pairs.iter().fold((0, 0), |(i, b), p| (i + p.0, b + p.1));
        let diffs: Vec<f64> = pairs.iter().map(|p| p.0 as f64 - p.1 as f64).collect();
        let ci = backdrive_bench::bootstrap_mean_interval(&diffs, 10_000, 0.95, 0x5eed);
        println!(
            "{what}: {i} in the swap windows, {b} in the windows before (ratio {}); per swap, mean difference {:+.2} (95 % bootstrap interval {})",
            if b > 0 { format!("{:.2}", i as f64 / b as f64) } else { "n/a".into() },
            diffs.iter().sum::<f64>() / diffs.len().max(1) as f64,
            ci.map_or("n/a".into(), |(lo, hi)| format!("{lo:+.2} … {hi:+.2}"))
        );
    };
    paired(
        |w| w.cycles_without_fresh_estimate_before.map(|b| (w.cycles_without_fresh_estimate, b)),
        "cycles without a fresh estimate",
    );
    paired(|w| Some((w.misses_in_window?, w.misses_in_window_before?)), "plant-observed misses");
    misses_by_phase(rep, run, &ok);
    println!(
        "whole run: {} plant-observed misses of {} cycles",
        rep.plant_observed_misses.map_or("null".to_string(), |m| m.to_string()),
        rep.cycles
    );
    println!(
        "compute p99.9 (µs), inside the swap windows / outside them (max inside / outside); connection slots taken, longest step:"
    );
    for id in [StageId::SensorReader, StageId::Estimator, StageId::Controller, StageId::ActuatorWriter] {
        if let Some(s) = rep.stages.of(id) {
            let q = |x: Option<backdrive_rt::histo::Summary>, f: fn(&backdrive_rt::histo::Summary) -> u64| {
                x.as_ref().map(|x| f(x) as f64 / 1e3)
            };
            let (i, o) = (q(s.compute_in_swaps_ns, |x| x.p999), q(s.compute_outside_swaps_ns, |x| x.p999));
            let (mi, mo) = (q(s.compute_in_swaps_ns, |x| x.max), q(s.compute_outside_swaps_ns, |x| x.max));
            let f = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{v:.1}"));
            println!(
                "  {:<16} {:>8} / {:>8}  (ratio {})   max {:>7} / {:>7}   slots {:>4}, longest {:.1} µs",
                id.name(),
                f(i),
                f(o),
                match (i, o) {
                    (Some(i), Some(o)) if o > 0.0 => format!("{:.2}", i / o),
                    _ => "n/a".into(),
                },
                f(mi),
                f(mo),
                s.counters.connect_slots,
                s.counters.connect_slot_max_ns as f64 / 1e3
            );
        }
    }
    // the candidates' ports created after their cycle's connection slot (the peers then met
    // them in a send or receive, inside a cycle)
    let (mut late, mut cands) = (0u64, 0u64);
    for g in &rep.estimator_generations {
        let path = run.join("stats").join(format!("estimator.g{}.json", g.generation));
        if let Some(st) = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str::<backdrive_rt::stats::StageStats>(&t).ok())
        {
            late += st.counters.join_ports_late;
            cands += 1;
        }
    }
    println!("candidates' ports created too late for their connection slot: {late} over {cands} candidates");
    match ct_max {
        Some(m) => println!("cyclictest beside it (CPU {}, prio 80, 500 µs): max wake-up latency {m} µs", a.ct_cpu),
        None => println!("cyclictest: not run (install rt-tests for the host's noise reference)"),
    }
    println!("host: {}", if rep.host.uname.is_empty() { "?" } else { &rep.host.uname });
}
