//! Helpers shared by the end-to-end tests in `tests/`: build and locate the `backdrive`
//! binary, write configs, run the pipeline, read its run folder (`report.json`, `trace.csv`
//! and the stats files through their types in `backdrive-report`).

pub use backdrive_report::{
    extra_of, ClockMode, ControllerExtra, EstimatorExtra, PlantExtra, Report, StageCommon, StageStats, SwapRecord,
    TraceRow, VerdictClass,
};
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

/// Builds the drive emulator's binary `ethercat-sim` (same profile as the tests) once and
/// returns its path (`CARGO_BIN_EXE_*` only names binaries of the test's own package).
pub fn ethercat_sim() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let st = Command::new(cargo)
            .current_dir(root())
            .args(["build", "-q", "-p", "ethercat-sim", "--bin", "ethercat-sim"])
            .status()
            .expect("run cargo build");
        assert!(st.success(), "building ethercat-sim failed");
        let exe = std::env::current_exe().unwrap();
        let bin = exe.parent().unwrap().parent().unwrap().join("ethercat-sim");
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
    let text = std::fs::read_to_string(root().join("launch.toml")).unwrap();
    let p = dir.join("launch.toml");
    std::fs::write(&p, edited_config(text, "launch.toml", replace, extra)).unwrap();
    p
}

/// The text of the configuration file `name` with `replace` pairs substituted (each must
/// occur) and `extra` appended.
pub fn edited_config(mut text: String, name: &str, replace: &[(&str, &str)], extra: &str) -> String {
    for (a, b) in replace {
        assert!(text.contains(a), "{name} has no `{a}`");
        text = text.replace(a, b);
    }
    text.push_str(extra);
    text
}

/// A fresh temporary folder `name` (as [`tmpdir`]) with the shipped `launch.toml` and `extra`
/// appended (as [`config`]) in it: returns the folder, the config and the folder for `--out`.
pub fn fresh_run(name: &str, extra: &str) -> (PathBuf, PathBuf, PathBuf) {
    let dir = tmpdir(name);
    let cfg = config(&dir, &[], extra);
    let out = dir.join("out");
    (dir, cfg, out)
}

/// Asserts that the launcher exited with `code` (the message is its output) and returns its
/// output, stdout then stderr, as text.
pub fn exited_with(o: &Output, code: i32) -> String {
    let t = text(o);
    assert_eq!(o.status.code(), Some(code), "{t}");
    t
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

/// `report.json` of a run folder, typed.
pub fn report(run: &Path) -> Report {
    Report::load(run).unwrap_or_else(|e| panic!("report.json parses: {e}"))
}

/// `trace.csv` of a run folder, one [`TraceRow`] per cycle.
pub fn trace(run: &Path) -> Vec<TraceRow> {
    backdrive_report::read_trace(run).unwrap_or_else(|e| panic!("trace.csv: {e}"))
}

/// Every column of a trace row, by name, in `trace.csv`'s order, the integer columns as f64
/// (exact: cycles below 2^53), for checks over the whole row. A test of this crate holds the
/// names to the header the recorder writes.
pub fn columns(r: &TraceRow) -> [(&'static str, f64); 24] {
    [
        ("t_s", r.t_s),
        ("ref_rad", r.ref_rad),
        ("theta_m_rad", r.theta_m_rad),
        ("theta_l_rad", r.theta_l_rad),
        ("omega_m_rad_s", r.omega_m_rad_s),
        ("tau_m_nm", r.tau_m_nm),
        ("tau_t_nm", r.tau_t_nm),
        ("tau_f_hat_nm", r.tau_f_hat_nm),
        ("tau_ext_nm", r.tau_ext_nm),
        ("tau_g_nm", r.tau_g_nm),
        ("tau_f_nm", r.tau_f_nm),
        ("tau_t_meas_nm", r.tau_t_meas_nm),
        ("omega_l_rad_s", r.omega_l_rad_s),
        ("e_v", r.e_v),
        ("cmd_diag0", r.cmd_diag0),
        ("cmd_diag1", r.cmd_diag1),
        ("cmd_diag2", r.cmd_diag2),
        ("cmd_diag3", r.cmd_diag3),
        ("cycle", r.cycle as f64),
        ("cmd_cycle", r.cmd_cycle as f64),
        ("flags", r.flags as f64),
        ("cmd_flags", r.cmd_flags as f64),
        ("cmd_generation", r.cmd_generation as f64),
        ("est_flags", r.est_flags as f64),
    ]
}

/// `stats/<file>.json` of a run folder (`file`: a stage name, or `estimator.g<G>`).
pub fn stats(run: &Path, file: &str) -> StageStats {
    let p = run.join("stats").join(format!("{file}.json"));
    let s = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The figures every stage has, of `stage` in `report.json`.
pub fn stage_of<'a>(rep: &'a Report, stage: &str) -> &'a StageCommon {
    rep.stages.get(stage).unwrap_or_else(|| panic!("report.json has no stage {stage}"))
}

/// The controller's figures in `report.json` (`stages.controller.extra`).
pub fn controller(rep: &Report) -> &ControllerExtra {
    &rep.stages.controller.as_ref().expect("report.json has no controller stage").extra
}

pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The pipelines of one test file, one real-time pipeline at a time: a real-time pipeline
/// beside any other (real-time or on the simulated clock, which keeps both CPUs busy) would
/// measure, or starve, the other. Each test that starts a real-time pipeline holds
/// [`real_time_slot`] (exclusive) while it runs; each test on the simulated clock in a file
/// that also has real-time tests holds [`sim_slot`] (shared: simulated runs still run beside
/// each other, never beside a real-time one). (Each test file is its own binary, and cargo
/// runs the binaries one after another, so the slot is per file.)
static PIPELINES: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// The exclusive slot of a test that starts a real-time pipeline (see [`PIPELINES`]).
pub fn real_time_slot() -> std::sync::RwLockWriteGuard<'static, ()> {
    PIPELINES.write().unwrap_or_else(|e| e.into_inner())
}

/// The shared slot of a simulated-clock test beside real-time ones (see [`PIPELINES`]).
pub fn sim_slot() -> std::sync::RwLockReadGuard<'static, ()> {
    PIPELINES.read().unwrap_or_else(|e| e.into_inner())
}

/// The hang limit of the tests that want a hang seen quickly (`supervision.hang_cycles`, at the
/// shipped 2 kHz: 150 ms): well above this VM's host stalls (one of 40 ms, while the suite
/// ran, made a sensor-reader miss a 50 ms limit — a true verdict, a failed test), well below a
/// test's run. Every test that sets a short hang limit sets this one ([`FAST_HANG`]).
pub const FAST_HANG_CYCLES: u64 = 300;

/// `[supervision] hang_cycles = FAST_HANG_CYCLES`, to append to a config.
pub const FAST_HANG: &str = "\n[supervision]\nhang_cycles = 300\n";

/// How many cycles after a stage's last cycle the motor may still be driven (README, "How
/// long the motor stays driven"): the fallback chain of the shipped `launch.toml`,
/// `controller.hold_cycles` 3, `actuator.max_stale_cycles` 3, `plant.watchdog_cycles` 4,
/// leaves it driven for at most 5 periods after a sensor-reader, controller or
/// actuator-writer stops.
pub const HOLD_BOUND_CYCLES: u64 = 5;

/// `backdrive_types::flags::STOPPING` (this library does not depend on the types; a test of
/// it holds the two equal): the pipeline's final zero command.
const STOPPING: u32 = 1 << 7;

/// The trace's applied torque is zero in every row from cycle `last + 1 + HOLD_BOUND_CYCLES`
/// (`last`: the last cycle a stopped or dead stage ran) to the end, and rows exist there
/// before the pipeline's stop (the first `STOPPING` command), so that the check is not the
/// actuator-writer's final zero. Returns how many such rows were checked.
pub fn assert_undriven_after(rows: &[TraceRow], last: u64, what: &str) -> usize {
    let from = last + 1 + HOLD_BOUND_CYCLES;
    let stop = rows.iter().find(|r| r.cmd_flags & STOPPING != 0).map_or(u64::MAX, |r| r.cycle);
    let driven: Vec<(u64, f64)> =
        rows.iter().filter(|r| r.cycle >= from && r.tau_m_nm != 0.0).map(|r| (r.cycle, r.tau_m_nm)).take(5).collect();
    assert!(
        driven.is_empty(),
        "{what}: the motor driven after cycle {last} + {HOLD_BOUND_CYCLES}: (cycle, τ) {driven:?}"
    );
    let checked = rows.iter().filter(|r| r.cycle >= from && r.cycle < stop).count();
    assert!(checked > 0, "{what}: no traced cycle between {from} and the stop at {stop}: nothing checked");
    checked
}

/// A test's precondition (`ok`; `what`: the test and why it cannot run). In CI (`CI` set, as
/// `.ci/run` and every CI service do) a missing precondition fails the test with the reason: a
/// test never passes there without running. Elsewhere (a developer without root, say) it
/// returns false and says `SKIP` on the real stderr, past libtest's capture, so that the skip
/// shows in cargo's output.
pub fn require(ok: bool, what: &str) -> bool {
    if ok {
        return true;
    }
    let in_ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "0" && v != "false");
    assert!(!in_ci, "cannot run in CI: {what}");
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIP {what}");
    false
}

/// `SIGHUP`, `SIGKILL` and `SIGSTOP` (Linux numbers), for [`send_signal`].
pub const SIGHUP: i32 = 1;
pub const SIGKILL: i32 = 9;
pub const SIGSTOP: i32 = 19;

/// Sends `signal` to process `pid` (`kill(2)`; its result is not checked: a process that is
/// already gone is what some tests expect).
pub fn send_signal(pid: i32, signal: i32) {
    extern "C" {
        fn kill(pid: i32, sig: i32) -> i32;
    }
    // SAFETY: kill(2) takes two integers and touches no memory of this process.
    unsafe { kill(pid, signal) };
}

/// The pid of `stage` in a run's `pids.json`.
pub fn pid_of(pids: &serde_json::Value, stage: &str) -> i32 {
    pids[stage].as_i64().unwrap() as i32
}

/// Starts `backdrive launch` in the background with `args` (as [`launch_in_background_with`]),
/// lets it run for `run_ms`, then sends `signal` to `stage`'s process; returns the launcher,
/// the run's `pids.json` and that stage's pid.
pub fn launch_and_signal(
    cfg: &Path,
    out: &Path,
    args: &[&str],
    run_ms: u64,
    stage: &str,
    signal: i32,
) -> (std::process::Child, serde_json::Value, i32) {
    let (child, pids) = launch_in_background_with(cfg, out, args);
    std::thread::sleep(std::time::Duration::from_millis(run_ms));
    let pid = pid_of(&pids, stage);
    send_signal(pid, signal);
    (child, pids, pid)
}

/// The shipped `launch.toml` with the estimator's fault hook set (`estimator.inject_fault =
/// fault` after `after_cycles` cycles) and `extra` appended.
pub fn config_with_estimator_fault(dir: &Path, fault: &str, after_cycles: u64, extra: &str) -> PathBuf {
    let hook = format!("observer_gain_per_s = 30.0\ninject_fault = \"{fault}\"\ninject_after_cycles = {after_cycles}");
    config(dir, &[("observer_gain_per_s = 30.0", &hook)], extra)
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
pub fn assert_real_time_allocation_budget(rep: &Report, stage: &str, publishes: u64, min_cycles: u64) {
    let a = &stage_of(rep, stage).alloc;
    let n = a.cycles;
    assert!(n >= min_cycles, "{stage} cycled {n}: {a:?}");
    let over = a.over_budget_allocations;
    assert!(over <= 2, "{stage}: {over} allocations beyond one per publish: {a:?}");
    assert!(a.max_per_cycle <= publishes + over, "{stage}: {a:?}");
    let after = a.total - a.warmup_allocations;
    assert!(after <= publishes * (n - 100) + over, "{stage}: {after} allocations in {} cycles: {a:?}", n - 100);
    assert_eq!(a.peak_growth_after_warmup_bytes, 0, "{stage}: {a:?}");
    assert_eq!(a.brk_growth_bytes, 0, "{stage}: {a:?}");
    assert_eq!(a.after_loop.failures, 0, "{stage}: {a:?}");
}

/// The simulated clock's allocation budget of one stage in `report.json`: at most one
/// allocation per publish in every cycle after warm-up (the lock-step ends before any peer
/// leaves, so not one over), the pool's high-water mark and the break unchanged.
pub fn assert_simulated_allocation_budget(rep: &Report, stage: &str, publishes: u64, min_cycles: u64) {
    let a = &stage_of(rep, stage).alloc;
    assert!(a.cycles >= min_cycles, "{stage}: {a:?}");
    assert!(a.max_per_cycle <= publishes, "{stage}: {a:?}");
    assert_eq!(a.over_budget_cycles, 0, "{stage}: {a:?}");
    assert_eq!(a.peak_growth_after_warmup_bytes, 0, "{stage}: {a:?}");
    assert_eq!(a.brk_growth_bytes, 0, "{stage}: {a:?}");
    assert_eq!(a.after_loop.failures, 0, "{stage}: {a:?}");
}

/// Each stage of a five-stage pipeline and how many samples it publishes per cycle.
pub const PUBLISHES: [(&str, u64); 5] =
    [("plant", 2), ("sensor-reader", 1), ("estimator", 1), ("controller", 1), ("actuator-writer", 1)];

#[cfg(test)]
mod tests {
    #[test]
    fn stopping_is_the_types_flag() {
        assert_eq!(super::STOPPING, backdrive_types::flags::STOPPING);
    }

    /// [`super::FAST_HANG`] sets [`super::FAST_HANG_CYCLES`].
    #[test]
    fn fast_hang_sets_the_one_hang_limit() {
        assert_eq!(super::FAST_HANG, format!("\n[supervision]\nhang_cycles = {}\n", super::FAST_HANG_CYCLES));
    }

    /// [`super::columns`] names every column of `trace.csv`, in order, each with its own value.
    #[test]
    fn columns_are_the_trace_header() {
        let names: Vec<&str> = super::columns(&Default::default()).iter().map(|c| c.0).collect();
        assert_eq!(names.join(","), backdrive_report::trace_header());
        // each column reads its own field: a row with distinct values gives distinct columns
        let mut csv = format!("{}\n", backdrive_report::trace_header());
        csv.push_str(&(1..=24).map(|i| i.to_string()).collect::<Vec<_>>().join(","));
        let row = backdrive_report::trace_rows(csv.as_bytes()).next().unwrap().unwrap();
        let values: Vec<f64> = super::columns(&row).iter().map(|c| c.1).collect();
        assert_eq!(values, (1..=24).map(f64::from).collect::<Vec<_>>());
    }
}
