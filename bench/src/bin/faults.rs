//! The fault campaign (issue 16): `kill -9` and SIGSTOP of every pipeline process at random
//! instants of real-time runs, at least 20 trials each, plus hostile inputs that need no
//! timing (bad values, stale folders). Prints one row per (process, fault): the exit codes
//! seen, whether the launcher named the process, whether the motor ended at zero, and how many
//! periods the plant applied a non-zero torque after the fault (from `trace.csv` and the
//! run's epoch).
//!
//! `cargo build --release -p launcher -p backdrive-bench && target/release/faults --trials 20`
//! (about 25 minutes on the 2-vCPU VM). Not a test: it measures. The fast assertions are in
//! `tests/faults.rs`.

use backdrive_report::Report;
use clap::Parser;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(about = "kill -9 / SIGSTOP every process at random instants and tabulate the outcome")]
struct Args {
    /// Trials per (process, fault).
    #[arg(long, default_value_t = 20)]
    trials: usize,
    /// Length of each real-time run (s); the fault comes at a random instant in its first half.
    #[arg(long, default_value_t = 3.0)]
    duration_s: f64,
    /// The config every trial uses.
    #[arg(long, default_value = "launch.toml")]
    config: PathBuf,
    /// Only these processes (default: all six).
    #[arg(long = "only")]
    only: Vec<String>,
    /// The backdrive binary (default: next to this binary, else target/release/backdrive).
    #[arg(long)]
    backdrive: Option<PathBuf>,
    /// Seed of the instants.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

const VICTIMS: [&str; 6] = ["plant", "sensor-reader", "estimator", "controller", "actuator-writer", "recorder"];

fn find_backdrive(a: &Args) -> Result<PathBuf, backdrive_bench::BackdriveNotFound> {
    backdrive_bench::find_backdrive(a.backdrive.as_deref())
}

/// xorshift64*: the instants, reproducible from the seed.
struct Rng(u64);
impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a plain clock read into a local.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One trial's outcome.
struct Outcome {
    code: Option<i32>,
    named: bool,
    motor_zero_at_end: Option<bool>,
    /// Periods the plant applied a non-zero torque after the fault's cycle (None: no trace or
    /// no epoch; the plant itself was the victim).
    driven_after: Option<u64>,
    restarted: bool,
    verdict: String,
}

fn run_dir(out: &Path) -> Option<PathBuf> {
    let mut d: Vec<PathBuf> = std::fs::read_dir(out).ok()?.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    d.sort();
    d.pop()
}

fn trial(exe: &Path, cfg: &Path, dir: &Path, victim: &str, sig: i32, at: Duration, duration_s: f64) -> Outcome {
    let out = dir.join("out");
    let _ = std::fs::remove_dir_all(&out);
    let mut child = Command::new(exe)
        .args(["launch", "--duration", &duration_s.to_string(), "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start backdrive");
    let t = Instant::now();
    let pids = loop {
        if let Some(s) = run_dir(&out).and_then(|r| std::fs::read_to_string(r.join("pids.json")).ok()) {
            if let Ok(v) = serde_json::from_str::<Value>(&s) {
                break v;
            }
        }
        if t.elapsed() > Duration::from_secs(60) || child.try_wait().ok().flatten().is_some() {
            let _ = child.kill();
            return Outcome {
                code: None,
                named: false,
                motor_zero_at_end: None,
                driven_after: None,
                restarted: false,
                verdict: "did not start".into(),
            };
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    std::thread::sleep(at);
    let pid = pids[victim].as_i64().unwrap_or(0) as i32;
    let fault_ns = now_ns();
    // SAFETY: signalling a pipeline process of this trial.
    unsafe { libc::kill(pid, sig) };
    let o = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    let run = run_dir(&out);
    let rep: Option<Report> = run.as_ref().and_then(|r| Report::load(r).ok());
    let named = err.contains(&format!("{victim} (pid {pid})"));
    // (a non-finite figure is `null` in report.json: not a number the motor ended at)
    let final_nm = rep.as_ref().and_then(|r| r.plant.as_ref()).map(|p| p.final_applied_nm).filter(|x| x.is_finite());
    let restarted =
        rep.as_ref().is_some_and(|r| r.restarts.iter().any(|r| i64::from(r.dead_pid) == i64::from(pid) && r.ok));
    let driven_after = (|| {
        let run = run.as_ref()?;
        let rep = rep.as_ref()?;
        let t0 = Some(rep.t0_ns).filter(|&t| t > 0)?;
        let period = rep.period_ns;
        let k_fault = fault_ns.saturating_sub(t0) / period;
        let rows = backdrive_report::read_trace(run).ok()?;
        let mut last_driven = None;
        for r in rows {
            if r.cycle >= k_fault && r.tau_m_nm != 0.0 {
                last_driven = Some(r.cycle);
            }
        }
        Some(last_driven.map_or(0, |k| k - k_fault + 1))
    })();
    Outcome {
        code: o.status.code(),
        named,
        motor_zero_at_end: final_nm.map(|x| x == 0.0),
        driven_after: if victim == "plant" || victim == "estimator" { None } else { driven_after },
        restarted,
        verdict: rep.as_ref().map_or("", |r| r.verdict.as_str()).chars().take(100).collect(),
    }
}

fn main() {
    let a = Args::parse();
    let exe = find_backdrive(&a).unwrap_or_else(|e| {
        eprintln!("faults: {e}");
        std::process::exit(2)
    });
    let dir = std::env::temp_dir().join(format!("backdrive-bench-faults-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let cfg = a.config.clone();
    let mut rng = Rng(a.seed.max(1));
    let victims: Vec<&str> =
        VICTIMS.iter().copied().filter(|v| a.only.is_empty() || a.only.iter().any(|o| o == v)).collect();
    println!(
        "| process | fault | trials | exit codes | named | motor 0 at end | periods driven after the fault (max) | restarted |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for victim in victims {
        for (sig, sname) in [(libc::SIGKILL, "kill -9"), (libc::SIGSTOP, "SIGSTOP")] {
            let mut codes = std::collections::BTreeMap::<String, usize>::new();
            let (mut named, mut zero, mut zero_known, mut restarted) = (0, 0, 0, 0);
            let mut driven: Vec<u64> = Vec::new();
            let mut odd = Vec::new();
            for _ in 0..a.trials {
                let at = Duration::from_secs_f64(0.2 + rng.next_f64() * (a.duration_s * 0.5));
                let o = trial(&exe, &cfg, &dir, victim, sig, at, a.duration_s);
                *codes.entry(o.code.map_or("none".into(), |c| c.to_string())).or_default() += 1;
                named += o.named as usize;
                if o.code == Some(0) {
                    odd.push(format!("exit 0: {}", o.verdict));
                }
                if let Some(z) = o.motor_zero_at_end {
                    zero_known += 1;
                    zero += z as usize;
                    if !z {
                        odd.push(format!("motor not at zero: {}", o.verdict));
                    }
                }
                restarted += o.restarted as usize;
                if let Some(d) = o.driven_after {
                    driven.push(d);
                }
            }
            let codes: Vec<String> = codes.iter().map(|(c, n)| format!("{c}×{n}")).collect();
            driven.sort_unstable();
            let driven_s = match driven.last() {
                Some(m) => format!("{m} (median {})", driven[driven.len() / 2]),
                None => "n/a".into(),
            };
            println!(
                "| {victim} | {sname} | {} | {} | {named}/{} | {zero}/{zero_known} | {driven_s} | {restarted}/{} |",
                a.trials,
                codes.join(" "),
                a.trials,
                a.trials
            );
            for v in odd.iter().take(3) {
                println!("|  | {v} | | | | | | |");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
