//! Faults the launcher must notice and report truthfully (issue 16): hung stages (SIGSTOP),
//! an estimator whose estimates go bad, a stage that ignores the stop, invalid sensor data,
//! a launcher killed by SIGKILL, a closed stdout and a full disk. The fast part of the fault
//! campaign; `cargo build --release -p launcher -p backdrive-bench && target/release/faults --trials 20` runs the long one.
//!
//! Nothing here asserts a latency. The hang tests use the suite's one short hang limit,
//! `supervision.hang_cycles = FAST_HANG_CYCLES` (tests/support: 150 ms, so a hang is seen
//! quickly, yet well above this VM's host stalls); the assertion is on what happened (named,
//! killed, exit code, motor at zero), never on how fast.

use backdrive_e2e::*;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Waits for the launcher, at most `limit`; kills it (and fails) when it takes longer.
fn wait_bounded(mut child: std::process::Child, limit: Duration) -> std::process::Output {
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > limit {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!("the launcher did not end within {limit:?}: {}", text(&o));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// SIGSTOP of the controller or the actuator-writer in real time: before supervision the run
/// went on to its end and exited 0. Now the stage is declared hung, named, killed, the
/// pipeline stops with exit 1, and the motor is undriven from the stage's last cycle plus the
/// hold bound (at most 5 periods, README) to the end.
#[test]
fn a_stopped_stage_is_declared_hung_named_and_the_motor_ends_at_zero() {
    let _slot = real_time_slot();
    for victim in ["controller", "actuator-writer", "sensor-reader"] {
        let (dir, cfg, out) = fresh_run(&format!("hang-{victim}"), FAST_HANG);
        let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "60"], 400, victim, SIGSTOP);
        let o = wait_bounded(child, Duration::from_secs(30));
        let t = text(&o);
        assert_eq!(o.status.code(), Some(1), "{victim}: {t}");
        assert!(t.contains(&format!("{victim} (pid {pid}) hung: no cycle for")), "{victim}: {t}");
        let rep = report(&run_dir(&out).unwrap());
        assert_eq!(rep.verdict_class, VerdictClass::Failed, "{victim}: {}", rep.verdict);
        assert_eq!(rep.stop_reason, format!("{victim} hung"));
        // The motor is undriven from the hung stage's last cycle (the supervision's, from its
        // heartbeat) plus the hold bound to the end: the trace, not the final zero.
        let at = t.find("after cycle ").unwrap_or_else(|| panic!("{victim}: no last cycle in {t}")) + 12;
        let last: u64 = t[at..].split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap();
        assert_undriven_after(&trace(&run_dir(&out).unwrap()), last, victim);
        assert_eq!(rep.plant().final_applied_nm, 0.0, "{victim}: the motor must end undriven: {:?}", rep.plant);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// A hung estimator (SIGSTOP) is killed and restarted, as after a kill: the run goes on to its
/// end, and its verdict is DEGRADED (exit 4), naming the restart and why.
#[test]
fn a_hung_estimator_is_killed_and_restarted_and_the_run_is_degraded() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("hang-estimator", FAST_HANG);
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "3"], 400, "estimator", SIGSTOP);
    let o = wait_bounded(child, Duration::from_secs(60));
    exited_with(&o, 4);
    let rep = report(&run_dir(&out).unwrap());
    let r = &rep.restarts[0];
    assert_eq!(i64::from(r.dead_pid), i64::from(pid), "{:?}", rep.restarts);
    assert!(r.how.starts_with("hung: no cycle for"), "{r:?}");
    assert!(r.ok, "{r:?}");
    assert!(rep.verdict.starts_with("DEGRADED"), "{}", rep.verdict);
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// On the simulated clock a stopped stage used to hang the launcher (and CI) forever. Now the
/// progress timeout names it, kills it and ends the run with exit 1.
#[test]
fn on_the_simulated_clock_a_stopped_stage_ends_the_run_with_its_name() {
    let _slot = sim_slot();
    let (dir, cfg, out) = fresh_run("hang-sim", "\n[supervision]\nsim_progress_timeout_s = 1.0\n");
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--sim", "--duration", "600"], 300, "sensor-reader", SIGSTOP);
    let o = wait_bounded(child, Duration::from_secs(60));
    let t = exited_with(&o, 1);
    assert!(t.contains(&format!("sensor-reader (pid {pid}) hung: no process advanced for")), "{t}");
    assert!(t.contains("stopped (SIGSTOP"), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The active estimator starts publishing NaN estimates from a valid input: before, the
/// controller held the motor at its safe zero for the rest of the run, which ended "OK".
/// Now the heartbeat shows it unsound, it is killed and restarted (the restarted one has the
/// same hook, so it happens again), and the run is DEGRADED.
#[test]
fn an_active_estimator_that_publishes_nan_is_restarted() {
    let dir = tmpdir("unsound");
    // Every restarted estimator has the same hook: restarts are not to run out in the run.
    let cfg = config_with_estimator_fault(&dir, "nan", 200, &format!("{FAST_HANG}[swap]\nmax_restarts = 1000\n"));
    // Real time: a restart on the simulated clock can stall the lock-step (then the progress
    // check ends the run; see the closing note of issue 16).
    let _slot = real_time_slot();
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "2"]);
    exited_with(&o, 4);
    let rep = report(&run.unwrap());
    let r = &rep.restarts[0];
    assert!(r.how.starts_with("unsound: no valid, finite estimate published in"), "{:?}", rep.restarts);
    assert_eq!(rep.verdict_class, VerdictClass::Degraded);
    let _ = std::fs::remove_dir_all(&dir);
}

/// After a successful swap the new estimator goes silent (its process lives on): before, the
/// joint stayed limp for the rest of the run with no restart. Now the heartbeat shows the
/// active generation unsound; it is killed and a fresh estimator restarted from the run's own
/// configuration (without the swap's overrides), and the run is DEGRADED.
#[test]
fn a_swapped_in_estimator_that_goes_silent_is_restarted() {
    let _slot = real_time_slot();
    let dir = tmpdir("silent-after-swap");
    let cfg = config(
        &dir,
        &[],
        "\n[swap]\nswap_at_s = [0.3]\nset = [\"estimator.inject_fault = silent\", \"estimator.inject_after_cycles = 600\"]\n",
    );
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "3"]);
    exited_with(&o, 4);
    let rep = report(&run.unwrap());
    assert!(rep.swaps[0].ok, "{:?}", rep.swaps);
    let r = &rep.restarts[0];
    assert_eq!(r.dead_generation, 2, "{:?}", rep.restarts);
    assert!(r.how.starts_with("unsound: no valid, finite estimate published in"), "{r:?}");
    assert!(r.ok, "{r:?}");
    assert_eq!(rep.plant().final_applied_nm, 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Invalid sensor data for most of the run (a range limit the Torque Encoder exceeds): every
/// such cycle the motor went to its safe zero. The run used to read "OK"; now DEGRADED, exit 4,
/// with the counts.
#[test]
fn a_run_with_sensor_faults_is_degraded_not_ok() {
    let _slot = sim_slot();
    let dir = tmpdir("verdict-faults");
    let cfg = config(&dir, &[], "\n[sensor]\nmax_abs_tau_t_nm = 0.001\n");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "0.5"]);
    exited_with(&o, 4);
    let rep = report(&run.unwrap());
    let v = &rep.verdict;
    assert!(v.starts_with("DEGRADED"), "{v}");
    assert!(v.contains("cycles with invalid data at the sensor-reader"), "{v}");
    assert!(v.contains("safe-zero commands written by the actuator-writer"), "{v}");
    // The fault path allocates no more than the normal one: only iceoryx2's one allocation per
    // publish (README, "The real-time path"), measured by each process's allocator counters.
    for (stage, publishes) in PUBLISHES {
        assert_simulated_allocation_budget(&rep, stage, publishes, 900);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A stage that does not stop on SIGTERM (here stopped just before the end, with hang
/// supervision set wider than the run) is SIGKILLed at the stop; that run is not OK.
#[test]
fn a_stage_killed_at_the_stop_makes_the_run_fail() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("killed-at-stop", "\n[supervision]\nhang_cycles = 20000\n");
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "1.5"], 800, "sensor-reader", SIGSTOP);
    let o = wait_bounded(child, Duration::from_secs(60));
    exited_with(&o, 1);
    let rep = report(&run_dir(&out).unwrap());
    let v = &rep.verdict;
    assert!(v.contains(&format!("sensor-reader (pid {pid}) ignored SIGTERM and was killed at the stop")), "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The launcher killed by SIGKILL (no handler runs): every stage exits (PR_SET_PDEATHSIG) and
/// the plant ends with the motor at zero, by the actuator-writer's final zero or the drive's
/// amplifier watchdog.
#[test]
fn sigkill_of_the_launcher_leaves_no_process_and_the_motor_at_zero() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("launcher-sigkill", "");
    let (mut child, pids) = launch_in_background(&cfg, &out, "60");
    std::thread::sleep(Duration::from_millis(500));
    send_signal(child.id() as i32, SIGKILL);
    let _ = child.wait();
    let t = Instant::now();
    for (name, pid) in pids.as_object().unwrap() {
        let pid = pid.as_i64().unwrap() as i32;
        while std::path::Path::new(&format!("/proc/{pid}")).exists()
            && !std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default().contains(") Z")
        {
            assert!(t.elapsed() < Duration::from_secs(20), "{name} (pid {pid}) outlived its launcher");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let run = run_dir(&out).unwrap();
    let plant: PlantExtra = extra_of(&stats(&run, "plant").extra).unwrap();
    assert_eq!(plant.final_applied_nm, 0.0, "{plant:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `kill -9` of the plant (the hardware's stand-in): the launcher names it, stops the rest of
/// the pipeline in order (every stage exits; the actuator-writer, whose last output is its
/// final zero, writes its stats), and the
/// run FAILED, exit 1 — a run that lost its hardware is never OK or degraded.
#[test]
fn kill_9_of_the_plant_stops_the_pipeline_and_fails_the_run() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("kill-plant", "");
    let (child, pids, pid) = launch_and_signal(&cfg, &out, &["--duration", "60"], 500, "plant", SIGKILL);
    let o = wait_bounded(child, Duration::from_secs(30));
    let t = exited_with(&o, 1);
    assert!(t.contains(&format!("plant (pid {pid}) died: killed by signal 9")), "{t}");
    for (name, p) in pids.as_object().unwrap() {
        let p = p.as_i64().unwrap() as i32;
        let alive = std::path::Path::new(&format!("/proc/{p}")).exists()
            && !std::fs::read_to_string(format!("/proc/{p}/stat")).unwrap_or_default().contains(") Z");
        assert!(!alive, "{name} (pid {p}) outlived the run");
    }
    let run = run_dir(&out).unwrap();
    let rep = report(&run);
    assert_eq!(rep.verdict_class, VerdictClass::Failed, "{}", rep.verdict);
    let aw = stats(&run, "actuator-writer");
    assert!(aw.next_cycle.unwrap() > 0, "the actuator-writer ran and stopped in order: {aw:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A stage started for a launcher that is already gone (its parent is not the launcher it was
/// told of) exits at once instead of running unsupervised.
#[test]
fn a_stage_whose_launcher_is_gone_exits_at_once() {
    let _slot = sim_slot();
    let dir = tmpdir("orphan");
    let o = Command::new(backdrive())
        .args(["stage", "sensor-reader", "--run-dir"])
        .arg(&dir)
        .env("BACKDRIVE_LAUNCHER_PID", "1")
        .output()
        .unwrap();
    exited_with(&o, 1);
    assert!(text(&o).contains("the launcher (pid 1) is gone"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `backdrive launch … 2>&1 | head -1`: the reader of stdout and stderr goes away. The run must finish, write
/// its report and exit with its verdict's code, not abort on the first print.
#[test]
fn a_closed_stdout_or_stderr_does_not_stop_the_run() {
    let _slot = sim_slot();
    let (dir, cfg, out) = fresh_run("closed-stdout", "");
    let mut child = Command::new(backdrive())
        .current_dir(root())
        .args(["launch", "--sim", "--duration", "0.3", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The readers are gone: every write to stdout or stderr (of the launcher and of the stages,
    // which share its stderr) fails with EPIPE.
    drop(child.stdout.take());
    drop(child.stderr.take());
    let o = wait_bounded(child, Duration::from_secs(60));
    exited_with(&o, 0);
    let rep = report(&run_dir(&out).unwrap());
    assert_eq!(rep.verdict_class, VerdictClass::Ok, "{}", rep.verdict);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A full disk for the trace (the recorder's RLIMIT_FSIZE set to 64 KiB while it runs; the
/// 2 s trace is larger): the run used to end "OK" with a truncated trace. Now the recorder
/// reports the write error and the run is DEGRADED (exit 4), naming the trace (and the
/// recording, `run.mcap`, which meets the same limit).
#[test]
fn a_trace_that_cannot_be_written_makes_the_run_degraded() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("full-disk", "");
    let (child, pids) = launch_in_background(&cfg, &out, "2");
    let pid = pid_of(&pids, "recorder");
    let lim = libc_rlimit { cur: 64 * 1024, max: 64 * 1024 };
    assert_eq!(
        unsafe {
            libc_prlimit(pid, 1 /* RLIMIT_FSIZE */, &lim, std::ptr::null_mut())
        },
        0
    );
    let o = wait_bounded(child, Duration::from_secs(60));
    let t = exited_with(&o, 4);
    assert!(t.contains("recorder: the trace is incomplete"), "{t}");
    let rep = report(&run_dir(&out).unwrap());
    let v = &rep.verdict;
    assert!(v.contains("the trace is incomplete"), "{v}");
    // run.mcap hits the same limit: its error is kept and named too, the trace written apart.
    let rec = &rep.stages.recorder.as_ref().expect("recorder stats").extra;
    assert!(rec.mcap_error.as_deref().is_some_and(|e| e.contains("run.mcap")), "{rec:?}");
    assert!(v.contains("the recording run.mcap is incomplete"), "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[repr(C)]
#[allow(non_camel_case_types)]
struct libc_rlimit {
    cur: u64,
    max: u64,
}

extern "C" {
    #[link_name = "prlimit"]
    fn libc_prlimit(pid: i32, resource: i32, new: *const libc_rlimit, old: *mut libc_rlimit) -> i32;
}
