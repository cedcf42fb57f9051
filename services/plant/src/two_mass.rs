//! The integration skeleton both simulated joints share: a motor-side and a load-side mass on an
//! elastic coupling, the command saturated and held (ZOH) over the control period, advanced in
//! fixed substeps of velocity Verlet (kick–drift–kick), the motor-side kick with the stick-slip
//! friction of [`MotorFriction::kick`]. Each joint keeps only its own physics (its coupling
//! torque, load side and motor torque). Nothing here allocates.

use crate::friction::MotorFriction;

/// The command `cmd` saturated at ±`lim`: `(applied, saturated)`. A NaN command is applied as 0
/// and reported as saturated; with a NaN limit the command passes unchanged.
#[inline]
pub fn saturate_symmetric(cmd: f64, lim: f64) -> (f64, bool) {
    if cmd.is_nan() {
        (0.0, true)
    } else if cmd > lim {
        (lim, true)
    } else if cmd < -lim {
        (-lim, true)
    } else {
        (cmd, false)
    }
}

/// An external torque as the joints apply it: a non-finite value is taken as 0, Nm.
#[inline]
pub fn finite_or_zero(tau_nm: f64) -> f64 {
    if tau_nm.is_finite() {
        tau_nm
    } else {
        0.0
    }
}

/// The mechanical state of a two-mass joint, as the shared integrator needs it.
pub trait TwoMassState: Copy {
    /// Drift: both angles advance over `h_s` at the current velocities.
    fn drift(&mut self, h_s: f64);

    /// The motor velocity (rad/s) and the flag that it is held at rest by static friction.
    fn motor_mut(&mut self) -> (&mut f64, &mut bool);

    /// This state with `stuck` kept only if friction is on and the motor velocity is exactly
    /// zero (a state set from outside cannot be stuck while moving).
    #[inline]
    fn with_stuck_only_at_rest(mut self, friction_enabled: bool) -> Self {
        let (omega_m_rad_s, stuck) = self.motor_mut();
        *stuck = *stuck && friction_enabled && *omega_m_rad_s == 0.0;
        self
    }

    /// Motor-side velocity kick over `h_s` of a motor of inertia `j_m_kgm2` under the driving
    /// torque `tau_drive_nm` (everything but friction), with stick-slip friction.
    #[inline]
    fn kick_motor(&mut self, friction: &MotorFriction, tau_drive_nm: f64, j_m_kgm2: f64, h_s: f64) {
        let (omega_m_rad_s, stuck) = self.motor_mut();
        let (w_new, now_stuck) = friction.kick(*omega_m_rad_s, tau_drive_nm, j_m_kgm2, h_s);
        *omega_m_rad_s = w_new;
        *stuck = now_stuck;
    }
}

/// A control period split into fixed integration substeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Substeps {
    /// Number of substeps (at least 1).
    pub count: u32,
    /// Substep length h, s.
    pub h_s: f64,
}

impl Substeps {
    /// `dt_s` in `substeps` equal substeps (0 is treated as 1); `None` for a non-positive or
    /// non-finite `dt_s` (the joint then only updates its applied command).
    #[inline]
    pub fn of(dt_s: f64, substeps: u32) -> Option<Self> {
        if dt_s.is_finite() && dt_s > 0.0 {
            let count = substeps.max(1);
            Some(Self { count, h_s: dt_s / count as f64 })
        } else {
            None
        }
    }

    /// Velocity Verlet over the period from `state`: in each substep `motor_torque_nm(s)` gives
    /// the motor torque held over it (it may advance a state of its own first, e.g. a current),
    /// then `kick(s, τ_m, h/2)`, the drift over h, `kick(s, τ_m, h/2)`. Returns the end state.
    #[inline]
    pub fn velocity_verlet<S: TwoMassState>(
        self,
        state: S,
        mut motor_torque_nm: impl FnMut(&mut S) -> f64,
        kick: impl Fn(&mut S, f64, f64),
    ) -> S {
        let half = 0.5 * self.h_s;
        let mut s = state;
        for _ in 0..self.count {
            let tau_m = motor_torque_nm(&mut s);
            kick(&mut s, tau_m, half);
            s.drift(self.h_s);
            kick(&mut s, tau_m, half);
        }
        s
    }
}
