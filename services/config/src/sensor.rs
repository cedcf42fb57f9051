//! `[sensor]` (the sensor-reader's limits and conversions), `[joint]` (the nominal joint model
//! of the estimator and controller) and `[estimator]`.

use serde::{Deserialize, Serialize};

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
    /// The motor-side check of the joint torque (paper 000 eq. 2; `estimator::motor_side_check`):
    /// the measured torque against the one the drive's torque and the motor's acceleration
    /// imply, within a bound derived from the terms below, the nominal `[joint]` model and the
    /// `[sensor]` resolutions. Beyond it for `motor_check_persist_s` the torque is untrusted
    /// (`TORQUE_UNTRUSTED`, latched), as after a channel disagreement. It catches what the
    /// channel comparison cannot: a fault common to both channels (a biased zero); with
    /// `fusion = false` the incremental channel's unknown power-up zero is such a fault. Joint A
    /// (paper 000); joint B's estimator has no friction observer to build it on.
    pub motor_check: bool,
    /// The largest friction at rest, F_s (breakaway), motor side (Nm). Reading notes: 0.04.
    pub motor_check_static_friction_nm: f64,
    /// The viscous friction b, motor side (Nm·s/rad). Reading notes: 2e-4.
    pub motor_check_viscous_friction_nms_per_rad: f64,
    /// The relative uncertainty of `joint.j_m_kgm2`. Default 0.1: the rotor is a datasheet value
    /// (1.01e-5), the wave generator a catalogue value (1.93e-5); Exp. 1's critically damped
    /// gains imply a J within 2 % of J_m + J_L/N².
    pub motor_check_inertia_uncertainty: f64,
    /// The accuracy of the drive's torque, motor side (Nm). 0: an ideal torque source (the
    /// reading notes, item 7); a real drive's, e.g. its current loop's error × the torque
    /// constant.
    pub motor_check_drive_torque_accuracy_nm: f64,
    /// The accuracy of the measured joint torque, link side (Nm): the Torque Encoder's 2.5 % of
    /// its 200 Nm range (paper 000 V.2), covering its ±2 Nm hysteresis and offset (II.E).
    pub motor_check_torque_accuracy_nm: f64,
    /// How long the residual must stay beyond the bound before the torque is untrusted (s).
    /// Default 50 ms = 1.5 observer time constants (1/L): a transient the model does not
    /// cover (commands the drive did not apply) decays at that rate.
    pub motor_check_persist_s: f64,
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
            motor_check: true,
            motor_check_static_friction_nm: 0.04,
            motor_check_viscous_friction_nms_per_rad: 2.0e-4,
            motor_check_inertia_uncertainty: 0.1,
            motor_check_drive_torque_accuracy_nm: 0.0,
            motor_check_torque_accuracy_nm: 5.0,
            motor_check_persist_s: 0.05,
            inject_fault: InjectFault::None,
            inject_after_cycles: 0,
        }
    }
}
