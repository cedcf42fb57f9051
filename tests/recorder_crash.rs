//! A recorder killed with `kill -9` loses a bounded, stated amount of trace (issue #25 item 3):
//! `trace.csv` (and `inputs.csv`) are handed to the kernel every 100 ms of run time
//! (`recorder::FLUSH_EVERY_NS`), which a process's death does not undo, and `run.mcap` ends
//! at its last chunk, cut on the same cadence. The launcher's verdict says the recorder died.

use backdrive_e2e::*;
use std::time::Duration;

/// The stated bound (README, "Faults"): the last 100 ms of rows not yet handed to the kernel
/// (200 cycles at the shipped 500 µs period) …
const FLUSH_CYCLES: u64 = 200;
/// … plus what was still on its way to the recorder: the rows in its truth queue (one 1 ms
/// poll, 2 cycles, on a machine that keeps time), the plant a cycle or two behind its release,
/// and host stalls of this shared 2-CPU VM: 100 cycles (50 ms).
const SLACK_CYCLES: u64 = 100;

/// CLOCK_MONOTONIC in ns, the clock of the run's epoch `t0_ns` (cycle k is released at
/// t0 + k·P).
fn monotonic_ns() -> u64 {
    // SAFETY: a zeroed timespec written by clock_gettime.
    let mut ts: libc::timespec = unsafe { std::mem::zeroed() };
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The last cycle of the complete rows of `trace.csv` (a torn last row, or none, is not one).
fn last_trace_cycle(run: &std::path::Path) -> Option<u64> {
    let f = std::fs::File::open(run.join("trace.csv")).expect("trace.csv exists");
    backdrive_report::trace_rows(f).map_while(Result::ok).last().map(|r| r.cycle)
}

/// The last cycle of the plant's truth in `run.mcap`, read as a stream to its first
/// incomplete record (the file has no summary after a crash).
fn last_mcap_truth_cycle(run: &std::path::Path) -> Option<u64> {
    let bytes = std::fs::read(run.join("run.mcap")).expect("run.mcap exists");
    let mut last = None;
    for m in mcap::MessageStream::new(&bytes).expect("run.mcap starts as an MCAP file") {
        let Ok(m) = m else { break };
        if m.channel.topic == "/backdrive/plant/truth" {
            let v: serde_json::Value = serde_json::from_slice(&m.data).expect("a truth message is JSON");
            last = v["header"]["cycle"].as_u64().or(last);
        }
    }
    last
}

#[test]
fn a_recorder_killed_by_sigkill_loses_at_most_the_stated_trace() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("recorder-kill9", "");
    let (child, pids) = launch_in_background(&cfg, &out, "10");
    // pids.json is written once the stages run (T0 is ~50 ms after the start): ~1.5 s in,
    // before a 1 MiB buffer of rows (~4000 at 250 bytes) would have filled once.
    std::thread::sleep(Duration::from_millis(1500));
    let recorder = pid_of(&pids, "recorder");
    let killed_at_ns = monotonic_ns();
    send_signal(recorder, SIGKILL);
    let o = child.wait_with_output().unwrap();
    let run = run_dir(&out).unwrap();
    let rep = report(&run);
    // the verdict tells the truth: the run failed, the recorder died, its trace may be short
    assert_eq!(rep.verdict_class, VerdictClass::Failed, "{}", rep.verdict);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let failure = rep.failure.clone().unwrap_or_default();
    assert!(failure.contains(&format!("recorder (pid {recorder}) died")), "{failure}");
    assert!(failure.contains("trace.csv"), "the verdict says the trace may be incomplete: {failure}");
    // the cycle the plant had reached at the kill, from the run's epoch
    let period_ns = rep.period_ns;
    assert!(rep.t0_ns > 0 && killed_at_ns > rep.t0_ns, "t0 {} kill {killed_at_ns}", rep.t0_ns);
    let at_kill = (killed_at_ns - rep.t0_ns) / period_ns;
    assert!(at_kill > 1000, "the kill came {at_kill} cycles into the run");
    let bound = FLUSH_CYCLES + SLACK_CYCLES;
    let last = last_trace_cycle(&run);
    let lost = at_kill - last.unwrap_or(0).min(at_kill);
    eprintln!("recorder killed at cycle {at_kill}: trace.csv ends at {last:?} ({lost} cycles lost)");
    assert!(lost <= bound, "trace.csv ends at cycle {last:?}, the plant was at {at_kill}: {lost} > {bound} lost");
    let inputs = std::fs::read_to_string(run.join("inputs.csv")).unwrap();
    let input_rows = inputs.lines().count().saturating_sub(1) as u64;
    assert!(input_rows + bound >= at_kill, "inputs.csv: {input_rows} rows, the plant at cycle {at_kill}");
    let last_mcap = last_mcap_truth_cycle(&run);
    let lost_mcap = at_kill - last_mcap.unwrap_or(0).min(at_kill);
    eprintln!("run.mcap's last truth: cycle {last_mcap:?} ({lost_mcap} cycles lost)");
    assert!(lost_mcap <= bound, "run.mcap ends at truth cycle {last_mcap:?}, the plant was at {at_kill}");
    let _ = std::fs::remove_dir_all(&dir);
}
