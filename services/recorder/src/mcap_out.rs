//! `run.mcap`: the pipeline's topics as an MCAP file that Foxglove Studio and PlotJuggler open.
//!
//! One channel per pipeline topic (sensor, estimate, command, actuator, plant truth) and the
//! controller's arbitration status (`SwapStatus`: the active estimator generation, the one on
//! trial and the state of a swap), each with
//! a JSON Schema and JSON messages: Foxglove decodes them without generated code, and
//! serde_json is already here. Messages are written in chunks compressed with zstd (the mcap
//! crate's default). Timestamps are the sample's own, on the common clock: `log_time` is the
//! producing stage's stamp (`header.stamps_ns`), `publish_time` the cycle's release
//! (`header.release_ns`); on the simulated clock both are `release_ns` = k·P, so two runs write
//! the same messages (the stages' stamps are wall-clock there, so the messages leave out
//! `header.stamps_ns`). On the simulated clock the messages are also written in a fixed order,
//! by (cycle, channel, generation), not in the order the recorder happened to drain them: see
//! [`McapOut::release_through`].
//!
//! Drops: the control topics are subscribed with latest-wins queues (the producers never
//! block), so a recorder that falls behind loses samples; each channel counts them from the
//! gaps in `header.cycle` (per producer generation: during an estimator hot-swap two
//! generations publish estimates, both are recorded). The first write error stops the MCAP
//! output and is kept for the report; `trace.csv` goes on regardless.

use backdrive_types::{Command, CycleHeader, Estimate, PlantTruth, SensorRegisters, StageId, SwapStatus};
use serde_json::{json, Value};
use std::io::BufWriter;

/// The recorded channels, in the order of [`TOPICS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    Sensor = 0,
    Estimate = 1,
    Command = 2,
    Actuator = 3,
    Truth = 4,
    /// The controller's arbitration status, sampled from its blackboard (on change).
    SwapStatus = 5,
}

/// Number of recorded channels.
pub const CHANNELS: usize = 6;

/// MCAP topic of each [`Channel`]: the iceoryx2 service name with a leading slash.
pub const TOPICS: [&str; CHANNELS] = [
    "/backdrive/joint/sensor",
    "/backdrive/joint/estimate",
    "/backdrive/joint/command",
    "/backdrive/plant/actuator",
    "/backdrive/plant/truth",
    "/backdrive/swap/status",
];

/// The stage whose stamp is each channel's `log_time`.
const PRODUCER: [StageId; CHANNELS] = [
    StageId::SensorReader,
    StageId::Estimator,
    StageId::Controller,
    StageId::ActuatorWriter,
    StageId::Plant,
    StageId::Controller,
];

/// JSON Schema of [`CycleHeader`] (embedded in every schema below as `header`).
macro_rules! header_schema {
    () => {
        r#""header":{"type":"object","properties":{"cycle":{"type":"integer"},"release_ns":{"type":"integer"},"generation":{"type":"integer"},"flags":{"type":"integer"},"stamps_ns":{"type":"array","items":{"type":"integer"}}}}"#
    };
}

/// JSON Schema of a `SensorRegisters` message.
pub const SENSOR_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.SensorRegisters","type":"object","properties":{"#,
    header_schema!(),
    r#","sampled_ns":{"type":"integer"},"motor_encoder_counts":{"type":"integer"},"te_incremental_counts":{"type":"integer"},"te_absolute_counts":{"type":"integer"},"aux_counts":{"type":"array","items":{"type":"integer"}},"theta_m_rad":{"type":"number"},"tau_t_inc_nm":{"type":"number"},"tau_t_abs_nm":{"type":"number"},"aux_si":{"type":"array","items":{"type":"number"}}}}"#
);

/// JSON Schema of an `Estimate` message.
pub const ESTIMATE_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.Estimate","type":"object","properties":{"#,
    header_schema!(),
    r#","theta_m_rad":{"type":"number"},"omega_m_rad_s":{"type":"number"},"tau_t_nm":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"theta_l_rad":{"type":"number"},"diag":{"type":"array","items":{"type":"number"}}}}"#
);

/// JSON Schema of a `Command` message (command and actuator channels).
pub const COMMAND_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.Command","type":"object","properties":{"#,
    header_schema!(),
    r#","tau_m_nm":{"type":"number"},"ref_rad":{"type":"number"},"u_m_nm":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"tau_t_meas_nm":{"type":"number"},"e_v":{"type":"number"},"diag":{"type":"array","items":{"type":"number"}},"mode":{"type":"integer"},"est_flags":{"type":"integer"}}}"#
);

/// JSON Schema of a `PlantTruth` message.
pub const TRUTH_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.PlantTruth","type":"object","properties":{"#,
    header_schema!(),
    r#","t_s":{"type":"number"},"theta_m_rad":{"type":"number"},"omega_m_rad_s":{"type":"number"},"theta_l_rad":{"type":"number"},"omega_l_rad_s":{"type":"number"},"tau_m_nm":{"type":"number"},"tau_t_nm":{"type":"number"},"tau_f_nm":{"type":"number"},"tau_ext_nm":{"type":"number"},"tau_g_nm":{"type":"number"},"ref_rad":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"tau_t_meas_nm":{"type":"number"},"e_v":{"type":"number"},"cmd_diag":{"type":"array","items":{"type":"number"}},"cmd_cycle":{"type":"integer"},"cmd_flags":{"type":"integer"},"cmd_generation":{"type":"integer"},"est_flags":{"type":"integer"}}}"#
);

/// JSON Schema of a `SwapStatus` message (the controller's generation arbitration).
pub const SWAP_STATUS_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.SwapStatus","type":"object","properties":{"#,
    header_schema!(),
    r#","active_generation":{"type":"integer"},"candidate_generation":{"type":"integer"},"state":{"type":"string","enum":["idle","trial"]},"agree_cycles":{"type":"integer"},"shadow_cycles":{"type":"integer"},"disagreeing_cycles":{"type":"integer"},"invalid_candidate_cycles":{"type":"integer"},"unmatched_input_cycles":{"type":"integer"},"refused_snapshot_samples":{"type":"integer"},"max_abs_diff_nm":{"type":"number"},"switches":{"type":"integer"},"switch_cycle":{"type":"integer"},"switch_from":{"type":"integer"},"switch_to":{"type":"integer"},"switch_shadow_cycles":{"type":"integer"},"switch_abs_dtau_nm":{"type":"number"},"p999_abs_dtau_nm":{"type":"number"},"cycles_without_fresh_estimate":{"type":"integer"},"current_gap_cycles":{"type":"integer"},"last_gap_cycles":{"type":"integer"},"adoptions":{"type":"integer"},"control_seq":{"type":"integer"}}}"#
);

fn header_json(h: &CycleHeader) -> Value {
    json!({"cycle": h.cycle, "release_ns": h.release_ns, "generation": h.generation, "flags": h.flags, "stamps_ns": h.stamps_ns})
}

/// JSON of a sensor sample.
pub fn sensor_json(s: &SensorRegisters) -> Value {
    json!({"header": header_json(&s.header), "sampled_ns": s.sampled_ns, "motor_encoder_counts": s.motor_encoder_counts,
        "te_incremental_counts": s.te_incremental_counts, "te_absolute_counts": s.te_absolute_counts,
        "aux_counts": s.aux_counts, "theta_m_rad": s.theta_m_rad, "tau_t_inc_nm": s.tau_t_inc_nm,
        "tau_t_abs_nm": s.tau_t_abs_nm, "aux_si": s.aux_si})
}

/// JSON of an estimate.
pub fn estimate_json(e: &Estimate) -> Value {
    json!({"header": header_json(&e.header), "theta_m_rad": e.theta_m_rad, "omega_m_rad_s": e.omega_m_rad_s,
        "tau_t_nm": e.tau_t_nm, "tau_f_hat_nm": e.tau_f_hat_nm, "theta_l_rad": e.theta_l_rad, "diag": e.diag})
}

/// JSON of a command (controller output or actuator write).
pub fn command_json(c: &Command) -> Value {
    json!({"header": header_json(&c.header), "tau_m_nm": c.tau_m_nm, "ref_rad": c.ref_rad, "u_m_nm": c.u_m_nm,
        "tau_f_hat_nm": c.tau_f_hat_nm, "tau_t_meas_nm": c.tau_t_meas_nm, "e_v": c.e_v, "diag": c.diag,
        "mode": c.mode, "est_flags": c.est_flags})
}

/// JSON of the plant's truth.
pub fn truth_json(t: &PlantTruth) -> Value {
    json!({"header": header_json(&t.header), "t_s": t.t_s, "theta_m_rad": t.theta_m_rad,
        "omega_m_rad_s": t.omega_m_rad_s, "theta_l_rad": t.theta_l_rad, "omega_l_rad_s": t.omega_l_rad_s,
        "tau_m_nm": t.tau_m_nm, "tau_t_nm": t.tau_t_nm, "tau_f_nm": t.tau_f_nm, "tau_ext_nm": t.tau_ext_nm,
        "tau_g_nm": t.tau_g_nm, "ref_rad": t.ref_rad, "tau_f_hat_nm": t.tau_f_hat_nm,
        "tau_t_meas_nm": t.tau_t_meas_nm, "e_v": t.e_v, "cmd_diag": t.cmd_diag, "cmd_cycle": t.cmd_cycle,
        "cmd_flags": t.cmd_flags, "cmd_generation": t.cmd_generation, "est_flags": t.est_flags})
}

/// JSON of the controller's arbitration status. `active_generation` repeats
/// `header.generation`; `state` is "trial" while a candidate generation runs in the shadow.
pub fn swap_status_json(s: &SwapStatus) -> Value {
    json!({"header": header_json(&s.header), "active_generation": s.header.generation,
        "candidate_generation": s.candidate_generation,
        "state": if s.candidate_generation != 0 { "trial" } else { "idle" },
        "agree_cycles": s.agree_cycles, "shadow_cycles": s.shadow_cycles,
        "disagreeing_cycles": s.disagreeing_cycles, "invalid_candidate_cycles": s.invalid_candidate_cycles,
        "unmatched_input_cycles": s.unmatched_input_cycles, "refused_snapshot_samples": s.refused_snapshot_samples,
        "max_abs_diff_nm": s.max_abs_diff_nm, "switches": s.switches, "switch_cycle": s.switch_cycle,
        "switch_from": s.switch_from, "switch_to": s.switch_to, "switch_shadow_cycles": s.switch_shadow_cycles,
        "switch_abs_dtau_nm": s.switch_abs_dtau_nm, "p999_abs_dtau_nm": s.p999_abs_dtau_nm,
        "cycles_without_fresh_estimate": s.cycles_without_fresh_estimate,
        "current_gap_cycles": s.current_gap_cycles, "last_gap_cycles": s.last_gap_cycles,
        "adoptions": s.adoptions, "control_seq": s.control_seq})
}

/// Whether two arbitration statuses differ in anything but the controller's cycle counter
/// (the blackboard is rewritten every cycle; a message is recorded when the state changed).
pub fn swap_status_changed(a: &SwapStatus, b: &SwapStatus) -> bool {
    let mut a = *a;
    a.header.cycle = b.header.cycle;
    // (A NaN field never equals itself: then every poll records, one message too many.)
    a != *b
}

/// The MCAP output of one run.
pub struct McapOut {
    /// None after the first error (or if the file could not be created).
    writer: Option<mcap::Writer<BufWriter<std::fs::File>>>,
    channel_ids: [u16; CHANNELS],
    /// Messages written and samples lost (cycle gaps), per channel.
    pub messages: [u64; CHANNELS],
    pub drops: [u64; CHANNELS],
    /// Last cycle seen per channel and producer generation.
    last_cycle: [Vec<(u32, u64)>; CHANNELS],
    /// Simulated clock: both timestamps are `release_ns`.
    sim: bool,
    /// The first error; the recording is incomplete from there on.
    pub error: Option<String>,
    /// Simulated clock: messages held back until [`McapOut::release_through`] writes them
    /// in order, keyed by (cycle, channel, generation, arrival number).
    pending: Vec<((u64, usize, u32, u64), u64, Vec<u8>)>,
    arrivals: u64,
}

impl McapOut {
    /// Creates `path` with its schemas and channels. An error is kept (see [`McapOut::error`]),
    /// never fatal: the trace is the recorder's first duty.
    pub fn create(path: &std::path::Path, sim: bool) -> McapOut {
        let mut out = McapOut {
            writer: None,
            channel_ids: [0; CHANNELS],
            messages: [0; CHANNELS],
            drops: [0; CHANNELS],
            last_cycle: Default::default(),
            sim,
            error: None,
            pending: Vec::new(),
            arrivals: 0,
        };
        let res = (|| -> Result<_, String> {
            let file = std::fs::File::create(path).map_err(|e| e.to_string())?;
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile("")
                .create(BufWriter::with_capacity(1 << 20, file))
                .map_err(|e| e.to_string())?;
            let schemas = [
                ("backdrive.SensorRegisters", SENSOR_SCHEMA),
                ("backdrive.Estimate", ESTIMATE_SCHEMA),
                ("backdrive.Command", COMMAND_SCHEMA),
                ("backdrive.Command", COMMAND_SCHEMA),
                ("backdrive.PlantTruth", TRUTH_SCHEMA),
                ("backdrive.SwapStatus", SWAP_STATUS_SCHEMA),
            ];
            let mut ids = [0u16; CHANNELS];
            for (i, (name, schema)) in schemas.iter().enumerate() {
                let sid = w.add_schema(name, "jsonschema", schema.as_bytes()).map_err(|e| e.to_string())?;
                ids[i] = w.add_channel(sid, TOPICS[i], "json", &Default::default()).map_err(|e| e.to_string())?;
            }
            Ok((w, ids))
        })();
        match res {
            Ok((w, ids)) => {
                out.writer = Some(w);
                out.channel_ids = ids;
            }
            Err(e) => out.error = Some(format!("{}: {e}", path.display())),
        }
        out
    }

    /// Records one sample of `ch` with header `h` and its JSON `data`, counting the cycles
    /// missing since the last sample of the same producer generation.
    pub fn record(&mut self, ch: Channel, h: &CycleHeader, mut data: Value) {
        let i = ch as usize;
        let last = &mut self.last_cycle[i];
        // The arbitration status is sampled (on change), not one message per cycle: no drops.
        if ch != Channel::SwapStatus {
            match last.iter_mut().find(|(g, _)| *g == h.generation) {
                Some((_, l)) => {
                    if h.cycle > *l + 1 {
                        self.drops[i] += h.cycle - *l - 1;
                    }
                    *l = (*l).max(h.cycle);
                }
                None => last.push((h.generation, h.cycle)),
            }
        }
        if self.writer.is_none() {
            return;
        }
        if self.sim {
            // Wall-clock stamps would differ from run to run; the release is the time here.
            if let Some(hdr) = data.get_mut("header").and_then(Value::as_object_mut) {
                hdr.remove("stamps_ns");
            }
        }
        let bytes = match serde_json::to_vec(&data) {
            Ok(b) => b,
            Err(e) => {
                self.error.get_or_insert_with(|| format!("run.mcap: {e}"));
                return;
            }
        };
        let stamp_ns = h.stamps_ns[PRODUCER[i] as usize];
        if self.sim {
            self.arrivals += 1;
            self.pending.push(((h.cycle, i, h.generation, self.arrivals), h.release_ns, bytes));
        } else {
            let log_time_ns = if stamp_ns == 0 { h.release_ns } else { stamp_ns };
            self.write(i, log_time_ns, h.release_ns, &bytes);
        }
    }

    /// Records the controller's arbitration status `s`, read from its blackboard, at its cycle's
    /// release `release_ns` (T0 + k·P; the status carries no stamps of its own).
    pub fn record_swap_status(&mut self, s: &SwapStatus, release_ns: u64) {
        let mut s = *s;
        s.header.release_ns = release_ns;
        self.record(Channel::SwapStatus, &s.header, swap_status_json(&s));
    }

    /// Counts a sample of `ch` as dropped without writing it (the recorder is behind on the
    /// trace, which comes first).
    pub fn drop_sample(&mut self, ch: Channel, h: &CycleHeader) {
        let i = ch as usize;
        self.drops[i] += 1;
        match self.last_cycle[i].iter_mut().find(|(g, _)| *g == h.generation) {
            Some((_, l)) => *l = (*l).max(h.cycle),
            None => self.last_cycle[i].push((h.generation, h.cycle)),
        }
    }

    /// Simulated clock: writes the held-back messages of cycles up to `cycle` in (cycle,
    /// channel, generation) order. The caller passes a cycle whose every sample has been
    /// drained: in lock-step the stages publish cycle k before the plant's truth of cycle k,
    /// so after draining the control topics, every cycle up to the newest truth read in an
    /// earlier pass is complete.
    pub fn release_through(&mut self, cycle: u64) {
        if self.pending.is_empty() {
            return;
        }
        self.pending.sort_unstable_by_key(|p| p.0);
        let n = self.pending.partition_point(|p| p.0 .0 <= cycle);
        let ready: Vec<_> = self.pending.drain(..n).collect();
        for ((_, i, _, _), release_ns, bytes) in ready {
            self.write(i, release_ns, release_ns, &bytes);
        }
    }

    fn write(&mut self, i: usize, log_time_ns: u64, publish_time_ns: u64, bytes: &[u8]) {
        let Some(w) = self.writer.as_mut() else { return };
        let header = mcap::records::MessageHeader {
            channel_id: self.channel_ids[i],
            sequence: self.messages[i] as u32,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        match w.write_to_known_channel(&header, bytes) {
            Ok(()) => self.messages[i] += 1,
            Err(e) => {
                self.error.get_or_insert_with(|| format!("run.mcap: {e}"));
                self.writer = None;
            }
        }
    }

    /// Writes the summary and flushes the file to disk.
    pub fn finish(&mut self) {
        self.release_through(u64::MAX);
        if let Some(mut w) = self.writer.take() {
            let res = w.finish().map_err(|e| e.to_string()).and_then(|_| {
                let buf = w.into_inner();
                let file = buf.into_inner().map_err(|e| e.to_string())?;
                file.sync_all().map_err(|e| e.to_string())
            });
            if let Err(e) = res {
                self.error.get_or_insert_with(|| format!("run.mcap: {e}"));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(cycle: u64, generation: u32) -> CycleHeader {
        let mut h = CycleHeader::new(cycle, cycle * 500_000);
        h.generation = generation;
        h.stamps_ns[StageId::Estimator as usize] = 1_000 + cycle;
        h
    }

    fn read(path: &std::path::Path) -> Vec<(String, u64, u64)> {
        let bytes = std::fs::read(path).unwrap();
        mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.topic.clone(), m.log_time, m.publish_time)
            })
            .collect()
    }

    /// Gaps in the cycle numbers are drops, per generation; log_time is the producer's stamp.
    #[test]
    fn counts_gaps_per_generation_and_stamps_log_time() {
        let dir = std::env::temp_dir().join(format!("mcap-out-rt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.mcap");
        let mut m = McapOut::create(&path, false);
        for (c, g) in [(0, 1), (1, 1), (1, 2), (4, 1), (2, 2)] {
            m.record(Channel::Estimate, &header(c, g), json!({"header": {"cycle": c}}));
        }
        m.finish();
        assert_eq!(m.error, None);
        assert_eq!(m.messages[Channel::Estimate as usize], 5);
        assert_eq!(m.drops[Channel::Estimate as usize], 2, "cycles 2 and 3 of generation 1");
        let msgs = read(&path);
        assert_eq!(msgs.len(), 5);
        assert_eq!(msgs[3], (TOPICS[1].to_string(), 1_004, 2_000_000));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Simulated clock: written in (cycle, channel) order, both times release_ns.
    #[test]
    fn sim_writes_in_cycle_order() {
        let dir = std::env::temp_dir().join(format!("mcap-out-sim-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.mcap");
        let mut m = McapOut::create(&path, true);
        m.record(Channel::Truth, &header(0, 1), json!({"header": {}}));
        m.record(Channel::Truth, &header(1, 1), json!({"header": {}}));
        m.record(Channel::Sensor, &header(1, 1), json!({"header": {}}));
        m.record(Channel::Sensor, &header(0, 1), json!({"header": {}}));
        m.release_through(0);
        m.finish();
        let msgs = read(&path);
        let order: Vec<_> = msgs.iter().map(|(t, l, p)| (t.as_str(), *l, *p)).collect();
        assert_eq!(
            order,
            [(TOPICS[0], 0, 0), (TOPICS[4], 0, 0), (TOPICS[0], 500_000, 500_000), (TOPICS[4], 500_000, 500_000)]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An unwritable path is an error kept for the report, not a panic.
    #[test]
    fn an_unwritable_path_is_recorded() {
        let mut m = McapOut::create(std::path::Path::new("/nonexistent-dir/run.mcap"), false);
        m.record(Channel::Sensor, &header(0, 1), json!({}));
        m.finish();
        assert!(m.error.as_deref().is_some_and(|e| e.contains("run.mcap")));
        assert_eq!(m.messages[0], 0);
    }
}
