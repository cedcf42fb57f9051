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

/// Every coefficient of every file kind has its rule in `backdrive_config::plausible` (a
/// missing one panics in `from_toml_plausible`), and the nominal files of the papers pass.
#[cfg(test)]
mod plausible_tests {
    use super::*;

    #[test]
    fn every_coefficient_has_a_rule_and_the_papers_values_pass() {
        let mut cfg = backdrive_config::LaunchConfig::default();
        cfg.joint.id = "B".into();
        cfg.sensor.encoder_counts_per_rev = 2048;
        let cal = TorqueSensorCalibrationFile::new("B", 6.53, 0.20);
        assert_eq!(TorqueSensorCalibrationFile::from_toml_plausible(&cal.to_toml(), &cfg).unwrap(), cal);
        let fr = FrictionModelFile::new("B", 1.8295, 0.030374);
        assert_eq!(FrictionModelFile::from_toml_plausible(&fr.to_toml(), &cfg).unwrap(), fr);
        let map = TorqueOffsetMapFile::new("B", vec![[-1.2, 2.0], [1.2, -2.0]]);
        assert_eq!(TorqueOffsetMapFile::from_toml_plausible(&map.to_toml(), &cfg).unwrap(), map);
        for r in backdrive_config::plausible::FILE_RULES {
            assert!(
                [
                    TorqueSensorCalibrationFile::CONFIG_KEY,
                    FrictionModelFile::CONFIG_KEY,
                    TorqueOffsetMapFile::CONFIG_KEY
                ]
                .contains(&r.file_key),
                "{r:?} names no file kind"
            );
        }
    }

    /// Issue #25 item 4: a joint-B friction model with E_c = 11.5 V (near the 12 V supply),
    /// E_c = 1e300 V or E_v = 1e6 V·s/rad was accepted; each is refused naming the key, its
    /// line, the value and the bound.
    #[test]
    fn an_implausible_friction_model_is_refused_naming_key_line_value_and_bound() {
        let mut cfg = backdrive_config::LaunchConfig::default();
        cfg.joint.id = "B".into();
        cfg.sensor.encoder_counts_per_rev = 2048;
        for (e_c, e_v, key, line, value) in [
            (11.5, 0.030374, "e_c_v", 4, "e_c_v = 11.5 V"),
            (1e300, 0.030374, "e_c_v", 4, "e_c_v = 1e300 V"),
            (1.8295, 1e6, "e_v_vs_per_rad", 5, "e_v_vs_per_rad = 1000000 V·s/rad"),
        ] {
            let text = FrictionModelFile::new("B", e_c, e_v).to_toml();
            let e = FrictionModelFile::from_toml_plausible(&text, &cfg).unwrap_err();
            assert_eq!((e.key.as_deref(), e.line), (Some(key), Some(line)), "{e}");
            let s = e.to_string();
            assert!(s.contains(value) && s.contains("is implausible: allowed 0 ..= "), "{s}");
        }
    }
}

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
