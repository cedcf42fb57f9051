//! Offline identification for backdrive: the one least-squares helper ([`least_squares`]),
//! the fits built on it (paper 001 eq. (11) torque-sensor calibration, paper 001 eq. (4)
//! kinetic friction, paper 000 II.E torque-offset map) and their TOML files.
//!
//! Nothing here runs in the real-time cycle: the launcher fits and writes the files, the
//! estimator reads them once at start-up and converts them to its own model structs.
//! Every file has a `version` ([`FORMAT_VERSION`]) and the `joint` it was made for, refuses
//! unknown keys, and its errors name the key and the line ([`FileError`]).

mod calibration;
mod file;
mod friction;
mod lsq;
mod offset_map;

pub use calibration::{
    fit_torque_sensor, fit_torque_sensor_with_direction, CalibrationFit, TorqueSensorCalibrationFile,
};
pub use file::{is_valid_joint_id, FileError, Problem, FORMAT_VERSION};
pub use friction::{fit_friction, FrictionModelFile, DEFAULT_MIN_ABS_OMEGA_RAD_S};
pub use lsq::{least_squares, FitError, FitStats, LeastSquares, RCOND_MIN};
pub use offset_map::{fit_torque_offset_map, TorqueOffsetMapFile, MAX_MAP_POINTS};

/// Deterministic Gaussian noise for the fit tests (xorshift64* + Box–Muller).
#[cfg(test)]
mod test_noise {
    pub(crate) struct Noise(pub(crate) u64);

    impl Noise {
        pub(crate) fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
            ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        pub(crate) fn gauss(&mut self, sigma: f64) -> f64 {
            let (u1, u2) = (self.uniform(), self.uniform());
            sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }
}
