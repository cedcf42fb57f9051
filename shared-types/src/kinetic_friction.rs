//! Paper 001 eq. (4), the kinetic friction of a DC motor with a reducer, once for every crate
//! that uses it: the loopback plant (the exact feed-forward model of its own parameters), the
//! estimator (the feed-forward compensator of Fig. 2 and the friction-model fit) and the
//! launcher's friction identification (the fitted curve of Fig. 7).
//!
//! With `L/R` small, no load and steady state, paper 001 eq. (1)–(3) become eq. (4),
//! `e_M = (R/Kt)·τ_f + Ke·θ̇_M`. With dry plus viscous friction `τ_f = F_c·sgn(θ̇_M) + b·θ̇_M`
//! that is the static relation `e_M = E_c·sgn(ω) + E_v·ω`, `E_c = F_c·R/Kt`,
//! `E_v = R·b/Kt + Ke` (reading notes, paper 001 item 9: `sgn(0) = 0`, so it gives nothing at
//! standstill).
//!
//! Pure arithmetic: O(1), no allocation, no panic.

/// Sign function with `sgn(0) = 0` (`f64::signum(0.0)` is 1, which is not wanted here); NaN
/// gives 0.
#[inline]
pub fn sgn(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Paper 001 eq. (4): the no-load, steady-state motor voltage `e_M = (R/Kt)·τ_f + Ke·θ̇_M`
/// (V) for the friction torque `τ_f` (Nm, motor side) at the motor speed `θ̇_M` (rad/s).
#[inline]
pub fn no_load_voltage(r_ohm: f64, kt_nm_per_a: f64, ke_vs_per_rad: f64, tau_f_nm: f64, omega_m_rad_s: f64) -> f64 {
    (r_ohm / kt_nm_per_a) * tau_f_nm + ke_vs_per_rad * omega_m_rad_s
}

/// Paper 001 eq. (4) with `τ_f = F_c·sgn(ω) + b·ω`: the coefficients `(E_c, E_v)` of the
/// kinetic friction model, `E_c = F_c·R/Kt` (V) and `E_v = R·b/Kt + Ke` (V·s/rad).
#[inline]
pub fn kinetic_friction_coefficients(
    fc_nm: f64,
    b_nms_per_rad: f64,
    r_ohm: f64,
    kt_nm_per_a: f64,
    ke_vs_per_rad: f64,
) -> (f64, f64) {
    (fc_nm * r_ohm / kt_nm_per_a, r_ohm * b_nms_per_rad / kt_nm_per_a + ke_vs_per_rad)
}

/// Paper 001 eq. (4) as the static kinetic friction model (reading notes item 9):
/// `e_M = E_c·sgn(ω) + E_v·ω` (V), unclamped; `sgn(0) = 0`.
#[inline]
pub fn kinetic_friction_voltage(e_c_v: f64, e_v_vs_per_rad: f64, omega_rad_s: f64) -> f64 {
    e_c_v * sgn(omega_rad_s) + e_v_vs_per_rad * omega_rad_s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sgn_of_zero_is_zero() {
        assert_eq!(sgn(0.0), 0.0);
        assert_eq!(sgn(-0.0), 0.0);
        assert_eq!(sgn(3.0), 1.0);
        assert_eq!(sgn(-1e-300), -1.0);
        assert_eq!(sgn(f64::NAN), 0.0);
    }

    #[test]
    fn the_three_forms_of_eq4_agree() {
        // Joint B of the reading notes: F_c = 0.020 Nm, b = 5e-5 Nm·s/rad, R = 2.36 Ω,
        // Kt = Ke = 2.58e-2 → E_c = 1.8295 V, E_v = 0.030374 V·s/rad.
        let (fc, b, r, kt, ke) = (0.020, 5e-5, 2.36, 2.58e-2, 2.58e-2);
        let (ec, ev) = kinetic_friction_coefficients(fc, b, r, kt, ke);
        assert!((ec - 1.8295).abs() < 1e-4 && (ev - 0.030374).abs() < 1e-6, "{ec} {ev}");
        for w in [-150.0, -1.0, 0.0, 2.0, 300.0] {
            let direct = no_load_voltage(r, kt, ke, fc * sgn(w) + b * w, w);
            let model = kinetic_friction_voltage(ec, ev, w);
            assert!((direct - model).abs() <= 1e-12 * (1.0 + direct.abs()), "ω = {w}: {direct} vs {model}");
        }
        assert_eq!(kinetic_friction_voltage(ec, ev, 0.0), 0.0);
    }
}
