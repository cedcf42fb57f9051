//! Helpers shared by the end-to-end tests in `tests/`: build and locate the `backdrive`
//! binary, write configs, run the pipeline, read its run folder.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The workspace root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Builds the `backdrive` binary (same profile as the tests) once and returns its path.
pub fn backdrive() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let st = Command::new(cargo)
            .current_dir(root())
            .args(["build", "-q", "-p", "launcher", "--bin", "backdrive"])
            .status()
            .expect("run cargo build");
        assert!(st.success(), "building backdrive failed");
        // tests run from target/<profile>/deps/<test>-<hash>
        let exe = std::env::current_exe().unwrap();
        let dir = exe.parent().unwrap().parent().unwrap();
        let bin = dir.join("backdrive");
        assert!(bin.exists(), "{} missing", bin.display());
        bin
    })
}

/// A fresh temporary folder for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("backdrive-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shipped `launch.toml` with `extra` appended (later keys in new tables only) or
/// `replace` pairs substituted.
pub fn config(dir: &Path, replace: &[(&str, &str)], extra: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(root().join("launch.toml")).unwrap();
    for (a, b) in replace {
        assert!(text.contains(a), "launch.toml has no `{a}`");
        text = text.replace(a, b);
    }
    text.push_str(extra);
    let p = dir.join("launch.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Runs `backdrive launch` and returns its output and the run folder.
pub fn launch(cfg: &Path, out: &Path, args: &[&str]) -> (Output, Option<PathBuf>) {
    let o = Command::new(backdrive())
        .current_dir(root())
        .arg("launch")
        .arg("--config")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .expect("run backdrive");
    (o, run_dir(out))
}

/// The (single) run folder under `out`.
pub fn run_dir(out: &Path) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> =
        std::fs::read_dir(out).ok()?.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    dirs.sort();
    dirs.pop()
}

pub fn report(run: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(run.join("report.json")).expect("report.json");
    serde_json::from_str(&s).expect("report.json parses")
}

/// `trace.csv` as (header, rows of numbers).
pub fn trace(run: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let s = std::fs::read_to_string(run.join("trace.csv")).expect("trace.csv");
    let mut lines = s.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    (header, rows)
}

pub fn col(header: &[String], name: &str) -> usize {
    header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"))
}

pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// Starts `backdrive launch` in the background (real time, `duration_s`) and waits until its
/// processes run; returns the launcher and the run's `pids.json`. Panics with the launcher's
/// stderr if it exits first.
pub fn launch_in_background(cfg: &Path, out: &Path, duration_s: &str) -> (std::process::Child, serde_json::Value) {
    launch_in_background_with(cfg, out, &["--duration", duration_s])
}

/// As [`launch_in_background`], with any `backdrive launch` arguments (e.g. `--sim`).
pub fn launch_in_background_with(cfg: &Path, out: &Path, args: &[&str]) -> (std::process::Child, serde_json::Value) {
    let mut child = Command::new(backdrive())
        .current_dir(root())
        .arg("launch")
        .args(args)
        .arg("--config")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run backdrive");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        if let Some(run) = run_dir(out) {
            if let Ok(s) = std::fs::read_to_string(run.join("pids.json")) {
                return (child, serde_json::from_str(&s).expect("pids.json parses"));
            }
        }
        if let Ok(Some(st)) = child.try_wait() {
            let mut e = String::new();
            use std::io::Read;
            let _ = child.stderr.take().map(|mut s| s.read_to_string(&mut e));
            panic!("launch exited before its processes ran ({st}): {e}");
        }
        assert!(std::time::Instant::now() < deadline, "pipeline did not start");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The real-time allocation budget of one stage in `report.json`: iceoryx2's `loan_uninit`
/// allocates once per publish (`publishes` per cycle: the plant 2, the others 1), measured by
/// the process's TLSF counters around every cycle after warm-up. Beyond it only a peer's
/// departure at the stop: tearing its connection down costs one more allocation in one cycle
/// (measured: exactly 1 for every stage with a downstream peer that stops first, 0 for the
/// actuator-writer); 2 allow for the upstream peer leaving too. The pool never grows.
pub fn assert_real_time_allocation_budget(rep: &serde_json::Value, stage: &str, publishes: u64, min_cycles: u64) {
    let a = &rep["stages"][stage]["alloc"];
    let n = a["cycles"].as_u64().unwrap_or(0);
    assert!(n >= min_cycles, "{stage} cycled {n}: {a}");
    let over = a["over_budget_allocations"].as_u64().unwrap();
    assert!(over <= 2, "{stage}: {over} allocations beyond one per publish: {a}");
    assert!(a["max_per_cycle"].as_u64().unwrap() <= publishes + over, "{stage}: {a}");
    let after = a["total"].as_u64().unwrap() - a["warmup_allocations"].as_u64().unwrap();
    assert!(after <= publishes * (n - 100) + over, "{stage}: {after} allocations in {} cycles: {a}", n - 100);
    assert_eq!(a["peak_growth_after_warmup_bytes"], 0, "{stage}: {a}");
    assert_eq!(a["brk_growth_bytes"], 0, "{stage}: {a}");
    assert_eq!(a["after_loop"]["failures"], 0, "{stage}: {a}");
}

/// The simulated clock's allocation budget of one stage in `report.json`: at most one
/// allocation per publish in every cycle after warm-up (the lock-step ends before any peer
/// leaves, so not one over), the pool's high-water mark and the break unchanged.
pub fn assert_simulated_allocation_budget(rep: &serde_json::Value, stage: &str, publishes: u64, min_cycles: u64) {
    let a = &rep["stages"][stage]["alloc"];
    assert!(a["cycles"].as_u64().unwrap() >= min_cycles, "{stage}: {a}");
    assert!(a["max_per_cycle"].as_u64().unwrap() <= publishes, "{stage}: {a}");
    assert_eq!(a["over_budget_cycles"], 0, "{stage}: {a}");
    assert_eq!(a["peak_growth_after_warmup_bytes"], 0, "{stage}: {a}");
    assert_eq!(a["brk_growth_bytes"], 0, "{stage}: {a}");
    assert_eq!(a["after_loop"]["failures"], 0, "{stage}: {a}");
}

/// Each stage of a five-stage pipeline and how many samples it publishes per cycle.
pub const PUBLISHES: [(&str, u64); 5] =
    [("plant", 2), ("sensor-reader", 1), ("estimator", 1), ("controller", 1), ("actuator-writer", 1)];
