//! recorder: the non-real-time process that writes `trace.csv`, one row per control cycle,
//! from the plant's truth topic, and beside it `inputs.csv` (the estimator's inputs of each
//! cycle, for `backdrive replay`). It runs at SCHED_OTHER and never touches an RT loop; the
//! plant publishes into a deep lossless queue (and, on the simulated clock, waits for it).
//!
//! It also writes `run.mcap` (see [`mcap_out`]): the truth and the four control topics, the
//! latter from latest-wins subscriptions (depth 8): the recorder drops and counts, it never
//! back-pressures the loop; and the controller's arbitration status, polled from its
//! blackboard.
//!
//! A crash (`kill -9`) loses a bounded part of the recording ([`cadence`]): the rows are
//! handed to the kernel every [`cadence::FLUSH_EVERY_NS`] (100 ms) of run time, and
//! `run.mcap` is cut into chunks on the same cadence.
//!
//! The end of a simulated run: the recorder knows the plant's cycle count from the config
//! (`LaunchConfig::sim_cycles`) and reports DONE once the last cycle's row is written; the
//! launcher stops the pipeline only after the plant and the recorder are both done. Nothing
//! at the stop waits for a queue to be "quiet" (a wall-clock guess a loaded machine breaks).

pub mod cadence;
pub mod mcap_out;

use backdrive_report::{extra_json, InputRow, InputWriter, RecorderExtra, TraceRow, TraceWriter};
use backdrive_rt::child::RunContext;
use backdrive_rt::ipc::{Ipc, Qos, StatusReader, Sub, Tap};
use backdrive_rt::signals;
use backdrive_types::{topic, Command, Estimate, PlantTruth, SensorRegisters, SwapStatus};
use mcap_out::{Channel, McapOut, Row};

/// Poll period in real time: a quarter of the control queues' depth at 2 kHz.
const POLL_REALTIME: std::time::Duration = std::time::Duration::from_millis(1);
/// Poll period on the simulated clock.
const POLL_SIM: std::time::Duration = std::time::Duration::from_micros(50);

/// Truth samples per drain pass beyond which, in real time, `run.mcap` drops the truth
/// rather than delay `trace.csv` (64 cycles = 32 ms behind at 2 kHz; a 1 ms poll normally
/// finds 2).
const TRUTH_CATCH_UP: usize = 64;

/// The recorder process.
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    let ipc = Ipc::new("recorder", &ctx.iceoryx2_toml).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let sim = ctx.config.pipeline.clock == backdrive_config::ClockMode::Sim;
    let depth = if sim { backdrive_rt::ipc::SIM_TRACE_DEPTH } else { backdrive_rt::ipc::TRACE_DEPTH };
    let sub: Sub<PlantTruth> = ipc
        .subscriber(topic::TRUTH, Qos::Trace { depth, block_when_full: false })
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    // (see RECORDER_TAP_DEPTH: as deep as the stages' own queues)
    let sensor: Tap<SensorRegisters> = ipc.recorder_tap(topic::SENSOR).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let estimate: Tap<Estimate> = ipc.recorder_tap(topic::ESTIMATE).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let command: Tap<Command> = ipc.recorder_tap(topic::COMMAND).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let actuator: Tap<Command> = ipc.recorder_tap(topic::ACTUATOR).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let path = ctx.run_dir.join("trace.csv");
    let file = std::fs::File::create(&path).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    // One csv writer with one 1 MiB buffer for the whole run; the header goes out at once.
    let mut w =
        TraceWriter::with_capacity(1 << 20, file).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    let inputs_path = ctx.run_dir.join("inputs.csv");
    let inputs =
        std::fs::File::create(&inputs_path).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", inputs_path.display())));
    let mut iw = InputWriter::with_capacity(1 << 18, inputs);
    if let Some(c) = ctx.config.stages.recorder.core {
        let _ = backdrive_rt::rtsetup::set_affinity(c);
    }
    // After the recorder's own placement: its writer thread inherits it (never a real-time
    // stage's core).
    let mut mcap = McapOut::create_if(ctx.config.pipeline.mcap, &ctx.run_dir.join("run.mcap"), sim);
    ctx.ready(&Default::default());
    let t0_ns = ctx.await_start().unwrap_or(0);
    let period_ns = ctx.config.period_ns();
    // The controller's arbitration status: its blackboard exists once every stage is ready
    // (the start comes after that). Without it (a controller of another build) the channel
    // stays empty and the recorder says why.
    let status: Option<StatusReader<SwapStatus>> = match ipc.status_reader(topic::SWAP_STATUS) {
        Ok(r) => Some(r),
        Err(e) => {
            backdrive_rt::elogln!("recorder: no arbitration status in run.mcap: {e}");
            None
        }
    };
    let mut last_status: Option<SwapStatus> = None;
    let heartbeat = backdrive_rt::heartbeat::Heartbeat::from_env();
    let (mut rows, mut gaps, mut last, mut first): (u64, u64, Option<u64>, Option<u64>) = (0, 0, None, None);
    // The recorder's CPU time per output (thread CPU clock, ns): what trace.csv and run.mcap
    // each cost (report.json: csv_cpu_ns, mcap_cpu_ns).
    let (mut csv_cpu_ns, mut mcap_cpu_ns) = (0u64, 0u64);
    // The first write error (a full disk, a quota): the trace is incomplete from there on, and
    // the report says so (the run is not OK).
    let mut write_error: Option<String> = None;
    let mut cadence = cadence::FlushCadence::default();
    let mut drain = |sub: &Sub<PlantTruth>,
                     w: &mut TraceWriter<std::fs::File>,
                     mcap: &mut McapOut,
                     csv_cpu_ns: &mut u64,
                     mcap_cpu_ns: &mut u64,
                     record_status: bool| {
        let t_mcap = backdrive_rt::clock::thread_cpu_ns();
        // The control topics first: their queues are shallow (latest wins).
        while let Some(s) = sensor.next() {
            mcap.record(Row::Sensor(s));
        }
        while let Some(e) = estimate.next() {
            mcap.record(Row::Estimate(e));
        }
        while let Some(c) = command.next() {
            mcap.record(Row::Command(c));
        }
        while let Some(c) = actuator.next() {
            mcap.record(Row::Actuator(c));
        }
        // The arbitration status, when it changed (real time; on the simulated clock only
        // its final state, at the stop: a poll would catch the controller at a cycle that
        // differs from run to run).
        if let (Some(r), true) = (&status, record_status) {
            let s = r.get();
            if last_status.is_none_or(|l| mcap_out::swap_status_changed(&l, &s)) {
                let release_ns = if sim { s.header.cycle * period_ns } else { t0_ns + s.header.cycle * period_ns };
                mcap.record_swap_status(&s, release_ns);
                last_status = Some(s);
            }
        }
        // Every cycle up to the newest truth of an earlier pass is complete now (sim order).
        if let Some(l) = last {
            mcap.release_through(l);
        }
        *mcap_cpu_ns += backdrive_rt::clock::thread_cpu_ns().saturating_sub(t_mcap);
        let mut backlog = 0usize;
        while let Some(t) = sub.next() {
            let t_truth = backdrive_rt::clock::thread_cpu_ns();
            // Far behind in real time (starved of CPU): the trace first, the MCAP truth
            // channel drops (counted) until the recorder has caught up.
            backlog += 1;
            if sim || backlog <= TRUTH_CATCH_UP {
                mcap.record(Row::Truth(t));
            } else {
                mcap.drop_sample(Channel::Truth, &t.header);
            }
            let t_csv = backdrive_rt::clock::thread_cpu_ns();
            if last.is_some_and(|l| t.header.cycle != l + 1) {
                gaps += 1;
            }
            last = Some(t.header.cycle);
            first.get_or_insert(t.header.cycle);
            if let Err(e) = w.write(&TraceRow::from(&t)) {
                write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
            }
            if let Err(e) = iw.write(&InputRow::from(&t)) {
                write_error.get_or_insert_with(|| format!("{}: {e}", inputs_path.display()));
            }
            rows += 1;
            // Every 100 ms of run time the rows go to the kernel (what a crash can lose), and
            // the MCAP rows to its writer thread, which cuts a chunk at the same truth row.
            if cadence.due(t.header.release_ns) {
                if let Err(e) = w.flush() {
                    write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
                }
                if let Err(e) = iw.flush() {
                    write_error.get_or_insert_with(|| format!("{}: {e}", inputs_path.display()));
                }
                mcap.hand_over();
            }
            let t_end = backdrive_rt::clock::thread_cpu_ns();
            *mcap_cpu_ns += t_csv.saturating_sub(t_truth);
            *csv_cpu_ns += t_end.saturating_sub(t_csv);
        }
        last
    };
    // Simulated clock: the trace is complete once the plant's last cycle is written. The
    // recorder says so (DONE), and the launcher stops the pipeline only after both the plant
    // and the recorder are done: the end of the trace never depends on how long a loaded
    // machine takes to drain a queue.
    let sim_cycles = sim.then(|| ctx.config.sim_cycles());
    let mut done_sent = false;
    while !signals::stop_requested() {
        let newest = drain(&sub, &mut w, &mut mcap, &mut csv_cpu_ns, &mut mcap_cpu_ns, !sim);
        // Progress is rows written: on the simulated clock a stalled pipeline stalls the
        // recorder too, and the launcher's progress check sees no one advance.
        if let (Some(hb), Some(c)) = (&heartbeat, newest) {
            hb.cycle_done(c, true);
        }
        if let (Some(n), false) = (sim_cycles, done_sent) {
            if n == 0 || newest.is_some_and(|c| c + 1 >= n) {
                ctx.done();
                done_sent = true;
            }
        }
        // Polled, not woken: the plant sends the truth without a notification, and the
        // control topics' queues (depth 8, 4 ms at 2 kHz) must be drained well within their
        // depth. 1 ms in real time; on the simulated clock the plant waits for the recorder
        // (its shallow truth queue), so a short poll keeps the simulation fast.
        std::thread::sleep(if sim { POLL_SIM } else { POLL_REALTIME });
    }
    // The stop: every other stage has exited (the recorder is stopped last); what they sent
    // is still queued (iceoryx2 keeps a departed publisher's undelivered samples), including
    // the stages' last safe outputs, and the arbitration status's final state.
    drain(&sub, &mut w, &mut mcap, &mut csv_cpu_ns, &mut mcap_cpu_ns, true);
    let t_finish = backdrive_rt::clock::thread_cpu_ns();
    mcap.finish();
    // the recorder thread's part (queueing the rows) and the writer thread's (encoding,
    // compression, the file)
    mcap_cpu_ns += backdrive_rt::clock::thread_cpu_ns().saturating_sub(t_finish) + mcap.writer_cpu_ns;
    if let Some(e) = &mcap.error {
        backdrive_rt::elogln!("recorder: the recording is incomplete: cannot write {e}");
    }
    let per_topic = |v: &[u64; mcap_out::CHANNELS]| {
        mcap_out::TOPICS.iter().zip(v).map(|(t, n)| (t.to_string(), *n)).collect::<std::collections::BTreeMap<_, _>>()
    };
    let t_flush = backdrive_rt::clock::thread_cpu_ns();
    if let Err(e) = w.flush().and_then(|_| w.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
    }
    if let Err(e) = iw.flush().and_then(|_| iw.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", inputs_path.display()));
    }
    csv_cpu_ns += backdrive_rt::clock::thread_cpu_ns().saturating_sub(t_flush);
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
            first_cycle: first,
            csv_cpu_ns,
            mcap_cpu_ns,
            cpu_ns: backdrive_rt::clock::process_cpu_ns(),
        }),
        ..Default::default()
    };
    ctx.write_stats(&stats, &[]);
    std::process::exit(0);
}
