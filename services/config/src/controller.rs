//! `[controller]` (mode, gains, references) and `[actuator]` (the actuator-writer's limits).

use serde::{Deserialize, Serialize};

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
