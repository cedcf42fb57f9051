//! recorder: the non-real-time process that writes `trace.csv`, one row per control cycle,
//! from the plant's truth topic, and beside it `inputs.csv` (the estimator's inputs of each
//! cycle, for `backdrive replay`). It runs at SCHED_OTHER and never touches an RT loop; the
//! plant publishes into a deep lossless queue (and, on the simulated clock, waits for it).

use backdrive_report::{extra_json, InputRow, InputWriter, RecorderExtra, TraceRow, TraceWriter};
use backdrive_rt::child::RunContext;
use backdrive_rt::ipc::{Ipc, Qos, Sub};
use backdrive_rt::signals;
use backdrive_rt::stage::SUPERVISION_TIMEOUT;
use backdrive_types::{topic, PlantTruth};

/// The recorder process.
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    let ipc = Ipc::new("recorder", &ctx.iceoryx2_toml).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut sub: Sub<PlantTruth> = ipc
        .subscriber(topic::TRUTH, Qos::Trace { depth: backdrive_rt::ipc::TRACE_DEPTH, block_when_full: false })
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let path = ctx.run_dir.join("trace.csv");
    let file = std::fs::File::create(&path).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    // One csv writer with one 1 MiB buffer for the whole run; the header goes out at once.
    let mut w =
        TraceWriter::with_capacity(1 << 20, file).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    let inputs_path = ctx.run_dir.join("inputs.csv");
    let inputs = std::fs::File::create(&inputs_path)
        .unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", inputs_path.display())));
    let mut iw = InputWriter::with_capacity(1 << 18, inputs);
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
    let mut drain = |sub: &Sub<PlantTruth>, w: &mut TraceWriter<std::fs::File>| {
        while let Some(t) = sub.next() {
            if last.is_some_and(|l| t.header.cycle != l + 1) {
                gaps += 1;
            }
            last = Some(t.header.cycle);
            if let Err(e) = w.write(&TraceRow::from(&t)) {
                write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
            }
            if let Err(e) = iw.write(&InputRow::from(&t)) {
                write_error.get_or_insert_with(|| format!("{}: {e}", inputs_path.display()));
            }
            rows += 1;
        }
        last
    };
    while !signals::stop_requested() {
        let newest = drain(&sub, &mut w);
        // Progress is rows written: on the simulated clock a stalled pipeline stalls the
        // recorder too, and the launcher's progress check sees no one advance.
        if let (Some(hb), Some(c)) = (&heartbeat, newest) {
            hb.cycle_done(c, true);
        }
        sub.wait(SUPERVISION_TIMEOUT);
    }
    drain(&sub, &mut w);
    if let Err(e) = w.flush().and_then(|_| w.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
    }
    if let Err(e) = iw.flush().and_then(|_| iw.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", inputs_path.display()));
    }
    if let Some(e) = &write_error {
        backdrive_rt::elogln!("recorder: the trace is incomplete: cannot write {e}");
    }
    let stats = backdrive_rt::stats::StageStats {
        stage: "recorder".into(),
        pid: std::process::id(),
        core: ctx.config.stages.recorder.core,
        extra: extra_json(&RecorderExtra { rows, gaps, last_cycle: last, write_error }),
        ..Default::default()
    };
    ctx.write_stats(&stats, &[]);
    std::process::exit(0);
}
