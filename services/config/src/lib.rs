//! `launch.toml`: the static, validated configuration of a pipeline run.
//!
//! Parsing rejects unknown keys and wrong types; [`LaunchConfig::validate`] checks ranges and
//! cross-field rules. Every error names the key (`stages.plant.core`) and the line it is on.

pub mod ranges;

use serde::{Deserialize, Serialize};
use std::fmt;

/// A configuration error: which key, on which line, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    pub file: String,
    pub line: Option<usize>,
    pub key: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{}: key `{}`: {}", self.file, l, self.key, self.message),
            None => write!(f, "{}: key `{}`: {}", self.file, self.key, self.message),
        }
    }
}

impl std::error::Error for ConfigError {}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// CLOCK_MONOTONIC absolute deadlines.
    Realtime,
    /// The plant drives time: lock-step, deterministic, as fast as the processes allow.
    Sim,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RtPolicy {
    /// Run anyway when SCHED_FIFO, mlockall or affinity fail or the kernel is not RT; the
    /// report is stamped "untuned".
    Warn,
    /// Refuse to start in those cases.
    Strict,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    /// The stage's own absolute schedule at its phase offset; reads the newest input.
    Time,
    /// Woken by the upstream stage's iceoryx2 event, or at the latest by its own timer at its
    /// deadline (`phase_us`): then it counts the miss and publishes its safe output.
    Event,
    /// A bounded busy-poll on the upstream sample until the stage's deadline (`phase_us`), for
    /// a stage alone on an isolated core. Refused on a core shared with another process.
    Spin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pipeline {
    /// Control period (µs). 500 = 2 kHz (both papers).
    pub period_us: u64,
    pub clock: ClockMode,
    /// Run length (s) when `--duration` is not given.
    pub duration_s: f64,
    pub rt_policy: RtPolicy,
    /// Default trigger of the estimator, controller and actuator-writer.
    pub trigger: Trigger,
    /// Where run folders go when `--out` is not given.
    pub out_dir: String,
    /// Root of the per-run iceoryx2 folders.
    pub ipc_root: String,
    /// How a process started into a running pipeline (hot-swap, restart) locks its memory.
    pub join_lock: JoinLock,
    /// The loop's actuation delay (µs): sensor sample → command applied to the motor. The
    /// simulated clock applies every command exactly this long after its sample; the stability
    /// check and the friction observer's applied-torque model assume it; a real-time run
    /// measures the true delay and warns when its p99 exceeds this. Default 50 µs: the event
    /// chain's sensor→actuator p99 on a tuned host (~30 µs) plus `plant.drive_latency_us`.
    pub actuation_delay_us: u64,
    /// How the control topics' consumers are woken (both clocks).
    pub event_transport: EventTransport,
}

/// The wake-up mechanism of a control topic's event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EventTransport {
    /// A process-shared semaphore (futex) in shared memory (`SemaphoreShmCountingBitSet`):
    /// fewer system calls per hop (`bench/transport`). Its wait has no timeout, so each
    /// waiting stage runs a deadline thread that notifies it at its deadline.
    #[default]
    Semaphore,
    /// iceoryx2's default: a Unix datagram socket, waited on with `ppoll` and the deadline.
    Socket,
}

/// Memory locking of a process that joins a running pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JoinLock {
    /// `mlockall(… | MCL_ONFAULT)` and the pool touched page by page: many short page faults
    /// instead of one long populating system call while the loop runs.
    #[default]
    OnFault,
    /// One populating `mlockall(MCL_CURRENT | MCL_FUTURE)`, as at the pipeline's start.
    Populate,
}

/// The longest a held (controller) or stale (actuator-writer) command may drive the motor
/// without a fresh input (µs).
pub const MAX_HOLD_US: u64 = 100_000;

/// The default `pipeline.ipc_root`: a runtime directory of the user, never a fixed shared
/// path. `$XDG_RUNTIME_DIR/backdrive` when `XDG_RUNTIME_DIR` names a directory owned by us
/// (and the result fits [`MAX_IPC_ROOT_BYTES`]), else `/run/backdrive` for root, else
/// `/tmp/backdrive-<uid>`. The launcher creates it 0700 and refuses it unless it is a real
/// directory owned by us that no one else can enter (`runfolder::prepare_ipc_root`).
pub fn default_ipc_root() -> String {
    use std::os::unix::fs::MetadataExt;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    if let Some(xdg) = std::env::var_os("XDG_RUNTIME_DIR") {
        let xdg = std::path::PathBuf::from(xdg);
        let ours = std::fs::symlink_metadata(&xdg).is_ok_and(|m| m.is_dir() && m.uid() == uid);
        let root = xdg.join("backdrive").display().to_string();
        if ours && xdg.is_absolute() && root.len() <= MAX_IPC_ROOT_BYTES {
            return root;
        }
    }
    if uid == 0 {
        "/run/backdrive".into()
    } else {
        format!("/tmp/backdrive-{uid}")
    }
}

impl Default for Pipeline {
    fn default() -> Self {
        Pipeline {
            period_us: 500,
            clock: ClockMode::Realtime,
            duration_s: 10.0,
            rt_policy: RtPolicy::Warn,
            trigger: Trigger::Event,
            out_dir: "runs".into(),
            ipc_root: default_ipc_root(),
            join_lock: JoinLock::OnFault,
            actuation_delay_us: 50,
            event_transport: EventTransport::default(),
        }
    }
}

/// Scheduling of one process.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// CPU to pin to.
    pub core: Option<usize>,
    /// SCHED_FIFO priority 1–99; absent = SCHED_OTHER.
    pub priority: Option<i32>,
    /// Offset within the period (µs). Time trigger: the release phase (defaults 0/100/200/300
    /// along the chain). Event and spin triggers: the deadline by which the upstream sample must
    /// have come; past it the stage wakes on its own timer, counts the miss and publishes its
    /// safe output (defaults: estimator 250, controller 300, actuator-writer 350). The plant has
    /// no phase: its deadline is `plant.deadline_us`.
    pub phase_us: Option<u64>,
    /// Overrides `pipeline.trigger` (estimator, controller, actuator-writer only).
    pub trigger: Option<Trigger>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stages {
    pub plant: StageConfig,
    #[serde(rename = "sensor-reader")]
    pub sensor_reader: StageConfig,
    pub estimator: StageConfig,
    pub controller: StageConfig,
    #[serde(rename = "actuator-writer")]
    pub actuator_writer: StageConfig,
    pub recorder: StageConfig,
}

impl Stages {
    pub fn get(&self, id: backdrive_types::StageId) -> &StageConfig {
        use backdrive_types::StageId::*;
        match id {
            Plant => &self.plant,
            SensorReader => &self.sensor_reader,
            Estimator => &self.estimator,
            Controller => &self.controller,
            ActuatorWriter => &self.actuator_writer,
            Recorder => &self.recorder,
        }
    }
}

/// Which joint the loopback plant simulates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlantModel {
    /// Paper 000: torque-controlled motor, harmonic drive N = 100, Torque Encoder.
    #[default]
    JointA,
    /// Paper 001: PWM-driven DC motor, harmonic drive γ = 80, optical torque sensor.
    JointB,
}

/// One piece of an external-torque profile: from `from_s` to `to_s` the torque goes
/// linearly from `start_nm` to `end_nm`, or (`half_sine`) is a half-sine of peak `start_nm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueSegment {
    pub from_s: f64,
    pub to_s: f64,
    pub start_nm: f64,
    #[serde(default)]
    pub end_nm: Option<f64>,
    #[serde(default)]
    pub half_sine: bool,
}

impl TorqueSegment {
    /// The segment's torque at `t_s` (None outside it).
    pub fn at(&self, t_s: f64) -> Option<f64> {
        if !(t_s >= self.from_s && t_s < self.to_s) {
            return None;
        }
        let x = (t_s - self.from_s) / (self.to_s - self.from_s);
        Some(if self.half_sine {
            self.start_nm * (std::f64::consts::PI * x).sin()
        } else {
            let end = self.end_nm.unwrap_or(self.start_nm);
            self.start_nm + (end - self.start_nm) * x
        })
    }
}

/// The loopback plant (defaults from the reading notes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    pub model: PlantModel,
    /// External torque profile on the link/arm (added to `external_torque_nm`).
    pub external_profile: Vec<TorqueSegment>,
    /// Joint B's optical torque sensor: imperfections on (false = the exact inverse of the
    /// paper's calibration line, no noise, drift, hysteresis or bandwidth limit).
    pub optical_sensor_imperfections: bool,
    /// Joint B: add the "PWM and mains" noise to the optical sensor.
    pub optical_sensor_noise: bool,
    /// Initial link angle (rad), at rest in static equilibrium.
    pub initial_link_rad: f64,
    pub friction: bool,
    pub gravity: bool,
    /// Integration substeps per period.
    pub substeps: u32,
    /// Joint stiffness K (Nm/rad); absent = series HD + sensor, 1.246e4.
    pub stiffness_nm_per_rad: Option<f64>,
    /// Cycles without a new command after which the plant's amplifier zeroes the motor.
    pub watchdog_cycles: u32,
    /// Real time: the plant (the drive) applies a command this long after the actuator-writer
    /// wrote it (µs): the drive's own delay, one sample of a 50 kHz current loop.
    pub drive_latency_us: u64,
    /// Real time: a cycle whose command has not reached the plant by `T0 + k·P + deadline_us`
    /// is a plant-observed miss (the oracle); the plant then holds the previous command.
    pub deadline_us: u64,
    /// Constant external torque on the link (Nm), applied from `external_from_s`.
    pub external_torque_nm: f64,
    pub external_from_s: f64,
    /// External torque duration (s); 0 = until the end.
    pub external_for_s: f64,
    /// Shape of the external torque: "constant" over the window, or a "half-sine" puff.
    pub external_shape: ExternalShape,
    /// The Torque Encoder's imperfections (paper 000 II.C–II.E).
    pub torque_encoder: TorqueEncoderConfig,
    /// Test hook: from `encoder_jump_at_s` on, the motor encoder reads `encoder_jump_rad`
    /// (rad, motor side, rounded to whole counts) more than the motor's true angle, as after a
    /// lost or spurious burst of counts. 0 = off. (A Torque Encoder jump is
    /// `torque_encoder.miscount_counts`: 1000 counts = 63 Nm.)
    pub encoder_jump_rad: f64,
    /// When the motor-encoder jump happens (s after the start; simulated seconds in sim).
    pub encoder_jump_at_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExternalShape {
    #[default]
    Constant,
    HalfSine,
}

/// Imperfections of the simulated Torque Encoder, each switchable (all on by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TorqueEncoderConfig {
    /// Seed of the run's random incremental zero and noise.
    pub seed: u64,
    /// The incremental channel powers up at an unknown zero.
    pub random_incremental_zero: bool,
    pub hysteresis: bool,
    /// The incremental channel's installation-direction "wave".
    pub wave: bool,
    /// The reproducible joint-angle-dependent torque offset (II.E).
    pub angle_offset: bool,
    pub noise: bool,
    /// Test hooks: a slow drift of the incremental channel, a constant bias of the absolute
    /// channel, and a one-off miscount of the incremental channel at `miscount_at_s`.
    pub inc_drift_nm_per_s: f64,
    pub abs_bias_nm: f64,
    pub miscount_counts: i64,
    pub miscount_at_s: f64,
}

impl Default for TorqueEncoderConfig {
    fn default() -> Self {
        TorqueEncoderConfig {
            seed: 1,
            random_incremental_zero: true,
            hysteresis: true,
            wave: true,
            angle_offset: true,
            noise: true,
            inc_drift_nm_per_s: 0.0,
            abs_bias_nm: 0.0,
            miscount_counts: 0,
            miscount_at_s: 0.0,
        }
    }
}

impl TorqueEncoderConfig {
    /// All imperfections off.
    pub fn ideal() -> Self {
        TorqueEncoderConfig {
            random_incremental_zero: false,
            hysteresis: false,
            wave: false,
            angle_offset: false,
            noise: false,
            ..Default::default()
        }
    }
}

impl Default for PlantConfig {
    fn default() -> Self {
        PlantConfig {
            model: PlantModel::JointA,
            external_profile: Vec::new(),
            optical_sensor_imperfections: true,
            optical_sensor_noise: false,
            initial_link_rad: 0.0,
            friction: true,
            gravity: true,
            substeps: 20,
            stiffness_nm_per_rad: None,
            watchdog_cycles: 4,
            drive_latency_us: 20,
            deadline_us: 400,
            external_torque_nm: 0.0,
            external_from_s: 0.0,
            external_for_s: 0.0,
            external_shape: ExternalShape::Constant,
            torque_encoder: TorqueEncoderConfig::default(),
            encoder_jump_rad: 0.0,
            encoder_jump_at_s: 0.0,
        }
    }
}

/// Sensor-reader validation limits and conversion constants (paper 000 joint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorConfig {
    pub encoder_counts_per_rev: u32,
    pub te_incremental_resolution_nm: f64,
    pub te_absolute_resolution_nm: f64,
    /// |τ_t| above this is out of range (the Torque Encoder's range is 200 Nm).
    pub max_abs_tau_t_nm: f64,
    /// |θ_m| above this is out of range (rad, motor side).
    pub max_abs_theta_m_rad: f64,
    /// ADC scale of the auxiliary channels (V per count): 16 bit over ±5 V.
    pub adc_volts_per_count: f64,
    /// Plausibility of the motor encoder (rad/s, motor side): a sample whose angle differs from
    /// the last accepted one by more than this × the time between samples is implausible
    /// (`FAULT_RATE`, not valid). Default 2500 rad/s: 4× the highest reachable motor speed of
    /// joint A, its 60 rpm no-load output speed × N = 100 = 628 rad/s (paper 000 Table II); joint
    /// B's no-load speed is 12 V / Ke = 465 rad/s (paper 001 IV.C). 1.25 rad (199 counts of
    /// 1000/rev) per 500 µs cycle.
    pub max_motor_speed_rad_per_s: f64,
    /// Plausibility of each Torque Encoder channel (Nm/s, link side), as for the motor encoder.
    /// The fastest physical change of τ_t = K(θ_m/N − θ_L) (paper 000 eq. 3) is a rigid
    /// collision at full speed: K·ω_m/N = 1.246e4 Nm/rad × 6.28 rad/s = 7.8e4 Nm/s (the
    /// drive train's ringing would need > 100 Nm of amplitude at 800 rad/s to be faster).
    /// Default 1e5 Nm/s = 50 Nm per 500 µs cycle, so a 63 Nm jump (1000 incremental counts) is
    /// refused; a stiffer joint (`plant.stiffness_nm_per_rad`) needs a higher value.
    pub max_torque_rate_nm_per_s: f64,
    /// Consecutive implausible samples of one channel after which the rate fault latches: every
    /// later sample is `FAULT_RATE` until the pipeline is restarted. Fewer are dropped singly
    /// (a spike: the next plausible sample is valid again and is compared with the last
    /// accepted one). Default 3 = 1.5 ms, the controller's `hold_cycles`.
    pub rate_latch_samples: u32,
}

impl Default for SensorConfig {
    fn default() -> Self {
        SensorConfig {
            encoder_counts_per_rev: 1000,
            te_incremental_resolution_nm: 6.3e-2,
            te_absolute_resolution_nm: 3.2e-1,
            max_abs_tau_t_nm: 200.0,
            max_abs_theta_m_rad: 1.0e4,
            adc_volts_per_count: 10.0 / 65536.0,
            max_motor_speed_rad_per_s: 2500.0,
            max_torque_rate_nm_per_s: 1.0e5,
            rate_latch_samples: 3,
        }
    }
}

/// The nominal joint model the estimator and controller use (paper 000 joint A; the plant's
/// true parameters are separate).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointConfig {
    /// Identifies the joint; calibration files made for another joint are refused.
    pub id: String,
    /// Reduction ratio N.
    pub gear_ratio: f64,
    /// Motor-side inertia J_m (kg·m²).
    pub j_m_kgm2: f64,
    /// Link inertia J_L (kg·m²).
    pub j_l_kgm2: f64,
    /// m·g·l_c of the link (Nm) for τ_g = m·g·l_c·sin θ_L.
    pub mgl_nm: f64,
}

impl Default for JointConfig {
    fn default() -> Self {
        JointConfig { id: "joint-a".into(), gear_ratio: 100.0, j_m_kgm2: 2.94e-5, j_l_kgm2: 2.08e-2, mgl_nm: 0.765 }
    }
}

/// Estimator: velocity by encoder difference, Torque Encoder fusion, friction observer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorConfig {
    /// Friction observer, paper 000 eq. (6)–(7).
    pub friction_observer: bool,
    /// Observer gain L (1/s), paper 000 IV.B: 30.
    pub observer_gain_per_s: f64,
    /// Torque Encoder fusion (incremental zero from the absolute channel, drift correction).
    /// Off: the incremental channel alone.
    pub fusion: bool,
    /// Calibrated angle-dependent torque offset map (`backdrive calibrate torque-offset`).
    pub offset_map: Option<String>,
    /// Bounded drift-correction rate (Nm/s).
    pub max_correction_nm_per_s: f64,
    /// Channel disagreement that raises the flag (Nm): the absolute channel's accuracy.
    pub disagreement_nm: f64,
    /// Cycles `TORQUE_DISAGREE` may persist before the joint torque is untrusted: the estimate
    /// is then invalid (`TORQUE_UNTRUSTED`, latched), so the controller's hold-then-safe path
    /// runs. Default 20 = 10 ms at 2 kHz; at most 100 ms.
    pub disagree_cycles: u32,
    /// Fault injection for testing the hot-swap's rollback (never set on a robot).
    pub inject_fault: InjectFault,
    /// Cycles after the start (or after the snapshot, for a new generation) before the fault.
    pub inject_after_cycles: u64,
}

/// A fault an estimator process injects into itself (tests of the hot-swap).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InjectFault {
    #[default]
    None,
    /// `abort()` (a crash).
    Abort,
    /// Publish NaN estimates.
    Nan,
    /// Stop publishing (a hang).
    Silent,
    /// Add 0.05 Nm to τ̂_f (a wrong estimator).
    Offset,
    /// Act as a build with another snapshot layout: expect the next content version, so every
    /// snapshot of this build is refused (a `[swap] bin` of an incompatible build).
    ForeignSnapshot,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            friction_observer: true,
            observer_gain_per_s: 30.0,
            fusion: true,
            offset_map: None,
            max_correction_nm_per_s: 0.5,
            disagreement_nm: 5.0,
            disagree_cycles: 20,
            inject_fault: InjectFault::None,
            inject_after_cycles: 0,
        }
    }
}

/// Controller mode (paper 000).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerMode {
    /// eq. (12): PD on the motor angle + gravity feed-forward + friction compensation.
    Position,
    /// eq. (13): joint-torque feedback + gravity + friction compensation (low impedance).
    Torque,
    /// eq. (4)–(5): everything.
    Full,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields, tag = "kind")]
pub enum Reference {
    /// Constant `value_rad`.
    Constant { value_rad: f64 },
    /// `initial_rad` until `at_s`, then `final_rad`.
    Step { initial_rad: f64, final_rad: f64, at_s: f64 },
    /// Triangle between ±`amplitude_rad` with `period_s`, starting at 0 rising.
    Triangle { amplitude_rad: f64, period_s: f64 },
}

/// Controller: paper 000 eq. (12) without friction compensation (PD on the motor angle plus
/// gravity feed-forward) for this stage of the project.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    pub mode: ControllerMode,
    /// K_p (Nm/rad, motor side).
    pub kp_nm_per_rad: f64,
    /// K_d (Nm·s/rad, motor side).
    pub kd_nms_per_rad: f64,
    /// Motor torque limit (Nm).
    pub tau_m_max_nm: f64,
    /// Gravity feed-forward τ_g/N.
    pub gravity_compensation: bool,
    /// Friction compensation with the observer's τ̂_f (eq. 5).
    pub friction_compensation: bool,
    /// Joint-torque feedback gain K_t (dimensionless, eq. 4); mutually exclusive with
    /// `inertia_ratio`.
    pub torque_feedback_gain: Option<f64>,
    /// Desired J̃_m/J_m: sets K_t = (1/ratio − 1)/N (eq. 10); refused outside the stable range.
    pub inertia_ratio: Option<f64>,
    /// Cycles the controller holds its last output on a stale or invalid estimate before it
    /// drops to a safe zero output.
    pub hold_cycles: u32,
    pub reference: Reference,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            mode: ControllerMode::Position,
            kp_nm_per_rad: 0.12,
            kd_nms_per_rad: 2.0e-3,
            tau_m_max_nm: 1.0,
            gravity_compensation: true,
            friction_compensation: true,
            torque_feedback_gain: None,
            inertia_ratio: None,
            hold_cycles: 3,
            reference: Reference::Step { initial_rad: 0.0, final_rad: std::f64::consts::TAU, at_s: 0.1 },
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActuatorConfig {
    /// Consecutive stale or invalid commands after which the actuator writes zero.
    pub max_stale_cycles: u32,
    /// Motor torque limit enforced at the actuator (Nm).
    pub tau_m_max_nm: f64,
    /// Motor voltage limit enforced at the actuator (V), voltage-driven joints.
    pub e_max_v: f64,
}

impl Default for ActuatorConfig {
    fn default() -> Self {
        ActuatorConfig { max_stale_cycles: 3, tau_m_max_nm: 1.0, e_max_v: 12.0 }
    }
}

/// What the launcher does when the active estimator dies unplanned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Restart it (up to `max_restarts` times); the controller bridges the gap.
    OnFailure,
    /// Stop the pipeline.
    Never,
}

/// Estimator hot-swap: make-before-break with a shadow trial, and restart after a loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwapConfig {
    /// Consecutive agreeing shadow cycles before the controller switches.
    pub shadow_cycles: u32,
    /// Agreement: |τ_m(new estimate) − τ_m(old estimate)| ≤ this (Nm), every shadow cycle.
    pub tolerance_nm: f64,
    /// Changed parameters: the new estimate has settled when that difference varies by at
    /// most `tolerance_nm` over the shadow window and stays within this bound (Nm).
    pub settled_bound_nm: f64,
    /// Whole swap (start, snapshot, shadow, switch) must finish within this (s), else rollback.
    pub timeout_s: f64,
    /// Scheduled swaps, seconds after the start (simulated seconds on the simulated clock).
    pub swap_at_s: Vec<f64>,
    /// `key = value` overrides for the scheduled swaps' new estimator (estimator keys only).
    pub set: Vec<String>,
    /// The binary the scheduled swaps start (default: the launcher's own `backdrive`).
    pub bin: Option<String>,
    /// Unplanned loss of the active estimator.
    pub restart: RestartPolicy,
    pub max_restarts: u32,
}

impl Default for SwapConfig {
    fn default() -> Self {
        SwapConfig {
            shadow_cycles: 200,
            tolerance_nm: 1e-3,
            settled_bound_nm: 1e-2,
            timeout_s: 5.0,
            swap_at_s: Vec::new(),
            set: Vec::new(),
            bin: None,
            restart: RestartPolicy::OnFailure,
            max_restarts: 3,
        }
    }
}

/// Longest `pipeline.ipc_root`: under it go `<run-id>/iox2/<prefix><hash>.event` sockets (73
/// bytes more), and a Unix socket path has 108 bytes.
pub const MAX_IPC_ROOT_BYTES: usize = 32;

/// The keys a hot-swap may change (`--set`): the estimator's own. This is the bound for
/// scheduled swaps (`[swap] set` in `launch.toml`, written by the owner); a request on the
/// control socket is held to the narrower [`client_settable_key`].
pub fn swappable_key(key: &str) -> bool {
    key.starts_with("estimator.") || key.starts_with("stages.estimator.")
}

/// The estimator's test hooks: settable in `launch.toml` (tests use them), never by a client.
pub const TEST_HOOK_KEYS: [&str; 2] = ["estimator.inject_fault", "estimator.inject_after_cycles"];

/// The keys a `backdrive swap --set` on the control socket may change: one plain
/// `estimator.<name>` parameter (lower-case letters, digits, `_`), not its scheduling
/// (`stages.estimator.*`: priority, core) and not the fault-injection [`TEST_HOOK_KEYS`].
pub fn client_settable_key(key: &str) -> bool {
    let Some(name) = key.strip_prefix("estimator.") else {
        return false;
    };
    !name.is_empty()
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
        && !TEST_HOOK_KEYS.contains(&key)
}

/// Applies `key = value` overrides to a `launch.toml` text and validates the result. A value
/// that is not TOML is taken as a string. Only [`swappable_key`]s are accepted.
pub fn with_overrides(text: &str, sets: &[String], file: &str) -> Result<LaunchConfig, ConfigError> {
    let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e: toml_edit::TomlError| ConfigError {
        file: file.into(),
        line: None,
        key: "(document)".into(),
        message: e.to_string(),
    })?;
    for set in sets {
        let bad =
            |key: &str, message: String| ConfigError { file: "--set".into(), line: None, key: key.into(), message };
        let Some((key, value)) = set.split_once('=') else {
            return Err(bad(set, "expected key=value".into()));
        };
        let (key, value) = (key.trim(), value.trim());
        if !swappable_key(key) {
            return Err(bad(key, "a swap may change only estimator.* and stages.estimator.* keys".into()));
        }
        // Numbers, booleans, quoted strings, arrays and tables are TOML; a bare word is a string
        // (`inject_fault=nan` is the word, not the float).
        let toml_like = value.starts_with(|c: char| c.is_ascii_digit() || "+-.\"'[{".contains(c))
            || value == "true"
            || value == "false";
        let v: toml_edit::Value = if toml_like {
            value.parse().map_err(|e| bad(key, format!("`{value}` is not a TOML value: {e}")))?
        } else {
            toml_edit::Value::from(value)
        };
        let parts: Vec<&str> = key.split('.').collect();
        let mut table = doc.as_table_mut();
        for p in &parts[..parts.len() - 1] {
            let item = table.entry(p).or_insert_with(|| {
                let mut t = toml_edit::Table::new();
                t.set_implicit(true);
                toml_edit::Item::Table(t)
            });
            table = item.as_table_mut().ok_or_else(|| bad(key, format!("`{p}` is not a table")))?;
        }
        table.insert(parts[parts.len() - 1], toml_edit::Item::Value(v));
    }
    let out = doc.to_string();
    LaunchConfig::parse(&out, &format!("{file} with --set {}", sets.join(" ")))
}

/// The whole `launch.toml`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LaunchConfig {
    pub pipeline: Pipeline,
    pub stages: Stages,
    pub plant: PlantConfig,
    pub sensor: SensorConfig,
    pub joint: JointConfig,
    pub estimator: EstimatorConfig,
    pub controller: ControllerConfig,
    pub actuator: ActuatorConfig,
    pub joint_b: JointBConfig,
    pub swap: SwapConfig,
    pub supervision: SupervisionConfig,
}

/// The launcher's supervision of the stage processes (heartbeats, see
/// `backdrive_rt::heartbeat`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisionConfig {
    /// Real time: a process whose cycle counter does not advance for this many periods is
    /// declared hung, named, killed and handled as a dead one (the estimator is restarted; any
    /// other stage stops the pipeline with the motor at zero). The same bound applies to an
    /// active estimator whose estimates are invalid while its input is valid. Default 200
    /// (100 ms at 2 kHz): well above this VM's ~10 ms host stalls, and the plant's amplifier
    /// watchdog (`plant.watchdog_cycles`) zeroes the motor long before.
    pub hang_cycles: u32,
    /// Simulated clock: a run in which no process advances for this long (wall-clock seconds)
    /// is stuck; the launcher names the stalled process, kills it and ends the run (exit 1).
    pub sim_progress_timeout_s: f64,
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        SupervisionConfig { hang_cycles: 200, sim_progress_timeout_s: 10.0 }
    }
}

/// Paper 001 compensation conditions (IV.C).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Condition {
    /// (a) no compensation.
    A,
    /// (b) feed-forward kinetic friction.
    B,
    /// (c) disturbance observer with the external-torque estimator.
    C,
    /// (d) feed-forward + disturbance observer.
    #[default]
    D,
}

/// Paper 001 joint: the 2-DOF servo, the feed-forward friction model and the disturbance
/// observer (values of IV.C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointBConfig {
    pub condition: Condition,
    pub r_ohm: f64,
    pub kt_nm_per_a: f64,
    /// Nominal total inertia Jn (motor side).
    pub jn_kgm2: f64,
    pub gamma: f64,
    pub omega_n_rad_s: f64,
    pub omega_n_ref_rad_s: f64,
    pub zeta: f64,
    pub alpha: f64,
    pub e_max_v: f64,
    /// DOB low-pass ω_L1 = ω_L2 (rad/s).
    pub omega_l_rad_s: f64,
    /// Feed-forward model file (`backdrive identify friction`); absent = the plant's exact values.
    pub friction_model: Option<String>,
    /// Torque-sensor calibration file (`backdrive calibrate torque-sensor`); absent = eq. (11).
    pub torque_calibration: Option<String>,
    /// Arm step reference: `step_deg` at `step_at_s`.
    pub step_deg: f64,
    pub step_at_s: f64,
    /// Friction identification (paper 001 IV.A): the controller drives an open-loop duty
    /// sweep instead of the servo.
    pub identify: Option<IdentifyConfig>,
}

/// The duty sweep of paper 001 IV.A: raised `stall_step_pct` per dwell while stalled and
/// `move_step_pct` once moving, up to `max_duty_pct`, then down at the same rate, in both
/// directions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifyConfig {
    /// Time per duty step (s). The paper recorded 1000 samples every 2 ms (2 s) per step;
    /// the default 0.1 s (two mechanical time constants) keeps a full sweep near 2 min.
    pub dwell_s: f64,
    pub max_duty_pct: f64,
    pub stall_step_pct: f64,
    pub move_step_pct: f64,
    /// |ω| (motor rad/s) above which the motor counts as moving.
    pub moving_rad_s: f64,
}

impl Default for IdentifyConfig {
    fn default() -> Self {
        IdentifyConfig { dwell_s: 0.1, max_duty_pct: 64.0, stall_step_pct: 1.0, move_step_pct: 0.2, moving_rad_s: 5.0 }
    }
}

impl Default for JointBConfig {
    fn default() -> Self {
        JointBConfig {
            condition: Condition::D,
            r_ohm: 2.36,
            kt_nm_per_a: 2.58e-2,
            jn_kgm2: 1.27e-5,
            gamma: 80.0,
            omega_n_rad_s: 4.5,
            omega_n_ref_rad_s: 50.0,
            zeta: 1.2,
            alpha: 0.6,
            e_max_v: 12.0,
            omega_l_rad_s: 600.0,
            friction_model: None,
            torque_calibration: None,
            step_deg: 5.0,
            step_at_s: 0.5,
            identify: None,
        }
    }
}

/// A check of the files a configuration names (the estimator's offset map, joint B's
/// calibration and friction model), run by [`LaunchConfig::validate`] once the configuration
/// itself is valid. Each violation names the key of the file; its message names the file, the
/// line and the bound. Registered by the launcher ([`set_file_check`]): the loaders live in the
/// stage crates, which depend on this one.
pub type FileCheck = fn(&LaunchConfig) -> Vec<Violation>;

static FILE_CHECK: std::sync::OnceLock<FileCheck> = std::sync::OnceLock::new();

/// Registers the [`FileCheck`] (once per process; later calls are ignored).
pub fn set_file_check(check: FileCheck) {
    let _ = FILE_CHECK.set(check);
}

/// A range/consistency violation found by [`LaunchConfig::validate`], before line lookup.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    pub key: String,
    pub message: String,
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].bytes().filter(|&b| b == b'\n').count() + 1
}

/// Finds the line of a dotted key path (`stages.plant.core`) in the document, or of its
/// deepest existing parent.
pub fn line_of_key(text: &str, key: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text.to_string()).ok()?;
    let mut item: &toml_edit::Item = doc.as_item();
    let mut best: Option<usize> = None;
    for part in key.split('.') {
        let table = item.as_table_like()?;
        let (k, v) = table.get_key_value(part)?;
        if let Some(span) = k.span().or_else(|| v.span()) {
            best = Some(line_of(text, span.start));
        }
        item = v;
    }
    best
}

impl LaunchConfig {
    /// Parses and validates `text` (named `file` in messages).
    pub fn parse(text: &str, file: &str) -> Result<LaunchConfig, ConfigError> {
        let de = toml::Deserializer::new(text);
        let cfg: LaunchConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| line_of(text, s.start));
            let message = inner.message().to_string();
            // serde_path_to_error's path already ends in the offending key.
            let key = match path.as_str() {
                "." | "" => match message.strip_prefix("unknown field `") {
                    Some(rest) => rest.split('`').next().unwrap_or("").to_string(),
                    None => "(document)".to_string(),
                },
                p => p.to_string(),
            };
            ConfigError { file: file.into(), line, key, message }
        })?;
        if let Some(v) = cfg.validate().into_iter().next() {
            return Err(ConfigError {
                file: file.into(),
                line: line_of_key(text, &v.key),
                key: v.key,
                message: v.message,
            });
        }
        Ok(cfg)
    }

    /// Reads and validates a file.
    pub fn load(path: &std::path::Path) -> Result<LaunchConfig, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: file.clone(),
            line: None,
            key: "(file)".into(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &file)
    }

    pub fn period_ns(&self) -> u64 {
        self.pipeline.period_us * 1000
    }

    /// A stage's phase offset (µs): the configured one or the stage's default. For a time-
    /// triggered stage its release phase; for an event- or spin-triggered one its deadline; for
    /// the plant `plant.deadline_us`.
    pub fn phase_us_of(&self, id: backdrive_types::StageId) -> u64 {
        use backdrive_types::StageId::*;
        if id == Plant {
            return self.plant.deadline_us;
        }
        let time = self.trigger_of(id) == Trigger::Time;
        self.stages.get(id).phase_us.unwrap_or(match (id, time) {
            (SensorReader | Recorder | Plant, _) => 0,
            (Estimator, true) => 100,
            (Controller, true) => 200,
            (ActuatorWriter, true) => 300,
            (Estimator, false) => 250,
            (Controller, false) => 300,
            (ActuatorWriter, false) => 350,
        })
    }

    /// The event transport the control topics use in this run. On the simulated clock the
    /// lock-step waits are `timed_wait`s for supervision; on a semaphore iceoryx2 implements
    /// that by yielding, then sleeping in 100 µs steps, which makes the lock-step hops about
    /// five times faster than the socket's (a simulation is a batch job: it may use the CPUs).
    pub fn event_transport(&self) -> EventTransport {
        self.pipeline.event_transport
    }

    /// The modelled actuation delay (s): `pipeline.actuation_delay_us`.
    pub fn actuation_delay_s(&self) -> f64 {
        self.pipeline.actuation_delay_us as f64 * 1e-6
    }

    /// The trigger a stage actually runs with (the plant and sensor-reader are always
    /// time-triggered in real time; everything is event-driven on the simulated clock).
    pub fn trigger_of(&self, id: backdrive_types::StageId) -> Trigger {
        use backdrive_types::StageId::*;
        if self.pipeline.clock == ClockMode::Sim {
            return Trigger::Event;
        }
        match id {
            Plant | SensorReader => Trigger::Time,
            Recorder => Trigger::Event,
            _ => self.stages.get(id).trigger.unwrap_or(self.pipeline.trigger),
        }
    }

    /// Range and consistency checks. Returns every violation, in document order of checks.
    pub fn validate(&self) -> Vec<Violation> {
        use backdrive_types::StageId;
        let mut v = Vec::new();
        let mut bad = |key: &str, message: String| v.push(Violation { key: key.into(), message });
        let p = &self.pipeline;
        if !(100..=100_000).contains(&p.period_us) {
            bad("pipeline.period_us", format!("{} is out of range (100..=100000 µs)", p.period_us));
        }
        if !(p.duration_s.is_finite() && p.duration_s > 0.0 && p.duration_s <= 86_400.0) {
            bad("pipeline.duration_s", format!("{} is out of range (0 < duration ≤ 86400 s)", p.duration_s));
        }
        let sv = &self.supervision;
        if !(10..=20_000).contains(&sv.hang_cycles) {
            bad("supervision.hang_cycles", format!("{} is out of range (10..=20000 periods)", sv.hang_cycles));
        }
        if !(sv.sim_progress_timeout_s.is_finite() && (0.5..=3600.0).contains(&sv.sim_progress_timeout_s)) {
            bad(
                "supervision.sim_progress_timeout_s",
                format!("{} is out of range (0.5..=3600 s)", sv.sim_progress_timeout_s),
            );
        }
        let ncpu = core_affinity::get_core_ids().map(|c| c.len()).unwrap_or(1);
        for id in StageId::ALL {
            let s = self.stages.get(id);
            let base = format!("stages.{}", id.name());
            if let Some(c) = s.core {
                if c >= ncpu {
                    bad(
                        &format!("{base}.core"),
                        format!("core {c} does not exist (this host has {ncpu} CPUs: 0..={})", ncpu - 1),
                    );
                }
            }
            if let Some(pr) = s.priority {
                if !(1..=99).contains(&pr) {
                    bad(&format!("{base}.priority"), format!("{pr} is out of range (SCHED_FIFO 1..=99)"));
                }
            }
            let phase = self.phase_us_of(id);
            if phase >= p.period_us {
                bad(&format!("{base}.phase_us"), format!("{phase} must be below the period ({} µs)", p.period_us));
            }
            if id == StageId::Plant && s.phase_us.is_some() {
                bad(
                    &format!("{base}.phase_us"),
                    "the plant has no phase: it applies each command when it is written (plus \
                     plant.drive_latency_us); its miss deadline is plant.deadline_us"
                        .into(),
                );
            }
            if s.trigger.is_some() && matches!(id, StageId::Plant | StageId::SensorReader | StageId::Recorder) {
                bad(
                    &format!("{base}.trigger"),
                    "only the estimator, controller and actuator-writer have a trigger".into(),
                );
            }
        }
        // Phases (time trigger) and deadlines (event, spin) follow the pipeline, before the
        // plant's deadline.
        let order = [StageId::SensorReader, StageId::Estimator, StageId::Controller, StageId::ActuatorWriter];
        let mut prev = self.phase_us_of(StageId::SensorReader);
        if self.pipeline.clock == ClockMode::Realtime {
            for id in order[1..].iter().copied().chain([StageId::Plant]) {
                let phase = self.phase_us_of(id);
                if phase <= prev {
                    let key = if id == StageId::Plant {
                        "plant.deadline_us".to_string()
                    } else {
                        format!("stages.{}.phase_us", id.name())
                    };
                    bad(&key, format!("{phase} must be after the upstream stage's phase or deadline ({prev} µs)"));
                }
                prev = phase;
            }
        }
        // A spinning stage owns its core: it must be pinned, and alone there.
        if self.pipeline.clock == ClockMode::Realtime {
            for id in [StageId::Estimator, StageId::Controller, StageId::ActuatorWriter] {
                if self.trigger_of(id) != Trigger::Spin {
                    continue;
                }
                let key = if self.stages.get(id).trigger.is_some() {
                    format!("stages.{}.trigger", id.name())
                } else {
                    "pipeline.trigger".to_string()
                };
                match self.stages.get(id).core {
                    None => bad(
                        &key,
                        format!("\"spin\" needs stages.{}.core: a busy-polling stage must own a core", id.name()),
                    ),
                    Some(c) => {
                        if let Some(other) =
                            StageId::ALL.into_iter().find(|&o| o != id && self.stages.get(o).core == Some(c))
                        {
                            bad(
                                &key,
                                format!(
                                    "\"spin\" busy-polls core {c}, which stages.{}.core shares: a spinning \
                                     stage must be alone on an isolated core",
                                    other.name()
                                ),
                            );
                        }
                    }
                }
            }
        }
        let pl = &self.plant;
        if p.actuation_delay_us >= p.period_us {
            bad(
                "pipeline.actuation_delay_us",
                format!("{} must be below the period ({} µs)", p.actuation_delay_us, p.period_us),
            );
        }
        if pl.deadline_us == 0 || pl.deadline_us + pl.drive_latency_us > p.period_us {
            bad(
                "plant.deadline_us",
                format!(
                    "{}: the deadline plus plant.drive_latency_us ({} µs) must be within the period ({} µs)",
                    pl.deadline_us, pl.drive_latency_us, p.period_us
                ),
            );
        }
        if !(1..=1000).contains(&pl.substeps) {
            bad("plant.substeps", format!("{} is out of range (1..=1000)", pl.substeps));
        }
        if let Some(k) = pl.stiffness_nm_per_rad {
            if !(k.is_finite() && k > 0.0) {
                bad("plant.stiffness_nm_per_rad", format!("{k} must be positive"));
            }
        }
        if pl.watchdog_cycles == 0 {
            bad("plant.watchdog_cycles", "must be at least 1".into());
        }
        let c = &self.controller;
        for (key, val) in
            [("controller.kp_nm_per_rad", c.kp_nm_per_rad), ("controller.kd_nms_per_rad", c.kd_nms_per_rad)]
        {
            if !(val.is_finite() && val >= 0.0) {
                bad(key, format!("{val} must be finite and non-negative"));
            }
        }
        if !(c.tau_m_max_nm.is_finite() && c.tau_m_max_nm > 0.0) {
            bad("controller.tau_m_max_nm", format!("{} must be positive", c.tau_m_max_nm));
        }
        let j = &self.joint;
        if !(j.gear_ratio.is_finite() && j.gear_ratio >= 1.0) {
            bad("joint.gear_ratio", format!("{} must be at least 1", j.gear_ratio));
        }
        for (key, val) in [("joint.j_m_kgm2", j.j_m_kgm2), ("joint.j_l_kgm2", j.j_l_kgm2)] {
            if !(val.is_finite() && val > 0.0) {
                bad(key, format!("{val} must be positive"));
            }
        }
        if c.torque_feedback_gain.is_some() && c.inertia_ratio.is_some() {
            bad("controller.inertia_ratio", "set either torque_feedback_gain or inertia_ratio, not both".into());
        }
        if let Some(r) = c.inertia_ratio {
            if !(r.is_finite() && r > 0.0 && r <= 1.0) {
                bad("controller.inertia_ratio", format!("{r} must be in (0, 1]"));
            }
        }
        if let Some(kt) = c.torque_feedback_gain {
            if !(kt.is_finite() && kt >= 0.0) {
                bad("controller.torque_feedback_gain", format!("{kt} must be finite and non-negative"));
            }
        }
        let e = &self.estimator;
        let ts = p.period_us as f64 * 1e-6;
        if !(e.observer_gain_per_s.is_finite() && e.observer_gain_per_s > 0.0 && e.observer_gain_per_s * ts < 2.0) {
            bad(
                "estimator.observer_gain_per_s",
                format!(
                    "{} must be positive and below 2/Ts = {:.0} 1/s (forward-Euler stability)",
                    e.observer_gain_per_s,
                    2.0 / ts
                ),
            );
        }
        if let Reference::Triangle { period_s, .. } = c.reference {
            if !(period_s.is_finite() && period_s > 0.0) {
                bad("controller.reference.period_s", format!("{period_s} must be positive"));
            }
        }
        if !(self.actuator.tau_m_max_nm.is_finite() && self.actuator.tau_m_max_nm > 0.0) {
            bad("actuator.tau_m_max_nm", format!("{} must be positive", self.actuator.tau_m_max_nm));
        }
        if p.ipc_root.len() > MAX_IPC_ROOT_BYTES {
            bad(
                "pipeline.ipc_root",
                format!(
                    "`{}` is {} bytes; iceoryx2's event sockets live under it and a Unix socket path must fit \
                     108 bytes: use at most {MAX_IPC_ROOT_BYTES}",
                    p.ipc_root,
                    p.ipc_root.len()
                ),
            );
        }
        // Values that would otherwise pass into the loop and break it there (a NaN limit
        // switches a range check off, a negative clamp bound panics, a huge hold count holds a
        // command forever).
        let finite_pos = [
            ("sensor.te_incremental_resolution_nm", self.sensor.te_incremental_resolution_nm),
            ("sensor.te_absolute_resolution_nm", self.sensor.te_absolute_resolution_nm),
            ("sensor.adc_volts_per_count", self.sensor.adc_volts_per_count),
            ("sensor.max_abs_tau_t_nm", self.sensor.max_abs_tau_t_nm),
            ("sensor.max_abs_theta_m_rad", self.sensor.max_abs_theta_m_rad),
            ("sensor.max_motor_speed_rad_per_s", self.sensor.max_motor_speed_rad_per_s),
            ("sensor.max_torque_rate_nm_per_s", self.sensor.max_torque_rate_nm_per_s),
            ("actuator.e_max_v", self.actuator.e_max_v),
            ("estimator.disagreement_nm", self.estimator.disagreement_nm),
            ("joint_b.r_ohm", self.joint_b.r_ohm),
            ("joint_b.kt_nm_per_a", self.joint_b.kt_nm_per_a),
            ("joint_b.jn_kgm2", self.joint_b.jn_kgm2),
            ("joint_b.gamma", self.joint_b.gamma),
            ("joint_b.omega_n_rad_s", self.joint_b.omega_n_rad_s),
            ("joint_b.omega_n_ref_rad_s", self.joint_b.omega_n_ref_rad_s),
            ("joint_b.zeta", self.joint_b.zeta),
            ("joint_b.alpha", self.joint_b.alpha),
            ("joint_b.e_max_v", self.joint_b.e_max_v),
            ("joint_b.omega_l_rad_s", self.joint_b.omega_l_rad_s),
        ];
        for (key, x) in finite_pos {
            if !(x.is_finite() && x > 0.0) {
                bad(key, format!("{x} must be finite and positive"));
            }
        }
        let finite_nonneg = [
            ("estimator.max_correction_nm_per_s", self.estimator.max_correction_nm_per_s),
            ("joint.mgl_nm", self.joint.mgl_nm),
            ("joint_b.step_at_s", self.joint_b.step_at_s),
            ("plant.external_from_s", pl.external_from_s),
            ("plant.external_for_s", pl.external_for_s),
            ("plant.encoder_jump_at_s", pl.encoder_jump_at_s),
        ];
        for (key, x) in finite_nonneg {
            if !(x.is_finite() && x >= 0.0) {
                bad(key, format!("{x} must be finite and non-negative"));
            }
        }
        let finite = [
            ("joint_b.step_deg", self.joint_b.step_deg),
            ("plant.external_torque_nm", pl.external_torque_nm),
            ("plant.initial_link_rad", pl.initial_link_rad),
            ("plant.encoder_jump_rad", pl.encoder_jump_rad),
        ];
        for (key, x) in finite {
            if !x.is_finite() {
                bad(key, format!("{x} must be finite"));
            }
        }
        if self.sensor.encoder_counts_per_rev == 0 {
            bad("sensor.encoder_counts_per_rev", "must be at least 1".into());
        }
        let reference_ok = match c.reference {
            Reference::Constant { value_rad } => value_rad.is_finite(),
            Reference::Step { initial_rad, final_rad, at_s } => {
                initial_rad.is_finite() && final_rad.is_finite() && at_s.is_finite()
            }
            Reference::Triangle { amplitude_rad, .. } => amplitude_rad.is_finite(),
        };
        if !reference_ok {
            bad("controller.reference", format!("{:?}: every value must be finite", c.reference));
        }
        if self.sensor.rate_latch_samples == 0 {
            bad("sensor.rate_latch_samples", "must be at least 1".into());
        }
        // A held or stale command may drive the motor at most this long without a fresh input;
        // an implausible sensor value or an untrusted torque may not be ridden out longer.
        for (key, n, what) in [
            ("controller.hold_cycles", c.hold_cycles, "hold the last command"),
            ("actuator.max_stale_cycles", self.actuator.max_stale_cycles, "hold the last command"),
            ("sensor.rate_latch_samples", self.sensor.rate_latch_samples, "ride out implausible samples"),
            ("estimator.disagree_cycles", self.estimator.disagree_cycles, "use a disagreeing joint torque"),
        ] {
            if n as u64 * p.period_us > MAX_HOLD_US {
                bad(
                    key,
                    format!(
                        "{n} cycles of {} µs {what} for {} ms without a fresh, valid input: at most {} ms",
                        p.period_us,
                        n as u64 * p.period_us / 1000,
                        MAX_HOLD_US / 1000
                    ),
                );
            }
        }
        let sw = &self.swap;
        if !(1..=1_000_000).contains(&sw.shadow_cycles) {
            bad("swap.shadow_cycles", format!("{} is out of range (1..=1000000)", sw.shadow_cycles));
        }
        for (key, x) in [("swap.tolerance_nm", sw.tolerance_nm), ("swap.settled_bound_nm", sw.settled_bound_nm)] {
            if !(x.is_finite() && x > 0.0) {
                bad(key, format!("{x} must be positive"));
            }
        }
        let shadow_s = sw.shadow_cycles as f64 * ts;
        if !(sw.timeout_s.is_finite() && sw.timeout_s > shadow_s && sw.timeout_s <= 600.0) {
            bad(
                "swap.timeout_s",
                format!("{} must exceed the shadow window ({shadow_s} s) and be ≤ 600 s", sw.timeout_s),
            );
        }
        let mut prev = 0.0;
        for t in &sw.swap_at_s {
            if !(t.is_finite() && *t > prev) {
                bad("swap.swap_at_s", format!("{t}: the times must be increasing and after 0"));
                break;
            }
            prev = *t;
        }
        for set in &sw.set {
            match set.split_once('=') {
                Some((k, _)) if swappable_key(k.trim()) => {}
                _ => bad("swap.set", format!("`{set}`: expected `estimator.<key> = <value>`")),
            }
        }
        // Then the one table every numeric key is checked against (the specific messages
        // above come first).
        match toml::Value::try_from(self) {
            Ok(doc) => v.extend(crate::ranges::check(&doc)),
            Err(e) => v.push(Violation { key: "(document)".into(), message: format!("cannot be checked: {e}") }),
        }
        // The files the configuration names (calibrations, models), if the program checks them.
        if v.is_empty() {
            if let Some(check) = FILE_CHECK.get() {
                v.extend(check(self));
            }
        }
        v
    }

    /// Serialises the effective configuration (what every child process reads).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use backdrive_types::StageId;

    fn err(text: &str) -> ConfigError {
        LaunchConfig::parse(text, "launch.toml").unwrap_err()
    }

    #[test]
    fn empty_file_gives_the_defaults() {
        let c = LaunchConfig::parse("", "launch.toml").unwrap();
        assert_eq!(c.period_ns(), 500_000);
        assert_eq!(c, LaunchConfig::default());
    }

    /// Every section present but empty: each omitted key still gets its `Default` value (the
    /// struct-level `#[serde(default)]`).
    #[test]
    fn empty_sections_give_the_defaults() {
        let text = "[pipeline]\n[stages.plant]\n[stages.sensor-reader]\n[stages.estimator]\n\
                    [stages.controller]\n[stages.actuator-writer]\n[stages.recorder]\n[plant]\n\
                    [plant.torque_encoder]\n[sensor]\n[joint]\n[estimator]\n[controller]\n[actuator]\n\
                    [joint_b]\n[joint_b.identify]\n[swap]\n[supervision]\n";
        let c = LaunchConfig::parse(text, "launch.toml").unwrap();
        let want = LaunchConfig {
            joint_b: JointBConfig { identify: Some(IdentifyConfig::default()), ..Default::default() },
            ..Default::default()
        };
        assert_eq!(c, want);
        let id = c.joint_b.identify.unwrap();
        assert_eq!((id.dwell_s, id.max_duty_pct, id.moving_rad_s), (0.1, 64.0, 5.0));
        assert_eq!((c.plant.substeps, c.plant.deadline_us, c.sensor.rate_latch_samples), (20, 400, 3));
        assert!(c.plant.torque_encoder.noise && c.estimator.fusion && c.controller.gravity_compensation);
    }

    #[test]
    fn shipped_launch_toml_is_valid() {
        let text = include_str!("../../../launch.toml");
        LaunchConfig::parse(text, "launch.toml").unwrap();
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let e = err("[pipeline]\nperiod_us = 500\n\n[stages.plant]\ncore = 0\nbogus = 3\n");
        assert_eq!(e.key, "stages.plant.bogus", "{e}");
        assert_eq!(e.line, Some(6), "{e}");
    }

    #[test]
    fn wrong_type_is_named_with_its_line() {
        let e = err("[pipeline]\nperiod_us = \"fast\"\n");
        assert_eq!(e.key, "pipeline.period_us", "{e}");
        assert_eq!(e.line, Some(2), "{e}");
    }

    #[test]
    fn period_out_of_range() {
        let e = err("[pipeline]\n\nperiod_us = 5\n");
        assert_eq!(e.key, "pipeline.period_us");
        assert_eq!(e.line, Some(3));
        assert!(e.message.contains("out of range"));
    }

    #[test]
    fn core_that_does_not_exist() {
        let e = err("[stages.estimator]\ncore = 4096\n");
        assert_eq!(e.key, "stages.estimator.core");
        assert_eq!(e.line, Some(2));
        assert!(e.message.contains("does not exist"), "{e}");
    }

    #[test]
    fn unknown_stage_is_refused() {
        let e = err("[stages.planner]\ncore = 0\n");
        assert_eq!(e.key, "stages.planner", "{e}");
    }

    #[test]
    fn phases_must_follow_the_pipeline() {
        let e = err("[stages.estimator]\nphase_us = 100\n[stages.controller]\nphase_us = 50\n");
        assert_eq!(e.key, "stages.controller.phase_us", "{e}");
        assert_eq!(e.line, Some(4));
    }

    #[test]
    fn the_plant_has_a_deadline_not_a_phase() {
        let e = err("[stages.plant]\ncore = 0\nphase_us = 400\n");
        assert_eq!(e.key, "stages.plant.phase_us", "{e}");
        assert_eq!(e.line, Some(3));
        assert!(e.message.contains("plant.deadline_us"), "{e}");
        let e = err("[plant]\ndeadline_us = 490\ndrive_latency_us = 20\n");
        assert_eq!(e.key, "plant.deadline_us", "{e}");
        let e = err("[stages.actuator-writer]\nphase_us = 420\n");
        assert_eq!(e.key, "plant.deadline_us", "{e}");
        let e = err("[pipeline]\nactuation_delay_us = 500\n");
        assert_eq!(e.key, "pipeline.actuation_delay_us", "{e}");
    }

    #[test]
    fn the_default_chain_is_event_triggered_with_deadlines() {
        let c = LaunchConfig::default();
        for (id, deadline) in [(StageId::Estimator, 250), (StageId::Controller, 300), (StageId::ActuatorWriter, 350)] {
            assert_eq!(c.trigger_of(id), Trigger::Event);
            assert_eq!(c.phase_us_of(id), deadline);
        }
        assert_eq!(c.trigger_of(StageId::SensorReader), Trigger::Time);
        assert_eq!(c.phase_us_of(StageId::Plant), 400);
        let t = LaunchConfig::parse("[pipeline]\ntrigger = \"time\"\n", "x").unwrap();
        assert_eq!(t.phase_us_of(StageId::Controller), 200);
    }

    #[test]
    fn spin_is_refused_on_a_shared_core() {
        let e = err("[stages.controller]\ncore = 0\ntrigger = \"spin\"\n[stages.plant]\ncore = 0\n");
        assert_eq!(e.key, "stages.controller.trigger", "{e}");
        assert_eq!(e.line, Some(3));
        assert!(e.message.contains("stages.plant.core"), "{e}");
        let e = err("[stages.controller]\ntrigger = \"spin\"\n");
        assert_eq!(e.key, "stages.controller.trigger", "{e}");
        assert!(e.message.contains("stages.controller.core"), "{e}");
        // Alone on its core: accepted.
        LaunchConfig::parse("[stages.controller]\ncore = 0\ntrigger = \"spin\"\n", "x").unwrap();
    }

    /// Values the loop cannot survive are refused at start, each naming its key and line.
    #[test]
    fn values_that_would_break_the_loop_are_refused() {
        for (text, key) in [
            ("[actuator]\ne_max_v = -1.0\n", "actuator.e_max_v"),
            ("[actuator]\ne_max_v = nan\n", "actuator.e_max_v"),
            ("[estimator]\nmax_correction_nm_per_s = -0.5\n", "estimator.max_correction_nm_per_s"),
            ("[controller]\nhold_cycles = 4294967295\n", "controller.hold_cycles"),
            ("[actuator]\nmax_stale_cycles = 4294967295\n", "actuator.max_stale_cycles"),
            ("[sensor]\nencoder_counts_per_rev = 0\n", "sensor.encoder_counts_per_rev"),
            ("[sensor]\nmax_abs_tau_t_nm = nan\n", "sensor.max_abs_tau_t_nm"),
            ("[joint]\nmgl_nm = nan\n", "joint.mgl_nm"),
            ("[joint_b]\nr_ohm = 0.0\n", "joint_b.r_ohm"),
            ("[controller.reference]\nkind = \"constant\"\nvalue_rad = inf\n", "controller.reference"),
            ("[sensor]\nmax_motor_speed_rad_per_s = 0.0\n", "sensor.max_motor_speed_rad_per_s"),
            ("[sensor]\nmax_torque_rate_nm_per_s = inf\n", "sensor.max_torque_rate_nm_per_s"),
            ("[sensor]\nmax_torque_rate_nm_per_s = -1.0\n", "sensor.max_torque_rate_nm_per_s"),
            ("[sensor]\nrate_latch_samples = 0\n", "sensor.rate_latch_samples"),
            ("[sensor]\nrate_latch_samples = 201\n", "sensor.rate_latch_samples"),
            ("[estimator]\ndisagree_cycles = 201\n", "estimator.disagree_cycles"),
            ("[plant]\nencoder_jump_rad = nan\n", "plant.encoder_jump_rad"),
            ("[plant]\nencoder_jump_at_s = -1.0\n", "plant.encoder_jump_at_s"),
        ] {
            let e = err(text);
            assert_eq!(e.key, key, "{text}: {e}");
            assert!(e.line.is_some(), "{text}: {e}");
        }
        // 100 ms of hold is the limit: 200 cycles at 500 µs pass, 201 do not.
        LaunchConfig::parse("[controller]\nhold_cycles = 200\n", "x").unwrap();
        assert_eq!(err("[controller]\nhold_cycles = 201\n").key, "controller.hold_cycles");
    }

    #[test]
    fn swap_overrides_change_estimator_keys_only() {
        let c = with_overrides(
            "[estimator]\nobserver_gain_per_s = 30.0\n",
            &["estimator.observer_gain_per_s=60".into()],
            "x",
        )
        .unwrap();
        assert_eq!(c.estimator.observer_gain_per_s, 60.0);
        let c = with_overrides("", &["estimator.inject_fault = abort".into()], "x").unwrap();
        assert_eq!(c.estimator.inject_fault, InjectFault::Abort);
        let c = with_overrides("", &["estimator.inject_fault=nan".into()], "x").unwrap();
        assert_eq!(c.estimator.inject_fault, InjectFault::Nan);
        let e = with_overrides("", &["pipeline.period_us=250".into()], "x").unwrap_err();
        assert_eq!(e.key, "pipeline.period_us");
        assert!(e.message.contains("only estimator"), "{e}");
        let e = with_overrides("", &["estimator.observer_gain_per_s=9000".into()], "x").unwrap_err();
        assert_eq!(e.key, "estimator.observer_gain_per_s", "{e}");
        let e = with_overrides("", &["estimator.bogus=1".into()], "x").unwrap_err();
        assert_eq!(e.key, "estimator.bogus", "{e}");
    }

    #[test]
    fn clients_may_set_plain_estimator_parameters_only() {
        assert!(client_settable_key("estimator.observer_gain_per_s"));
        assert!(client_settable_key("estimator.offset_map"));
        for k in [
            "estimator.inject_fault",
            "estimator.inject_after_cycles",
            "stages.estimator.priority",
            "stages.estimator.core",
            "pipeline.period_us",
            "estimator.",
            "estimator",
            "estimator.x.y",
            "estimator.\"inject_fault\"",
        ] {
            assert!(!client_settable_key(k), "{k} must be refused for a client");
        }
        // the owner's launch.toml keeps the wider set (tests use the hooks)
        assert!(swappable_key("estimator.inject_fault") && swappable_key("stages.estimator.priority"));
    }

    #[test]
    fn the_default_ipc_root_is_per_user() {
        let r = default_ipc_root();
        assert!(r.len() <= MAX_IPC_ROOT_BYTES, "{r}");
        assert_ne!(r, "/tmp/backdrive");
        // SAFETY: no preconditions.
        let uid = unsafe { libc::geteuid() };
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            let want = if uid == 0 { "/run/backdrive".to_string() } else { format!("/tmp/backdrive-{uid}") };
            assert_eq!(r, want);
        }
    }

    #[test]
    fn scheduled_swaps_must_fall_inside_the_run() {
        let e = err("[pipeline]\nduration_s = 2.0\n[swap]\nswap_at_s = [1.0, 0.5]\n");
        assert_eq!(e.key, "swap.swap_at_s");
        assert_eq!(e.line, Some(4));
    }

    #[test]
    fn effective_config_round_trips() {
        let mut c = LaunchConfig::default();
        c.pipeline.clock = ClockMode::Sim;
        let back = LaunchConfig::parse(&c.to_toml(), "x").unwrap();
        assert_eq!(back, c);
    }
}
