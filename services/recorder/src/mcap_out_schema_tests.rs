//! `run.mcap` against its own declared schemas, field by field: every channel's message is
//! read back from a written file and checked against the JSON Schema its channel declares
//! (every field the schema names is present with the declared type, no field it does not
//! name), and every value against the sample that was recorded, each of whose fields holds a
//! distinct known value. The expected values are written out here, not taken from the
//! module's reference `*_json` functions. Also: timestamps, sequence numbers, drop counts,
//! chunk cuts and the canonical summary.

use super::*;
use serde_json::json;
use std::io::Cursor;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("mcap-schema-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A header whose every field is distinct (`base` apart per sample type).
fn hdr(base: u64) -> CycleHeader {
    CycleHeader {
        cycle: base + 1,
        release_ns: base + 2,
        generation: base as u32 + 3,
        flags: base as u32 + 4,
        stamps_ns: [base + 10, base + 11, base + 12, base + 13, base + 14, base + 15],
    }
}

fn hdr_json(base: u64, with_stamps: bool) -> Value {
    let mut v = json!({"cycle": base + 1, "release_ns": base + 2, "generation": base + 3, "flags": base + 4});
    if with_stamps {
        v["stamps_ns"] = json!([base + 10, base + 11, base + 12, base + 13, base + 14, base + 15]);
    }
    v
}

fn sensor() -> SensorRegisters {
    SensorRegisters {
        header: hdr(100),
        sampled_ns: 21,
        motor_encoder_counts: -22,
        te_incremental_counts: 23,
        te_absolute_counts: -24,
        aux_counts: [25, -26, 27, -28],
        theta_m_rad: 0.125,
        tau_t_inc_nm: -1.5,
        tau_t_abs_nm: 2.25,
        aux_si: [0.5, -0.75, 1.75, -3.5],
    }
}

fn estimate() -> Estimate {
    Estimate {
        header: hdr(200),
        theta_m_rad: 4.5,
        omega_m_rad_s: -5.25,
        tau_t_nm: 6.125,
        tau_f_hat_nm: -7.75,
        theta_l_rad: 8.5,
        diag: [9.25, -10.5, 11.75, -12.125],
        input_cycle: 31,
        taken_cycle: 32,
        taken_mask: 33,
        applied_cycle: 34,
        applied_mask: 35,
    }
}

fn command(base: u64) -> Command {
    let x = base as f64;
    Command {
        header: hdr(base),
        tau_m_nm: x + 0.5,
        ref_rad: x + 1.25,
        u_m_nm: -(x + 2.75),
        tau_f_hat_nm: x + 3.125,
        tau_t_meas_nm: -(x + 4.5),
        e_v: x + 5.75,
        diag: [x + 6.5, -(x + 7.25), x + 8.125, -(x + 9.5)],
        mode: base as u32 + 41,
        est_flags: base as u32 + 42,
        input_cycle: base + 43,
    }
}

fn truth() -> PlantTruth {
    PlantTruth {
        header: hdr(500),
        t_s: 0.25,
        theta_m_rad: 1.5,
        omega_m_rad_s: -2.5,
        theta_l_rad: 3.25,
        omega_l_rad_s: -4.25,
        tau_m_nm: 5.5,
        tau_t_nm: -6.5,
        tau_f_nm: 7.125,
        tau_ext_nm: -8.125,
        tau_g_nm: 9.75,
        ref_rad: -10.75,
        tau_f_hat_nm: 11.5,
        tau_t_meas_nm: -12.5,
        e_v: 13.25,
        cmd_diag: [14.5, -15.5, 16.25, -17.25],
        cmd_cycle: 51,
        cmd_flags: 52,
        cmd_generation: 53,
        est_flags: 54,
        cmd_tau_m_nm: 18.5,
        cmd_e_v: -19.5,
        ..Default::default()
    }
}

fn status(candidate: u32) -> SwapStatus {
    SwapStatus {
        header: hdr(600),
        candidate_generation: candidate,
        agree_cycles: 61,
        shadow_cycles: 62,
        disagreeing_cycles: 63,
        invalid_candidate_cycles: 64,
        unmatched_input_cycles: 65,
        refused_snapshot_samples: 66,
        max_abs_diff_nm: 0.5,
        switches: 67,
        switch_cycle: 68,
        switch_from: 69,
        switch_to: 70,
        switch_shadow_cycles: 71,
        switch_abs_dtau_nm: 1.5,
        p999_abs_dtau_nm: 2.5,
        cycles_without_fresh_estimate: 72,
        current_gap_cycles: 73,
        last_gap_cycles: 74,
        adoptions: 75,
        control_seq: 76,
    }
}

/// The message each sample must be: its fields by name, as its struct holds them.
fn expected(row: &Row, with_stamps: bool) -> Value {
    let h = |b| hdr_json(b, with_stamps);
    match row {
        Row::Sensor(_) => json!({"header": h(100), "sampled_ns": 21, "motor_encoder_counts": -22,
            "te_incremental_counts": 23, "te_absolute_counts": -24, "aux_counts": [25, -26, 27, -28],
            "theta_m_rad": 0.125, "tau_t_inc_nm": -1.5, "tau_t_abs_nm": 2.25, "aux_si": [0.5, -0.75, 1.75, -3.5]}),
        Row::Estimate(_) => json!({"header": h(200), "theta_m_rad": 4.5, "omega_m_rad_s": -5.25,
            "tau_t_nm": 6.125, "tau_f_hat_nm": -7.75, "theta_l_rad": 8.5, "diag": [9.25, -10.5, 11.75, -12.125],
            "input_cycle": 31, "taken_cycle": 32, "taken_mask": 33, "applied_cycle": 34, "applied_mask": 35}),
        Row::Command(c) | Row::Actuator(c) => {
            let b = c.header.cycle - 1;
            let x = b as f64;
            json!({"header": h(b), "tau_m_nm": x + 0.5, "ref_rad": x + 1.25, "u_m_nm": -(x + 2.75),
                "tau_f_hat_nm": x + 3.125, "tau_t_meas_nm": -(x + 4.5), "e_v": x + 5.75,
                "diag": [x + 6.5, -(x + 7.25), x + 8.125, -(x + 9.5)], "mode": b + 41, "est_flags": b + 42,
                "input_cycle": b + 43})
        }
        Row::Truth(_) => json!({"header": h(500), "t_s": 0.25, "theta_m_rad": 1.5, "omega_m_rad_s": -2.5,
            "theta_l_rad": 3.25, "omega_l_rad_s": -4.25, "tau_m_nm": 5.5, "tau_t_nm": -6.5, "tau_f_nm": 7.125,
            "tau_ext_nm": -8.125, "tau_g_nm": 9.75, "ref_rad": -10.75, "tau_f_hat_nm": 11.5,
            "tau_t_meas_nm": -12.5, "e_v": 13.25, "cmd_diag": [14.5, -15.5, 16.25, -17.25], "cmd_cycle": 51,
            "cmd_flags": 52, "cmd_generation": 53, "est_flags": 54, "cmd_tau_m_nm": 18.5, "cmd_e_v": -19.5}),
        Row::SwapStatus(s) => json!({"header": h(600), "active_generation": 603,
            "candidate_generation": s.candidate_generation,
            "state": if s.candidate_generation == 0 { "idle" } else { "trial" },
            "agree_cycles": 61, "shadow_cycles": 62, "disagreeing_cycles": 63, "invalid_candidate_cycles": 64,
            "unmatched_input_cycles": 65, "refused_snapshot_samples": 66, "max_abs_diff_nm": 0.5, "switches": 67,
            "switch_cycle": 68, "switch_from": 69, "switch_to": 70, "switch_shadow_cycles": 71,
            "switch_abs_dtau_nm": 1.5, "p999_abs_dtau_nm": 2.5, "cycles_without_fresh_estimate": 72,
            "current_gap_cycles": 73, "last_gap_cycles": 74, "adoptions": 75, "control_seq": 76}),
        Row::Dropped(..) => Value::Null,
    }
}

/// Checks `v` against the JSON Schema `schema` (the subset the declared schemas use: object
/// properties, integer, number, string with enum, array of items): every declared property is
/// present (`optional` aside, by path), of its type; no undeclared one.
fn conforms(schema: &Value, v: &Value, path: &str, optional: &[&str]) {
    match schema["type"].as_str().unwrap_or_else(|| panic!("{path}: no type in {schema}")) {
        "object" => {
            let props = schema["properties"].as_object().unwrap_or_else(|| panic!("{path}: no properties"));
            let obj = v.as_object().unwrap_or_else(|| panic!("{path}: not an object: {v}"));
            for (k, sub) in props {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match obj.get(k) {
                    Some(x) => conforms(sub, x, &p, optional),
                    None => assert!(optional.contains(&p.as_str()), "{p}: declared, missing in {v}"),
                }
            }
            for k in obj.keys() {
                assert!(props.contains_key(k), "{path}.{k}: in the message, not in the schema");
            }
        }
        "integer" => assert!(v.is_u64() || v.is_i64(), "{path}: not an integer: {v}"),
        "number" => assert!(v.is_f64(), "{path}: not a number: {v}"),
        "string" => {
            let s = v.as_str().unwrap_or_else(|| panic!("{path}: not a string: {v}"));
            if let Some(e) = schema["enum"].as_array() {
                assert!(e.iter().any(|x| x == s), "{path}: {s} not in {e:?}");
            }
        }
        "array" => {
            for (i, x) in v.as_array().unwrap_or_else(|| panic!("{path}: not an array: {v}")).iter().enumerate() {
                conforms(&schema["items"], x, &format!("{path}[{i}]"), optional);
            }
        }
        t => panic!("{path}: type {t} is not one the schemas use"),
    }
}

/// The samples of every channel, in channel order (two statuses: idle, then on trial).
fn rows() -> Vec<Row> {
    vec![
        Row::Sensor(sensor()),
        Row::Estimate(estimate()),
        Row::Command(command(300)),
        Row::Actuator(command(400)),
        Row::Truth(truth()),
        Row::SwapStatus(status(0)),
        Row::SwapStatus(status(604)),
    ]
}

/// The stage whose stamp each channel's `log_time` is (the README: the producing stage's).
fn producer(topic: &str) -> StageId {
    match topic {
        "/backdrive/joint/sensor" => StageId::SensorReader,
        "/backdrive/joint/estimate" => StageId::Estimator,
        "/backdrive/joint/command" => StageId::Controller,
        "/backdrive/plant/actuator" => StageId::ActuatorWriter,
        "/backdrive/plant/truth" => StageId::Plant,
        "/backdrive/swap/status" => StageId::Controller,
        t => panic!("unexpected topic {t}"),
    }
}

/// Every channel's message in a real-time file (with stamps) and a simulated-clock one
/// (without): the declared schema (its title, encoding and name), the message's fields against
/// it, each value the recorded sample's; `log_time` the producer's stamp in real time, the
/// release on the simulated clock, `publish_time` the release; sequence numbers per channel.
#[test]
fn every_channels_messages_match_their_declared_schema_field_by_field() {
    let dir = tmp("fields");
    let names = ["SensorRegisters", "Estimate", "Command", "Command", "PlantTruth", "SwapStatus", "SwapStatus"];
    for sim in [false, true] {
        let path = dir.join(format!("{sim}.mcap"));
        let mut m = McapOut::create(&path, sim);
        for r in rows() {
            match r {
                // the status carries the cycle's release given with it
                Row::SwapStatus(s) => {
                    m.record_swap_status(&SwapStatus { header: CycleHeader { release_ns: 0, ..s.header }, ..s }, 602)
                }
                r => m.record(r),
            }
        }
        m.finish();
        assert_eq!((m.error.as_ref(), m.messages, m.drops), (None, [1, 1, 1, 1, 1, 2], [0; CHANNELS]));
        let bytes = std::fs::read(&path).unwrap();
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(msgs.len(), 7);
        let mut seen = Vec::new();
        for (i, (msg, row)) in msgs.iter().zip(rows()).enumerate() {
            let ch = &msg.channel;
            assert_eq!(ch.topic, TOPICS[row.channel() as usize]);
            assert_eq!(ch.message_encoding, "json");
            let schema = ch.schema.as_ref().expect("a schema");
            assert_eq!(
                (schema.name.as_str(), schema.encoding.as_str()),
                (&*format!("backdrive.{}", names[i]), "jsonschema")
            );
            let schema: Value = serde_json::from_slice(&schema.data).unwrap();
            assert_eq!(schema["title"], format!("backdrive.{}", names[i]));
            let v: Value = serde_json::from_slice(&msg.data).unwrap();
            let optional: &[&str] = if sim { &["header.stamps_ns"] } else { &[] };
            conforms(&schema, &v, "", optional);
            assert_eq!(v, expected(&row, !sim), "{}", ch.topic);
            let h = row.header();
            let stamp = h.stamps_ns[producer(&ch.topic) as usize];
            assert_eq!(msg.publish_time, h.release_ns, "{}", ch.topic);
            assert_eq!(msg.log_time, if sim { h.release_ns } else { stamp }, "{}", ch.topic);
            assert_ne!(stamp, h.release_ns);
            let n = seen.iter().filter(|t| **t == ch.topic).count();
            assert_eq!(msg.sequence as usize, n, "per channel");
            seen.push(ch.topic.clone());
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Real time: a sample its producer did not stamp (no input yet) is logged at its release.
#[test]
fn an_unstamped_sample_is_logged_at_its_release() {
    let dir = tmp("unstamped");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, false);
    let mut s = sensor();
    s.header.stamps_ns[StageId::SensorReader as usize] = 0;
    m.record(Row::Sensor(s));
    m.finish();
    let bytes = std::fs::read(&path).unwrap();
    let msg = mcap::MessageStream::new(&bytes).unwrap().next().unwrap().unwrap();
    assert_eq!((msg.log_time, msg.publish_time), (102, 102));
    let _ = std::fs::remove_dir_all(&dir);
}

fn est(cycle: u64, generation: u32) -> Row {
    let mut e = estimate();
    (e.header.cycle, e.header.generation) = (cycle, generation);
    Row::Estimate(e)
}

/// Drops, exactly: each cycle missing between two samples of a channel and producer
/// generation, each sample counted dropped (and the next one not counted again), none for an
/// older sample arriving late nor for the status (sampled on change); the messages written.
#[test]
fn drops_are_counted_exactly() {
    let dir = tmp("drops");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, false);
    for (c, g) in [(0, 1), (1, 1), (5, 1), (3, 1), (6, 1), (100, 2), (103, 2)] {
        m.record(est(c, g)); // gen 1: 2, 3, 4 missing (3 arrives late: no drop); gen 2: 101, 102
    }
    m.drop_sample(Channel::Estimate, &CycleHeader { cycle: 7, generation: 1, ..Default::default() });
    m.record(est(8, 1)); // no gap after the counted drop of 7
    m.drop_sample(Channel::Estimate, &CycleHeader { cycle: 50, generation: 9, ..Default::default() });
    m.record(est(51, 9)); // a new generation's first sample dropped: counted, and no gap after it
    for c in [0, 10, 30] {
        let mut s = status(0);
        s.header.cycle = c;
        m.record(Row::SwapStatus(s));
    }
    m.finish();
    let e = Channel::Estimate as usize;
    assert_eq!(m.messages[e], 9);
    assert_eq!(m.drops[e], 3 + 2 + 1 + 1);
    assert_eq!((m.messages[Channel::SwapStatus as usize], m.drops[Channel::SwapStatus as usize]), (3, 0));
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(mcap::MessageStream::new(&bytes).unwrap().count(), 12, "as many messages as counted");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The simulated clock's order: (cycle, channel, generation), then arrival; only cycles up to
/// the one released; a reversed arrival is sorted.
#[test]
fn the_simulated_clock_writes_in_cycle_channel_generation_arrival_order() {
    let dir = tmp("order");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, true);
    let tagged = |cycle: u64, generation: u32, tag: f64| {
        let mut e = estimate();
        (e.header.cycle, e.header.generation, e.tau_f_hat_nm) = (cycle, generation, tag);
        Row::Estimate(e)
    };
    // strictly descending, all released at once: sorted
    for c in [3, 2, 1] {
        m.record(tagged(c, 1, c as f64));
    }
    m.release_through(3);
    m.record(tagged(5, 2, 10.0));
    m.record(tagged(5, 1, 11.0));
    m.record(tagged(5, 1, 12.0)); // the same key as the one before: after it
    m.record(Row::Sensor(SensorRegisters { header: CycleHeader { cycle: 5, ..hdr(0) }, ..sensor() }));
    m.record(tagged(4, 1, 13.0));
    m.release_through(4); // cycle 4 only
    m.record(tagged(5, 3, 14.0)); // recorded after 4 was released: still in cycle 5's order
    m.finish();
    let bytes = std::fs::read(&path).unwrap();
    let got: Vec<(String, u64, f64)> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            (
                m.channel.topic.clone(),
                v["header"]["cycle"].as_u64().unwrap(),
                v["tau_f_hat_nm"].as_f64().unwrap_or(-1.0),
            )
        })
        .collect();
    let e = |c: u64, tag: f64| (TOPICS[1].to_string(), c, tag);
    let want = [
        e(1, 1.0),
        e(2, 2.0),
        e(3, 3.0),
        e(4, 13.0),
        (TOPICS[0].to_string(), 5, -1.0),
        e(5, 11.0),
        e(5, 12.0),
        e(5, 10.0),
        e(5, 14.0),
    ];
    assert_eq!(got, want);
    let _ = std::fs::remove_dir_all(&dir);
}

/// run.mcap is cut into a chunk after the truth row that completes 100 ms of run time: 700
/// truth rows at 2 kHz (0 to 349.5 ms) are four chunks (cuts at 100, 200 and 300 ms), however
/// many other rows there are; other channels' rows do not cut.
#[test]
fn chunks_are_cut_at_the_truth_row_of_each_100_ms() {
    let dir = tmp("chunks");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, false);
    for k in 0..700u64 {
        let mut h = CycleHeader::new(k, k * 500_000);
        h.generation = 1;
        if k < 100 {
            m.record(Row::Sensor(SensorRegisters { header: h, ..Default::default() }));
        }
        m.record(Row::Truth(PlantTruth { header: h, ..Default::default() }));
    }
    m.finish();
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(
        summary.chunk_indexes.len(),
        4,
        "{:?}",
        summary.chunk_indexes.iter().map(|c| c.message_end_time).collect::<Vec<_>>()
    );
    let ends: Vec<u64> = summary.chunk_indexes.iter().map(|c| c.message_end_time).collect();
    assert_eq!(ends, [100_000_000, 200_000_000, 300_000_000, 349_500_000]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The arbitration status is recorded on change: a new cycle alone is no change, any field is.
#[test]
fn a_status_changes_in_anything_but_its_cycle() {
    let a = status(0);
    let mut b = a;
    b.header.cycle += 5;
    assert!(!swap_status_changed(&a, &b));
    b.agree_cycles += 1;
    assert!(swap_status_changed(&a, &b));
}

/// Offsets of the summary section's records: (start, end) of each.
fn summary_records(f: &[u8]) -> (usize, Vec<(usize, usize)>) {
    let footer = f.len() - 8 - 29;
    let start = u64::from_le_bytes(f[footer + 9..footer + 17].try_into().unwrap()) as usize;
    let mut at = start;
    let mut out = Vec::new();
    while at < footer {
        let n = u64::from_le_bytes(f[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((at, at + 9 + n));
        at += 9 + n;
    }
    (start, out)
}

/// A finished file's summary with its schema and channel records in reverse order (as a hash
/// map may give them) and a stale CRC is put back in id order with the right CRC: the same
/// bytes as the canonical file.
#[test]
fn canonical_summary_sorts_the_records_back_and_fixes_the_crc() {
    let dir = tmp("canonical");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, true);
    for r in rows() {
        m.record(r);
    }
    m.finish();
    let good = std::fs::read(&path).unwrap();
    let (_, recs) = summary_records(&good);
    let mut scrambled = good.clone();
    for op in [0x03u8, 0x04] {
        let group: Vec<(usize, usize)> = recs.iter().copied().filter(|(a, _)| good[*a] == op).collect();
        assert!(group.len() > 1, "{op:#x}: several records");
        let (from, to) = (group[0].0, group.last().unwrap().1);
        let mut w = from;
        for (a, b) in group.iter().rev() {
            scrambled[w..w + (b - a)].copy_from_slice(&good[*a..*b]);
            w += b - a;
        }
        assert_eq!(w, to);
    }
    let n = scrambled.len();
    scrambled[n - 8 - 4..n - 8].copy_from_slice(&[0, 0, 0, 0]);
    assert_ne!(scrambled, good);
    let mut c = Cursor::new(scrambled);
    canonical_summary(&mut c).unwrap();
    assert!(c.into_inner() == good, "the canonical bytes");
    // a file whose summary is empty (starts at the footer) gets its CRC, nothing else
    let footer = good.len() - 8 - 29;
    let (start, _) = summary_records(&good);
    let mut e2 = good[..start].to_vec();
    e2.extend_from_slice(&good[footer..]);
    let f2 = e2.len() - 8 - 29;
    e2[f2 + 9..f2 + 17].copy_from_slice(&(f2 as u64).to_le_bytes());
    e2[f2 + 17..f2 + 25].copy_from_slice(&0u64.to_le_bytes());
    let mut c = Cursor::new(e2.clone());
    canonical_summary(&mut c).unwrap();
    let out = c.into_inner();
    let mut h = crc32fast::Hasher::new();
    h.update(&out[f2..f2 + 25]);
    assert_eq!(&out[f2 + 25..f2 + 29], &h.finalize().to_le_bytes());
    assert_eq!(out[..f2 + 25], e2[..f2 + 25]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A file that is not a finished MCAP file is refused with the reason, and one without a
/// summary section is left as it is.
#[test]
fn canonical_summary_refuses_what_is_not_a_finished_file() {
    let err = |b: Vec<u8>| canonical_summary(&mut Cursor::new(b)).unwrap_err().to_string();
    assert!(err(vec![0; 36]).contains("file too short"));
    assert!(err(vec![0; 37]).contains("no footer"));
    let footer = |start: u64, body: &[u8]| {
        let mut f = body.to_vec();
        f.push(0x02);
        f.extend_from_slice(&20u64.to_le_bytes());
        f.extend_from_slice(&start.to_le_bytes());
        f.extend_from_slice(&[0; 12]);
        f.extend_from_slice(b"\x89MCAP0\r\n");
        f
    };
    // no summary: unchanged
    let none = footer(0, &[1, 2, 3]);
    let mut c = Cursor::new(none.clone());
    canonical_summary(&mut c).unwrap();
    assert_eq!(c.into_inner(), none);
    assert!(err(footer(4, &[1, 2, 3])).contains("beyond the footer"));
    // records: a truncated header, a length past the summary
    assert!(err(footer(1, &[0, 0x04, 1, 0, 0])).contains("truncated record"));
    let mut body = vec![0u8, 0x04];
    body.extend_from_slice(&100u64.to_le_bytes());
    body.extend_from_slice(&[7; 4]);
    assert!(err(footer(1, &body)).contains("record overruns"));
    // a record exactly as long as the summary is fine
    let mut body = vec![0u8, 0x05];
    body.extend_from_slice(&4u64.to_le_bytes());
    body.extend_from_slice(&[7; 4]);
    canonical_summary(&mut Cursor::new(footer(1, &body))).unwrap();
    canonical_summary(&mut Cursor::new(footer(1, &[0, 0x05, 0, 0, 0, 0, 0, 0, 0, 0]))).unwrap();
}

/// `hand_over` gives the rows recorded so far to the writer at once (not when a batch is full):
/// a truth row completing 100 ms of run time then cuts a chunk and the file reaches the kernel
/// before `finish` (what a recorder killed with SIGKILL leaves). A hang limit, not a timing.
#[test]
fn hand_over_sends_a_partial_batch_to_the_writer() {
    let dir = tmp("hand-over");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, false);
    for k in [0u64, 200] {
        m.record(Row::Truth(PlantTruth { header: CycleHeader::new(k, k * 500_000), ..Default::default() }));
    }
    // (the rows are still in the producer's batch: the writer has not seen them)
    std::thread::sleep(std::time::Duration::from_millis(50));
    let before = std::fs::metadata(&path).unwrap().len();
    m.hand_over();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while std::fs::metadata(&path).unwrap().len() == before {
        assert!(std::time::Instant::now() < deadline, "the handed-over rows never reached the file");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    m.finish();
    assert_eq!(m.messages[Channel::Truth as usize], 2);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The writer's batches are recycled: however far the producer runs ahead, no more than
/// `BATCHES + 1` are ever allocated (the producer waits for the writer instead).
#[test]
fn the_batches_are_recycled() {
    let dir = tmp("batches");
    let mut m = McapOut::create(&dir.join("run.mcap"), false);
    for k in 0..100_000u64 {
        m.record(Row::Sensor(SensorRegisters { header: CycleHeader::new(k, k), ..sensor() }));
        assert!(m.sink.allocated <= BATCHES + 1, "{} batches allocated at row {k}", m.sink.allocated);
    }
    m.finish();
    assert_eq!((m.messages[0], m.drops[0], m.error.as_ref()), (100_000, 0, None));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The simulated clock keeps the arrival order of samples of one (cycle, channel,
/// generation), however many (here 300 statuses of one cycle, after a later cycle's sample).
#[test]
fn many_samples_of_one_key_keep_their_arrival_order() {
    let dir = tmp("arrival");
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, true);
    m.record(Row::Sensor(SensorRegisters { header: CycleHeader::new(9, 9), ..sensor() }));
    for i in 0..300u64 {
        let mut s = status(0);
        s.header.cycle = 1;
        s.agree_cycles = ((i * 7919) % 300 + 1000 * i) as u32;
        m.record(Row::SwapStatus(s));
    }
    m.finish();
    let bytes = std::fs::read(&path).unwrap();
    let agree: Vec<u64> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| serde_json::from_slice::<Value>(&m.unwrap().data).unwrap())
        .filter_map(|v| v["agree_cycles"].as_u64())
        .collect();
    assert_eq!(agree, (0..300u64).map(|i| (i * 7919) % 300 + 1000 * i).collect::<Vec<_>>());
    let _ = std::fs::remove_dir_all(&dir);
}
