//! Paper 001 eq. (11), the linear calibration of the optical torque sensor, once for the
//! estimator (the reading it converts every cycle) and the loopback plant (its simulated
//! sensor's count-to-torque helper).
//!
//! Pure arithmetic: O(1), no allocation, no panic.

/// Paper 001 eq. (11), `τ_est = h⁻¹(e_meas) = a·e_meas + b` (Nm) for the sensor voltage
/// `e_meas` (V); the paper's line is a = 6.53 Nm/V, b = 0.20 Nm.
#[inline]
pub fn calibrated_torque_nm(a_nm_per_v: f64, b_nm: f64, e_meas_v: f64) -> f64 {
    a_nm_per_v * e_meas_v + b_nm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_line() {
        assert!((calibrated_torque_nm(6.53, 0.20, 0.0) - 0.20).abs() < 1e-15);
        assert!((calibrated_torque_nm(6.53, 0.20, 1.0) - 6.73).abs() < 1e-12);
        assert!((calibrated_torque_nm(6.53, 0.20, -0.2) - (0.20 - 1.306)).abs() < 1e-12);
    }
}
