//! `launch.toml`: the static, validated configuration of a pipeline run.
//!
//! Parsing rejects unknown keys and wrong types; [`LaunchConfig::validate`] checks ranges and
//! cross-field rules. Every error names the key (`stages.plant.core`) and the line it is on.
//!
//! One module per concern: pipeline and stages, plant, sensor and estimator, controller and
//! actuator, joint B, swap and supervision; parsing and overrides, the typed errors, validation
//! and the [`ranges`] table of the numeric keys. Every item is re-exported at the crate root
//! (`backdrive_config` re-exports this crate).

mod controller;
mod error;
mod hardware;
mod input_file;
mod joint_b;
pub mod keys;
mod parse;
mod pipeline;
mod plant;
pub mod plausible;
pub mod ranges;
mod sensor;
mod swap;
mod validate;

pub use controller::{ActuatorConfig, ControllerConfig, ControllerMode, Reference};
pub use error::{ConfigError, Violation};
pub use hardware::{
    Backend, EthercatConfig, HardwareConfig, JointTorqueChannel, SimFault, SimFaultKind, DEFAULT_PRODUCT_CODE,
    DEFAULT_VENDOR_ID,
};
pub use input_file::{open_regular, read_regular, read_regular_at_most, InputFileError, MAX_INPUT_FILE_BYTES};
pub use joint_b::{Condition, IdentifyConfig, JointBConfig};
pub use keys::{
    check_set_key, check_sets, client_settable_key, is_test_hook, key_of_set, swappable_key, KeyRefusal, SetOrigin,
    TEST_HOOK_KEYS,
};
pub use parse::{line_of_key, with_overrides};
pub use pipeline::{
    default_ipc_root, ClockMode, EventTransport, JoinConnect, JoinLock, JoinStartup, Pipeline, RtPolicy, Runner,
    StageConfig, Stages, Trigger, MAX_HOLD_US, MAX_IPC_ROOT_BYTES,
};
pub use plant::{ExternalShape, PlantConfig, PlantModel, TorqueEncoderConfig, TorqueSegment};
pub use sensor::{EstimatorConfig, InjectFault, JointConfig, SensorConfig};
pub use swap::{RestartPolicy, SupervisionConfig, SwapConfig};
pub use validate::{online_cpus, set_file_check, FileCheck};

use serde::{Deserialize, Serialize};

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
    pub hardware: HardwareConfig,
}

impl LaunchConfig {
    pub fn period_ns(&self) -> u64 {
        self.pipeline.period_us * 1000
    }

    /// Simulated clock: the cycles the plant runs, `pipeline.duration_s / period` rounded
    /// (cycles 0 .. sim_cycles − 1). The recorder knows from it when the trace is complete.
    pub fn sim_cycles(&self) -> u64 {
        (self.pipeline.duration_s / (self.period_ns() as f64 * 1e-9)).round() as u64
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

    /// Motor angle per count of the sensor registers' `motor_encoder_counts` (rad): the drive's
    /// 0x6064 scaling with the EtherCAT back-end, `sensor.encoder_counts_per_rev` otherwise.
    pub fn motor_rad_per_count(&self) -> f64 {
        match (&self.hardware.backend, &self.hardware.ethercat) {
            (Backend::Ethercat, Some(e)) => e.motor_rad_per_count(),
            _ => std::f64::consts::TAU / self.sensor.encoder_counts_per_rev as f64,
        }
    }

    /// Serialises the effective configuration (what every child process reads).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests;
