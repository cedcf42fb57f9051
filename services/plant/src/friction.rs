//! Motor-side friction shared by both simulated joints: Stribeck + viscous while slipping,
//! Karnopp-style stick at v = 0, and stick-slip without chattering (a kick that would carry the
//! velocity through zero lands exactly on v = 0 and, for the rest of the kick, sticks or breaks
//! away).

/// Friction parameters (motor side).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorFriction {
    /// Coulomb friction Fc (Nm).
    pub fc_nm: f64,
    /// Static (break-away) friction Fs (Nm).
    pub fs_nm: f64,
    /// Viscous friction b (Nm·s/rad).
    pub b_nms_per_rad: f64,
    /// Stribeck velocity v_s (rad/s).
    pub vs_rad_s: f64,
    /// Off: frictionless (also no viscous term).
    pub enabled: bool,
}

impl MotorFriction {
    /// Friction parameters from Fc, Fs, b, v_s (motor side) and the on switch.
    #[inline]
    pub fn new(fc_nm: f64, fs_nm: f64, b_nms_per_rad: f64, vs_rad_s: f64, enabled: bool) -> Self {
        Self { fc_nm, fs_nm, b_nms_per_rad, vs_rad_s, enabled }
    }

    /// Sliding friction at motor velocity `v` ≠ 0: `sgn(v)·(Fc + (Fs − Fc)·exp(−(v/v_s)²)) + b·v`.
    #[inline]
    pub fn slip(&self, v: f64) -> f64 {
        let r = v / self.vs_rad_s;
        v.signum() * (self.fc_nm + (self.fs_nm - self.fc_nm) * (-r * r).exp()) + self.b_nms_per_rad * v
    }

    /// Motor at v = 0 for time `h` under driving torque `tau_drive`: stick if |τ| ≤ Fs,
    /// otherwise break away (friction Fs against the driving torque). Returns (ω, stuck).
    #[inline]
    fn from_rest(&self, tau_drive: f64, j_kgm2: f64, h: f64) -> (f64, bool) {
        let fs = self.fs_nm.abs();
        if tau_drive.abs() <= fs || tau_drive.is_nan() {
            (0.0, true)
        } else {
            (h * (tau_drive - tau_drive.signum() * fs) / j_kgm2, false)
        }
    }

    /// Velocity kick of a motor of inertia `j_kgm2` at velocity `w` over `h` under the driving
    /// torque `tau_drive` (everything but friction). Returns the new velocity and whether the
    /// motor is stuck.
    #[inline]
    pub fn kick(&self, w: f64, tau_drive: f64, j_kgm2: f64, h: f64) -> (f64, bool) {
        if !self.enabled {
            return (w + h * tau_drive / j_kgm2, false);
        }
        if w == 0.0 {
            return self.from_rest(tau_drive, j_kgm2, h);
        }
        let accel = (tau_drive - self.slip(w)) / j_kgm2;
        let w_try = w + h * accel;
        if w_try == 0.0 || (w_try > 0.0) != (w > 0.0) {
            // Zero crossing inside this kick: land on v = 0 at t0, then stick or break away for
            // the remainder (no sign flip-flop of the friction torque).
            let t0 = -w / accel;
            let t0 = if (0.0..=h).contains(&t0) { t0 } else { h };
            self.from_rest(tau_drive, j_kgm2, h - t0)
        } else {
            (w_try, false)
        }
    }

    /// The friction torque acting at velocity `w` under `tau_drive`: the holding torque
    /// (limited to ±Fs) at rest, otherwise the sliding friction.
    #[inline]
    pub fn acting(&self, w: f64, tau_drive: f64) -> f64 {
        if !self.enabled {
            0.0
        } else if w == 0.0 {
            let fs = self.fs_nm.abs();
            tau_drive.max(-fs).min(fs)
        } else {
            self.slip(w)
        }
    }
}
