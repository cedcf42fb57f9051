//! The link-side gravity torque of paper 000 eq. (1), once for the loopback plant (the joint's
//! physics) and the controller (the gravity compensation of eq. (4), (12), (13)).

/// Paper 000 eq. (1)'s gravity term, `τ_g(θ_L) = m·g·l_c·sin θ_L` (Nm, link side; θ_L = 0
/// hanging down).
#[inline]
pub fn gravity_torque_nm(mgl_nm: f64, theta_l_rad: f64) -> f64 {
    mgl_nm * theta_l_rad.sin()
}
