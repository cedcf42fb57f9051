//! Joint-torque feedback control of paper 000 (Kawakami et al.): eq. (4)–(5), (12), (13),
//! inertia scaling (eq. 9–11); the sampled-data stability check of the torque loop is in
//! [`stability`] (its items are re-exported here).
//!
//! # Control law (per cycle)
//!
//! ```text
//! u_m = K_p·(θ_m^ref − θ_m) − K_d·θ̇_m + K_t·(τ_g − τ_t) + τ_g/N     (eq. 4, mode Full)
//! u_m = K_p·(θ_m^ref − θ_m) − K_d·θ̇_m + τ_g/N                       (eq. 12, Position)
//! u_m =                                  K_t·(τ_g − τ_t) + τ_g/N     (eq. 13, TorqueOnly)
//! τ_m = sat(u_m + τ̂_f)                                               (eq. 5)
//! ```
//!
//! θ_m, θ̇_m, K_p (Nm/rad), K_d (Nm·s/rad) and τ_m, τ̂_f are motor side; τ_t and τ_g are link
//! side and K_t is dimensionless (motor Nm per link Nm), reading notes items 3–4. The gravity
//! torque is evaluated at the measured motor angle, `τ_g = m·g·l_c·sin(θ_m/N)` (the spring
//! deflection, < 3e-6 rad for joint A, is ignored). With `gravity_compensation = false`,
//! `τ_g = 0` in both terms (the torque loop then regulates τ_t to 0); with
//! `friction_compensation = false` the τ̂_f term is dropped.
//!
//! [`TorqueController::control`] is O(1), does not allocate and does not panic. A non-finite
//! command (any non-finite input that enters the active mode's terms) gives `τ_m = 0` with
//! `saturated = true`; `u_m_nm` and `tau_g_nm` keep the raw values so the fault is visible.
//!
//! # Inertia scaling (eq. 9–11)
//!
//! With τ̂_f = τ_f, eq. (2) + (5) give `J̃_m·θ̈_m = ũ_m − τ_t/N` with
//! `J̃_m = J_m/(1 + N·K_t)` (eq. 10): [`InertiaScaling`] converts between the ratio `J̃_m/J_m`
//! and K_t (ratio 1/4 at N = 100 is K_t = 0.03).
//!

pub mod stability;
pub use stability::*;

/// Which terms of paper 000 eq. (4) are active.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlMode {
    /// paper 000 eq. (4)–(5): PD + K_t(τ_g − τ_t) + τ_g/N + τ̂_f
    Full,
    /// paper 000 eq. (12): PD + τ_g/N + τ̂_f (no torque feedback)
    Position,
    /// paper 000 eq. (13): K_t(τ_g − τ_t) + τ_g/N + τ̂_f (the low-impedance joint)
    TorqueOnly,
}

/// Controller parameters (SI; K_p, K_d motor side, K_t dimensionless).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueControlParams {
    pub mode: ControlMode,
    /// K_p (Nm per motor rad).
    pub kp_nm_per_rad: f64,
    /// K_d (Nm·s per motor rad).
    pub kd_nms_per_rad: f64,
    /// K_t (motor Nm per link Nm), paper 000 eq. (4), (10), (13).
    pub kt: f64,
    /// Reduction ratio N.
    pub gear_ratio: f64,
    /// m·g·l_c of the link (Nm) for τ_g = m·g·l_c·sin θ_L.
    pub mgl_nm: f64,
    pub gravity_compensation: bool,
    pub friction_compensation: bool,
    /// Symmetric motor torque limit (Nm). NaN or negative: the output is held at 0.
    pub tau_m_max_nm: f64,
}

impl TorqueControlParams {
    /// Joint A of paper 000 in `mode`: Exp. 1 gains (K_p 2.9e-3, K_d 6.1e-4), K_t = 0.03
    /// (ratio 1/4), N = 100, m·g·l_c = 0.765 Nm, both compensations on, τ_m max 1 Nm.
    pub fn joint_a(mode: ControlMode) -> Self {
        TorqueControlParams {
            mode,
            kp_nm_per_rad: 2.9e-3,
            kd_nms_per_rad: 6.1e-4,
            kt: 0.03,
            gear_ratio: 100.0,
            mgl_nm: 0.765,
            gravity_compensation: true,
            friction_compensation: true,
            tau_m_max_nm: 1.0,
        }
    }
}

/// The per-cycle control law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueController {
    pub p: TorqueControlParams,
}

/// Result of one control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// Motor torque command τ_m after saturation (Nm, motor side).
    pub tau_m_nm: f64,
    /// Controller output u_m before friction compensation and saturation (Nm, motor side).
    pub u_m_nm: f64,
    /// Link-side gravity torque τ_g used (Nm; 0 without gravity compensation).
    pub tau_g_nm: f64,
    /// The command was limited (or was non-finite and replaced by 0).
    pub saturated: bool,
}

impl TorqueController {
    pub fn new(p: TorqueControlParams) -> Self {
        TorqueController { p }
    }

    /// One cycle of paper 000's control law: the gravity torque τ_g ([`gravity_torque`]), the
    /// mode's law, paper 000 eq. (4) ([`full_control_law`]), eq. (12)
    /// ([`position_control_law`]) or paper 000 eq. (13) ([`torque_only_control_law`]), then the friction
    /// compensation and saturation of paper 000 eq. (5) ([`saturated_torque_command`]).
    ///
    /// θ_m, ω_m motor side; τ_t link side (measured); τ̂_f motor side; reference θ_m^ref.
    /// τ_g(θ_L) = m g l_c sin θ_L at θ_L = θ_m/N (notes item 3).
    pub fn control(
        &self,
        theta_m_ref_rad: f64,
        theta_m_rad: f64,
        omega_m_rad_s: f64,
        tau_t_nm: f64,
        tau_f_hat_nm: f64,
    ) -> ControlOutput {
        let p = &self.p;
        let tau_g = gravity_torque(p, theta_m_rad);
        let gravity_ff = gravity_feed_forward(p, tau_g);
        // Only the active mode's terms are evaluated (an unused input cannot poison u_m).
        let u = match p.mode {
            ControlMode::Full => {
                full_control_law(p, theta_m_ref_rad, theta_m_rad, omega_m_rad_s, tau_g, tau_t_nm, gravity_ff)
            }
            ControlMode::Position => position_control_law(p, theta_m_ref_rad, theta_m_rad, omega_m_rad_s, gravity_ff),
            ControlMode::TorqueOnly => torque_only_control_law(p, tau_g, tau_t_nm, gravity_ff),
        };
        let (tau_m, saturated) = saturated_torque_command(u, tau_f_hat_nm, p.friction_compensation, p.tau_m_max_nm);
        ControlOutput { tau_m_nm: tau_m, u_m_nm: u, tau_g_nm: tau_g, saturated }
    }
}

/// The link-side gravity torque of paper 000 eq. (1), `τ_g(θ_L) = m·g·l_c·sin θ_L`, evaluated
/// at `θ_L = θ_m/N` (reading notes item 3; the spring deflection is ignored). 0 without
/// gravity compensation.
#[inline]
pub fn gravity_torque(p: &TorqueControlParams, theta_m_rad: f64) -> f64 {
    if p.gravity_compensation {
        backdrive_types::link_gravity::gravity_torque_nm(p.mgl_nm, theta_m_rad / p.gear_ratio)
    } else {
        0.0
    }
}

/// The gravity feed-forward term `(1/N)·τ_g` of paper 000 eq. (4), (11), (12), (13)
/// (0 without gravity compensation).
#[inline]
pub fn gravity_feed_forward(p: &TorqueControlParams, tau_g_nm: f64) -> f64 {
    if p.gravity_compensation {
        tau_g_nm / p.gear_ratio
    } else {
        0.0
    }
}

/// The PD term `K_p·(θ_m^ref − θ_m) − K_d·θ̇_m` of paper 000 eq. (4) and (12).
#[inline]
fn pd_term(p: &TorqueControlParams, theta_m_ref_rad: f64, theta_m_rad: f64, omega_m_rad_s: f64) -> f64 {
    p.kp_nm_per_rad * (theta_m_ref_rad - theta_m_rad) - p.kd_nms_per_rad * omega_m_rad_s
}

/// The joint-torque feedback term `K_t·(τ_g − τ_t)` of paper 000 eq. (4) and (13).
#[inline]
fn torque_feedback_term(p: &TorqueControlParams, tau_g_nm: f64, tau_t_nm: f64) -> f64 {
    p.kt * (tau_g_nm - tau_t_nm)
}

/// Paper 000 eq. (4), the full law (mode Full):
/// `u_m = K_p·(θ_m^ref − θ_m) − K_d·θ̇_m + K_t·(τ_g − τ_t) + (1/N)·τ_g`.
/// `gravity_ff_nm` is the last term, from [`gravity_feed_forward`].
#[inline]
pub fn full_control_law(
    p: &TorqueControlParams,
    theta_m_ref_rad: f64,
    theta_m_rad: f64,
    omega_m_rad_s: f64,
    tau_g_nm: f64,
    tau_t_nm: f64,
    gravity_ff_nm: f64,
) -> f64 {
    pd_term(p, theta_m_ref_rad, theta_m_rad, omega_m_rad_s)
        + torque_feedback_term(p, tau_g_nm, tau_t_nm)
        + gravity_ff_nm
}

/// Paper 000 eq. (12), position control without torque feedback (mode Position), the part
/// before `+ τ̂_f`: `u_m = K_p·(θ_m^ref − θ_m) − K_d·θ̇_m + (1/N)·τ_g`.
#[inline]
pub fn position_control_law(
    p: &TorqueControlParams,
    theta_m_ref_rad: f64,
    theta_m_rad: f64,
    omega_m_rad_s: f64,
    gravity_ff_nm: f64,
) -> f64 {
    pd_term(p, theta_m_ref_rad, theta_m_rad, omega_m_rad_s) + gravity_ff_nm
}

/// Paper 000 eq. (13), torque feedback only (mode TorqueOnly, the low-impedance joint), the
/// part before `+ τ̂_f`: `u_m = K_t·(τ_g − τ_t) + (1/N)·τ_g`.
#[inline]
pub fn torque_only_control_law(p: &TorqueControlParams, tau_g_nm: f64, tau_t_nm: f64, gravity_ff_nm: f64) -> f64 {
    torque_feedback_term(p, tau_g_nm, tau_t_nm) + gravity_ff_nm
}

/// Paper 000 eq. (5), `τ_m = u_m + τ̂_f`, saturated at `±tau_m_max_nm` (the `+ τ̂_f` is
/// dropped without friction compensation). Returns `(τ_m, saturated)`; a non-finite command
/// or limit gives 0 (saturated).
#[inline]
pub fn saturated_torque_command(
    u_m_nm: f64,
    tau_f_hat_nm: f64,
    friction_compensation: bool,
    tau_m_max_nm: f64,
) -> (f64, bool) {
    let cmd = if friction_compensation { u_m_nm + tau_f_hat_nm } else { u_m_nm };
    saturate(cmd, tau_m_max_nm)
}

/// Symmetric saturation; a non-finite command or limit gives 0 (saturated).
#[inline]
fn saturate(cmd: f64, limit: f64) -> (f64, bool) {
    let lim = if limit >= 0.0 { limit } else { 0.0 }; // NaN → 0
    if !cmd.is_finite() {
        return (0.0, true);
    }
    let out = cmd.clamp(-lim, lim);
    (out, out != cmd)
}

/// Inertia scaling, paper 000 eq. (9)–(11): with τ̂_f = τ_f, eq. (4) + (5) give the motor
/// side of paper 000 eq. (9), `J̃_m·θ̈_m = ũ_m − τ_t/N`, whose inertia is eq. (10), and `ũ_m` is eq. (11)'s
/// PD scaled by `J̃_m/J_m`. K_t = (1/ratio − 1)/N for the desired ratio J̃_m/J_m.
pub struct InertiaScaling;

impl InertiaScaling {
    /// Paper 000 eq. (10) solved for K_t: the K_t for the ratio `J̃_m/J_m`. NaN for a non-positive
    /// or non-finite ratio or N.
    /// A ratio above 1 (more inertia) gives a negative K_t.
    pub fn kt_for_ratio(ratio: f64, gear_ratio: f64) -> f64 {
        if !(ratio.is_finite() && ratio > 0.0 && gear_ratio.is_finite() && gear_ratio > 0.0) {
            return f64::NAN;
        }
        (1.0 / ratio - 1.0) / gear_ratio
    }

    /// Paper 000 eq. (10): the ratio `J̃_m/J_m = 1/(1 + N·K_t)`. NaN when `1 + N·K_t ≤ 0` (no positive inertia)
    /// or for non-finite inputs.
    pub fn ratio_for_kt(kt: f64, gear_ratio: f64) -> f64 {
        let den = 1.0 + gear_ratio * kt;
        if !(den.is_finite() && den > 0.0 && gear_ratio.is_finite() && gear_ratio > 0.0) {
            return f64::NAN;
        }
        1.0 / den
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    const N: f64 = 100.0;

    fn params(mode: ControlMode) -> TorqueControlParams {
        TorqueControlParams {
            mode,
            kp_nm_per_rad: 2.0e-3,
            kd_nms_per_rad: 5.0e-4,
            kt: 0.05,
            gear_ratio: N,
            mgl_nm: 0.765,
            gravity_compensation: true,
            friction_compensation: true,
            tau_m_max_nm: 1.0e9,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-15 * (1.0 + a.abs().max(b.abs()))
    }

    #[test]
    fn eq4_full_mode_term_by_term() {
        let c = TorqueController::new(params(ControlMode::Full));
        let (r, th, w, tt, tf) = (12.0, 10.0, 3.0, 0.5, 0.01);
        let out = c.control(r, th, w, tt, tf);
        let tau_g = 0.765 * (th / N).sin();
        let pd = 2.0e-3 * (r - th) - 5.0e-4 * w;
        let tfb = 0.05 * (tau_g - tt);
        assert!(close(out.tau_g_nm, tau_g));
        assert!(close(out.u_m_nm, pd + tfb + tau_g / N));
        assert!(close(out.tau_m_nm, pd + tfb + tau_g / N + tf));
        assert!(!out.saturated);
        // Each term separately (the law is linear in the gains).
        let only = |kp: f64, kd: f64, kt: f64, mgl: f64| {
            let mut p = params(ControlMode::Full);
            p.kp_nm_per_rad = kp;
            p.kd_nms_per_rad = kd;
            p.kt = kt;
            p.mgl_nm = mgl;
            TorqueController::new(p).control(r, th, w, tt, 0.0).u_m_nm
        };
        assert!(close(only(2.0e-3, 0.0, 0.0, 0.0), 2.0e-3 * (r - th)));
        assert!(close(only(0.0, 5.0e-4, 0.0, 0.0), -5.0e-4 * w));
        assert!(close(only(0.0, 0.0, 0.05, 0.0), -0.05 * tt));
        assert!(close(only(0.0, 0.0, 0.0, 0.765), tau_g / N));
        assert!(close(only(0.0, 0.0, 0.05, 0.765), 0.05 * tau_g + tau_g / N - 0.05 * tt));
    }

    #[test]
    fn eq12_and_eq13_drop_the_right_terms() {
        let (r, th, w, tt, tf) = (12.0, 10.0, 3.0, 0.5, 0.01);
        let tau_g = 0.765 * (th / N).sin();
        let pos = TorqueController::new(params(ControlMode::Position)).control(r, th, w, tt, tf);
        let pd = 2.0e-3 * (r - th) - 5.0e-4 * w;
        assert!(close(pos.u_m_nm, pd + tau_g / N));
        assert!(close(pos.tau_m_nm, pd + tau_g / N + tf));
        // τ_t does not enter eq. (12).
        let pos2 = TorqueController::new(params(ControlMode::Position)).control(r, th, w, 99.0, tf);
        assert_eq!(pos.tau_m_nm, pos2.tau_m_nm);
        let tor = TorqueController::new(params(ControlMode::TorqueOnly)).control(r, th, w, tt, tf);
        assert!(close(tor.u_m_nm, 0.05 * (tau_g - tt) + tau_g / N));
        assert!(close(tor.tau_m_nm, 0.05 * (tau_g - tt) + tau_g / N + tf));
        // The reference and the velocity do not enter eq. (13), not even as NaN.
        let tor2 = TorqueController::new(params(ControlMode::TorqueOnly)).control(f64::NAN, th, f64::NAN, tt, tf);
        assert_eq!(tor.tau_m_nm, tor2.tau_m_nm);
        // Compensations off.
        let mut p = params(ControlMode::Full);
        p.gravity_compensation = false;
        p.friction_compensation = false;
        let o = TorqueController::new(p).control(r, th, w, tt, tf);
        assert_eq!(o.tau_g_nm, 0.0);
        assert!(close(o.tau_m_nm, pd - 0.05 * tt));
        assert_eq!(o.tau_m_nm, o.u_m_nm);
    }

    #[test]
    fn control_composes_the_equation_functions() {
        // Paper 000 eq. (4), (12), (13) give u_m of their mode; eq. (5) gives τ_m.
        let (r, th, w, tt, tf) = (12.0, 10.0, 3.0, 0.5, 0.01);
        for mode in [ControlMode::Full, ControlMode::Position, ControlMode::TorqueOnly] {
            let p = params(mode);
            let out = TorqueController::new(p).control(r, th, w, tt, tf);
            let tau_g = gravity_torque(&p, th);
            let ff = gravity_feed_forward(&p, tau_g);
            let u = match mode {
                ControlMode::Full => full_control_law(&p, r, th, w, tau_g, tt, ff),
                ControlMode::Position => position_control_law(&p, r, th, w, ff),
                ControlMode::TorqueOnly => torque_only_control_law(&p, tau_g, tt, ff),
            };
            assert_eq!((out.tau_g_nm, out.u_m_nm), (tau_g, u), "{mode:?}");
            assert_eq!((out.tau_m_nm, out.saturated), saturated_torque_command(u, tf, true, p.tau_m_max_nm));
        }
        assert_eq!(saturated_torque_command(0.5, 0.7, true, 1.0), (1.0, true));
        assert_eq!(saturated_torque_command(0.5, 0.7, false, 1.0), (0.5, false));
    }

    #[test]
    fn statics_hold_the_link_against_gravity() {
        // At rest with τ_t = τ_g the command is exactly the gravity feed-forward τ_g/N.
        let th = 0.7 * N;
        let tau_g = 0.765 * 0.7f64.sin();
        for mode in [ControlMode::Full, ControlMode::TorqueOnly, ControlMode::Position] {
            let o = TorqueController::new(params(mode)).control(th, th, 0.0, tau_g, 0.0);
            assert!((o.tau_m_nm - tau_g / N).abs() < 1e-15, "{mode:?}");
        }
    }

    #[test]
    fn saturation_and_non_finite_inputs() {
        let mut p = params(ControlMode::Position);
        p.tau_m_max_nm = 1.0;
        let c = TorqueController::new(p);
        let o = c.control(1.0e4, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(o.tau_m_nm, 1.0);
        assert!(o.saturated);
        assert!(o.u_m_nm > 1.0);
        let o = c.control(-1.0e4, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(o.tau_m_nm, -1.0);
        assert!(o.saturated);
        let o = c.control(1.0, 0.0, 0.0, 0.0, 0.0);
        assert!(!o.saturated);
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for i in 0..5 {
                let mut a = [1.0, 0.5, 0.1, 0.2, 0.01];
                a[i] = bad;
                let o = TorqueController::new(params(ControlMode::Full)).control(a[0], a[1], a[2], a[3], a[4]);
                assert_eq!(o.tau_m_nm, 0.0);
                assert!(o.saturated);
            }
        }
        for lim in [f64::NAN, -1.0] {
            let mut p = params(ControlMode::Full);
            p.tau_m_max_nm = lim;
            let o = TorqueController::new(p).control(1.0, 0.0, 0.0, 0.0, 0.0);
            assert_eq!(o.tau_m_nm, 0.0);
        }
        let mut p = params(ControlMode::Full);
        p.gear_ratio = 0.0;
        let o = TorqueController::new(p).control(1.0, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(o.tau_m_nm, 0.0);
    }

    #[test]
    fn inertia_scaling_kt_for_quarter_ratio_and_round_trip() {
        assert!((InertiaScaling::kt_for_ratio(0.25, 100.0) - 0.03).abs() < 1e-15);
        assert!((InertiaScaling::ratio_for_kt(0.03, 100.0) - 0.25).abs() < 1e-15);
        for &r in &[1.0, 0.5, 0.25, 0.1, 0.0623, 0.01, 2.0] {
            let kt = InertiaScaling::kt_for_ratio(r, 100.0);
            assert!((InertiaScaling::ratio_for_kt(kt, 100.0) - r).abs() < 1e-12 * r);
        }
        assert_eq!(InertiaScaling::kt_for_ratio(1.0, 100.0), 0.0);
        assert!(InertiaScaling::kt_for_ratio(0.0, 100.0).is_nan());
        assert!(InertiaScaling::kt_for_ratio(-0.5, 100.0).is_nan());
        assert!(InertiaScaling::kt_for_ratio(f64::NAN, 100.0).is_nan());
        // the doc: NaN for a non-positive or non-finite N (N = 0 would give ±∞)
        for n in [0.0, -0.0, -100.0, f64::NAN, f64::INFINITY] {
            assert!(InertiaScaling::kt_for_ratio(0.5, n).is_nan(), "N = {n}");
        }
        assert!(InertiaScaling::ratio_for_kt(-0.01, 100.0).is_nan());
        assert!(InertiaScaling::ratio_for_kt(0.03, 0.0).is_nan());
    }
}
