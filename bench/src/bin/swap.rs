//! `swap`: a long series of estimator hot-swaps on the running pipeline (real time), under
//! optional CPU load, with cyclictest beside it as the host's noise reference. Prints the
//! distribution of swap durations, of the switch cycle's command step against the p99.9 step
//! of normal running, the hand-over gaps, and plant-observed misses in the swap windows
//! against the same-length windows before them. A benchmark: it reports, it asserts nothing.

use backdrive_report::{Report, SwapRecord};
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
    /// Number of swaps.
    #[arg(long, default_value_t = 60)]
    swaps: usize,
    /// Seconds between swap starts.
    #[arg(long, default_value_t = 0.8)]
    interval_s: f64,
    /// `key=value` overrides every swap applies (e.g. estimator.observer_gain_per_s=60).
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Busy-loop processes (SCHED_OTHER) running during the series.
    #[arg(long, default_value_t = 1)]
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

fn main() {
    let a = Args::parse();
    let exe = find_backdrive(&a).unwrap_or_else(|e| {
        eprintln!("swap: {e}");
        std::process::exit(2)
    });
    let stamp = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("backdrive-bench-swap-{stamp}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let base = std::fs::read_to_string(&a.config).unwrap_or_else(|e| {
        eprintln!("swap: {}: {e}", a.config.display());
        std::process::exit(2)
    });
    if base.contains("[swap]") {
        eprintln!("swap: {} already has a [swap] table; use one without", a.config.display());
        std::process::exit(2);
    }
    let at: Vec<String> = (0..a.swaps).map(|i| format!("{:.3}", 0.5 + a.interval_s * i as f64)).collect();
    let sets: Vec<String> = a.sets.iter().map(|s| format!("{s:?}")).collect();
    let duration = 0.5 + a.interval_s * a.swaps as f64 + 1.0;
    let cfg = dir.join("launch.toml");
    std::fs::write(&cfg, format!("{base}\n[swap]\nswap_at_s = [{}]\nset = [{}]\n", at.join(", "), sets.join(", ")))
        .expect("write config");

    let mut load: Vec<std::process::Child> = (0..a.load)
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
    eprintln!(
        "swap: {} swaps every {} s for {duration:.1} s, {} busy-loop processes, cyclictest {}",
        a.swaps,
        a.interval_s,
        a.load,
        if ct.is_some() { "beside it" } else { "not installed" }
    );
    let out = dir.join("out");
    let st = Command::new(&exe)
        .current_dir(backdrive_bench::workspace_root())
        .arg("launch")
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .arg("--duration")
        .arg(format!("{duration:.1}"))
        .stdout(Stdio::null())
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
        eprintln!("swap: the run failed ({st:?}); run folder under {}", out.display());
        std::process::exit(1);
    }
    let run = std::fs::read_dir(&out).ok().and_then(|d| d.flatten().map(|e| e.path()).max()).expect("run folder");
    let rep = Report::load(&run).expect("report.json");
    let swaps = &rep.swaps;
    let ok: Vec<&SwapRecord> = rep.ok_swaps().collect();
    let mut dur: Vec<f64> = ok.iter().map(|w| w.duration_ms).collect();
    let mut sw: Vec<f64> = ok.iter().map(|w| w.switch_after_ms).collect();
    let mut step: Vec<f64> = ok.iter().map(|w| w.max_abs_dtau_at_switch_nm).collect();
    let mut p999: Vec<f64> = ok.iter().map(|w| w.p999_abs_dtau_normal_nm).collect();
    let bumpless = ok.iter().filter(|w| w.max_abs_dtau_at_switch_nm <= w.p999_abs_dtau_normal_nm).count();
    let sum = |f: fn(&SwapRecord) -> Option<u64>| ok.iter().map(|w| f(w).unwrap_or(0)).sum::<u64>();
    println!("backdrive swap bench: {} of {} swaps ok (run folder {})", ok.len(), swaps.len(), run.display());
    for w in swaps.iter().filter(|w| !w.ok) {
        println!("  rolled back: {}", w.reason.as_deref().unwrap_or("?"));
    }
    let row = |name: &str, v: &mut Vec<f64>, unit: &str, scale: f64| {
        println!(
            "{name:<34} p50 {:>10.3}  p90 {:>10.3}  p99 {:>10.3}  max {:>10.3}  {unit}",
            pct(v, 0.5) * scale,
            pct(v, 0.9) * scale,
            pct(v, 0.99) * scale,
            pct(v, 1.0) * scale
        );
    };
    row("swap duration (start → old exited)", &mut dur, "ms", 1.0);
    row("start → switch", &mut sw, "ms", 1.0);
    row("|Δτ_m| at the switch cycle", &mut step, "mNm", 1e3);
    row("p99.9 |Δτ_m| of normal running", &mut p999, "mNm", 1e3);
    println!(
        "bumpless (step ≤ normal p99.9): {bumpless} of {}; ratio of median step to median p99.9: {:.3}",
        ok.len(),
        pct(&mut step, 0.5) / pct(&mut p999, 0.5)
    );
    println!(
        "cycles without a fresh estimate: {} in the swap windows, {} in the same-length windows before",
        sum(|w| Some(w.cycles_without_fresh_estimate)),
        sum(|w| w.cycles_without_fresh_estimate_before)
    );
    let (mi, mb) = (sum(|w| w.misses_in_window), sum(|w| w.misses_in_window_before));
    println!(
        "plant-observed misses: {mi} in the swap windows, {mb} in the same-length windows before (ratio {:.2}); whole run {} of {}",
        if mb > 0 { mi as f64 / mb as f64 } else { f64::NAN },
        rep.plant_observed_misses.map_or("null".to_string(), |m| m.to_string()),
        rep.cycles
    );
    match ct_max {
        Some(m) => println!("cyclictest beside it (CPU {}, prio 80, 500 µs): max wake-up latency {m} µs", a.ct_cpu),
        None => println!("cyclictest: not run (install rt-tests for the host's noise reference)"),
    }
    println!("host: {}", if rep.host.uname.is_empty() { "?" } else { &rep.host.uname });
}
