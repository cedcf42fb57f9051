//! Real-time runs on this (noisy, non-RT) machine. Nothing here asserts a latency: only that
//! the real parts ran and that every cycle is accounted for.

use backdrive_e2e::*;
use std::collections::HashSet;
use std::time::Duration;

const STAGES: [&str; 5] = ["plant", "sensor-reader", "estimator", "controller", "actuator-writer"];

#[test]
fn smoke_five_processes_full_histograms_and_a_complete_report() {
    let dir = tmpdir("rt-smoke");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let run = run.unwrap();
    let rep = report(&run);
    for k in [
        "period_ns",
        "clock",
        "cycles",
        "duration_s",
        "host",
        "stages",
        "end_to_end_ns",
        "plant_observed_misses",
        "sequence_gaps",
    ] {
        assert!(rep.get(k).is_some(), "report.json lacks {k}");
    }
    assert_eq!(rep["period_ns"], 500_000);
    assert_eq!(rep["clock"], "realtime");
    assert!(rep["host"].get("preempt_rt").is_some());
    let expected = 3.0 / 500e-6;
    let mut pids = HashSet::new();
    for s in STAGES {
        let st = &rep["stages"][s];
        pids.insert(st["pid"].as_u64().unwrap());
        for fig in ["wakeup_latency_ns", "period_jitter_ns", "compute_ns", "response_ns"] {
            for q in ["count", "min", "p50", "p90", "p99", "p999", "p9999", "max"] {
                assert!(st[fig].get(q).is_some(), "{s}.{fig}.{q}");
            }
        }
        // Cycle numbers are continuous apart from counted misses: every release in the run
        // is either a recorded wake-up or a counted missed release.
        let n = st["wakeup_latency_ns"]["count"].as_u64().unwrap() + st["missed_releases"].as_u64().unwrap();
        assert!((n as f64) > 0.9 * expected && (n as f64) < 1.1 * expected, "{s}: {n} releases for {expected}");
        let a = &st["alloc"];
        assert_eq!(a["brk_growth_bytes"], 0, "{s}: {a}");
        assert_eq!(a["peak_growth_after_warmup_bytes"], 0, "{s}: {a}");
        assert!(run.join("hgrm").join(format!("{s}.wakeup_latency.hgrm")).exists());
    }
    assert_eq!(pids.len(), 5, "five distinct processes");
    assert!(!pids.contains(&(std::process::id() as u64)));
    assert!(rep["end_to_end_ns"]["count"].as_u64().unwrap() > 0);
    assert!(run.join("hgrm").join("actuator-writer.end_to_end.hgrm").exists());
    // trace.csv: one row per plant cycle, written by the recorder.
    let (h, rows) = trace(&run);
    assert_eq!(rows.len() as u64, rep["cycles"].as_u64().unwrap());
    let cyc = col(&h, "cycle");
    assert!(rows.windows(2).all(|w| w[1][cyc] == w[0][cyc] + 1.0), "trace rows are continuous");
    for f in ["host.txt", "host.json", "launch.toml", "iceoryx2.toml"] {
        assert!(run.join(f).exists(), "{f}");
    }
    // the final command was the actuator-writer's safe zero
    assert_eq!(rep["plant"]["final_applied_nm"], 0.0);
    assert_eq!(rep["plant"]["stop_seen"], true);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `kill -9` of any child but the estimator mid-run: the launcher stops the pipeline, names
/// the child, exits non-zero, and the plant ends with the motor command at zero. (The
/// estimator is restarted instead: `tests/hotswap.rs`.)
#[test]
fn kill_9_of_any_child_stops_the_pipeline_safely() {
    for victim in ["sensor-reader", "controller", "actuator-writer", "recorder"] {
        let dir = tmpdir(&format!("kill-{victim}"));
        let cfg = config(&dir, &[], "");
        let out = dir.join("out");
        let (child, pids) = launch_in_background(&cfg, &out, "60");
        std::thread::sleep(Duration::from_millis(500)); // let it run
        let pid = pids[victim].as_i64().unwrap() as i32;
        unsafe { libc_kill(pid, 9) };
        let o = child.wait_with_output().unwrap();
        let t = text(&o);
        assert_eq!(o.status.code(), Some(1), "{victim}: {t}");
        assert!(t.contains(&format!("{victim} (pid {pid}) died: killed by signal 9")), "{victim}: {t}");
        let rep = report(&run_dir(&out).unwrap());
        assert_eq!(rep["plant"]["final_applied_nm"], 0.0, "{victim}: the motor must end undriven: {}", rep["plant"]);
        assert!(rep["failure"].as_str().unwrap().contains(victim));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
