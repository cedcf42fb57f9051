//! `run.mcap`: the pipeline's topics as an MCAP file that Foxglove Studio and PlotJuggler open.
//!
//! One channel per pipeline topic (sensor, estimate, command, actuator, plant truth) and the
//! controller's arbitration status (`SwapStatus`: the active estimator generation, the one on
//! trial and the state of a swap), each with a JSON Schema and JSON messages: Foxglove decodes
//! them without generated code. Timestamps are the sample's own, on the common clock:
//! `log_time` is the producing stage's stamp (`header.stamps_ns`), `publish_time` the cycle's
//! release (`header.release_ns`); on the simulated clock both are `release_ns` = k·P, so two
//! runs write the same messages (the stages' stamps are wall-clock there, so the messages leave
//! out `header.stamps_ns`). On the simulated clock the messages are also written in a fixed
//! order, by (cycle, channel, generation), not in the order the recorder happened to drain
//! them: see [`McapOut::release_through`].
//!
//! One code path for the recorder process and the in-process runner (`backdrive-runner`):
//! both hand [`McapOut`] the samples themselves ([`Row`], fixed size, `Copy`); a writer thread
//! ([`McapOut`]'s sink, fed in batches of rows over a bounded channel: order preserved, no
//! allocation per message) encodes them with [`encode`] (a JSON encoder for the fixed schemas,
//! the same bytes `serde_json` writes for the reference `*_json` values) and writes the file:
//! chunks of at most 768 KiB compressed with zstd level 1 on that one thread (no zstd workers:
//! the bytes do not depend on the host's core count), each chunk also ended and handed to the
//! kernel after the truth row that completes 100 ms of run time ([`crate::cadence`]: a crash
//! loses at most that, and the file reads as a stream to its last chunk), and a summary whose repeated schema and
//! channel records are put in id order ([`canonical_summary`]; the mcap crate writes them in
//! hash-map order), so two files of the same messages are byte-identical.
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
    r#","theta_m_rad":{"type":"number"},"omega_m_rad_s":{"type":"number"},"tau_t_nm":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"theta_l_rad":{"type":"number"},"diag":{"type":"array","items":{"type":"number"}},"input_cycle":{"type":"integer"},"taken_cycle":{"type":"integer"},"taken_mask":{"type":"integer"},"applied_cycle":{"type":"integer"},"applied_mask":{"type":"integer"}}}"#
);

/// JSON Schema of a `Command` message (command and actuator channels).
pub const COMMAND_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.Command","type":"object","properties":{"#,
    header_schema!(),
    r#","tau_m_nm":{"type":"number"},"ref_rad":{"type":"number"},"u_m_nm":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"tau_t_meas_nm":{"type":"number"},"e_v":{"type":"number"},"diag":{"type":"array","items":{"type":"number"}},"mode":{"type":"integer"},"est_flags":{"type":"integer"},"input_cycle":{"type":"integer"}}}"#
);

/// JSON Schema of a `PlantTruth` message.
pub const TRUTH_SCHEMA: &str = concat!(
    r#"{"title":"backdrive.PlantTruth","type":"object","properties":{"#,
    header_schema!(),
    r#","t_s":{"type":"number"},"theta_m_rad":{"type":"number"},"omega_m_rad_s":{"type":"number"},"theta_l_rad":{"type":"number"},"omega_l_rad_s":{"type":"number"},"tau_m_nm":{"type":"number"},"tau_t_nm":{"type":"number"},"tau_f_nm":{"type":"number"},"tau_ext_nm":{"type":"number"},"tau_g_nm":{"type":"number"},"ref_rad":{"type":"number"},"tau_f_hat_nm":{"type":"number"},"tau_t_meas_nm":{"type":"number"},"e_v":{"type":"number"},"cmd_diag":{"type":"array","items":{"type":"number"}},"cmd_cycle":{"type":"integer"},"cmd_flags":{"type":"integer"},"cmd_generation":{"type":"integer"},"est_flags":{"type":"integer"},"cmd_tau_m_nm":{"type":"number"},"cmd_e_v":{"type":"number"}}}"#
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

/// JSON of a sensor sample (the reference encoding: [`encode`] writes the same bytes).
pub fn sensor_json(s: &SensorRegisters) -> Value {
    json!({"header": header_json(&s.header), "sampled_ns": s.sampled_ns, "motor_encoder_counts": s.motor_encoder_counts,
        "te_incremental_counts": s.te_incremental_counts, "te_absolute_counts": s.te_absolute_counts,
        "aux_counts": s.aux_counts, "theta_m_rad": s.theta_m_rad, "tau_t_inc_nm": s.tau_t_inc_nm,
        "tau_t_abs_nm": s.tau_t_abs_nm, "aux_si": s.aux_si})
}

/// JSON of an estimate (the reference encoding).
pub fn estimate_json(e: &Estimate) -> Value {
    json!({"header": header_json(&e.header), "theta_m_rad": e.theta_m_rad, "omega_m_rad_s": e.omega_m_rad_s,
        "tau_t_nm": e.tau_t_nm, "tau_f_hat_nm": e.tau_f_hat_nm, "theta_l_rad": e.theta_l_rad, "diag": e.diag,
        "input_cycle": e.input_cycle, "taken_cycle": e.taken_cycle, "taken_mask": e.taken_mask,
        "applied_cycle": e.applied_cycle, "applied_mask": e.applied_mask})
}

/// JSON of a command (controller output or actuator write; the reference encoding).
pub fn command_json(c: &Command) -> Value {
    json!({"header": header_json(&c.header), "tau_m_nm": c.tau_m_nm, "ref_rad": c.ref_rad, "u_m_nm": c.u_m_nm,
        "tau_f_hat_nm": c.tau_f_hat_nm, "tau_t_meas_nm": c.tau_t_meas_nm, "e_v": c.e_v, "diag": c.diag,
        "mode": c.mode, "est_flags": c.est_flags, "input_cycle": c.input_cycle})
}

/// JSON of the plant's truth (the reference encoding).
pub fn truth_json(t: &PlantTruth) -> Value {
    json!({"header": header_json(&t.header), "t_s": t.t_s, "theta_m_rad": t.theta_m_rad,
        "omega_m_rad_s": t.omega_m_rad_s, "theta_l_rad": t.theta_l_rad, "omega_l_rad_s": t.omega_l_rad_s,
        "tau_m_nm": t.tau_m_nm, "tau_t_nm": t.tau_t_nm, "tau_f_nm": t.tau_f_nm, "tau_ext_nm": t.tau_ext_nm,
        "tau_g_nm": t.tau_g_nm, "ref_rad": t.ref_rad, "tau_f_hat_nm": t.tau_f_hat_nm,
        "tau_t_meas_nm": t.tau_t_meas_nm, "e_v": t.e_v, "cmd_diag": t.cmd_diag, "cmd_cycle": t.cmd_cycle,
        "cmd_flags": t.cmd_flags, "cmd_generation": t.cmd_generation, "est_flags": t.est_flags,
        "cmd_tau_m_nm": t.cmd_tau_m_nm, "cmd_e_v": t.cmd_e_v})
}

/// JSON of the controller's arbitration status (the reference encoding). `active_generation`
/// repeats `header.generation`; `state` is "trial" while a candidate generation runs in the
/// shadow.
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

/// One recorded sample, as the pipeline carried it (fixed size, `Copy`: what the writer
/// thread is fed), or a sample lost on the recorder's side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Row {
    Sensor(SensorRegisters),
    Estimate(Estimate),
    /// The controller's output.
    Command(Command),
    /// The actuator-writer's output.
    Actuator(Command),
    Truth(PlantTruth),
    /// The controller's arbitration status; its `header.release_ns` is the cycle's release
    /// (see [`McapOut::record_swap_status`]).
    SwapStatus(SwapStatus),
    /// A sample of the channel that was counted as dropped, not written.
    Dropped(Channel, CycleHeader),
}

impl Row {
    pub fn channel(&self) -> Channel {
        match self {
            Row::Sensor(_) => Channel::Sensor,
            Row::Estimate(_) => Channel::Estimate,
            Row::Command(_) => Channel::Command,
            Row::Actuator(_) => Channel::Actuator,
            Row::Truth(_) => Channel::Truth,
            Row::SwapStatus(_) => Channel::SwapStatus,
            Row::Dropped(ch, _) => *ch,
        }
    }

    pub fn header(&self) -> &CycleHeader {
        match self {
            Row::Sensor(s) => &s.header,
            Row::Estimate(e) => &e.header,
            Row::Command(c) | Row::Actuator(c) => &c.header,
            Row::Truth(t) => &t.header,
            Row::SwapStatus(s) => &s.header,
            Row::Dropped(_, h) => h,
        }
    }
}

/// A value of the JSON encoder: appends itself as `serde_json` would.
trait Enc {
    fn enc(&self, b: &mut Vec<u8>);
}

impl Enc for f64 {
    #[inline]
    fn enc(&self, b: &mut Vec<u8>) {
        // serde_json's: the shortest round-trip form (zmij), null for NaN and ±inf
        if self.is_finite() {
            b.extend_from_slice(zmij::Buffer::new().format_finite(*self).as_bytes());
        } else {
            b.extend_from_slice(b"null");
        }
    }
}

macro_rules! enc_int {
    ($($t:ty),*) => {$(
        impl Enc for $t {
            #[inline]
            fn enc(&self, b: &mut Vec<u8>) {
                b.extend_from_slice(itoa::Buffer::new().format(*self).as_bytes());
            }
        }
    )*};
}
enc_int!(u32, u64, i64);

impl<T: Enc, const N: usize> Enc for [T; N] {
    fn enc(&self, b: &mut Vec<u8>) {
        b.push(b'[');
        for (i, v) in self.iter().enumerate() {
            if i > 0 {
                b.push(b',');
            }
            v.enc(b);
        }
        b.push(b']');
    }
}

/// A string needing no escapes (the status's `state`).
struct Plain(&'static str);

impl Enc for Plain {
    fn enc(&self, b: &mut Vec<u8>) {
        b.push(b'"');
        b.extend_from_slice(self.0.as_bytes());
        b.push(b'"');
    }
}

/// A header, with or without its stamps (the simulated clock leaves them out).
struct Hdr<'a>(&'a CycleHeader, bool);

/// A JSON object of fixed keys, which must be given in byte order: `serde_json`'s map (a
/// `BTreeMap`) writes them so, and the tests compare the bytes with it.
macro_rules! obj {
    ($b:expr; $k0:literal => $v0:expr $(, $k:literal => $v:expr)* $(,)?) => {{
        let b: &mut Vec<u8> = $b;
        b.extend_from_slice(concat!("{\"", $k0, "\":").as_bytes());
        Enc::enc(&$v0, b);
        $(
            b.extend_from_slice(concat!(",\"", $k, "\":").as_bytes());
            Enc::enc(&$v, b);
        )*
        b.push(b'}');
    }};
}

impl Enc for Hdr<'_> {
    fn enc(&self, b: &mut Vec<u8>) {
        let h = self.0;
        if self.1 {
            obj!(b; "cycle" => h.cycle, "flags" => h.flags, "generation" => h.generation,
                "release_ns" => h.release_ns, "stamps_ns" => h.stamps_ns);
        } else {
            obj!(b; "cycle" => h.cycle, "flags" => h.flags, "generation" => h.generation,
                "release_ns" => h.release_ns);
        }
    }
}

/// Appends the JSON message of `row` to `b` (nothing for [`Row::Dropped`]): the bytes
/// `serde_json` writes for the reference value (`sensor_json`, …), without
/// `header.stamps_ns` when `with_stamps` is false (the simulated clock).
pub fn encode(row: &Row, with_stamps: bool, b: &mut Vec<u8>) {
    match row {
        Row::Sensor(s) => obj!(b;
            "aux_counts" => s.aux_counts, "aux_si" => s.aux_si, "header" => Hdr(&s.header, with_stamps),
            "motor_encoder_counts" => s.motor_encoder_counts, "sampled_ns" => s.sampled_ns,
            "tau_t_abs_nm" => s.tau_t_abs_nm, "tau_t_inc_nm" => s.tau_t_inc_nm,
            "te_absolute_counts" => s.te_absolute_counts, "te_incremental_counts" => s.te_incremental_counts,
            "theta_m_rad" => s.theta_m_rad),
        Row::Estimate(e) => obj!(b;
            "applied_cycle" => e.applied_cycle, "applied_mask" => e.applied_mask,
            "diag" => e.diag, "header" => Hdr(&e.header, with_stamps), "input_cycle" => e.input_cycle,
            "omega_m_rad_s" => e.omega_m_rad_s, "taken_cycle" => e.taken_cycle, "taken_mask" => e.taken_mask,
            "tau_f_hat_nm" => e.tau_f_hat_nm, "tau_t_nm" => e.tau_t_nm, "theta_l_rad" => e.theta_l_rad,
            "theta_m_rad" => e.theta_m_rad),
        Row::Command(c) | Row::Actuator(c) => obj!(b;
            "diag" => c.diag, "e_v" => c.e_v, "est_flags" => c.est_flags, "header" => Hdr(&c.header, with_stamps),
            "input_cycle" => c.input_cycle, "mode" => c.mode, "ref_rad" => c.ref_rad, "tau_f_hat_nm" => c.tau_f_hat_nm, "tau_m_nm" => c.tau_m_nm,
            "tau_t_meas_nm" => c.tau_t_meas_nm, "u_m_nm" => c.u_m_nm),
        Row::Truth(t) => obj!(b;
            "cmd_cycle" => t.cmd_cycle, "cmd_diag" => t.cmd_diag, "cmd_e_v" => t.cmd_e_v,
            "cmd_flags" => t.cmd_flags, "cmd_generation" => t.cmd_generation, "cmd_tau_m_nm" => t.cmd_tau_m_nm,
            "e_v" => t.e_v, "est_flags" => t.est_flags,
            "header" => Hdr(&t.header, with_stamps), "omega_l_rad_s" => t.omega_l_rad_s,
            "omega_m_rad_s" => t.omega_m_rad_s, "ref_rad" => t.ref_rad, "t_s" => t.t_s,
            "tau_ext_nm" => t.tau_ext_nm, "tau_f_hat_nm" => t.tau_f_hat_nm, "tau_f_nm" => t.tau_f_nm,
            "tau_g_nm" => t.tau_g_nm, "tau_m_nm" => t.tau_m_nm, "tau_t_meas_nm" => t.tau_t_meas_nm,
            "tau_t_nm" => t.tau_t_nm, "theta_l_rad" => t.theta_l_rad, "theta_m_rad" => t.theta_m_rad),
        Row::SwapStatus(s) => obj!(b;
            "active_generation" => s.header.generation, "adoptions" => s.adoptions,
            "agree_cycles" => s.agree_cycles, "candidate_generation" => s.candidate_generation,
            "control_seq" => s.control_seq, "current_gap_cycles" => s.current_gap_cycles,
            "cycles_without_fresh_estimate" => s.cycles_without_fresh_estimate,
            "disagreeing_cycles" => s.disagreeing_cycles, "header" => Hdr(&s.header, with_stamps),
            "invalid_candidate_cycles" => s.invalid_candidate_cycles, "last_gap_cycles" => s.last_gap_cycles,
            "max_abs_diff_nm" => s.max_abs_diff_nm, "p999_abs_dtau_nm" => s.p999_abs_dtau_nm,
            "refused_snapshot_samples" => s.refused_snapshot_samples, "shadow_cycles" => s.shadow_cycles,
            "state" => Plain(if s.candidate_generation != 0 { "trial" } else { "idle" }),
            "switch_abs_dtau_nm" => s.switch_abs_dtau_nm, "switch_cycle" => s.switch_cycle,
            "switch_from" => s.switch_from, "switch_shadow_cycles" => s.switch_shadow_cycles,
            "switch_to" => s.switch_to, "switches" => s.switches,
            "unmatched_input_cycles" => s.unmatched_input_cycles),
        Row::Dropped(..) => {}
    }
}

/// zstd level of the chunks: 1, the fastest positive level (the mcap crate's default, 3, cost
/// about twice the CPU for a file ~10 % smaller on these messages).
pub const ZSTD_LEVEL: u32 = 1;

/// Rows per batch handed to the writer thread, and batches in flight: the producer waits
/// (back-pressure, never a drop) only when the writer is this far behind.
const BATCH_ROWS: usize = 512;
const BATCHES: usize = 4;

/// What a finished [`McapOut`] reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct McapTotals {
    /// Messages written and samples lost (cycle gaps and counted drops), per channel.
    pub messages: [u64; CHANNELS],
    pub drops: [u64; CHANNELS],
    /// The first error; the recording is incomplete from there on.
    pub error: Option<String>,
    /// CPU time of the writer thread (encoding, compression, the file; ns).
    pub writer_cpu_ns: u64,
}

/// The file side: the mcap writer, the drop accounting and the encoder's buffer (owned by the
/// writer thread).
struct McapFile {
    /// None after the first error (or if the file could not be created).
    writer: Option<mcap::Writer<BufWriter<std::fs::File>>>,
    path: std::path::PathBuf,
    channel_ids: [u16; CHANNELS],
    /// Last cycle seen per channel and producer generation.
    last_cycle: [Vec<(u32, u64)>; CHANNELS],
    /// Simulated clock: both timestamps are `release_ns`, no stamps in the messages.
    sim: bool,
    buf: Vec<u8>,
    totals: McapTotals,
    /// When the current chunk is ended and the file handed to the kernel (truth rows).
    cadence: crate::cadence::FlushCadence,
}

impl McapFile {
    /// No file (`pipeline.mcap = false`).
    fn none(sim: bool) -> McapFile {
        McapFile {
            writer: None,
            path: Default::default(),
            channel_ids: [0; CHANNELS],
            last_cycle: Default::default(),
            sim,
            buf: Vec::new(),
            totals: McapTotals::default(),
            cadence: Default::default(),
        }
    }

    fn create(path: &std::path::Path, sim: bool) -> McapFile {
        Self::create_with(path, sim, Some(mcap::Compression::Zstd), ZSTD_LEVEL)
    }

    fn create_with(path: &std::path::Path, sim: bool, compression: Option<mcap::Compression>, level: u32) -> McapFile {
        let mut out = McapFile {
            writer: None,
            path: path.to_path_buf(),
            channel_ids: [0; CHANNELS],
            last_cycle: Default::default(),
            sim,
            buf: Vec::with_capacity(4096),
            totals: McapTotals::default(),
            cadence: Default::default(),
        };
        let res = (|| -> Result<_, String> {
            // read and write: the summary is put in order after the mcap crate wrote it
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .open(path)
                .map_err(|e| e.to_string())?;
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .compression_level(level)
                .compression_threads(0)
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
            Err(e) => out.totals.error = Some(format!("{}: {e}", path.display())),
        }
        out
    }

    /// Counts the cycles missing since the last sample of the same channel and producer
    /// generation (the arbitration status is sampled on change: never a drop).
    fn count_gap(&mut self, ch: Channel, h: &CycleHeader) {
        let i = ch as usize;
        if ch == Channel::SwapStatus {
            return;
        }
        match self.last_cycle[i].iter_mut().find(|(g, _)| *g == h.generation) {
            Some((_, l)) => {
                if h.cycle > *l + 1 {
                    self.totals.drops[i] += h.cycle - *l - 1;
                }
                *l = (*l).max(h.cycle);
            }
            None => self.last_cycle[i].push((h.generation, h.cycle)),
        }
    }

    fn write_row(&mut self, row: &Row) {
        let ch = row.channel();
        let i = ch as usize;
        let h = *row.header();
        if let Row::Dropped(..) = row {
            self.totals.drops[i] += 1;
            match self.last_cycle[i].iter_mut().find(|(g, _)| *g == h.generation) {
                Some((_, l)) => *l = (*l).max(h.cycle),
                None => self.last_cycle[i].push((h.generation, h.cycle)),
            }
            return;
        }
        self.count_gap(ch, &h);
        let Some(w) = self.writer.as_mut() else { return };
        self.buf.clear();
        encode(row, !self.sim, &mut self.buf);
        let stamp_ns = h.stamps_ns[PRODUCER[i] as usize];
        let log_time = if self.sim || stamp_ns == 0 { h.release_ns } else { stamp_ns };
        let header = mcap::records::MessageHeader {
            channel_id: self.channel_ids[i],
            sequence: self.totals.messages[i] as u32,
            log_time,
            publish_time: h.release_ns,
        };
        // After the truth row that completes 100 ms of run time: the chunk ends and the file
        // goes to the kernel (the mcap crate's flush).
        let cut = ch == Channel::Truth && self.cadence.due(h.release_ns);
        let written = w.write_to_known_channel(&header, &self.buf).map(|()| self.totals.messages[i] += 1);
        match written.and_then(|()| if cut { w.flush() } else { Ok(()) }) {
            Ok(()) => {}
            Err(e) => {
                self.totals.error.get_or_insert_with(|| format!("run.mcap: {e}"));
                self.writer = None;
            }
        }
    }

    /// Writes the summary, puts it in canonical order and flushes the file to disk.
    fn finish(&mut self) {
        if let Some(mut w) = self.writer.take() {
            let res = w.finish().map_err(|e| e.to_string()).and_then(|_| {
                let buf = w.into_inner();
                let mut file = buf.into_inner().map_err(|e| e.to_string())?;
                canonical_summary(&mut file).map_err(|e| e.to_string())?;
                file.sync_all().map_err(|e| e.to_string())
            });
            if let Err(e) = res {
                self.totals.error.get_or_insert_with(|| format!("{}: {e}", self.path.display()));
            }
        }
    }
}

/// Puts the repeated schema and channel records of a finished MCAP file's summary section in
/// id order and updates the footer's summary CRC. The mcap crate writes them in the order of
/// a `HashMap`, which differs from process to process; every other byte of the file follows
/// from the messages. Same records, same lengths: the summary offsets stay valid.
pub fn canonical_summary<F: std::io::Read + std::io::Write + std::io::Seek>(f: &mut F) -> std::io::Result<()> {
    use std::io::SeekFrom;
    let bad = |what: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("run.mcap summary: {what}"));
    // footer record (opcode 0x02, length 20: summary_start, summary_offset_start, crc), magic
    let len = f.seek(SeekFrom::End(0))?;
    if len < 8 + 29 {
        return Err(bad("file too short"));
    }
    let footer_at = len - 8 - 29;
    f.seek(SeekFrom::Start(footer_at))?;
    let mut footer = [0u8; 29];
    f.read_exact(&mut footer)?;
    if footer[0] != 0x02 {
        return Err(bad("no footer"));
    }
    let summary_start = u64::from_le_bytes(footer[9..17].try_into().unwrap_or_default());
    if summary_start == 0 {
        return Ok(()); // no summary section
    }
    if summary_start > footer_at {
        return Err(bad("summary start beyond the footer"));
    }
    f.seek(SeekFrom::Start(summary_start))?;
    let mut summary = vec![0u8; (footer_at - summary_start) as usize];
    f.read_exact(&mut summary)?;
    // records: opcode u8, length u64, body; schema (0x03) and channel (0x04) bodies start
    // with their u16 id
    let mut records: Vec<(usize, usize)> = Vec::new();
    let mut at = 0usize;
    while at < summary.len() {
        if at + 9 > summary.len() {
            return Err(bad("truncated record"));
        }
        let n = u64::from_le_bytes(summary[at + 1..at + 9].try_into().unwrap_or_default()) as usize;
        let end = at.checked_add(9 + n).filter(|e| *e <= summary.len()).ok_or_else(|| bad("record overruns"))?;
        records.push((at, end));
        at = end;
    }
    let mut out = summary.clone();
    let mut i = 0;
    while i < records.len() {
        let op = summary[records[i].0];
        let mut j = i;
        while j < records.len() && summary[records[j].0] == op {
            j += 1;
        }
        if (op == 0x03 || op == 0x04) && j - i > 1 {
            let mut group: Vec<&[u8]> = records[i..j].iter().map(|&(a, b)| &summary[a..b]).collect();
            group.sort_by_key(|r| u16::from_le_bytes([r[9], r.get(10).copied().unwrap_or(0)]));
            let mut w = records[i].0;
            for r in group {
                out[w..w + r.len()].copy_from_slice(r);
                w += r.len();
            }
        }
        i = j;
    }
    let mut h = crc32fast::Hasher::new();
    h.update(&out);
    h.update(&footer[..25]);
    let crc = h.finalize();
    f.seek(SeekFrom::Start(summary_start))?;
    f.write_all(&out)?;
    f.seek(SeekFrom::Start(footer_at + 25))?;
    f.write_all(&crc.to_le_bytes())?;
    f.flush()
}

/// The producer's side of the writer thread: rows go into a batch; a full batch goes over a
/// bounded channel, and comes back empty to be refilled (no allocation after the first
/// [`BATCHES`]).
struct Sink {
    batch: Vec<Row>,
    full: Option<std::sync::mpsc::SyncSender<Vec<Row>>>,
    empty: std::sync::mpsc::Receiver<Vec<Row>>,
    allocated: usize,
    thread: Option<std::thread::JoinHandle<McapTotals>>,
}

impl Sink {
    /// A sink that drops everything, without a thread (no `run.mcap`).
    fn spawn_if(enabled: bool, file: McapFile) -> Sink {
        if enabled {
            return Sink::spawn(file);
        }
        let (_, empty) = std::sync::mpsc::sync_channel(0);
        Sink { batch: Vec::new(), full: None, empty, allocated: 0, thread: None }
    }

    fn spawn(mut file: McapFile) -> Sink {
        let (full_tx, full_rx) = std::sync::mpsc::sync_channel::<Vec<Row>>(BATCHES);
        let (empty_tx, empty_rx) = std::sync::mpsc::sync_channel::<Vec<Row>>(BATCHES + 1);
        let spawned = std::thread::Builder::new().name("mcap-writer".into()).spawn(move || {
            while let Ok(mut batch) = full_rx.recv() {
                for r in &batch {
                    file.write_row(r);
                }
                batch.clear();
                let _ = empty_tx.try_send(batch);
            }
            file.finish();
            file.totals.writer_cpu_ns = backdrive_rt::clock::thread_cpu_ns();
            file.totals
        });
        let (full, thread) = match spawned {
            Ok(t) => (Some(full_tx), Some(t)),
            Err(_) => (None, None),
        };
        Sink { batch: Vec::with_capacity(BATCH_ROWS), full, empty: empty_rx, allocated: 1, thread }
    }

    #[inline]
    fn push(&mut self, row: Row) {
        self.batch.push(row);
        if self.batch.len() >= BATCH_ROWS {
            self.send();
        }
    }

    /// Sends the rows batched so far now (not only when a batch is full).
    fn send_partial(&mut self) {
        if !self.batch.is_empty() {
            self.send();
        }
    }

    fn send(&mut self) {
        let Some(tx) = &self.full else {
            self.batch.clear();
            return;
        };
        let next = match self.empty.try_recv() {
            Ok(b) => b,
            Err(_) if self.allocated < BATCHES + 1 => {
                self.allocated += 1;
                Vec::with_capacity(BATCH_ROWS)
            }
            // the writer is BATCHES behind: wait for it (the order and every row are kept)
            Err(_) => self.empty.recv().unwrap_or_else(|_| Vec::with_capacity(BATCH_ROWS)),
        };
        let full = std::mem::replace(&mut self.batch, next);
        if tx.send(full).is_err() {
            self.full = None;
        }
    }

    fn finish(&mut self) -> McapTotals {
        if !self.batch.is_empty() {
            self.send();
        }
        self.full = None; // closes the channel: the writer finishes the file
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(t)) => t,
            Some(Err(_)) => {
                McapTotals { error: Some("run.mcap: the writer thread panicked".into()), ..Default::default() }
            }
            None => McapTotals { error: Some("run.mcap: cannot start the writer thread".into()), ..Default::default() },
        }
    }
}

/// The MCAP output of one run (the recorder process's and the in-process runner's).
pub struct McapOut {
    sink: Sink,
    /// Simulated clock: rows are held back until [`McapOut::release_through`] writes them in
    /// (cycle, channel, generation, arrival) order.
    sim: bool,
    pending: Vec<((u64, usize, u32, u64), Row)>,
    arrivals: u64,
    /// After [`McapOut::finish`]: messages written and samples lost per channel, the first
    /// error, the writer thread's CPU time.
    pub messages: [u64; CHANNELS],
    pub drops: [u64; CHANNELS],
    pub error: Option<String>,
    pub writer_cpu_ns: u64,
    finished: bool,
    /// False: no file, every row ignored (`pipeline.mcap = false`).
    enabled: bool,
}

impl McapOut {
    /// Creates `path` with its schemas and channels, and the writer thread. An error is kept
    /// (see [`McapOut::error`]), never fatal: the trace is the recorder's first duty.
    pub fn create(path: &std::path::Path, sim: bool) -> McapOut {
        Self::create_if(true, path, sim)
    }

    /// As [`McapOut::create`] when `enabled`; otherwise no file and no thread, and every row
    /// is ignored (`pipeline.mcap = false`).
    pub fn create_if(enabled: bool, path: &std::path::Path, sim: bool) -> McapOut {
        let file = if enabled { McapFile::create(path, sim) } else { McapFile::none(sim) };
        McapOut {
            enabled,
            sink: Sink::spawn_if(enabled, file),
            sim,
            pending: Vec::with_capacity(64),
            arrivals: 0,
            messages: [0; CHANNELS],
            drops: [0; CHANNELS],
            error: None,
            writer_cpu_ns: 0,
            finished: false,
        }
    }

    /// Records one sample (gaps in its channel's cycles, per producer generation, are counted
    /// as drops by the writer).
    #[inline]
    pub fn record(&mut self, row: Row) {
        if !self.enabled {
            return;
        }
        if self.sim {
            let h = row.header();
            self.arrivals += 1;
            self.pending.push(((h.cycle, row.channel() as usize, h.generation, self.arrivals), row));
        } else {
            self.sink.push(row);
        }
    }

    /// Records the controller's arbitration status `s`, read from its blackboard (or the
    /// in-process controller), at its cycle's release `release_ns` (T0 + k·P; the status
    /// carries no stamps of its own).
    pub fn record_swap_status(&mut self, s: &SwapStatus, release_ns: u64) {
        let mut s = *s;
        s.header.release_ns = release_ns;
        self.record(Row::SwapStatus(s));
    }

    /// Counts a sample of `ch` as dropped without writing it (the recorder is behind on the
    /// trace, which comes first).
    pub fn drop_sample(&mut self, ch: Channel, h: &CycleHeader) {
        self.record(Row::Dropped(ch, *h));
    }

    /// Simulated clock: writes the held-back rows of cycles up to `cycle` in (cycle,
    /// channel, generation) order. The caller passes a cycle whose every sample has been
    /// recorded: in lock-step the stages publish cycle k before the plant's truth of cycle k,
    /// so after draining the control topics, every cycle up to the newest truth read in an
    /// earlier pass is complete (the in-process runner: the cycle it just ran).
    pub fn release_through(&mut self, cycle: u64) {
        if self.pending.is_empty() {
            return;
        }
        if !self.pending.windows(2).all(|w| w[0].0 <= w[1].0) {
            self.pending.sort_unstable_by_key(|p| p.0);
        }
        let n = self.pending.partition_point(|p| p.0 .0 <= cycle);
        for (_, row) in &self.pending[..n] {
            self.sink.push(*row);
        }
        self.pending.drain(..n);
    }

    /// Hands the rows recorded so far (released, on the simulated clock) to the writer thread
    /// now, not when a batch of them is full: the recorder calls it on its flush cadence, so a
    /// crash loses no more of `run.mcap` than of `trace.csv` (plus the writer's backlog).
    pub fn hand_over(&mut self) {
        if self.enabled {
            self.sink.send_partial();
        }
    }

    /// Writes everything held back, the summary, and flushes the file to disk; the totals
    /// are in [`McapOut::messages`], [`McapOut::drops`], [`McapOut::error`].
    pub fn finish(&mut self) {
        if self.finished {
            return;
        }
        self.finished = true;
        if !self.enabled {
            return;
        }
        self.release_through(u64::MAX);
        let t = self.sink.finish();
        self.messages = t.messages;
        self.drops = t.drops;
        self.error = t.error;
        self.writer_cpu_ns = t.writer_cpu_ns;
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

    fn estimate(cycle: u64, generation: u32) -> Row {
        Row::Estimate(Estimate { header: header(cycle, generation), ..Default::default() })
    }

    fn truth(cycle: u64) -> Row {
        Row::Truth(PlantTruth { header: header(cycle, 1), ..Default::default() })
    }

    fn sensor(cycle: u64) -> Row {
        Row::Sensor(SensorRegisters { header: header(cycle, 1), ..Default::default() })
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

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("mcap-out-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Gaps in the cycle numbers are drops, per generation; log_time is the producer's stamp.
    #[test]
    fn counts_gaps_per_generation_and_stamps_log_time() {
        let dir = tmp("rt");
        let path = dir.join("run.mcap");
        let mut m = McapOut::create(&path, false);
        for (c, g) in [(0, 1), (1, 1), (1, 2), (4, 1), (2, 2)] {
            m.record(estimate(c, g));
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
        let dir = tmp("sim");
        let path = dir.join("run.mcap");
        let mut m = McapOut::create(&path, true);
        m.record(truth(0));
        m.record(truth(1));
        m.record(sensor(1));
        m.record(sensor(0));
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
        m.record(sensor(0));
        m.finish();
        assert!(m.error.as_deref().is_some_and(|e| e.contains("run.mcap")));
        assert_eq!(m.messages[0], 0);
    }

    /// `pipeline.mcap = false`: no file, nothing counted, no error.
    #[test]
    fn a_disabled_output_writes_nothing() {
        let dir = tmp("off");
        let path = dir.join("run.mcap");
        for sim in [true, false] {
            let mut m = McapOut::create_if(false, &path, sim);
            m.record(sensor(0));
            m.release_through(0);
            m.finish();
            assert_eq!((m.error.as_ref(), m.messages), (None, [0; CHANNELS]));
            assert!(!path.exists());
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A few awkward values per field type: the encoder must write what serde_json writes.
    fn odd(i: usize) -> f64 {
        [0.0, -0.0, 1.0, -1.5e-300, 1e300, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.1 + 0.2, 123456.789][i % 10]
    }

    /// The fast encoder writes the bytes serde_json writes for the reference values, for every
    /// message type, with and without stamps (NaN and ±inf as null, -0.0, extreme exponents).
    #[test]
    fn the_encoder_writes_serde_jsons_bytes() {
        for i in 0..20 {
            let mut h = CycleHeader::new(u64::MAX - i as u64, 7 * i as u64);
            h.generation = i as u32;
            h.flags = 0xdead_0000 | i as u32;
            h.stamps_ns = [1, 2, 3, u64::MAX, 5, i as u64];
            let f = |k: usize| odd(i + k);
            let s = SensorRegisters {
                header: h,
                sampled_ns: 9,
                motor_encoder_counts: i64::MIN,
                te_incremental_counts: -3,
                te_absolute_counts: i64::MAX,
                aux_counts: [1, -2, 3, -4],
                theta_m_rad: f(0),
                tau_t_inc_nm: f(1),
                tau_t_abs_nm: f(2),
                aux_si: [f(3), f(4), f(5), f(6)],
            };
            let e = Estimate {
                header: h,
                theta_m_rad: f(1),
                omega_m_rad_s: f(2),
                tau_t_nm: f(3),
                tau_f_hat_nm: f(4),
                theta_l_rad: f(5),
                diag: [f(6), f(7), f(8), f(9)],
                input_cycle: u64::MAX,
                taken_cycle: 12,
                taken_mask: 0b1011,
                applied_cycle: 11,
                applied_mask: u64::MAX,
            };
            let c = Command {
                header: h,
                tau_m_nm: f(2),
                ref_rad: f(3),
                u_m_nm: f(4),
                tau_f_hat_nm: f(5),
                tau_t_meas_nm: f(6),
                e_v: f(7),
                diag: [f(8), f(9), f(0), f(1)],
                mode: 3,
                est_flags: u32::MAX,
                input_cycle: 8,
            };
            let t = PlantTruth {
                header: h,
                t_s: f(0),
                theta_m_rad: f(1),
                omega_m_rad_s: f(2),
                theta_l_rad: f(3),
                omega_l_rad_s: f(4),
                tau_m_nm: f(5),
                tau_t_nm: f(6),
                tau_f_nm: f(7),
                tau_ext_nm: f(8),
                tau_g_nm: f(9),
                ref_rad: f(10),
                tau_f_hat_nm: f(11),
                tau_t_meas_nm: f(12),
                e_v: f(13),
                cmd_diag: [f(14), f(15), f(16), f(17)],
                cmd_cycle: 77,
                cmd_flags: 5,
                cmd_generation: 2,
                est_flags: 6,
                cmd_tau_m_nm: f(18),
                cmd_e_v: f(19),
                ..Default::default()
            };
            let st = SwapStatus {
                header: h,
                candidate_generation: (i % 2) as u32,
                agree_cycles: 4,
                shadow_cycles: 5,
                max_abs_diff_nm: f(3),
                switch_abs_dtau_nm: f(4),
                p999_abs_dtau_nm: f(5),
                control_seq: 99,
                ..Default::default()
            };
            let cases: [(Row, Value); 6] = [
                (Row::Sensor(s), sensor_json(&s)),
                (Row::Estimate(e), estimate_json(&e)),
                (Row::Command(c), command_json(&c)),
                (Row::Actuator(c), command_json(&c)),
                (Row::Truth(t), truth_json(&t)),
                (Row::SwapStatus(st), swap_status_json(&st)),
            ];
            for (row, mut v) in cases {
                for with_stamps in [true, false] {
                    if !with_stamps {
                        v["header"].as_object_mut().unwrap().remove("stamps_ns");
                    }
                    let mut b = Vec::new();
                    encode(&row, with_stamps, &mut b);
                    let want = serde_json::to_vec(&v).unwrap();
                    assert_eq!(String::from_utf8_lossy(&b), String::from_utf8_lossy(&want), "{row:?}");
                }
            }
        }
    }

    /// Two files of the same messages are byte-identical, the summary included (its schema and
    /// channel records in id order, whatever order the mcap crate's hash map gave them), and
    /// the result is a valid MCAP file whose summary a reader accepts (CRC included).
    #[test]
    fn the_same_messages_give_byte_identical_files() {
        let dir = tmp("identical");
        let mut files = Vec::new();
        for i in 0..3 {
            let path = dir.join(format!("{i}.mcap"));
            let mut m = McapOut::create(&path, true);
            for k in 0..2000 {
                m.record(sensor(k));
                m.record(estimate(k, 1));
                m.record(truth(k));
                m.release_through(k);
            }
            m.record_swap_status(&SwapStatus::default(), 0);
            m.finish();
            assert_eq!(m.error, None);
            files.push(std::fs::read(&path).unwrap());
        }
        assert!(files[0] == files[1] && files[1] == files[2], "byte-identical");
        let summary = mcap::Summary::read(&files[0]).unwrap().expect("a summary");
        assert_eq!(summary.channels.len(), CHANNELS);
        assert_eq!(summary.stats.unwrap().message_count, 3 * 2000 + 1);
        // the summary section's repeated channel and schema records, in file order
        let f = &files[0];
        let footer = &f[f.len() - 8 - 29..];
        let mut at = u64::from_le_bytes(footer[9..17].try_into().unwrap()) as usize;
        let (mut ids, mut schema_ids) = (Vec::new(), Vec::new());
        while at < f.len() - 8 - 29 {
            let n = u64::from_le_bytes(f[at + 1..at + 9].try_into().unwrap()) as usize;
            let id = u16::from_le_bytes([f[at + 9], f[at + 10]]);
            match f[at] {
                0x03 => schema_ids.push(id),
                0x04 => ids.push(id),
                _ => {}
            }
            at += 9 + n;
        }
        assert_eq!(ids.len(), CHANNELS, "{ids:?}");
        assert!(schema_ids.windows(2).all(|w| w[0] < w[1]), "schema records in id order: {schema_ids:?}");
        let mut sorted = ids.clone();
        sorted.sort();
        assert_eq!(ids, sorted, "channel records in id order");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The writer's CPU per cycle (five messages: sensor, estimate, command, actuator, truth),
    /// before and after: the old path (a serde_json `Value` per message, `to_vec`, zstd at the
    /// mcap crate's default level with its default worker threads) against [`McapFile`]'s
    /// (the fixed-schema encoder, zstd level 1, no workers), same rows, one thread's CPU time
    /// (the zstd workers' excluded: the old figure is a lower bound). A measurement, not a
    /// check: `cargo test --release -p recorder -- --ignored --nocapture measure`.
    #[test]
    #[ignore]
    fn measure_the_writers_cpu_per_cycle() {
        let dir = tmp("measure");
        let n = 20_000u64;
        let rows = |k: u64| {
            let x = k as f64 * 1e-3;
            let mut h = header(k, 1);
            h.flags = 1;
            let f = |i: f64| (x * (1.0 + i)).sin() * (1.0 + i) + 1e-3 * i;
            let s = SensorRegisters {
                header: h,
                motor_encoder_counts: (f(1.0) * 1e5) as i64,
                theta_m_rad: f(1.0),
                tau_t_inc_nm: f(2.0),
                tau_t_abs_nm: f(3.0),
                ..Default::default()
            };
            let e = Estimate {
                header: h,
                theta_m_rad: f(1.0),
                omega_m_rad_s: f(4.0),
                tau_t_nm: f(2.0),
                tau_f_hat_nm: f(5.0),
                theta_l_rad: f(6.0),
                diag: [f(7.0), f(8.0), f(9.0), 0.0],
                input_cycle: k,
                taken_cycle: k,
                taken_mask: 1,
                applied_cycle: k.saturating_sub(1),
                applied_mask: 1,
            };
            let c = Command {
                header: h,
                tau_m_nm: f(10.0),
                ref_rad: f(11.0),
                u_m_nm: f(12.0),
                tau_f_hat_nm: f(5.0),
                tau_t_meas_nm: f(2.0),
                diag: [f(13.0), 0.0, 0.0, 0.0],
                mode: 1,
                est_flags: 1,
                input_cycle: k,
                ..Default::default()
            };
            let t = PlantTruth {
                header: h,
                t_s: x,
                theta_m_rad: f(1.0),
                omega_m_rad_s: f(4.0),
                theta_l_rad: f(6.0),
                omega_l_rad_s: f(14.0),
                tau_m_nm: f(10.0),
                tau_t_nm: f(2.0),
                tau_f_nm: f(15.0),
                ref_rad: f(11.0),
                tau_f_hat_nm: f(5.0),
                tau_t_meas_nm: f(2.0),
                cmd_cycle: k,
                cmd_flags: 1,
                cmd_generation: 1,
                ..Default::default()
            };
            [Row::Sensor(s), Row::Estimate(e), Row::Command(c), Row::Actuator(c), Row::Truth(t)]
        };
        // before
        let t0 = backdrive_rt::clock::thread_cpu_ns();
        {
            let file = std::fs::File::create(dir.join("old.mcap")).unwrap();
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile("")
                .create(BufWriter::with_capacity(1 << 20, file))
                .unwrap();
            let sid = w.add_schema("s", "jsonschema", b"{}").unwrap();
            let ids: Vec<u16> =
                (0..5).map(|i| w.add_channel(sid, TOPICS[i], "json", &Default::default()).unwrap()).collect();
            for k in 0..n {
                for (i, r) in rows(k).iter().enumerate() {
                    let mut v = match r {
                        Row::Sensor(s) => sensor_json(s),
                        Row::Estimate(e) => estimate_json(e),
                        Row::Command(c) | Row::Actuator(c) => command_json(c),
                        Row::Truth(t) => truth_json(t),
                        _ => unreachable!(),
                    };
                    v["header"].as_object_mut().unwrap().remove("stamps_ns");
                    let bytes = serde_json::to_vec(&v).unwrap();
                    let h = mcap::records::MessageHeader {
                        channel_id: ids[i],
                        sequence: k as u32,
                        log_time: k,
                        publish_time: k,
                    };
                    w.write_to_known_channel(&h, &bytes).unwrap();
                }
            }
            w.finish().unwrap();
        }
        let old_ns = backdrive_rt::clock::thread_cpu_ns() - t0;
        let size = |p: &str| std::fs::metadata(dir.join(p)).unwrap().len();
        let variant = |name: &str, c: Option<mcap::Compression>, level: u32| {
            let t0 = backdrive_rt::clock::thread_cpu_ns();
            let mut f = McapFile::create_with(&dir.join(name), true, c, level);
            for k in 0..n {
                for r in &rows(k) {
                    f.write_row(r);
                }
            }
            f.finish();
            let ns = backdrive_rt::clock::thread_cpu_ns() - t0;
            eprintln!("  {name}: {:.2} µs per cycle, {} B per cycle", ns as f64 / n as f64 / 1e3, size(name) / n);
            ns
        };
        variant("none.mcap", None, 0);
        variant("zstd3.mcap", Some(mcap::Compression::Zstd), 0);
        variant("lz4.mcap", Some(mcap::Compression::Lz4), 0);
        let new_ns = variant("new.mcap", Some(mcap::Compression::Zstd), ZSTD_LEVEL);
        let t0 = backdrive_rt::clock::thread_cpu_ns();
        let mut b = Vec::new();
        for k in 0..n {
            for r in &rows(k) {
                b.clear();
                encode(r, false, &mut b);
            }
        }
        eprintln!(
            "  the encoder alone: {:.2} µs per cycle",
            (backdrive_rt::clock::thread_cpu_ns() - t0) as f64 / n as f64 / 1e3
        );
        eprintln!(
            "writer CPU per cycle (5 messages): before {:.2} µs ({} B/cycle), after {:.2} µs ({} B/cycle)",
            old_ns as f64 / n as f64 / 1e3,
            size("old.mcap") / n,
            new_ns as f64 / n as f64 / 1e3,
            size("new.mcap") / n
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[cfg(test)]
#[path = "mcap_out_schema_tests.rs"]
mod schema_tests;
