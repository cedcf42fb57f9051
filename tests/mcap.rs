//! `run.mcap`: the recorder's MCAP file, read back with the mcap crate.

use backdrive_e2e::*;
use std::collections::BTreeMap;
use std::path::Path;

/// The per-cycle channels the recorder writes, and the MCAP topic of each.
const TOPICS: [&str; 5] = [
    "/backdrive/joint/sensor",
    "/backdrive/joint/estimate",
    "/backdrive/joint/command",
    "/backdrive/plant/actuator",
    "/backdrive/plant/truth",
];

/// The controller's arbitration status: sampled from its blackboard, on change.
const SWAP_STATUS: &str = "/backdrive/swap/status";

/// The stage producing each of [`TOPICS`].
const PRODUCERS: [&str; 5] = ["sensor-reader", "estimator", "controller", "actuator-writer", "plant"];

/// The stage whose stamp is each of [`TOPICS`]' `log_time` (the README: the sensor-reader's
/// register read, the actuator-writer's write, the others' publish).
const PRODUCER_STAMP: [backdrive_types::StageId; 5] = {
    use backdrive_types::StageId::*;
    [SensorReader, Estimator, Controller, ActuatorWriter, Plant]
};

/// The first cycle `stage` did not reach (its stats' `next_cycle`).
fn next_cycle(rep: &Report, stage: &str) -> u64 {
    stage_of(rep, stage).next_cycle.unwrap_or_else(|| panic!("{stage}: next_cycle"))
}

/// One message of the file: topic, log_time, publish_time, data.
type Msg = (String, u64, u64, Vec<u8>);

/// Every message of `run/run.mcap` in file order, checking each channel's schema on the way.
fn read_mcap(run: &Path) -> Vec<Msg> {
    let bytes = std::fs::read(run.join("run.mcap")).expect("run.mcap exists");
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("run.mcap is an MCAP file") {
        let m = m.expect("every message decodes");
        let schema = m.channel.schema.as_ref().expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema", "{}", m.channel.topic);
        assert_eq!(m.channel.message_encoding, "json", "{}", m.channel.topic);
        let _: serde_json::Value = serde_json::from_slice(&schema.data).expect("the schema is JSON");
        out.push((m.channel.topic.clone(), m.log_time, m.publish_time, m.data.into_owned()));
    }
    out
}

/// A 1.5 s real-time run: the five channels with their JSON Schemas, one message per cycle on
/// the control channels apart from the counted drops, and non-decreasing log times.
///
/// Bound, per channel against its producer's own cycle count (`next_cycle` in its stats: the
/// stages stop one after the other, downstream ones up to ~100 cycles before the plant, so the
/// report's `cycles`, the plant's, is no bound for them): messages + drops ≥ next_cycle − 20.
/// Drops are counted from gaps between recorded cycles, so only cycles before the first and
/// after the last recorded sample can go uncounted: the recorder subscribes before it reports
/// ready (the stages start after that, at a future t0), and it drains its queues once more
/// after the stages stopped; 20 cycles (10 ms) leave room for a sample still in flight at the
/// stop on a loaded machine. A stage that outlives the recorder at the stop (the launcher
/// stops them in turn; on a loaded machine one may run on for a while) is bounded by the last
/// cycle the recorder saw, its trace's `last_cycle`. At most next_cycle + 2 messages: one per cycle, plus a
/// stage's last safe output at its stop.
#[test]
fn real_time_run_writes_every_channel_with_json_schemas_and_counts_its_drops() {
    let _rt = real_time_slot();
    let dir = tmpdir("mcap-rt");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--duration", "1.5"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let rep = report(&run);
    let rec = &rep.stages.recorder.as_ref().expect("recorder stats").extra;
    assert_eq!(rec.mcap_error, None);
    let msgs = read_mcap(&run);
    let mut per: BTreeMap<&str, Vec<(u64, u64)>> = BTreeMap::new();
    // per channel: the (generation, cycle) of every message, for the drop count
    let mut cycles_of: BTreeMap<&str, Vec<(u64, u64)>> = BTreeMap::new();
    let mut status = Vec::new();
    for (t, log, publ, data) in &msgs {
        let v: serde_json::Value = serde_json::from_slice(data).expect("JSON message");
        assert!(v["header"]["cycle"].is_u64(), "{t}: a header with its cycle");
        if t == SWAP_STATUS {
            status.push((*log, v));
            continue;
        }
        let i = TOPICS.iter().position(|x| *x == t.as_str()).unwrap_or_else(|| panic!("unexpected topic {t}"));
        let topic = TOPICS[i];
        per.entry(topic).or_default().push((*log, *publ));
        // The README's timestamps: log_time the producing stage's stamp in the message's own
        // header (its release when the stage did not stamp it), publish_time its release.
        let h = &v["header"];
        let release = h["release_ns"].as_u64().unwrap();
        let stamp = h["stamps_ns"][PRODUCER_STAMP[i] as usize].as_u64().expect("real time: the stamps");
        assert_eq!(*publ, release, "{t}: publish_time = header.release_ns: {v}");
        assert_eq!(*log, if stamp == 0 { release } else { stamp }, "{t}: log_time = the producer's stamp: {v}");
        let g = h["generation"].as_u64().unwrap();
        cycles_of.entry(topic).or_default().push((g, h["cycle"].as_u64().unwrap()));
    }
    // The arbitration status: at least its first state, the active generation 1 and no trial
    // (no swap in this run), stamped at its cycle's release T0 + k·P.
    assert!(!status.is_empty(), "no message on {SWAP_STATUS}");
    assert_eq!(rec.mcap_messages.get(SWAP_STATUS), Some(&(status.len() as u64)));
    for (log, v) in &status {
        assert_eq!(v["active_generation"], 1, "{v}");
        assert_eq!(v["state"], "idle", "{v}");
        let k = v["header"]["cycle"].as_u64().unwrap();
        assert_eq!(*log, rep.t0_ns + k * rep.period_ns, "{v}");
    }
    assert!(rep.cycles > 2000, "a 1.5 s run at 2 kHz: {} cycles", rep.cycles);
    for t in TOPICS {
        let times = per.get(t).unwrap_or_else(|| panic!("no message on {t}"));
        let n = times.len() as u64;
        assert_eq!(rec.mcap_messages.get(t), Some(&n), "{t}: the report counts what the file holds");
        let drops = rec.mcap_drops.get(t).copied().unwrap_or_else(|| panic!("{t}: drops reported"));
        let stage = PRODUCERS[TOPICS.iter().position(|x| *x == t).unwrap()];
        let cycles = next_cycle(&rep, stage);
        let recorded_until = rec.last_cycle.expect("trace rows") + 1;
        assert!(
            n + drops + 20 >= cycles.min(recorded_until),
            "{t}: {n} messages + {drops} drops for {stage}'s {cycles} cycles"
        );
        assert!(n <= cycles + 2, "{t}: at most one message per cycle ({n} for {stage}'s {cycles})");
        // Drops, bounded from both sides by the messages present: at least every cycle missing
        // between two messages of one generation (the gaps in the file), at most those plus
        // the cycles of the producer outside the recorded span (a sample counted dropped
        // before the first message or after the last leaves no gap).
        let mut by_gen: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
        for (g, c) in &cycles_of[t] {
            by_gen.entry(*g).or_default().push(*c);
        }
        let (mut gaps, mut outside) = (0u64, 0u64);
        for cs in by_gen.values_mut() {
            cs.sort();
            cs.dedup();
            gaps += cs.windows(2).map(|w| w[1] - w[0] - 1).sum::<u64>();
            outside += cs[0] + (cycles + 1).saturating_sub(cs[cs.len() - 1] + 1);
        }
        assert!(drops >= gaps, "{t}: {drops} drops counted, {gaps} cycles missing between messages");
        assert!(drops <= gaps + outside, "{t}: {drops} drops counted, {gaps} gaps + {outside} outside the messages");
        for w in times.windows(2) {
            assert!(w[1].0 >= w[0].0, "{t}: log times non-decreasing: {:?}", w);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The simulated clock: two runs of the same config write the same MCAP messages (topic,
/// log_time, publish_time and data of every message, in order), with log_time = release_ns =
/// k·P, and no drops (the plant waits for the recorder there: `SIM_TRACE_DEPTH`).
#[test]
fn simulated_clock_runs_write_identical_mcap_messages() {
    let _slot = sim_slot();
    let dir = tmpdir("mcap-sim");
    let cfg = config(&dir, &[], "");
    let mut runs = Vec::new();
    let mut files = Vec::new();
    for i in 0..2 {
        let (o, run) = launch(&cfg, &dir.join(format!("out{i}")), &["--sim", "--duration", "0.5"]);
        exited_with(&o, 0);
        let run = run.unwrap();
        let rep = report(&run);
        let rec = &rep.stages.recorder.as_ref().expect("recorder stats").extra;
        assert_eq!(rec.mcap_error, None);
        let msgs = read_mcap(&run);
        // The simulated clock writes the arbitration status once, its final state.
        let status: Vec<_> = msgs.iter().filter(|m| m.0 == SWAP_STATUS).collect();
        assert_eq!(status.len(), 1, "{SWAP_STATUS}: the final state only");
        let v: serde_json::Value = serde_json::from_slice(&status[0].3).unwrap();
        assert_eq!((v["active_generation"].as_u64(), v["switches"].as_u64()), (Some(1), Some(0)), "{v}");
        for (t, stage) in TOPICS.iter().zip(PRODUCERS) {
            assert_eq!(rec.mcap_drops.get(*t), Some(&0), "{t}: no drops on the simulated clock");
            let n = msgs.iter().filter(|m| m.0 == *t).count() as u64;
            let cycles = next_cycle(&rep, stage);
            assert!(n >= cycles && n <= cycles + 1, "{t}: one message per cycle of {stage} ({n} for {cycles})");
        }
        for (t, log, publ, data) in &msgs {
            let v: serde_json::Value = serde_json::from_slice(data).unwrap();
            let k = v["header"]["cycle"].as_u64().unwrap();
            assert_eq!(Some(*log), v["header"]["release_ns"].as_u64(), "{t}: log_time = release_ns");
            if k < rep.cycles {
                // (A stage's last safe output at its stop may come after the plant's last cycle.)
                assert_eq!(*log, k * rep.period_ns, "{t}: log_time = k·P");
            }
            assert_eq!(log, publ, "{t}");
        }
        runs.push(msgs);
        files.push(std::fs::read(run.join("run.mcap")).unwrap());
    }
    // Byte-identical up to the summary section (header, schemas, channels, every chunk and
    // message index, DataEnd), and then as a whole.
    let data_section = |f: &[u8]| {
        // The footer (opcode 0x02, 20 bytes: summary_start, summary_offset_start, crc) ends
        // right before the closing magic.
        let footer = &f[f.len() - 8 - 20..f.len() - 8];
        assert_eq!(f[f.len() - 8 - 29], 0x02, "a footer record");
        let start = u64::from_le_bytes(footer[..8].try_into().unwrap()) as usize;
        assert!(start > 0 && start < f.len(), "a summary section");
        f[..start].to_vec()
    };
    assert!(data_section(&files[0]) == data_section(&files[1]), "the data sections are byte-identical");
    // and the whole files: the recorder puts the summary's repeated schema and channel records
    // in id order (the mcap crate writes them in hash-map order)
    assert!(files[0] == files[1], "the files are byte-identical, summary and footer CRC included");
    assert_eq!(runs[0].len(), runs[1].len(), "same number of messages");
    for (i, (a, b)) in runs[0].iter().zip(&runs[1]).enumerate() {
        assert!(a == b, "message {i} differs: {:?} vs {:?}", (&a.0, a.1, a.2), (&b.0, b.1, b.2));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `backdrive plot latency RUN` on a real run folder: a PNG of the figure's size that decodes,
/// and a missing run folder or one without histograms is a clear error (exit 2), no PNG.
#[test]
fn plot_latency_draws_a_run_folders_histograms_and_refuses_a_bad_run() {
    let _slot = sim_slot();
    let dir = tmpdir("plot-latency");
    let cfg = config(&dir, &[], "");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "0.2"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    assert!(run.join("hgrm").join("controller.wakeup_latency.hgrm").is_file());
    let png = dir.join("latency.png");
    let plot = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(backdrive())
            .current_dir(root())
            .args(["plot", "latency"])
            .args(args)
            .output()
            .expect("run backdrive plot latency")
    };
    let o = plot(&[run.as_os_str(), "--out".as_ref(), png.as_os_str()]);
    exited_with(&o, 0);
    let decoder = png::Decoder::new(std::fs::File::open(&png).expect("latency.png written"));
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("the image decodes");
    assert_eq!((info.width, info.height), (1400, 1500));
    // Not a blank image: the curves and axes leave dark pixels.
    assert!(buf.iter().filter(|&&b| b < 128).count() > 1000, "something is drawn");

    let missing = dir.join("no-such-run");
    let o = plot(&[missing.as_os_str()]);
    exited_with(&o, 2);
    assert!(text(&o).contains("no such run folder"), "{}", text(&o));
    let empty = dir.join("empty-run");
    std::fs::create_dir_all(&empty).unwrap();
    let o = plot(&[empty.as_os_str()]);
    exited_with(&o, 2);
    assert!(text(&o).contains("no latency histograms"), "{}", text(&o));
    assert!(!empty.join("latency.png").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGCONT (Linux), to let a stopped process go on.
const SIGCONT: i32 = 18;

/// A recorder far behind (more than 64 truth samples in one poll: here it is stopped for 60 ms,
/// SIGSTOP then SIGCONT, so about 120 are queued) drops the MCAP truth rather than delay
/// trace.csv: trace.csv has every row, and run.mcap's truth lacks exactly the samples counted
/// dropped (messages + drops = trace rows, the missing cycles as many as the drops), at least
/// the backlog beyond 64.
#[test]
fn a_recorder_far_behind_drops_the_mcap_truth_not_the_trace() {
    let _rt = real_time_slot();
    let dir = tmpdir("mcap-behind");
    let cfg = config(&dir, &[], "");
    let out = dir.join("out");
    let (child, _, pid) = launch_and_signal(&cfg, &out, &["--duration", "1.5"], 500, "recorder", SIGSTOP);
    std::thread::sleep(std::time::Duration::from_millis(60));
    send_signal(pid, SIGCONT);
    let o = child.wait_with_output().unwrap();
    let run = run_dir(&out).unwrap_or_else(|| panic!("{}", text(&o)));
    let rep = report(&run);
    let rec = &rep.stages.recorder.as_ref().expect("recorder stats").extra;
    let rows = trace(&run);
    assert_eq!(rec.gaps, 0, "trace.csv: every cycle");
    assert_eq!(rows.len() as u64, rec.rows);
    for w in rows.windows(2) {
        assert_eq!(w[1].cycle, w[0].cycle + 1, "trace.csv: contiguous");
    }
    let truth: std::collections::BTreeSet<u64> = read_mcap(&run)
        .iter()
        .filter(|m| m.0 == "/backdrive/plant/truth")
        .map(|m| serde_json::from_slice::<serde_json::Value>(&m.3).unwrap()["header"]["cycle"].as_u64().unwrap())
        .collect();
    let drops = rec.mcap_drops["/backdrive/plant/truth"];
    assert_eq!(rec.mcap_messages["/backdrive/plant/truth"], truth.len() as u64);
    assert_eq!(truth.len() as u64 + drops, rows.len() as u64, "every truth row written or counted dropped");
    let missing = rows.iter().filter(|r| !truth.contains(&r.cycle)).count() as u64;
    assert_eq!(missing, drops, "the dropped ones are the cycles missing from run.mcap");
    // 60 ms = 120 cycles queued at 2 kHz: at least those beyond 64 (less a margin for the
    // cycles the recorder drained before it stopped)
    assert!(drops >= 120 - 64 - 20, "{drops} truth samples dropped after a 60 ms stop");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A hot-swap's two generations are both in run.mcap (the README): the estimates of the
/// candidate (generation 2) beside the active one's (1) during the trial, told apart by
/// `header.generation`, no drops counted across the two, and the final arbitration status
/// names the new generation with one switch.
#[test]
fn a_swaps_two_generations_are_both_recorded() {
    let _slot = sim_slot();
    let dir = tmpdir("mcap-swap");
    let cfg = config(&dir, &[], "\n[swap]\nswap_at_s = [0.3]\n");
    let (o, run) = launch(&cfg, &dir.join("out"), &["--sim", "--duration", "1.5"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let rep = report(&run);
    assert_eq!(rep.swaps.len(), 1, "{:?}", rep.swaps);
    let w = &rep.swaps[0];
    assert!(w.ok && w.new_generation == 2, "{w:?}");
    let msgs = read_mcap(&run);
    let mut by_gen: BTreeMap<u64, std::collections::BTreeSet<u64>> = BTreeMap::new();
    for (t, _, _, data) in &msgs {
        if t == "/backdrive/joint/estimate" {
            let v: serde_json::Value = serde_json::from_slice(data).unwrap();
            let h = &v["header"];
            by_gen.entry(h["generation"].as_u64().unwrap()).or_default().insert(h["cycle"].as_u64().unwrap());
        }
    }
    assert_eq!(by_gen.keys().copied().collect::<Vec<_>>(), [1, 2], "both generations' estimates");
    let both: Vec<u64> = by_gen[&1].intersection(&by_gen[&2]).copied().collect();
    assert!(!both.is_empty(), "cycles with both generations' estimates (the trial)");
    assert!(both[0] >= w.start_cycle && *both.last().unwrap() >= w.switch_cycle, "{both:?} vs {w:?}");
    // generation 1 from cycle 0, generation 2 from its start: neither has a gap
    for (g, cs) in &by_gen {
        let (first, last) = (*cs.iter().next().unwrap(), *cs.iter().last().unwrap());
        assert_eq!(cs.len() as u64, last - first + 1, "generation {g}: every cycle from {first} to {last}");
    }
    assert_eq!(*by_gen[&1].iter().next().unwrap(), 0);
    let rec = &rep.stages.recorder.as_ref().unwrap().extra;
    assert_eq!(rec.mcap_drops["/backdrive/joint/estimate"], 0);
    let status: Vec<serde_json::Value> =
        msgs.iter().filter(|m| m.0 == SWAP_STATUS).map(|m| serde_json::from_slice(&m.3).unwrap()).collect();
    let last = status.last().expect("the final status");
    assert_eq!((last["active_generation"].as_u64(), last["switches"].as_u64()), (Some(2), Some(1)), "{last}");
    assert_eq!(last["switch_cycle"].as_u64(), Some(w.switch_cycle), "{last}");
    let _ = std::fs::remove_dir_all(&dir);
}
