//! `backdrive monitor` against a real running `backdrive launch` (real time): a `status`
//! snapshot taken from its control socket while it runs, one frame of it rendered into a
//! buffer (ratatui's test backend) with every stage's name and figures; the command's
//! headless frames; and a clear message, not a panic, once the launch has ended.

use backdrive_e2e::*;
use backdrive_monitor::{render_to_string, App, Snapshot};
use backdrive_rt::live::{bucket_of, bucket_upper_ns};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The control socket of the one run under `ipc_root`.
fn control_socket(ipc_root: &Path) -> PathBuf {
    let runs: Vec<_> = std::fs::read_dir(ipc_root).unwrap().flatten().map(|e| e.path().join("control.sock")).collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs[0].clone()
}

/// One `status` request as the monitor sends it; the answer's snapshot.
fn status(sock: &Path) -> Result<Snapshot, String> {
    use std::io::{BufRead, Write};
    let mut s = std::os::unix::net::UnixStream::connect(sock).map_err(|e| e.to_string())?;
    s.write_all(b"{\"cmd\":\"status\"}\n").map_err(|e| e.to_string())?;
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut line = String::new();
    std::io::BufReader::new(s).read_line(&mut line).map_err(|e| e.to_string())?;
    let v: serde_json::Value = serde_json::from_str(line.trim()).map_err(|e| format!("{e}: {line}"))?;
    if v["ok"] != true {
        return Err(line);
    }
    serde_json::from_value(v["status"].clone()).map_err(|e| format!("{e}: {line}"))
}

fn monitor(args: &[&str]) -> std::process::Output {
    std::process::Command::new(backdrive()).current_dir(root()).arg("monitor").args(args).output().unwrap()
}

#[test]
fn the_monitor_shows_every_stage_of_a_running_launch() {
    let _slot = real_time_slot();
    let dir = tmpdir("monitor");
    // short: iceoryx2's event sockets live under it (pipeline.ipc_root ≤ 32 bytes)
    let ipc_root = PathBuf::from(format!("/tmp/bdm{}", std::process::id()));
    let cfg = config(
        &dir,
        &[("out_dir = \"runs\"", &format!("out_dir = \"runs\"\nipc_root = \"{}\"", ipc_root.display()))],
        "",
    );
    let out = dir.join("out");
    let (child, pids) = launch_in_background(&cfg, &out, "8");
    let sock = control_socket(&ipc_root);
    // Until every stage has cycled for more than a second (its last-second window is full).
    let deadline = Instant::now() + Duration::from_secs(20);
    let snap = loop {
        match status(&sock) {
            Ok(s) if s.uptime_s > 1.5 && s.stages.len() == 6 && s.stages.iter().all(|st| st.cycles > 0) => break s,
            Ok(_) => {}
            Err(e) if e.contains("no status yet") => {}
            Err(e) => panic!("status: {e}"),
        }
        assert!(Instant::now() < deadline, "no full snapshot in time");
        std::thread::sleep(Duration::from_millis(100));
    };
    // The figures are the running processes' own.
    assert_eq!(snap.clock, "realtime");
    assert_eq!(snap.period_us, 500);
    for stage in ["plant", "sensor-reader", "estimator", "controller", "actuator-writer", "recorder"] {
        let st = snap.stages.iter().find(|s| s.name == stage).unwrap_or_else(|| panic!("{stage} missing: {snap:?}"));
        assert_eq!(st.pid as i32, pid_of(&pids, stage), "{stage}");
        assert!(st.cycles > 1000, "{stage}: {} cycles after {} s", st.cycles, snap.uptime_s);
        assert_eq!(st.state, "running");
        if stage != "recorder" {
            // the control stages and the plant run real-time loops: wake-ups recorded
            let all = st.wakeup_since_start.unwrap_or_else(|| panic!("{stage}: no wake-ups"));
            let last = st.wakeup_last_s.unwrap_or_else(|| panic!("{stage}: no wake-ups in the last second"));
            // The last second at 2 kHz: 2000 wake-ups (−25 % for misses on a loaded host, +10 %
            // for the 100 ms copies the window is built from); since start, one per cycle.
            assert!(last.count >= 1500 && last.count <= 2200, "{stage}: {} wake-ups in the last second", last.count);
            // (a cycle run after a missed release, or one just begun, has no wake-up yet)
            let (c, m) = (st.cycles, st.missed_releases);
            assert!(all.count + m + 2 >= c && all.count <= c + 2, "{stage}: {all:?}, {c} cycles, {m} missed");
            // README: a percentile is its log bucket's upper bound (8 per power of two).
            for v in [all.p50_ns, all.p99_ns, last.p50_ns, last.p99_ns] {
                assert_eq!(bucket_upper_ns(bucket_of(v)), v, "{stage}: {v} ns is not a bucket's bound");
            }
            assert!(st.loop_cpu.is_some(), "{stage}");
        }
    }
    // The live figures move at the loop's rate: a second snapshot 2 s of uptime later has
    // 2000 more cycles per second of uptime per stage (within 10 %: the snapshot is rebuilt
    // every 100 ms, and a missed release is a cycle not run).
    let later = loop {
        let s2 = status(&sock).unwrap();
        if s2.uptime_s >= snap.uptime_s + 2.0 {
            break s2;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let du = later.uptime_s - snap.uptime_s;
    for st in snap.stages.iter().filter(|st| st.name != "recorder") {
        let st2 = later.stages.iter().find(|s| s.name == st.name).unwrap();
        let rate = (st2.cycles - st.cycles) as f64 / (du / 500e-6);
        assert!(rate > 0.9 && rate < 1.1, "{}: {} → {} cycles in {du} s", st.name, st.cycles, st2.cycles);
        let (a, b) = (st.wakeup_since_start.unwrap(), st2.wakeup_since_start.unwrap());
        assert!(b.count > a.count && b.max_ns >= a.max_ns, "{}: {a:?} → {b:?}", st.name);
    }
    // "The max since start is exact" (README), not its bucket's upper bound like the
    // percentiles: an exact value of tens of µs falls on one of its bucket's ≥ 2000 ns with
    // probability ≤ 1/2000, so one of the five real-time stages' maxes at least is off the bounds.
    let exact = later.stages.iter().filter_map(|st| st.wakeup_since_start).map(|p| p.max_ns);
    let exact: Vec<u64> = exact.filter(|&m| bucket_upper_ns(bucket_of(m)) != m).collect();
    assert!(!exact.is_empty(), "every max is a bucket's bound: {:?}", later.stages);
    let plant = snap.plant.expect("the plant's view");
    let swap = snap.swap.as_ref().expect("hot-swap is available");
    assert_eq!((swap.active_generation, swap.state.as_str()), (1, "idle"));
    assert!(
        snap.angle_rad.len() > 20 && snap.torque_nm.len() == snap.angle_rad.len(),
        "trends: {}",
        snap.angle_rad.len()
    );
    // One frame of it, rendered into a buffer.
    let app = App { snapshot: Some(snap.clone()), error: None };
    let frame = render_to_string(&app, 160, 32);
    for st in &snap.stages {
        for want in [st.name.clone(), st.pid.to_string(), st.cycles.to_string()] {
            assert!(frame.contains(&want), "`{want}` ({}) missing from the frame:\n{frame}", st.name);
        }
    }
    for want in ["watchdog trips", "generation g1 active; swap: idle", "joint angle", "motor torque"] {
        assert!(frame.contains(want), "`{want}` missing from the frame:\n{frame}");
    }
    // The command itself, headless: two frames.
    let s = sock.to_str().unwrap();
    let o = monitor(&["--socket", s, "--frames", "2", "--interval-ms", "100"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert_eq!(t.matches("backdrive monitor").count(), 2, "{t}");
    for stage in ["plant", "sensor-reader", "estimator", "controller", "actuator-writer", "recorder"] {
        assert!(t.contains(stage), "{stage} missing:\n{t}");
    }
    // A hot-swap (`backdrive swap` waits for its outcome): the monitor then shows the new
    // generation active, its process, and the swap done.
    let o = std::process::Command::new(backdrive())
        .current_dir(root())
        .args(["swap", "estimator", "--socket", s])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let deadline = Instant::now() + Duration::from_secs(10);
    let after = loop {
        let a = status(&sock).unwrap();
        if a.swap.as_ref().is_some_and(|w| w.swaps_ok == 1 && w.state == "idle") {
            break a;
        }
        assert!(Instant::now() < deadline, "the swap never showed: {:?}", a.swap);
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(after.swap.as_ref().unwrap().active_generation, 2, "{:?}", after.swap);
    let g2 = after.stages.iter().find(|st| st.name == "estimator.g2").expect("the new generation's row");
    assert!(g2.cycles > 0 && g2.pid != snap.stages.iter().find(|st| st.name == "estimator").unwrap().pid);
    let frame = render_to_string(&App { snapshot: Some(after.clone()), error: None }, 160, 32);
    assert!(frame.contains("generation g2 active; swap: idle (1 swapped"), "{frame}");
    assert!(frame.contains("estimator.g2"), "{frame}");
    let o = child.wait_with_output().unwrap();
    exited_with(&o, 0);
    // The live figures were the processes' own: at most what they report at the end, with the
    // pids, cores and priorities of the report; the cycles at the end are those of the live
    // rate carried on to the run's end (8 s at 2 kHz, within 5 %).
    let rep = report(&run_dir(&out).unwrap());
    // (the estimator's entry in the report is the generation active at the end: g2)
    for st in snap.stages.iter().filter(|st| st.name != "estimator") {
        let end = stage_of(&rep, &st.name);
        assert_eq!((st.pid, st.core), (end.pid, end.core), "{}", st.name);
        assert!(st.missed_releases <= end.counters.missed_releases, "{}", st.name);
        assert!(st.stale_inputs <= end.counters.stale_inputs, "{}", st.name);
        // (the recorder's heartbeat counts the cycles it recorded; it has no loop counters)
        if st.name != "recorder" {
            let c = end.counters.cycles;
            assert!(st.cycles <= c + 1, "{}: {} live, {c} at the end", st.name, st.cycles);
            assert!((c as f64 - 16_000.0).abs() < 800.0, "{}: {c} cycles in 8 s", st.name);
            assert_eq!(st.priority, end.priority.unwrap_or(0), "{}", st.name);
            // "The max since start is exact": never above the end's HDR max (3 significant
            // digits, rounded up), which a bucket's bound (up to 12.5 % high) would exceed
            // unless a larger wake-up came later.
            let live = later.stages.iter().find(|s| s.name == st.name).unwrap();
            let live_max = live.wakeup_since_start.unwrap().max_ns;
            let end_max = end.timing.wakeup_latency_ns.max;
            assert!(live_max <= end_max, "{}: live max {live_max} ns > {end_max} ns at the end", st.name);
        }
    }
    assert!(plant.watchdog_trips <= rep.plant().watchdog_trips, "{plant:?}");
    assert!(plant.observed_misses <= rep.plant().plant_observed_misses, "{plant:?}");
    // The launch has ended: a clear message and exit 3, not a panic.
    let o = monitor(&["--socket", s, "--frames", "1"]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(3), "{t}");
    assert!(t.contains("backdrive monitor: the launch is not running any more"), "{t}");
    assert!(!t.contains("panicked"), "{t}");
    // and with no socket given, none found
    let o = monitor(&["--config", cfg.to_str().unwrap(), "--frames", "1"]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(3), "{t}");
    assert!(t.contains("no running `backdrive launch` found under"), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&ipc_root);
}
