//! recorder: the non-real-time process that writes `trace.csv`, one row per control cycle,
//! from the plant's truth topic. It runs at SCHED_OTHER and never touches an RT loop; the
//! plant publishes into a deep lossless queue (and, on the simulated clock, waits for it).
//!
//! It also writes `run.mcap` (see [`mcap_out`]): the truth and the four control topics, the
//! latter from latest-wins subscriptions (depth 8): the recorder drops and counts, it never
//! back-pressures the loop.

pub mod mcap_out;

use backdrive_report::{extra_json, RecorderExtra, TraceRow, TraceWriter};
use backdrive_rt::child::RunContext;
use backdrive_rt::ipc::{Ipc, Qos, Sub, Tap};
use backdrive_rt::signals;
use backdrive_types::{topic, Command, Estimate, PlantTruth, SensorRegisters};
use mcap_out::{Channel, McapOut};

/// Poll period in real time: a quarter of the control queues' depth at 2 kHz.
const POLL_REALTIME: std::time::Duration = std::time::Duration::from_millis(1);
/// Poll period on the simulated clock.
const POLL_SIM: std::time::Duration = std::time::Duration::from_micros(50);

/// Truth samples per drain pass beyond which, in real time, `run.mcap` drops the truth
/// rather than delay `trace.csv` (64 cycles = 32 ms behind at 2 kHz; a 1 ms poll normally
/// finds 2).
const TRUTH_CATCH_UP: usize = 64;

/// Simulated clock: how long the truth must be quiet after a stop before the recorder ends.
const SIM_STOP_QUIET: std::time::Duration = std::time::Duration::from_millis(50);

/// The recorder process.
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    let ipc = Ipc::new("recorder", &ctx.iceoryx2_toml).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let sim = ctx.config.pipeline.clock == backdrive_config::ClockMode::Sim;
    let depth = if sim { backdrive_rt::ipc::SIM_TRACE_DEPTH } else { backdrive_rt::ipc::TRACE_DEPTH };
    let sub: Sub<PlantTruth> = ipc
        .subscriber(topic::TRUTH, Qos::Trace { depth, block_when_full: false })
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let sensor: Tap<SensorRegisters> =
        ipc.tap(topic::SENSOR, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let estimate: Tap<Estimate> = ipc.tap(topic::ESTIMATE, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let command: Tap<Command> = ipc.tap(topic::COMMAND, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let actuator: Tap<Command> = ipc.tap(topic::ACTUATOR, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut mcap = McapOut::create(&ctx.run_dir.join("run.mcap"), sim);
    let path = ctx.run_dir.join("trace.csv");
    let file = std::fs::File::create(&path).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    // One csv writer with one 1 MiB buffer for the whole run; the header goes out at once.
    let mut w =
        TraceWriter::with_capacity(1 << 20, file).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    if let Some(c) = ctx.config.stages.recorder.core {
        let _ = backdrive_rt::rtsetup::set_affinity(c);
    }
    ctx.ready(&Default::default());
    let _ = ctx.await_start();
    let heartbeat = backdrive_rt::heartbeat::Heartbeat::from_env();
    let (mut rows, mut gaps, mut last): (u64, u64, Option<u64>) = (0, 0, None);
    // The first write error (a full disk, a quota): the trace is incomplete from there on, and
    // the report says so (the run is not OK).
    let mut write_error: Option<String> = None;
    let mut drain = |sub: &Sub<PlantTruth>, w: &mut TraceWriter<std::fs::File>, mcap: &mut McapOut| {
        // The control topics first: their queues are shallow (latest wins).
        while let Some(s) = sensor.next() {
            mcap.record(Channel::Sensor, &s.header, mcap_out::sensor_json(&s));
        }
        while let Some(e) = estimate.next() {
            mcap.record(Channel::Estimate, &e.header, mcap_out::estimate_json(&e));
        }
        while let Some(c) = command.next() {
            mcap.record(Channel::Command, &c.header, mcap_out::command_json(&c));
        }
        while let Some(c) = actuator.next() {
            mcap.record(Channel::Actuator, &c.header, mcap_out::command_json(&c));
        }
        // Every cycle up to the newest truth of an earlier pass is complete now (sim order).
        if let Some(l) = last {
            mcap.release_through(l);
        }
        let mut backlog = 0usize;
        while let Some(t) = sub.next() {
            // Far behind in real time (starved of CPU): the trace first, the MCAP truth
            // channel drops (counted) until the recorder has caught up.
            backlog += 1;
            if sim || backlog <= TRUTH_CATCH_UP {
                mcap.record(Channel::Truth, &t.header, mcap_out::truth_json(&t));
            } else {
                mcap.drop_sample(Channel::Truth, &t.header);
            }
            if last.is_some_and(|l| t.header.cycle != l + 1) {
                gaps += 1;
            }
            last = Some(t.header.cycle);
            if let Err(e) = w.write(&TraceRow::from(&t)) {
                write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
            }
            rows += 1;
        }
        last
    };
    while !signals::stop_requested() {
        let newest = drain(&sub, &mut w, &mut mcap);
        // Progress is rows written: on the simulated clock a stalled pipeline stalls the
        // recorder too, and the launcher's progress check sees no one advance.
        if let (Some(hb), Some(c)) = (&heartbeat, newest) {
            hb.cycle_done(c, true);
        }
        // Polled, not woken: the plant sends the truth without a notification, and the
        // control topics' queues (depth 8, 4 ms at 2 kHz) must be drained well within their
        // depth. 1 ms in real time; on the simulated clock the plant waits for the recorder
        // (its shallow truth queue), so a short poll keeps the simulation fast.
        std::thread::sleep(if sim { POLL_SIM } else { POLL_REALTIME });
    }
    let mut newest = drain(&sub, &mut w, &mut mcap);
    if sim {
        // The plant waits for the recorder here (a 2-deep truth queue): a stop that comes
        // while it still sends its last cycles must not cut them off. Drain until the truth
        // has been quiet for SIM_STOP_QUIET.
        let mut quiet_since = std::time::Instant::now();
        while quiet_since.elapsed() < SIM_STOP_QUIET {
            std::thread::sleep(POLL_SIM);
            let n = drain(&sub, &mut w, &mut mcap);
            if n != newest {
                newest = n;
                quiet_since = std::time::Instant::now();
            }
        }
    }
    mcap.finish();
    if let Some(e) = &mcap.error {
        backdrive_rt::elogln!("recorder: the recording is incomplete: cannot write {e}");
    }
    let per_topic = |v: &[u64; mcap_out::CHANNELS]| {
        mcap_out::TOPICS.iter().zip(v).map(|(t, n)| (t.to_string(), *n)).collect::<std::collections::BTreeMap<_, _>>()
    };
    if let Err(e) = w.flush().and_then(|_| w.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
    }
    if let Some(e) = &write_error {
        backdrive_rt::elogln!("recorder: the trace is incomplete: cannot write {e}");
    }
    let stats = backdrive_rt::stats::StageStats {
        stage: "recorder".into(),
        pid: std::process::id(),
        core: ctx.config.stages.recorder.core,
        extra: extra_json(&RecorderExtra {
            rows,
            gaps,
            last_cycle: last,
            write_error,
            mcap_messages: per_topic(&mcap.messages),
            mcap_drops: per_topic(&mcap.drops),
            mcap_error: mcap.error.clone(),
        }),
        ..Default::default()
    };
    ctx.write_stats(&stats, &[]);
    std::process::exit(0);
}
