//! Every runner stops in order on SIGTERM, SIGINT and SIGHUP (issue #25 item 2): the
//! in-process runner (`launch --sim --in-process`) ends its run as the multi-process launcher
//! does on the same signal: the same exit code and verdict class, `report.json` with the stop
//! reason `signal <n>`, a complete `trace.csv` up to the stop, the actuator-writer's final zero
//! applied by the plant, and a `run.mcap` readable to its end (summary and footer written).

use backdrive_e2e::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;

/// A run far longer than the test: only a signal ends it.
const LONG_S: &str = "600";

/// How long the run goes on before the signal.
const RUN_BEFORE_SIGNAL: Duration = Duration::from_millis(1500);

/// Generous: a hang, not a slow stop, fails the test.
const STOP_TIMEOUT: Duration = Duration::from_secs(90);

/// One pipeline at a time on the two CPUs.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// Starts `backdrive launch --config cfg --out out args…`, stdout and stderr to files in `dir`.
fn start(dir: &Path, cfg: &Path, out: &Path, args: &[&str]) -> Child {
    let log = |name: &str| Stdio::from(std::fs::File::create(dir.join(name)).unwrap());
    Command::new(backdrive())
        .current_dir(root())
        .arg("launch")
        .args(args)
        .arg("--config")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .stdout(log("stdout.txt"))
        .stderr(log("stderr.txt"))
        .spawn()
        .expect("run backdrive")
}

/// Waits until `file` exists in the run folder under `out` (the run is under way), then
/// `RUN_BEFORE_SIGNAL` more; panics if the launcher exits first.
fn wait_running(child: &mut Child, dir: &Path, out: &Path, file: &str) -> PathBuf {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Some(run) = run_dir(out).filter(|r| r.join(file).exists()) {
            std::thread::sleep(RUN_BEFORE_SIGNAL);
            return run;
        }
        if let Ok(Some(st)) = child.try_wait() {
            panic!("launch exited before it ran ({st}): {}", logs(dir));
        }
        assert!(Instant::now() < deadline, "the run did not start: {}", logs(dir));
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn logs(dir: &Path) -> String {
    let r = |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_default();
    format!("{}{}", r("stdout.txt"), r("stderr.txt"))
}

/// Waits for the launcher's exit, at most `STOP_TIMEOUT` (then kills it and fails).
fn wait_exit(child: &mut Child, dir: &Path) -> ExitStatus {
    let deadline = Instant::now() + STOP_TIMEOUT;
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the launcher did not stop within {STOP_TIMEOUT:?} of the signal: {}", logs(dir));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What a stopped run left: its exit code and report.
struct Stopped {
    code: Option<i32>,
    report: Report,
    run: PathBuf,
    log: String,
}

/// Runs `launch args` for `LONG_S`, sends `signal` to the launcher once the run is under way
/// (`file` exists in its run folder) and returns how it ended.
fn run_and_signal(name: &str, args: &[&str], file: &str, signal: i32) -> Stopped {
    let (dir, cfg, out) = fresh_run(name, "");
    let mut child = start(&dir, &cfg, &out, args);
    let run = wait_running(&mut child, &dir, &out, file);
    send_signal(child.id() as i32, signal);
    let st = wait_exit(&mut child, &dir);
    let log = logs(&dir);
    assert!(st.code().is_some(), "{name}: the launcher was killed by signal {signal} ({st}): {log}");
    assert!(run.join("report.json").exists(), "{name}: no report.json after signal {signal}: {log}");
    Stopped { code: st.code(), report: report(&run), run, log }
}

/// The reference: the multi-process launcher on the simulated clock, stopped by SIGTERM.
fn processes_on_sigterm() -> &'static (Option<i32>, VerdictClass, String) {
    static REF: OnceLock<(Option<i32>, VerdictClass, String)> = OnceLock::new();
    REF.get_or_init(|| {
        let s = run_and_signal("stop-processes", &["--sim", "--duration", LONG_S], "pids.json", SIGTERM);
        assert_eq!(s.report.stop_reason, format!("signal {SIGTERM}"), "{}", s.log);
        // the ordered stop: the actuator-writer's final zero reached the plant
        assert!(s.report.plant().stop_seen, "{}", s.log);
        assert_eq!(s.report.plant().final_applied_nm, 0.0, "{}", s.log);
        let _ = std::fs::remove_dir_all(s.run.parent().unwrap().parent().unwrap());
        (s.code, s.report.verdict_class, s.report.verdict)
    })
}

/// `run.mcap` is readable to its end: the summary (written with the footer) is there and
/// counts every message the file holds, and every message decodes.
fn assert_mcap_complete(run: &Path) {
    let bytes = std::fs::read(run.join("run.mcap")).expect("run.mcap exists");
    let summary = mcap::Summary::read(&bytes)
        .expect("run.mcap has a readable footer and summary")
        .expect("run.mcap has a summary section");
    let counted = summary.stats.as_ref().expect("the summary has statistics").message_count;
    let mut read = 0u64;
    for m in mcap::MessageStream::new(&bytes).expect("run.mcap is an MCAP file") {
        m.expect("every message decodes");
        read += 1;
    }
    assert!(read > 1000, "a recording of the run up to the stop: {read} messages");
    assert_eq!(read, counted, "the summary counts every message of the file");
}

/// The in-process runner stopped by `signal`, against the multi-process reference.
fn in_process_stops_in_order(signal: i32) {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (ref_code, ref_class, ref_verdict) = processes_on_sigterm().clone();
    let name = format!("stop-inproc-{signal}");
    let s = run_and_signal(&name, &["--sim", "--in-process", "--duration", LONG_S], "trace.csv", signal);
    assert_eq!(s.code, ref_code, "the multi-process launcher's exit code on a signal ({ref_verdict}): {}", s.log);
    assert_eq!(s.report.verdict_class, ref_class, "{}", s.log);
    assert_eq!(s.report.stop_reason, format!("signal {signal}"), "{}", s.log);
    let cycles = s.report.cycles;
    assert!(cycles > 0 && cycles < 1_200_000, "stopped part-way through the 600 s run: {cycles} cycles");
    // the trace holds every cycle the plant ran, up to the stop
    let rows = trace(&s.run);
    assert_eq!(rows.len() as u64, cycles, "{}", s.log);
    assert_eq!(rows.last().map(|r| r.cycle), Some(cycles - 1));
    // the ordered stop, as the processes do it: the actuator-writer's final zero reached the plant
    assert!(s.report.plant().stop_seen, "{}", s.log);
    assert_eq!(s.report.plant().final_applied_nm, 0.0, "{}", s.log);
    assert_mcap_complete(&s.run);
    let _ = std::fs::remove_dir_all(s.run.parent().unwrap().parent().unwrap());
}

#[test]
fn in_process_runner_stops_in_order_on_sigterm() {
    in_process_stops_in_order(SIGTERM);
}

#[test]
fn in_process_runner_stops_in_order_on_sigint() {
    in_process_stops_in_order(SIGINT);
}

#[test]
fn in_process_runner_stops_in_order_on_sighup() {
    in_process_stops_in_order(SIGHUP);
}

/// A command made of runs (here `calibrate torque-offset`, one long in-process sweep) stopped
/// by a signal fits nothing from the part of the sweep that ran: it writes no map and exits
/// 128 + 15 (the run itself stopped in order), not 0 with a map of a partial sweep.
#[test]
fn a_calibration_stopped_by_sigterm_writes_no_map() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, cfg, _) = fresh_run("stop-calibrate", "");
    let map = dir.join("cal").join("torque-offset.map");
    let log = |name: &str| Stdio::from(std::fs::File::create(dir.join(name)).unwrap());
    let mut child = Command::new(backdrive())
        .current_dir(root())
        .args(["calibrate", "torque-offset", "--sweep-s", "3600", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&map)
        .stdout(log("stdout.txt"))
        .stderr(log("stderr.txt"))
        .spawn()
        .expect("run backdrive");
    wait_running(&mut child, &dir, &dir.join("cal").join("runs"), "trace.csv");
    send_signal(child.id() as i32, SIGTERM);
    let st = wait_exit(&mut child, &dir);
    let log = logs(&dir);
    assert_eq!(st.code(), Some(128 + SIGTERM), "{log}");
    assert!(log.contains(&format!("signal {SIGTERM}: stopped after")), "the run stopped in order: {log}");
    assert!(!map.exists(), "a map fitted from a partial sweep was written: {log}");
    let _ = std::fs::remove_dir_all(&dir);
}
