//! Joint B: simulated DC-motor + harmonic-drive joint with an optical torque sensor of
//! "A low-cost backdrivable motor control system" (paper 001, eqs. 1–4, IV.A–IV.C).
//!
//! All quantities SI; "motor side" is before the γ = 80 reducer, "arm side" after it.
//!
//! * electrical, eq. (1): `L_w·di/dt = e − R·i − Ke·θ̇_M`, `e = e_max·d` (eq. 10, PWM averaged),
//!   saturated at ±e_max;
//! * motor torque, eq. (3): `τ_M = Kt·i`;
//! * motor side, eq. (2) literally: `J_M·θ̈_M = τ_M − τ_f(θ̇_M) + τ_e/γ`;
//! * arm side (horizontal, no gravity): `J_A·θ̈_A = τ_ext − τ_e`;
//! * torsion bar (the torque sensor's elastic element, HD in series) between gear output and arm:
//!   `τ_e = K_B·(θ_A − θ_M/γ) + D_B·(θ̇_A − θ̇_M/γ)`.
//!
//! # Sign convention
//!
//! `τ_ext > 0` pushes the arm forward (towards +θ_A). The sensor torque `τ_e`
//! ([`JointB::tau_sensor_nm`]) is the paper's external torque τ_e of eq. (2): the torque the
//! torsion bar applies to the gear output, positive when it drives the motor forward. At rest
//! `τ_e = +τ_ext`, so the optical sensor reports the load torque with the sign the DOB of
//! eq. (8) expects (reading notes, paper 001 item 2). In the brief's notation
//! `τ_s = K_B(θ_M/γ − θ_A) + D_B(θ̇_M/γ − θ̇_A)` this is `τ_e = −τ_s`; the dynamics are identical.
//!
//! # Friction
//!
//! Motor side, Stribeck + viscous while slipping,
//! `τ_f = sgn(v)·(Fc + (Fs − Fc)·exp(−(v/v_s)²)) + b·v`, and Karnopp-style stick at `v = 0`
//! (friction balances the driving torque `τ_M + τ_e/γ` up to `Fs`). A kick that would carry the
//! motor velocity through zero lands exactly on `v = 0` and, for the rest of that kick, sticks or
//! breaks away, so there is no chattering. `friction = false` removes all of τ_f (including b).
//!
//! # Integration
//!
//! `params.substeps` fixed substeps per `step()` (default 20 × 25 µs at 500 µs). In each substep
//! the current is advanced with the exact solution of eq. (1) for the held voltage and motor
//! speed (`i → i_ss + (i − i_ss)·exp(−h·R/L_w)`, unconditionally stable for the 85 µs electrical
//! time constant), then the mechanics with velocity Verlet (kick–drift–kick) under the held
//! motor torque `Kt·i`. Torsion mode ≈ 326 rad/s gives ω·h ≈ 0.008.
//!
//! Defaults and provenance: `/work/shared/reference/papers-reading-notes.md`, "Joint B (paper
//! 001): given / assumed". `step()` is O(substeps), does not allocate and does not panic.

use crate::friction::MotorFriction;
use crate::two_mass::{finite_or_zero, saturate_symmetric, Substeps, TwoMassState};
use backdrive_types::kinetic_friction::kinetic_friction_coefficients;
use std::f64::consts::PI;

/// Physical parameters of joint B plus simulation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointBParams {
    /// Coil resistance R (IV.C), Ω.
    pub r_ohm: f64,
    /// Coil inductance L_w (assumed, RE-max 29 class), H.
    pub l_h: f64,
    /// Back-EMF constant Ke (assumed = Kt in SI), V·s/rad.
    pub ke_vs_per_rad: f64,
    /// Torque constant Kt (IV.C), Nm/A.
    pub kt_nm_per_a: f64,
    /// Supply voltage e_max of paper 001 eq. (10) (assumed), V.
    pub e_max_v: f64,
    /// Motor-side inertia J_M = Jn − J_A/γ², kg·m².
    pub j_m_kgm2: f64,
    /// Reduction ratio γ (IV.C).
    pub gamma: f64,
    /// Torsion-bar stiffness K_B (assumed, arm side), Nm/rad.
    pub k_b_nm_per_rad: f64,
    /// Damping ratio ζ_B of the torsion mode; D_B = 2·ζ_B·sqrt(K_B·J_red).
    pub zeta_b: f64,
    /// Arm inertia J_A (assumed), kg·m².
    pub j_a_kgm2: f64,
    /// Coulomb friction Fc (motor side), Nm.
    pub fc_nm: f64,
    /// Static (breakaway) friction Fs (motor side), Nm.
    pub fs_nm: f64,
    /// Viscous friction b (motor side), Nm·s/rad.
    pub b_nms_per_rad: f64,
    /// Stribeck velocity v_s (motor side), rad/s.
    pub vs_rad_s: f64,
    /// Motor encoder counts per motor revolution after quadrature decoding (512 CPT × 4).
    pub encoder_counts_per_rev: u32,
    /// Integration substeps per `step()` call (0 is treated as 1).
    pub substeps: u32,
    /// Motor-side friction on; `false` is the frictionless joint.
    pub friction: bool,
}

impl Default for JointBParams {
    fn default() -> Self {
        let gamma = 80.0;
        let j_a = 5.0e-3;
        let jn = 1.27e-5;
        Self {
            r_ohm: 2.36,
            l_h: 0.20e-3,
            ke_vs_per_rad: 2.58e-2,
            kt_nm_per_a: 2.58e-2,
            e_max_v: 12.0,
            // Jn − J_A/γ² = 1.1919e-5 kg·m², so the total inertia equals the paper's Jn.
            j_m_kgm2: jn - j_a / (gamma * gamma),
            gamma,
            k_b_nm_per_rad: 500.0,
            zeta_b: 0.05,
            j_a_kgm2: j_a,
            fc_nm: 0.020,
            fs_nm: 0.026,
            b_nms_per_rad: 5e-5,
            vs_rad_s: 1.0,
            encoder_counts_per_rev: 2048,
            substeps: 20,
            friction: true,
        }
    }
}

impl JointBParams {
    /// Reduced inertia of the torsion mode (arm side), `J_M·γ²·J_A / (J_M·γ² + J_A)`, kg·m².
    pub fn reduced_inertia_kgm2(&self) -> f64 {
        let jr = self.j_m_kgm2 * self.gamma * self.gamma;
        let sum = jr + self.j_a_kgm2;
        if sum.is_nan() || sum <= 0.0 {
            return 0.0;
        }
        jr * self.j_a_kgm2 / sum
    }

    /// Torsion-bar damping `D_B = 2·ζ_B·sqrt(K_B·J_red)` (arm side), Nm·s/rad (≈ 0.1532).
    pub fn d_b_nms_per_rad(&self) -> f64 {
        2.0 * self.zeta_b * (self.k_b_nm_per_rad * self.reduced_inertia_kgm2()).max(0.0).sqrt()
    }

    /// Undamped torsion-mode frequency `sqrt(K_B/J_red)`, rad/s (≈ 326.4).
    pub fn torsion_mode_rad_s(&self) -> f64 {
        (self.k_b_nm_per_rad / self.reduced_inertia_kgm2()).sqrt()
    }

    /// Total motor-side inertia with a rigid bar, `J_M + J_A/γ²` (= Jn by default), kg·m².
    pub fn total_inertia_kgm2(&self) -> f64 {
        self.j_m_kgm2 + self.j_a_kgm2 / (self.gamma * self.gamma)
    }

    /// Electrical time constant `L_w/R`, s (≈ 85 µs).
    pub fn electrical_time_constant_s(&self) -> f64 {
        self.l_h / self.r_ohm
    }

    /// Break-away voltage of a stalled motor, `Fs·R/Kt`, V (≈ 2.378).
    pub fn breakaway_voltage_v(&self) -> f64 {
        self.fs_nm * self.r_ohm / self.kt_nm_per_a
    }

    /// Motor encoder quantum `2π / counts`, rad (3.068e-3 by default).
    pub fn encoder_quantum_rad(&self) -> f64 {
        2.0 * PI / self.encoder_counts_per_rev.max(1) as f64
    }
}

/// Joint state. `stuck` is true while the motor is held at zero velocity by static friction.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointBState {
    pub theta_m_rad: f64,
    pub omega_m_rad_s: f64,
    pub theta_a_rad: f64,
    pub omega_a_rad_s: f64,
    pub current_a: f64,
    pub stuck: bool,
}

impl TwoMassState for JointBState {
    #[inline]
    fn drift(&mut self, h_s: f64) {
        self.theta_m_rad += h_s * self.omega_m_rad_s;
        self.theta_a_rad += h_s * self.omega_a_rad_s;
    }

    #[inline]
    fn motor_mut(&mut self) -> (&mut f64, &mut bool) {
        (&mut self.omega_m_rad_s, &mut self.stuck)
    }
}

/// Simulated joint B.
#[derive(Debug, Clone)]
pub struct JointB {
    params: JointBParams,
    d_b: f64,
    state: JointBState,
    e_applied_v: f64,
    tau_f_nm: f64,
    tau_e_nm: f64,
}

impl JointB {
    /// Joint at rest (all angles, speeds and the current zero, bar relaxed); stuck if friction is on.
    pub fn new(p: JointBParams) -> Self {
        let state = JointBState { stuck: p.friction, ..JointBState::default() };
        Self::with_state(p, state)
    }

    /// Joint in an arbitrary state (applied voltage 0).
    pub fn with_state(p: JointBParams, state: JointBState) -> Self {
        let mut j = Self {
            params: p,
            d_b: p.d_b_nms_per_rad(),
            state: JointBState::default(),
            e_applied_v: 0.0,
            tau_f_nm: 0.0,
            tau_e_nm: 0.0,
        };
        j.set_state(state);
        j
    }

    /// Overwrite the state. `stuck` is kept only if friction is on and the motor speed is exactly
    /// zero. Derived torques are refreshed.
    pub fn set_state(&mut self, state: JointBState) {
        self.state = state.with_stuck_only_at_rest(self.params.friction);
        self.update_outputs();
    }

    /// Paper 001 eq. (1) (`e_M = R·i + Ke·θ̇_M + L·di/dt`, solved exactly for the held voltage
    /// over each substep), paper 001 eq. (3) (`τ_M = Kt·i`) and eq. (2) (in `kick`), integrated.
    /// Advance by `dt_s` with the voltage command held (ZOH, PWM averaged, paper 001 eq. 10) and an
    /// external arm torque `tau_ext_nm` (positive pushes the arm forward). The command is
    /// saturated at ±e_max (NaN is applied as 0); a non-finite τ_ext is taken as 0. A
    /// non-positive or non-finite `dt_s` only updates the applied voltage. Never allocates.
    pub fn step(&mut self, dt_s: f64, e_cmd_v: f64, tau_ext_nm: f64) {
        let e = self.saturate(e_cmd_v);
        let tau_ext = finite_or_zero(tau_ext_nm);
        if let Some(substeps) = Substeps::of(dt_s, self.params.substeps) {
            let p = self.params;
            let h = substeps.h_s;
            // Exact current update factor for the held voltage/speed; L_w ≤ 0 means quasi-static.
            let tau_el = p.l_h / p.r_ohm;
            let decay = if tau_el.is_finite() && tau_el > 0.0 { (-h / tau_el).exp() } else { 0.0 };
            let exact = p.r_ohm > 0.0 && p.l_h > 0.0;
            let motor_torque_nm = |s: &mut JointBState| {
                let v_drive = e - p.ke_vs_per_rad * s.omega_m_rad_s;
                if exact {
                    let i_ss = v_drive / p.r_ohm;
                    s.current_a = i_ss + (s.current_a - i_ss) * decay;
                } else if p.l_h > 0.0 {
                    // Zero/negative resistance: forward Euler on paper 001 eq. (1).
                    s.current_a += h * (v_drive - p.r_ohm * s.current_a) / p.l_h;
                } else if p.r_ohm != 0.0 {
                    s.current_a = v_drive / p.r_ohm;
                }
                p.kt_nm_per_a * s.current_a // paper 001 eq. (3)
            };
            let kick = |s: &mut JointBState, tau_m: f64, h: f64| self.kick(s, tau_m, tau_ext, h);
            self.state = substeps.velocity_verlet(self.state, motor_torque_nm, kick);
        }
        self.update_outputs();
    }

    /// Current state.
    pub fn state(&self) -> JointBState {
        self.state
    }

    /// Parameters in use.
    pub fn params(&self) -> &JointBParams {
        &self.params
    }

    /// Voltage applied in the last step (after saturation at ±e_max), V.
    pub fn e_applied_v(&self) -> f64 {
        self.e_applied_v
    }

    /// True sensor (torsion-bar) torque τ_e = K_B(θ_A − θ_M/γ) + D_B(θ̇_A − θ̇_M/γ), Nm, at the
    /// current state. Positive drives the motor forward; equals +τ_ext at rest.
    pub fn tau_sensor_nm(&self) -> f64 {
        self.tau_e_nm
    }

    /// True friction torque on the motor (opposes τ_M in paper 001 eq. 2), Nm; while stuck it is the
    /// holding torque (|τ_f| ≤ Fs).
    pub fn tau_f_nm(&self) -> f64 {
        self.tau_f_nm
    }

    /// Paper 001 eq. (3): the motor torque `τ_M = Kt·i` at the current state, Nm.
    pub fn tau_m_nm(&self) -> f64 {
        self.params.kt_nm_per_a * self.state.current_a
    }

    /// Torsion-bar damping D_B in use, Nm·s/rad.
    pub fn d_b_nms_per_rad(&self) -> f64 {
        self.d_b
    }

    /// Motor encoder, multi-turn, `floor(θ_M / (2π/counts))` (saturating at the i64 limits, NaN → 0).
    pub fn encoder_counts(&self) -> i64 {
        (self.state.theta_m_rad / self.params.encoder_quantum_rad()).floor() as i64
    }

    /// Feed-forward model of paper 001 eq. (4) from the plant parameters: `(E_c, E_v)` with
    /// `E_c = Fc·R/Kt` (V) and `E_v = R·b/Kt + Ke` (V·s/rad); 1.8295 V and 0.030374 V·s/rad
    /// ([`kinetic_friction_coefficients`]).
    pub fn ff_model(&self) -> (f64, f64) {
        let p = &self.params;
        kinetic_friction_coefficients(p.fc_nm, p.b_nms_per_rad, p.r_ohm, p.kt_nm_per_a, p.ke_vs_per_rad)
    }

    /// Stored energy: kinetic + torsion bar + magnetic `½·L_w·i²`, J.
    pub fn energy_j(&self) -> f64 {
        let p = &self.params;
        let s = &self.state;
        let defl = s.theta_a_rad - s.theta_m_rad / p.gamma;
        0.5 * p.j_m_kgm2 * s.omega_m_rad_s * s.omega_m_rad_s
            + 0.5 * p.j_a_kgm2 * s.omega_a_rad_s * s.omega_a_rad_s
            + 0.5 * p.k_b_nm_per_rad * defl * defl
            + 0.5 * p.l_h * s.current_a * s.current_a
    }

    // ---- internals ----

    fn saturate(&mut self, cmd: f64) -> f64 {
        let (e, _saturated) = saturate_symmetric(cmd, self.params.e_max_v.abs());
        self.e_applied_v = e;
        e
    }

    /// Torsion-bar torque τ_e (positive drives the motor forward).
    #[inline]
    fn bar_torque(&self, s: &JointBState) -> f64 {
        let p = &self.params;
        p.k_b_nm_per_rad * (s.theta_a_rad - s.theta_m_rad / p.gamma)
            + self.d_b * (s.omega_a_rad_s - s.omega_m_rad_s / p.gamma)
    }

    /// The motor-side friction model.
    #[inline]
    fn friction(&self) -> MotorFriction {
        let p = &self.params;
        MotorFriction::new(p.fc_nm, p.fs_nm, p.b_nms_per_rad, p.vs_rad_s, p.friction)
    }

    /// Velocity kick of both inertias over `h` with torques evaluated at `s`: the arm on the
    /// torsion bar, and paper 001 eq. (2), `J·θ̈_M = τ_M − τ_f + τ_e/γ` (the friction, with
    /// stick, in [`MotorFriction::kick`]).
    #[inline]
    fn kick(&self, s: &mut JointBState, tau_m: f64, tau_ext: f64, h: f64) {
        let p = &self.params;
        let tau_e = self.bar_torque(s);
        s.omega_a_rad_s += h * (tau_ext - tau_e) / p.j_a_kgm2;
        // Paper 001 eq. (2).
        s.kick_motor(&self.friction(), tau_m + tau_e / p.gamma, p.j_m_kgm2, h);
    }

    fn update_outputs(&mut self) {
        let p = self.params;
        let s = self.state;
        self.tau_e_nm = self.bar_torque(&s);
        let tau_drive = p.kt_nm_per_a * s.current_a + self.tau_e_nm / p.gamma;
        self.tau_f_nm = self.friction().acting(s.omega_m_rad_s, tau_drive);
    }
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    const TS: f64 = 500e-6;

    fn run(j: &mut JointB, seconds: f64, e: f64, tau_ext: f64) {
        let n = (seconds / TS).round() as usize;
        for _ in 0..n {
            j.step(TS, e, tau_ext);
        }
    }

    #[test]
    fn defaults_match_notes() {
        let p = JointBParams::default();
        assert!((p.j_m_kgm2 - 1.1919e-5).abs() < 1e-9, "J_M = {}", p.j_m_kgm2);
        assert!((p.total_inertia_kgm2() - 1.27e-5).abs() < 1e-15);
        assert!((p.torsion_mode_rad_s() - 326.0).abs() < 1.0, "ω_B = {}", p.torsion_mode_rad_s());
        assert!((p.d_b_nms_per_rad() - 0.1532).abs() < 5e-4, "D_B = {}", p.d_b_nms_per_rad());
        assert!((p.electrical_time_constant_s() - 84.7e-6).abs() < 1e-6);
        assert!((p.breakaway_voltage_v() - 2.378).abs() < 1e-3);
        assert!((p.encoder_quantum_rad() - 3.068e-3).abs() < 1e-6);
    }

    #[test]
    fn ff_model_matches_notes() {
        let (ec, ev) = JointB::new(JointBParams::default()).ff_model();
        assert!((ec - 1.8295).abs() < 1e-4, "E_c = {ec}");
        assert!((ev - 0.030374).abs() < 1e-6, "E_v = {ev}");
    }

    #[test]
    fn steady_no_load_speed_obeys_eq4() {
        for &e in &[3.0, 6.0, 10.0, -7.5] {
            let mut j = JointB::new(JointBParams::default());
            run(&mut j, 1.0, e, 0.0);
            let w = j.state().omega_m_rad_s;
            let p = j.params();
            let tau_f = p.fc_nm * w.signum() + p.b_nms_per_rad * w;
            let rhs =
                backdrive_types::kinetic_friction::no_load_voltage(p.r_ohm, p.kt_nm_per_a, p.ke_vs_per_rad, tau_f, w);
            assert!(((rhs - e) / e).abs() < 5e-3, "e = {e}: paper 001 eq. (4) gives {rhs} at ω = {w}");
            let (ec, ev) = j.ff_model();
            let w_pred = (e - ec * e.signum()) / ev;
            assert!(((w - w_pred) / w_pred).abs() < 5e-3, "ω = {w}, predicted {w_pred}");
            // At steady speed the bar carries no torque (no load).
            assert!(j.tau_sensor_nm().abs() < 1e-6, "τ_e = {}", j.tau_sensor_nm());
            assert!((j.state().omega_a_rad_s - w / p.gamma).abs() < 1e-6);
        }
    }

    #[test]
    fn stalled_motor_stays_stalled_below_breakaway() {
        let mut j = JointB::new(JointBParams::default());
        let e_ba = j.params().breakaway_voltage_v();
        for &e in &[0.5, 2.0, e_ba - 0.01, -(e_ba - 0.01)] {
            run(&mut j, 0.5, e, 0.0);
            let s = j.state();
            assert!(s.stuck, "e = {e}");
            assert_eq!(s.theta_m_rad, 0.0);
            assert_eq!(s.omega_m_rad_s, 0.0);
            assert_eq!(j.encoder_counts(), 0);
            assert!((j.tau_f_nm() - j.tau_m_nm()).abs() < 1e-12);
            assert!((s.current_a - e / j.params().r_ohm).abs() < 1e-9);
        }
        run(&mut j, 0.5, e_ba + 0.02, 0.0);
        assert!(!j.state().stuck && j.state().omega_m_rad_s > 0.0, "breaks away above {e_ba} V");
    }

    #[test]
    fn coasting_motor_stops_without_chatter() {
        let mut j = JointB::new(JointBParams::default());
        run(&mut j, 0.5, 6.0, 0.0);
        assert!(j.state().omega_m_rad_s > 100.0);
        let mut stopped_at = None;
        for k in 0..2000 {
            j.step(TS, 0.0, 0.0);
            let w = j.state().omega_m_rad_s;
            assert!(w >= 0.0, "velocity reversed at step {k}: {w}");
            if w == 0.0 && stopped_at.is_none() {
                stopped_at = Some(k);
            }
            if stopped_at.is_some() {
                assert_eq!(w, 0.0, "restarted at step {k}");
                assert!(j.state().stuck);
            }
        }
        assert!(stopped_at.is_some());
        // Once stuck the encoder does not move any more.
        let c = j.encoder_counts();
        run(&mut j, 0.2, 0.0, 0.0);
        assert_eq!(j.encoder_counts(), c);
    }

    #[test]
    fn sinusoidal_voltage_reversals_do_not_chatter() {
        let mut j = JointB::new(JointBParams::default());
        let mut changes = 0;
        let mut prev = 0.0f64;
        for k in 0..8000 {
            let t = k as f64 * TS;
            j.step(TS, 4.0 * (2.0 * PI * 1.0 * t).sin(), 0.0);
            let w = j.state().omega_m_rad_s;
            if w != 0.0 {
                if prev != 0.0 && (w > 0.0) != (prev > 0.0) {
                    changes += 1;
                }
                prev = w;
            }
        }
        // 4 s at 1 Hz: one reversal per half period at most (8), no chatter.
        assert!(changes <= 8, "{changes} sign changes");
    }

    #[test]
    fn torsion_mode_shows_in_free_oscillation() {
        let mut p = JointBParams::default();
        p.friction = false;
        let s0 = JointBState { theta_a_rad: 1e-3, ..JointBState::default() };
        let mut j = JointB::with_state(p, s0);
        let dt = 50e-6;
        let mut prev = j.tau_sensor_nm();
        let mut crossings = Vec::new();
        for k in 1..=4000 {
            j.step(dt, 0.0, 0.0);
            let tau = j.tau_sensor_nm();
            if (prev > 0.0) != (tau > 0.0) {
                let frac = prev / (prev - tau);
                crossings.push((k as f64 - 1.0 + frac) * dt);
            }
            prev = tau;
        }
        assert!(crossings.len() >= 10);
        let n = crossings.len() - 1;
        let half_period = (crossings[n] - crossings[0]) / n as f64;
        let w = PI / half_period;
        let wn = p.torsion_mode_rad_s();
        assert!(((w - wn) / wn).abs() < 0.01, "ω = {w}, sqrt(K_B/J_red) = {wn}");
    }

    #[test]
    fn conservative_variant_conserves_energy() {
        let mut p = JointBParams::default();
        p.friction = false;
        p.zeta_b = 0.0;
        p.ke_vs_per_rad = 0.0;
        p.kt_nm_per_a = 0.0;
        let s0 = JointBState { theta_a_rad: 2e-3, omega_m_rad_s: 5.0, ..JointBState::default() };
        let mut j = JointB::with_state(p, s0);
        let e0 = j.energy_j();
        let mut worst = 0.0f64;
        for _ in 0..4000 {
            j.step(TS, 0.0, 0.0);
            worst = worst.max(((j.energy_j() - e0) / e0).abs());
        }
        assert!(worst < 1e-4, "relative energy error {worst}");
    }

    #[test]
    fn default_damped_joint_dissipates_energy() {
        let mut p = JointBParams::default();
        p.friction = false;
        let s0 = JointBState { theta_a_rad: 2e-3, omega_m_rad_s: 20.0, current_a: 0.3, ..JointBState::default() };
        let mut j = JointB::with_state(p, s0);
        let e0 = j.energy_j();
        let mut prev = e0;
        for k in 0..4000 {
            j.step(TS, 0.0, 0.0);
            let e = j.energy_j();
            assert!(e.is_finite());
            assert!(e <= prev * (1.0 + 1e-4) + 1e-15, "energy grew at step {k}: {prev} → {e}");
            prev = e;
        }
        assert!(prev < 0.01 * e0, "E = {prev} of {e0}");
    }

    #[test]
    fn sign_convention_and_backdrive_threshold() {
        // Static arm load below Fs·γ = 2.08 Nm: motor stays stuck and τ_e settles at +τ_ext.
        let mut j = JointB::new(JointBParams::default());
        run(&mut j, 1.0, 0.0, 1.0);
        assert!(j.state().stuck);
        assert!((j.tau_sensor_nm() - 1.0).abs() < 1e-3, "τ_e = {}", j.tau_sensor_nm());
        assert!(j.state().theta_a_rad > 0.0);
        // Above it the arm backdrives the motor forward.
        let mut j = JointB::new(JointBParams::default());
        run(&mut j, 0.5, 0.0, 3.0);
        assert!(!j.state().stuck && j.state().theta_m_rad > 0.0 && j.state().omega_m_rad_s > 0.0);
    }

    #[test]
    fn saturation_of_voltage() {
        let mut j = JointB::new(JointBParams::default());
        j.step(TS, 100.0, 0.0);
        assert_eq!(j.e_applied_v(), 12.0);
        j.step(TS, -100.0, 0.0);
        assert_eq!(j.e_applied_v(), -12.0);
        j.step(TS, f64::NAN, 0.0);
        assert_eq!(j.e_applied_v(), 0.0);
        j.step(TS, 7.2, 0.0);
        assert_eq!(j.e_applied_v(), 7.2);
    }

    #[test]
    fn encoder_quantisation() {
        let p = JointBParams::default();
        let q = 2.0 * PI / 2048.0;
        let mut j = JointB::new(p);
        for &(theta, counts) in &[(0.0, 0), (2.0 * PI, 2048), (-1e-9, -1), (2.5 * q, 2), (-2.5 * q, -3), (100.0, 32594)]
        {
            j.set_state(JointBState { theta_m_rad: theta, ..JointBState::default() });
            assert_eq!(j.encoder_counts(), counts, "θ = {theta}");
        }
        j.set_state(JointBState { theta_m_rad: f64::NAN, ..JointBState::default() });
        assert_eq!(j.encoder_counts(), 0);
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let mut j = JointB::new(JointBParams::default());
        for &dt in &[0.0, -1.0, f64::NAN, f64::INFINITY, 1e-12, 1.0] {
            for &e in &[0.0, f64::NAN, f64::INFINITY, -f64::INFINITY, 1e9] {
                for &t in &[0.0, f64::NAN, f64::INFINITY, 1e6] {
                    j.step(dt, e, t);
                }
            }
        }
        let mut j = JointB::new(JointBParams { substeps: 0, l_h: 0.0, vs_rad_s: 0.0, ..JointBParams::default() });
        run(&mut j, 0.1, 6.0, 0.0);
        assert!(j.state().omega_m_rad_s.is_finite());
        let mut j = JointB::new(JointBParams {
            r_ohm: 0.0,
            encoder_counts_per_rev: 0,
            kt_nm_per_a: 0.0,
            ..JointBParams::default()
        });
        run(&mut j, 0.01, 6.0, 0.0);
        let _ = (j.encoder_counts(), j.ff_model(), j.tau_f_nm(), j.energy_j());
    }
}
