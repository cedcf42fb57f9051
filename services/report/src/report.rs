//! `report.json`: the whole run's figures and verdict, and the stage-specific figures each
//! stage writes into its `stats/<stage>.json` → `extra`.

use crate::float::{nan_if_null, nullable};
use backdrive_config::{ClockMode, Trigger};
use backdrive_rt::histo::{Counters, Summary, TimingSummary};
use backdrive_rt::rtsetup::RtOutcome;
use backdrive_rt::stats::{LoopAllocations, StageStats};
use backdrive_types::StageId;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `report.json`. Every key is always written (a missing figure is `null`); reading, every key
/// but the later additions `swaps`, `restarts`, `estimator_generations` and `t0_ns` is required.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub period_ns: u64,
    pub clock: ClockMode,
    /// Cycles the plant ran (0 without plant stats).
    pub cycles: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub duration_s: f64,
    /// The configuration file the run was started with (its label).
    pub config: String,
    pub host: Host,
    /// Not a tuned PREEMPT_RT host, or a stage's RT set-up failed.
    pub untuned: bool,
    pub stages: Stages,
    /// Sensor read → actuator write of the same cycle (the actuator-writer's; None without it).
    #[serde(deserialize_with = "nullable")]
    pub end_to_end_ns: Option<Summary>,
    /// Cycles whose command had not reached the plant by its deadline (None: no plant stats).
    #[serde(deserialize_with = "nullable")]
    pub plant_observed_misses: Option<u64>,
    /// The plant's figures (its stats' `extra`; None: no plant stats).
    #[serde(deserialize_with = "nullable")]
    pub plant: Option<PlantExtra>,
    /// Measured actuation delay beside the loop model's assumption (None: no plant stats).
    #[serde(deserialize_with = "nullable")]
    pub actuation_delay: Option<ActuationDelay>,
    /// Sum of every stage's input sequence gaps.
    pub sequence_gaps: u64,
    /// `finished`, `signal <n>`, `<stage> died`, `<stage> hung`, `start-up failed`.
    pub stop_reason: String,
    #[serde(deserialize_with = "nullable")]
    pub failure: Option<String>,
    /// The one-line verdict (`OK: …`, `MISSES: …`, `DEGRADED: …`, `FAILED: …`, `INCOMPLETE: …`).
    pub verdict: String,
    pub verdict_class: VerdictClass,
    /// Estimator hot-swaps, in order.
    #[serde(default)]
    pub swaps: Vec<SwapRecord>,
    /// Estimator restarts after an unplanned loss, in order.
    #[serde(default)]
    pub restarts: Vec<RestartRecord>,
    /// The estimator processes of later generations (hot-swaps, restarts), by generation.
    #[serde(default)]
    pub estimator_generations: Vec<EstimatorGeneration>,
    /// The run's epoch T0 (CLOCK_MONOTONIC ns; cycle k is released at T0 + k·P): a fault's
    /// instant maps to its cycle. 0 if the pipeline never started.
    #[serde(default)]
    pub t0_ns: u64,
}

/// An empty report: real time, no stages, incomplete (a start for tests and tools).
impl Default for Report {
    fn default() -> Report {
        Report {
            period_ns: 0,
            clock: ClockMode::Realtime,
            cycles: 0,
            duration_s: 0.0,
            config: String::new(),
            host: Host::default(),
            untuned: false,
            stages: Stages::default(),
            end_to_end_ns: None,
            plant_observed_misses: None,
            plant: None,
            actuation_delay: None,
            sequence_gaps: 0,
            stop_reason: String::new(),
            failure: None,
            verdict: String::new(),
            verdict_class: VerdictClass::Incomplete,
            swaps: Vec::new(),
            restarts: Vec::new(),
            estimator_generations: Vec::new(),
            t0_ns: 0,
        }
    }
}

/// Why a `report.json` could not be loaded ([`Report::from_json`], [`Report::load`]).
#[derive(Debug)]
pub enum LoadReportError {
    /// The file could not be read.
    Read { path: PathBuf, error: std::io::Error },
    /// The text is not a report (`path` is `report.json` for text given by [`Report::from_json`]).
    Parse { path: PathBuf, error: serde_json::Error },
}

impl std::fmt::Display for LoadReportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LoadReportError::Read { path, error } => write!(f, "{}: {error}", path.display()),
            LoadReportError::Parse { path, error } => write!(f, "{}: {error}", path.display()),
        }
    }
}

impl std::error::Error for LoadReportError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LoadReportError::Read { error, .. } => Some(error),
            LoadReportError::Parse { error, .. } => Some(error),
        }
    }
}

/// For the callers that still report errors as text (`?` into a `String`).
impl From<LoadReportError> for String {
    fn from(e: LoadReportError) -> String {
        e.to_string()
    }
}

impl Report {
    /// Parses `report.json` text.
    pub fn from_json(text: &str) -> Result<Report, LoadReportError> {
        serde_json::from_str(text).map_err(|error| LoadReportError::Parse { path: PathBuf::from("report.json"), error })
    }

    /// Reads `<run_dir>/report.json` (or the file `path` itself, if it is one).
    pub fn load(path: &Path) -> Result<Report, LoadReportError> {
        let file = if path.is_dir() { path.join("report.json") } else { path.to_path_buf() };
        let text = match std::fs::read_to_string(&file) {
            Ok(t) => t,
            Err(error) => return Err(LoadReportError::Read { path: file, error }),
        };
        serde_json::from_str(&text).map_err(|error| LoadReportError::Parse { path: file, error })
    }

    /// The pretty-printed JSON the launcher writes.
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The plant's figures; panics naming the run's verdict if the plant wrote no stats
    /// (for tests and tools that require them).
    pub fn plant(&self) -> &PlantExtra {
        self.plant.as_ref().unwrap_or_else(|| panic!("report.json has no plant block: {}", self.verdict))
    }

    /// The ok swaps.
    pub fn ok_swaps(&self) -> impl Iterator<Item = &SwapRecord> {
        self.swaps.iter().filter(|s| s.ok)
    }
}

/// The host check the launcher ran before the run (`backdrive check-host`, `host.json`).
/// Its schema belongs to the host check; the run-header facts readers use are typed here, the
/// rest (`cmdline`, `cpu_model`, the checklist, …) is kept as the host check wrote it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Host {
    /// From `uname -v` (corroborated by `/sys/kernel/realtime` and the kernel config); the key
    /// is always present, `null` when undecided.
    #[serde(deserialize_with = "nullable")]
    pub preempt_rt: Option<bool>,
    /// Like `uname -a`.
    #[serde(default)]
    pub uname: String,
    /// Every other key of the host check.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

/// The class of a run's verdict (`report.json` → `verdict_class`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VerdictClass {
    /// Ran to the end, every cycle in time, nothing faulted (exit 0).
    Ok,
    /// Ran to the end without faults, but cycles missed at the plant (timing, exit 0: the
    /// figure is the run's result; on an untuned host it is expected).
    Misses,
    /// Ran to the end but not cleanly: invalid sensor data, invalid estimates or commands
    /// (each such cycle drove the motor to its safe zero), an estimator restarted after a
    /// death or hang, or an incomplete trace (exit 4).
    Degraded,
    /// A stage died, hung or had to be killed at the stop, or the report could not be
    /// written (exit 1).
    Failed,
    /// The plant wrote no stats (exit 1).
    Incomplete,
}

/// The measured actuation delay (sensor sample → command applied, real time) beside the
/// delay the simulated clock and the stability check assume (`report.json` → `actuation_delay`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActuationDelay {
    /// `pipeline.actuation_delay_us`.
    pub assumed_us: u64,
    /// `plant.drive_latency_us` (only beside a measurement: real time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drive_latency_us: Option<u64>,
    /// None on the simulated clock (the delay is the assumption there).
    pub measured_ns: Option<Summary>,
    pub p99_exceeds_assumption: bool,
}

/// The stages of `report.json` → `stages`, by name; a stage without stats is absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stages {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<StageReport<PlantExtra>>,
    #[serde(rename = "sensor-reader", default, skip_serializing_if = "Option::is_none")]
    pub sensor_reader: Option<StageReport<()>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<StageReport<EstimatorExtra>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<StageReport<ControllerExtra>>,
    #[serde(rename = "actuator-writer", default, skip_serializing_if = "Option::is_none")]
    pub actuator_writer: Option<StageReport<ActuatorWriterExtra>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorder: Option<StageReport<RecorderExtra>>,
}

impl Stages {
    /// The figures every stage has, of the stage `id`.
    pub fn of(&self, id: StageId) -> Option<&StageCommon> {
        match id {
            StageId::Plant => self.plant.as_ref().map(|s| &s.common),
            StageId::SensorReader => self.sensor_reader.as_ref().map(|s| &s.common),
            StageId::Estimator => self.estimator.as_ref().map(|s| &s.common),
            StageId::Controller => self.controller.as_ref().map(|s| &s.common),
            StageId::ActuatorWriter => self.actuator_writer.as_ref().map(|s| &s.common),
            StageId::Recorder => self.recorder.as_ref().map(|s| &s.common),
        }
    }

    /// As [`Stages::of`], by the stage's name (`"sensor-reader"`, …).
    pub fn get(&self, name: &str) -> Option<&StageCommon> {
        StageId::ALL.into_iter().find(|id| id.name() == name).and_then(|id| self.of(id))
    }

    /// Every stage present, in `StageId::ALL` order.
    pub fn iter(&self) -> impl Iterator<Item = (StageId, &StageCommon)> {
        StageId::ALL.into_iter().filter_map(move |id| self.of(id).map(|s| (id, s)))
    }

    /// Adds a stage from its stats file; its `extra` is read as the stage's extra type.
    /// Err: the stage is not one of the pipeline's, or its `extra` does not have the shape
    /// of that type (the stage is added without it, its extra at the default).
    pub fn insert(&mut self, st: &StageStats) -> Result<(), InsertStageError> {
        let Some(id) = StageId::ALL.into_iter().find(|id| id.name() == st.stage) else {
            return Err(InsertStageError::UnknownStage { stage: st.stage.clone() });
        };
        let common = StageCommon::of(st);
        let mut err = None;
        fn typed<E: DeserializeOwned + Default>(st: &StageStats, err: &mut Option<InsertStageError>) -> E {
            extra_of(&st.extra).unwrap_or_else(|error| {
                *err = Some(InsertStageError::Extra { stage: st.stage.clone(), error });
                E::default()
            })
        }
        let e = &mut err;
        match id {
            StageId::Plant => self.plant = Some(StageReport { common, extra: typed(st, e) }),
            StageId::SensorReader => self.sensor_reader = Some(StageReport { common, extra: typed(st, e) }),
            StageId::Estimator => self.estimator = Some(StageReport { common, extra: typed(st, e) }),
            StageId::Controller => self.controller = Some(StageReport { common, extra: typed(st, e) }),
            StageId::ActuatorWriter => self.actuator_writer = Some(StageReport { common, extra: typed(st, e) }),
            StageId::Recorder => self.recorder = Some(StageReport { common, extra: typed(st, e) }),
        }
        err.map_or(Ok(()), Err)
    }
}

/// Why [`Stages::insert`] refused a stage's stats, or took it without its `extra`.
#[derive(Debug)]
pub enum InsertStageError {
    /// The stats name a stage that is not one of the pipeline's.
    UnknownStage { stage: String },
    /// The stage's `extra` does not have the shape of its type (the stage was added, its extra
    /// at the default).
    Extra { stage: String, error: serde_json::Error },
}

impl std::fmt::Display for InsertStageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InsertStageError::UnknownStage { stage } => write!(f, "unknown stage `{stage}`"),
            InsertStageError::Extra { stage, error } => write!(f, "stats/{stage}.json: extra: {error}"),
        }
    }
}

impl std::error::Error for InsertStageError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            InsertStageError::UnknownStage { .. } => None,
            InsertStageError::Extra { error, .. } => Some(error),
        }
    }
}

/// A stage's `extra` as its type (`null` is the default: a stage that wrote none).
pub fn extra_of<E: DeserializeOwned + Default>(v: &serde_json::Value) -> Result<E, serde_json::Error> {
    if v.is_null() {
        return Ok(E::default());
    }
    E::deserialize(v)
}

/// A stage's `extra` as JSON, for its stats file (the writing side of [`extra_of`]).
pub fn extra_json<E: Serialize>(extra: &E) -> serde_json::Value {
    serde_json::to_value(extra).unwrap_or(serde_json::Value::Null)
}

/// One stage of `report.json` → `stages`: the figures every stage has (flattened into the
/// same JSON object; reachable as fields through `Deref`) and the stage-specific `extra`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageReport<E> {
    #[serde(flatten)]
    pub common: StageCommon,
    pub extra: E,
}

impl<E> std::ops::Deref for StageReport<E> {
    type Target = StageCommon;
    fn deref(&self) -> &StageCommon {
        &self.common
    }
}

/// The figures of one stage every stage has (from its [`StageStats`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageCommon {
    pub pid: u32,
    /// The program file this process ran.
    #[serde(default)]
    pub exe: String,
    pub core: Option<usize>,
    pub priority: Option<i32>,
    /// The CPU at the end of its start-up and at the start of its loop (see `StageStats`).
    #[serde(default)]
    pub startup_cpu: Option<u32>,
    #[serde(default)]
    pub loop_cpu: Option<u32>,
    pub trigger: Option<Trigger>,
    /// Outcome of each real-time set-up step.
    pub rt_setup: RtOutcome,
    /// `wakeup_latency_ns`, `wakeup_latency_corrected_ns`, `period_jitter_ns`,
    /// `period_jitter_signed_min_ns`, `period_jitter_signed_max_ns`, `compute_ns`, `response_ns`.
    #[serde(flatten)]
    pub timing: TimingSummary,
    /// `counters.missed_releases`, repeated at the stage's top level.
    pub missed_releases: u64,
    pub counters: Counters,
    pub first_cycle: Option<u64>,
    pub next_cycle: Option<u64>,
    pub alloc: LoopAllocations,
    /// Compute time of the cycles inside and outside hot-swap windows (see `StageStats`).
    #[serde(default)]
    pub compute_in_swaps_ns: Option<Summary>,
    #[serde(default)]
    pub compute_outside_swaps_ns: Option<Summary>,
}

impl StageCommon {
    pub fn of(s: &StageStats) -> StageCommon {
        StageCommon {
            pid: s.pid,
            exe: s.exe.clone(),
            core: s.core,
            priority: s.priority,
            startup_cpu: s.startup_cpu,
            loop_cpu: s.loop_cpu,
            trigger: s.trigger,
            rt_setup: s.rt.clone(),
            timing: s.timing,
            missed_releases: s.counters.missed_releases,
            counters: s.counters,
            first_cycle: s.first_cycle,
            next_cycle: s.next_cycle,
            alloc: s.alloc,
            compute_in_swaps_ns: s.compute_in_swaps_ns,
            compute_outside_swaps_ns: s.compute_outside_swaps_ns,
        }
    }
}

/// The plant's figures (`stats/plant.json` → `extra`, `report.json` → `plant` and
/// `stages.plant.extra`): the independent oracle.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PlantExtra {
    /// Cycles run (0..cycles were each run or counted missed).
    pub cycles: u64,
    /// Cycles whose command had not reached the plant by its deadline, in events, longest burst.
    pub plant_observed_misses: u64,
    pub plant_observed_miss_events: u64,
    pub plant_observed_longest_burst: u64,
    /// Amplifier watchdog trips, and cycles it held the motor at zero.
    pub watchdog_trips: u64,
    pub watchdog_cycles: u64,
    /// The actuator-writer's final `STOPPING` command reached the plant.
    pub stop_seen: bool,
    /// The last command received (Nm; V for a voltage-driven joint) and its flags.
    #[serde(deserialize_with = "nan_if_null")]
    pub final_command_nm: f64,
    pub final_command_flags: u32,
    /// The motor command applied last (after the watchdog).
    #[serde(deserialize_with = "nan_if_null")]
    pub final_applied_nm: f64,
    /// Cycles after the stop request with a non-zero motor command applied.
    pub driven_cycles_after_stop: u64,
    /// Truth samples the recorder's queue could not take.
    pub truth_dropped: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub final_theta_l_rad: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub final_theta_m_rad: f64,
    /// `pipeline.actuation_delay_us` and `plant.drive_latency_us`.
    pub actuation_delay_assumed_us: u64,
    pub drive_latency_us: u64,
    /// Real time only: sensor sample → command applied by the drive.
    pub actuation_delay_ns: Option<Summary>,
    /// The EtherCAT back-end's bus figures (`[hardware] backend = "ethercat"` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ethercat: Option<EthercatExtra>,
}

/// The EtherCAT back-end's figures (`stats/plant.json` → `extra.ethercat`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EthercatExtra {
    /// Process-data exchanges (LRW frames), those without a reply in time, and those with a
    /// wrong working counter.
    pub exchanges: u64,
    pub lost: u64,
    pub wrong_wkc: u64,
    /// The CiA 402 master's latched fault at the end (none: the drive was enabled throughout).
    pub master_fault: Option<String>,
    /// Exchanges after which the drive was operation enabled.
    #[serde(default)]
    pub enabled_exchanges: u64,
    /// Real time: the process-data frame's round trip inside the back-end (queued → reply
    /// processed, ns) of the exchanges answered in time; null on the simulated clock.
    #[serde(default)]
    pub reply_ns: Option<Summary>,
    /// Real time: replies that came after their cycle's reply budget, in a later cycle
    /// (counted, not used).
    #[serde(default)]
    pub late_replies: u64,
    /// Real time: cycles without fresh inputs, their frame not back by the reply budget but not
    /// yet given up (not valid, no fault), and cycles skipped after an overrun (no frame sent).
    #[serde(default)]
    pub late_cycles: u64,
    #[serde(default)]
    pub skipped_cycles: u64,
    /// Real time: how often the TX/RX (io_uring) thread ended, and how often a spare took over.
    #[serde(default)]
    pub io_ended: u32,
    #[serde(default)]
    pub io_restarts: u32,
}

/// The controller's figures (`stats/controller.json` → `extra`): its estimate arbiter.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControllerExtra {
    /// The estimator generation it used last.
    pub active_generation: u32,
    /// Switches to a hot-swap candidate, and adoptions of a restarted estimator.
    pub switches: u64,
    pub adoptions: u64,
    /// Cycles without a fresh estimate of the active generation.
    pub cycles_without_fresh_estimate: u64,
    /// p99.9 of |Δτ_m| between consecutive commands.
    #[serde(deserialize_with = "nan_if_null")]
    pub p999_abs_dtau_nm: f64,
}

/// An estimator's figures (`stats/estimator.json`, `stats/estimator.g<G>.json` → `extra`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimatorExtra {
    pub swap: EstimatorSwap,
}

/// An estimator process's part in hot-swaps.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimatorSwap {
    pub generation: u32,
    /// It started as a candidate on trial (in shadow).
    pub shadow: bool,
    /// Snapshot requests it sent, snapshots it answered (as the active one), requests it
    /// found too old to answer.
    pub requests_sent: u64,
    pub snapshots_answered: u64,
    pub snapshots_too_old: u64,
    /// (generation, cycle) of the state this process took over.
    pub restored_from: Option<(u32, u64)>,
    /// Why it refused the active one's snapshot (a static text in the process that refused,
    /// so setting it in the loop allocates nothing; owned when read back).
    pub restore_error: Option<std::borrow::Cow<'static, str>>,
}

/// The actuator-writer's figures (`stats/actuator-writer.json` → `extra`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActuatorWriterExtra {
    /// The last command it wrote.
    #[serde(deserialize_with = "nan_if_null")]
    pub last_tau_m_nm: f64,
}

/// The recorder's figures (`stats/recorder.json` → `extra`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecorderExtra {
    /// `trace.csv` rows written, jumps in their cycle numbers, the last cycle.
    pub rows: u64,
    pub gaps: u64,
    pub last_cycle: Option<u64>,
    /// The first write error (the trace is incomplete from there on).
    pub write_error: Option<String>,
    /// `run.mcap`: messages written per MCAP topic (`/backdrive/joint/sensor`, ...).
    #[serde(default)]
    pub mcap_messages: std::collections::BTreeMap<String, u64>,
    /// `run.mcap`: samples lost per MCAP topic (gaps in `header.cycle` per producer
    /// generation: the recorder fell behind a latest-wins control queue, and drops rather
    /// than back-pressure the loop).
    #[serde(default)]
    pub mcap_drops: std::collections::BTreeMap<String, u64>,
    /// The first error writing `run.mcap` (the recording is incomplete from there on).
    #[serde(default)]
    pub mcap_error: Option<String>,
    /// The first cycle of the trace (0 unless the recorder missed the run's first rows).
    #[serde(default)]
    pub first_cycle: Option<u64>,
    /// CPU time the recorder spent (thread CPU clock, ns): formatting and writing
    /// `trace.csv` rows, encoding and writing `run.mcap` messages (with the zstd chunks and
    /// the summary), and the whole process from start to its stats.
    #[serde(default)]
    pub csv_cpu_ns: u64,
    #[serde(default)]
    pub mcap_cpu_ns: u64,
    #[serde(default)]
    pub cpu_ns: u64,
}

/// One estimator process of a later generation (`report.json` → `estimator_generations`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimatorGeneration {
    pub generation: u64,
    pub pid: u32,
    pub exe: String,
    /// Loop cycles it ran.
    pub cycles: u64,
    pub missed_releases: u64,
    pub stale_inputs: u64,
    /// None: its stats had no swap figures.
    pub swap: Option<EstimatorSwap>,
}

impl EstimatorGeneration {
    /// From `stats/estimator.g<generation>.json`.
    pub fn of(generation: u64, st: &StageStats) -> EstimatorGeneration {
        EstimatorGeneration {
            generation,
            pid: st.pid,
            exe: st.exe.clone(),
            cycles: st.alloc.cycles,
            missed_releases: st.counters.missed_releases,
            stale_inputs: st.counters.stale_inputs,
            swap: if st.extra.is_null() { None } else { extra_of::<EstimatorExtra>(&st.extra).ok().map(|x| x.swap) },
        }
    }
}

/// One swap's outcome and measurements (`report.json` → `swaps`, and the launcher's answer to
/// `backdrive swap` on the control socket).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SwapRecord {
    pub ok: bool,
    /// Why it was rolled back (None when ok).
    pub reason: Option<String>,
    pub scheduled: bool,
    pub bin: Option<String>,
    pub set: Vec<String>,
    pub old_pid: u32,
    pub new_pid: u32,
    pub old_generation: u32,
    pub new_generation: u32,
    /// Controller cycle when the swap began and ended.
    pub start_cycle: u64,
    pub end_cycle: u64,
    pub switch_cycle: u64,
    /// Paired (old, new) cycles the controller compared before the switch.
    pub shadow_cycles: u64,
    /// Controller cycles in the swap window without a fresh estimate of the active generation
    /// (the guarantee: 0 on a host that keeps time), and in the same-length window before it
    /// (a host stall starves any estimator; this is the comparison).
    pub cycles_without_fresh_estimate: u64,
    pub cycles_without_fresh_estimate_before: Option<u64>,
    /// |Δτ_m| (|Δe| for a voltage-driven joint) of the switch cycle's command.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_abs_dtau_at_switch_nm: f64,
    /// p99.9 of |Δτ_m| between consecutive commands in normal running, at the switch.
    #[serde(deserialize_with = "nan_if_null")]
    pub p999_abs_dtau_normal_nm: f64,
    /// Largest |Δτ_m| between the commands of the new and the old estimate during the trial.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_abs_diff_in_shadow_nm: f64,
    /// Where the time of a swap goes (ms from its start, wall clock): the new process
    /// reported ready (exec, loading, locking, ports created), then the first cycle judged in
    /// the trial (it had the active one's snapshot and its first estimate reached the
    /// controller); 0 where not reached.
    #[serde(default)]
    pub ready_after_ms: f64,
    #[serde(default)]
    pub trial_after_ms: f64,
    /// Trial cycles not judged because the two estimates did not come from the same inputs.
    #[serde(default)]
    pub unmatched_input_cycles: u64,
    /// Start to switch, and start to the old process's exit (ms, wall clock).
    #[serde(deserialize_with = "nan_if_null")]
    pub switch_after_ms: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub duration_ms: f64,
    /// Plant-observed missed releases in the swap window and in the same-length window
    /// before it (filled from the trace after the run).
    pub misses_in_window: Option<u64>,
    pub misses_in_window_before: Option<u64>,
}

/// One restart after an unplanned loss (`report.json` → `restarts`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RestartRecord {
    pub ok: bool,
    pub reason: Option<String>,
    pub dead_pid: u32,
    pub how: String,
    pub dead_generation: u32,
    pub new_pid: u32,
    pub new_generation: u32,
    /// Controller cycles without a fresh estimate from the loss to the adoption.
    pub gap_cycles: u64,
    /// The dead process's exit seen → the controller adopted the new generation (ms).
    #[serde(deserialize_with = "nan_if_null")]
    pub restart_ms: f64,
    /// A candidate on trial was adopted instead of starting a new process.
    pub adopted_candidate: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(stage: &str, extra: serde_json::Value) -> StageStats {
        let mut s = StageStats { stage: stage.into(), pid: 42, exe: "/bin/x".into(), extra, ..Default::default() };
        s.core = Some(1);
        s.priority = Some(79);
        s.trigger = Some(Trigger::Event);
        s.rt.affinity = Some(Ok(()));
        s.rt.sched_fifo = Some(Err("EPERM".into()));
        s.timing.wakeup_latency_ns.p99 = 12_345;
        s.timing.period_jitter_signed_min_ns = -7;
        s.counters.missed_releases = 3;
        s.counters.deadline_wakes = 2;
        s.first_cycle = Some(0);
        s.next_cycle = Some(2000);
        s.alloc.max_per_cycle = 1;
        s
    }

    fn full_report() -> Report {
        let mut stages = Stages::default();
        let plant =
            PlantExtra { cycles: 2000, plant_observed_misses: 4, actuation_delay_ns: None, ..Default::default() };
        for st in [
            stats("plant", extra_json(&plant)),
            stats("sensor-reader", serde_json::Value::Null),
            stats(
                "estimator",
                extra_json(&EstimatorExtra {
                    swap: EstimatorSwap { generation: 1, restored_from: Some((1, 99)), ..Default::default() },
                }),
            ),
            stats(
                "controller",
                extra_json(&ControllerExtra { switches: 1, p999_abs_dtau_nm: 1e-4, ..Default::default() }),
            ),
            stats("actuator-writer", extra_json(&ActuatorWriterExtra { last_tau_m_nm: -0.0 })),
            stats("recorder", extra_json(&RecorderExtra { rows: 2000, last_cycle: Some(1999), ..Default::default() })),
        ] {
            stages.insert(&st).unwrap();
        }
        let mut other = serde_json::Map::new();
        other.insert("checks".into(), serde_json::json!([{"id": "1", "ok": false}]));
        Report {
            period_ns: 500_000,
            clock: ClockMode::Sim,
            cycles: 2000,
            duration_s: 1.0,
            config: "launch.toml".into(),
            host: Host { preempt_rt: None, uname: "Linux x".into(), other },
            stages,
            plant_observed_misses: Some(4),
            plant: Some(plant),
            actuation_delay: Some(ActuationDelay {
                assumed_us: 50,
                drive_latency_us: None,
                measured_ns: None,
                p99_exceeds_assumption: false,
            }),
            verdict: "MISSES: 4 of 2000".into(),
            verdict_class: VerdictClass::Misses,
            swaps: vec![SwapRecord { ok: true, new_generation: 2, switch_cycle: 1000, ..Default::default() }],
            restarts: vec![RestartRecord {
                ok: true,
                dead_pid: 7,
                how: "killed by signal 9".into(),
                ..Default::default()
            }],
            estimator_generations: vec![EstimatorGeneration { generation: 2, pid: 43, ..Default::default() }],
            t0_ns: 123,
            ..Default::default()
        }
    }

    #[test]
    fn a_report_reads_back_as_written() {
        let r = full_report();
        let back = Report::from_json(&r.to_json_pretty()).unwrap();
        assert_eq!(back, r);
        let st = back.stages.get("controller").unwrap();
        assert_eq!((st.pid, st.timing.wakeup_latency_ns.p99, st.counters.deadline_wakes), (42, 12_345, 2));
        assert_eq!(st.rt_setup.sched_fifo, Some(Err("EPERM".into())));
        assert_eq!(back.stages.controller.as_ref().unwrap().extra.switches, 1);
        assert_eq!(back.stages.iter().count(), 6);
        assert_eq!(back.host.other["checks"][0]["id"], "1");
    }

    /// The JSON names and nesting `report.json` always had.
    #[test]
    fn the_json_has_the_names_and_nesting_of_report_json() {
        let j = serde_json::to_value(full_report()).unwrap();
        let st = &j["stages"]["sensor-reader"];
        for k in [
            "pid",
            "exe",
            "core",
            "priority",
            "startup_cpu",
            "loop_cpu",
            "trigger",
            "rt_setup",
            "wakeup_latency_ns",
            "wakeup_latency_corrected_ns",
            "period_jitter_ns",
            "period_jitter_signed_min_ns",
            "period_jitter_signed_max_ns",
            "compute_ns",
            "response_ns",
            "missed_releases",
            "counters",
            "first_cycle",
            "next_cycle",
            "alloc",
            "compute_in_swaps_ns",
            "compute_outside_swaps_ns",
            "extra",
        ] {
            assert!(st.get(k).is_some(), "stages.sensor-reader.{k}");
        }
        assert_eq!(st.as_object().unwrap().len(), 23);
        assert_eq!(st["trigger"], "event");
        assert_eq!(st["rt_setup"]["affinity"], serde_json::json!({"Ok": null}));
        assert_eq!(st["extra"], serde_json::Value::Null);
        assert_eq!(j["stages"]["estimator"]["extra"]["swap"]["restored_from"], serde_json::json!([1, 99]));
        assert_eq!(j["clock"], "sim");
        assert_eq!(j["verdict_class"], "misses");
        assert_eq!(j["host"]["preempt_rt"], serde_json::Value::Null);
        assert_eq!(j["host"]["checks"][0]["id"], "1");
        assert!(j["actuation_delay"].get("drive_latency_us").is_none(), "only beside a measurement");
        assert_eq!(j["plant"]["cycles"], 2000);
        for k in ["swaps", "restarts", "estimator_generations", "t0_ns", "end_to_end_ns", "failure"] {
            assert!(j.get(k).is_some(), "{k}");
        }
    }

    /// A non-finite figure is `null` in JSON (as it always was) and NaN when read back.
    #[test]
    fn a_non_finite_figure_is_null_and_reads_back_as_nan() {
        let mut r = full_report();
        r.swaps[0].max_abs_diff_in_shadow_nm = f64::NAN;
        let text = r.to_json_pretty();
        let j: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(j["swaps"][0]["max_abs_diff_in_shadow_nm"], serde_json::Value::Null);
        assert!(Report::from_json(&text).unwrap().swaps[0].max_abs_diff_in_shadow_nm.is_nan());
    }

    /// A key of `report.json` that is `null` must still be there.
    #[test]
    fn every_key_is_required() {
        let mut j = serde_json::to_value(full_report()).unwrap();
        j.as_object_mut().unwrap().remove("end_to_end_ns");
        let e = serde_json::from_value::<Report>(j).unwrap_err().to_string();
        assert!(e.contains("missing field `end_to_end_ns`"), "{e}");
    }

    #[test]
    fn a_stage_extra_of_the_wrong_shape_is_named() {
        let mut s = Stages::default();
        let e = s.insert(&stats("controller", serde_json::json!({"switches": "two"}))).unwrap_err();
        assert!(matches!(&e, InsertStageError::Extra { stage, .. } if stage == "controller"), "{e:?}");
        assert!(e.to_string().starts_with("stats/controller.json: extra:"), "{e}");
        assert!(s.controller.is_some());
        let e = s.insert(&stats("observer", serde_json::Value::Null)).unwrap_err();
        assert_eq!(e.to_string(), "unknown stage `observer`");
    }
}
