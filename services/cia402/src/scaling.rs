//! The SI scaling of the CiA 402 objects, both ways (the master converts to the pipeline's
//! units, the emulator from its physics), and the unwrapping of the 32-bit position.

/// Scaling of one drive's objects to the pipeline's SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Motor angle per count of 0x6064 (rad, motor side): 2π · gear ratio / counts per rev.
    pub motor_rad_per_count: f64,
    /// The motor's rated torque (Nm): 0x6071 and 0x6077 are per mille of it.
    pub rated_torque_nm: f64,
}

impl Scaling {
    /// From `[hardware.ethercat]`'s keys.
    pub fn new(encoder_counts_per_rev: u32, gear_ratio: f64, rated_torque_nm: f64) -> Self {
        Scaling {
            motor_rad_per_count: std::f64::consts::TAU * gear_ratio / encoder_counts_per_rev as f64,
            rated_torque_nm,
        }
    }

    /// 0x6076 (mNm) of the rated torque, as the drive reports it.
    pub fn rated_torque_mnm(&self) -> u32 {
        (self.rated_torque_nm * 1000.0).round().clamp(0.0, u32::MAX as f64) as u32
    }

    /// The smallest torque step of 0x6071 (Nm): 1 ‰ of the rated torque.
    pub fn torque_quantum_nm(&self) -> f64 {
        self.rated_torque_nm * 1e-3
    }

    /// Motor torque (Nm) → 0x6071 (‰ of rated, rounded to nearest, saturated at ±32767).
    /// NaN gives 0: a value that is no number never drives the motor.
    pub fn torque_to_permille(&self, tau_nm: f64) -> i16 {
        let x = tau_nm / self.rated_torque_nm * 1000.0;
        if x.is_nan() {
            0
        } else {
            x.round().clamp(-(i16::MAX as f64), i16::MAX as f64) as i16
        }
    }

    /// 0x6071/0x6077 (‰ of rated) → motor torque (Nm).
    pub fn permille_to_torque_nm(&self, permille: i16) -> f64 {
        permille as f64 * 1e-3 * self.rated_torque_nm
    }

    /// Counts of 0x6064 → motor angle (rad).
    pub fn counts_to_rad(&self, counts: i64) -> f64 {
        counts as f64 * self.motor_rad_per_count
    }

    /// Motor angle (rad) → counts of 0x6064 (floored, as an incremental encoder counts).
    pub fn rad_to_counts(&self, theta_m_rad: f64) -> i64 {
        (theta_m_rad / self.motor_rad_per_count).floor() as i64
    }

    /// 0x606C (counts/s) → motor speed (rad/s).
    pub fn velocity_to_rad_s(&self, counts_per_s: i32) -> f64 {
        counts_per_s as f64 * self.motor_rad_per_count
    }

    /// Motor speed (rad/s) → 0x606C (counts/s, rounded, saturated).
    pub fn rad_s_to_velocity(&self, omega_m_rad_s: f64) -> i32 {
        let x = omega_m_rad_s / self.motor_rad_per_count;
        if x.is_nan() {
            0
        } else {
            x.round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
        }
    }
}

/// Extends the drive's 32-bit position 0x6064 (which wraps) to the pipeline's 64-bit counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PositionUnwrap {
    last: Option<(i32, i64)>,
}

impl PositionUnwrap {
    /// The 64-bit position of `raw`: the previous one plus the wrapped difference.
    pub fn unwrap(&mut self, raw: i32) -> i64 {
        let v = match self.last {
            None => raw as i64,
            Some((r, v)) => v + raw.wrapping_sub(r) as i64,
        };
        self.last = Some((raw, v));
        v
    }
}
