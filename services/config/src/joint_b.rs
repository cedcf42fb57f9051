//! `[joint_b]`: the paper 001 joint (2-DOF servo, feed-forward friction, disturbance observer)
//! and its friction-identification sweep.

use serde::{Deserialize, Serialize};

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
