//! `[plant]`: the loopback plant, its external-torque profile and the simulated Torque
//! Encoder's imperfections.

use serde::{Deserialize, Serialize};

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
