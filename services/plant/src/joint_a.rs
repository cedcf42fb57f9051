//! Joint A: simulated torque-sensing pitch joint of Kawakami et al., "High-Fidelity Joint
//! Drive System by Torque Feedback Control Using High Precision Linear Encoder" (paper 000).
//!
//! Two-mass model, all quantities SI, motor side before the reducer, link side after it:
//!
//! * link side (eq. 1): `J_L·θ̈_L = τ_t + τ_ext − τ_g(θ_L)`, `τ_g = m·g·l_c·sin θ_L`
//!   (θ_L = 0 is the link hanging down);
//! * motor side (eq. 2): `J_m·θ̈_m = τ_m − τ_t/N − τ_f(θ̇_m)`;
//! * joint torque (eq. 3 plus structural damping): `τ_t = K·(θ_m/N − θ_L) + D·(θ̇_m/N − θ̇_L)`.
//!
//! Friction `τ_f` acts on the motor side: Stribeck + viscous while slipping,
//! `τ_f = sgn(v)·(Fc + (Fs − Fc)·exp(−(v/v_s)²)) + b·v`, and Karnopp-style stick at `v = 0`
//! (friction balances the driving torque `τ_m − τ_t/N` up to `Fs`). A substep that would
//! carry the motor velocity through zero lands exactly on `v = 0` and, for the rest of that
//! substep, sticks or breaks away, so there is no chattering around zero velocity.
//!
//! Integration: fixed substeps of velocity Verlet (kick–drift–kick), second order and
//! symplectic for the conservative part; the motor torque command is held (ZOH) over the
//! control period. Stable for ω·h ≪ 2; the sensor-only spring (3.0e5 Nm/rad, joint mode
//! ≈ 3.9e3 rad/s) gives ω·h ≈ 0.1 at 25 µs substeps.
//!
//! Parameter defaults and their provenance: `/work/shared/reference/papers-reading-notes.md`,
//! section "Joint A". `step()` does not allocate and does not panic.

use crate::friction::MotorFriction;
use crate::two_mass::{finite_or_zero, saturate_symmetric, Substeps, TwoMassState};
use std::f64::consts::PI;

/// Torsional stiffness of the Torque Encoder alone (Table I), Nm/rad.
pub const K_SENSOR_NM_PER_RAD: f64 = 3.0e5;
/// Harmonic Drive size-20 stiffness (assumed, catalogue order of magnitude), Nm/rad.
pub const K_HD_NM_PER_RAD: f64 = 1.3e4;
/// Default joint stiffness: HD and sensor in series, `1/(1/K_sensor + 1/K_HD)`, Nm/rad.
pub const K_SERIES_NM_PER_RAD: f64 = 1.246e4;
/// Assumed structural damping ratio of the joint mode (no source).
pub const ZETA_JOINT: f64 = 0.05;
/// Standard gravity, m/s².
pub const G_M_S2: f64 = 9.81;

/// Link-side gravity torque `τ_g = m·g·l_c·sin θ_L` of paper 000 eq. (1), Nm (θ_L = 0 hanging
/// down), shared with the controller.
pub use backdrive_types::link_gravity::gravity_torque_nm;

/// Physical parameters of joint A plus simulation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointAParams {
    /// Reduction ratio N (Table II).
    pub n: f64,
    /// Motor-side inertia J_m (rotor + wave generator), kg·m².
    pub j_m_kgm2: f64,
    /// Link-side inertia J_L, kg·m².
    pub j_l_kgm2: f64,
    /// Joint stiffness K of paper 000 eq. (3), link coordinates, Nm/rad.
    pub k_nm_per_rad: f64,
    /// Joint damping D (link coordinates), Nm·s/rad.
    pub d_nms_per_rad: f64,
    /// Coulomb friction Fc (motor side), Nm.
    pub fc_nm: f64,
    /// Static (breakaway) friction Fs (motor side), Nm.
    pub fs_nm: f64,
    /// Viscous friction b (motor side), Nm·s/rad.
    pub b_nms_per_rad: f64,
    /// Stribeck velocity v_s (motor side), rad/s.
    pub vs_rad_s: f64,
    /// Gravity torque amplitude m·g·l_c, Nm.
    pub mgl_nm: f64,
    /// Motor torque limit (symmetric), Nm.
    pub tau_m_max_nm: f64,
    /// Motor encoder counts per motor revolution (used literally, no quadrature factor).
    pub encoder_counts_per_rev: u32,
    /// Torque Encoder incremental channel resolution, Nm.
    pub te_inc_resolution_nm: f64,
    /// Torque Encoder absolute channel resolution, Nm.
    pub te_abs_resolution_nm: f64,
    /// Integration substeps per `step()` call (0 is treated as 1).
    pub substeps: u32,
    /// Motor-side friction on; `false` is the frictionless ("ideal") joint.
    pub friction: bool,
    /// Link-side gravity on.
    pub gravity: bool,
}

impl Default for JointAParams {
    /// Joint A defaults: series HD + sensor spring, D from ζ = 0.05 (≈ 1.556 Nm·s/rad).
    fn default() -> Self {
        let n = 100.0;
        let j_m = 2.94e-5;
        let j_l = 2.08e-2;
        let k = K_SERIES_NM_PER_RAD;
        Self {
            n,
            j_m_kgm2: j_m,
            j_l_kgm2: j_l,
            k_nm_per_rad: k,
            d_nms_per_rad: Self::damping_from_zeta(k, j_m, n, j_l, ZETA_JOINT),
            fc_nm: 0.030,
            fs_nm: 0.040,
            b_nms_per_rad: 2.0e-4,
            vs_rad_s: 1.0,
            mgl_nm: 0.765,
            tau_m_max_nm: 1.0,
            encoder_counts_per_rev: 1000,
            te_inc_resolution_nm: 6.3e-2,
            te_abs_resolution_nm: 3.2e-1,
            substeps: 20,
            friction: true,
            gravity: true,
        }
    }
}

impl JointAParams {
    /// Joint damping in link coordinates for damping ratio `zeta` of the joint (torsion) mode:
    /// `D = 2·ζ·sqrt(K·J_red)`, `J_red = J_m·N²·J_L / (J_m·N² + J_L)` (kg·m², link side).
    /// With the defaults and ζ = 0.05 this gives 1.5558 Nm·s/rad (notes: 1.556).
    pub fn damping_from_zeta(k: f64, j_m: f64, n: f64, j_l: f64, zeta: f64) -> f64 {
        let j_m_reflected = j_m * n * n;
        let sum = j_m_reflected + j_l;
        if sum.is_nan() || sum <= 0.0 {
            return 0.0;
        }
        let j_red = j_m_reflected * j_l / sum;
        2.0 * zeta * (k * j_red).max(0.0).sqrt()
    }

    /// Sensor-only variant: K = 3.0e5 Nm/rad (Table I), D recomputed for ζ = 0.05.
    pub fn sensor_only() -> Self {
        let mut p = Self::default();
        p.k_nm_per_rad = K_SENSOR_NM_PER_RAD;
        p.d_nms_per_rad = Self::damping_from_zeta(p.k_nm_per_rad, p.j_m_kgm2, p.n, p.j_l_kgm2, ZETA_JOINT);
        p
    }

    /// Total inertia seen at the link with a rigid joint, `J_m·N² + J_L` (paper 000 eq. 14 with
    /// K_t = 0), kg·m².
    pub fn rigid_link_inertia_kgm2(&self) -> f64 {
        self.j_m_kgm2 * self.n * self.n + self.j_l_kgm2
    }

    /// Natural frequency of the free joint (torsion) mode, `sqrt(K/J_red)`, rad/s.
    pub fn joint_mode_rad_s(&self) -> f64 {
        let jr = self.j_m_kgm2 * self.n * self.n;
        let j_red = jr * self.j_l_kgm2 / (jr + self.j_l_kgm2);
        (self.k_nm_per_rad / j_red).sqrt()
    }

    /// Motor encoder quantum `2π / counts`, rad.
    pub fn motor_encoder_quantum_rad(&self) -> f64 {
        2.0 * PI / self.encoder_counts_per_rev as f64
    }
}

/// Mechanical state. `stuck` is true while the motor is held at zero velocity by static friction.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointAState {
    pub theta_m_rad: f64,
    pub omega_m_rad_s: f64,
    pub theta_l_rad: f64,
    pub omega_l_rad_s: f64,
    pub stuck: bool,
}

impl TwoMassState for JointAState {
    #[inline]
    fn drift(&mut self, h_s: f64) {
        self.theta_m_rad += h_s * self.omega_m_rad_s;
        self.theta_l_rad += h_s * self.omega_l_rad_s;
    }

    #[inline]
    fn motor_mut(&mut self) -> (&mut f64, &mut bool) {
        (&mut self.omega_m_rad_s, &mut self.stuck)
    }
}

/// Raw hardware registers as a real interface card would expose them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointARegisters {
    /// Motor encoder, multi-turn, `floor(θ_m / (2π/counts))`.
    pub motor_encoder_counts: i64,
    /// Torque Encoder incremental channel, `round(τ_t / te_inc_resolution_nm)`.
    pub te_incremental_counts: i64,
    /// Torque Encoder absolute channel, `round(τ_t / te_abs_resolution_nm)`.
    pub te_absolute_counts: i64,
}

/// Simulated joint A (paper 000 eqs. 1–3 with friction, damping, saturation and quantised sensors).
#[derive(Debug, Clone)]
pub struct JointA {
    params: JointAParams,
    state: JointAState,
    tau_m_applied_nm: f64,
    tau_f_nm: f64,
    tau_t_nm: f64,
    saturated: bool,
}

impl JointA {
    /// Joint at rest, hanging down (θ_m = θ_L = 0, spring relaxed); stuck if friction is on.
    pub fn new(params: JointAParams) -> Self {
        let state = JointAState { stuck: params.friction, ..JointAState::default() };
        Self::with_state(params, state)
    }

    /// Start in static equilibrium at link angle `theta_l0_rad`, at rest: the spring is
    /// pre-deflected so that τ_t = τ_g(θ_L0) (paper 000 eq. 1 statics) and θ_m = N·(θ_L0 + τ_g/K).
    /// Holding τ_m = τ_g/N keeps it there (with or without friction).
    pub fn new_at_rest(params: JointAParams, theta_l0_rad: f64) -> Self {
        let tau_g = if params.gravity { gravity_torque_nm(params.mgl_nm, theta_l0_rad) } else { 0.0 };
        let deflection = if params.k_nm_per_rad != 0.0 { tau_g / params.k_nm_per_rad } else { 0.0 };
        let state = JointAState {
            theta_m_rad: params.n * (theta_l0_rad + deflection),
            omega_m_rad_s: 0.0,
            theta_l_rad: theta_l0_rad,
            omega_l_rad_s: 0.0,
            stuck: params.friction,
        };
        Self::with_state(params, state)
    }

    /// Joint in an arbitrary state (no command applied yet).
    pub fn with_state(params: JointAParams, state: JointAState) -> Self {
        let mut j = Self {
            params,
            state: JointAState::default(),
            tau_m_applied_nm: 0.0,
            tau_f_nm: 0.0,
            tau_t_nm: 0.0,
            saturated: false,
        };
        j.set_state(state);
        j
    }

    /// Overwrite the mechanical state (e.g. for tests or re-initialisation). `stuck` is kept only
    /// if friction is on and the motor velocity is exactly zero. Derived torques are refreshed.
    pub fn set_state(&mut self, state: JointAState) {
        self.state = state.with_stuck_only_at_rest(self.params.friction);
        self.update_outputs();
    }

    /// Advance by `dt_s` with the motor torque command held (ZOH) and an external link torque
    /// `tau_ext_nm` (paper 000 eq. 1). The command is saturated at ±`tau_m_max_nm` first (a NaN command
    /// is applied as 0 and reported as saturated; a non-finite τ_ext is taken as 0).
    /// Uses `params.substeps` velocity-Verlet substeps. A non-positive or non-finite `dt_s`
    /// only updates the applied command. Never allocates.
    pub fn step(&mut self, dt_s: f64, tau_m_cmd_nm: f64, tau_ext_nm: f64) {
        let tau_m = self.saturate(tau_m_cmd_nm);
        let tau_ext = finite_or_zero(tau_ext_nm);
        if let Some(substeps) = Substeps::of(dt_s, self.params.substeps) {
            // A kick changes only velocities, so the second kick of a substep and the first of
            // the next see the same θ_L: its gravity torque (a sine) is computed once for both.
            let gravity = std::cell::Cell::new((f64::NAN, 0.0));
            let kick = |s: &mut JointAState, tau_m: f64, h: f64| {
                let (theta, g) = gravity.get();
                let tau_g = if theta.to_bits() == s.theta_l_rad.to_bits() {
                    g
                } else {
                    let g = self.gravity_at(s.theta_l_rad);
                    gravity.set((s.theta_l_rad, g));
                    g
                };
                self.kick(s, tau_m, tau_ext, tau_g, h)
            };
            self.state = substeps.velocity_verlet(self.state, |_| tau_m, kick);
        }
        self.update_outputs();
    }

    /// Current mechanical state.
    pub fn state(&self) -> JointAState {
        self.state
    }

    /// Parameters in use.
    pub fn params(&self) -> &JointAParams {
        &self.params
    }

    /// Motor torque actually applied in the last step (after saturation), Nm.
    pub fn tau_m_applied_nm(&self) -> f64 {
        self.tau_m_applied_nm
    }

    /// True if the last step's command exceeded ±`tau_m_max_nm` (or was NaN).
    pub fn saturated(&self) -> bool {
        self.saturated
    }

    /// True joint torque (spring + damper, paper 000 eq. 3), link side, Nm, at the current state.
    pub fn tau_t_nm(&self) -> f64 {
        self.tau_t_nm
    }

    /// True friction torque acting on the motor (sign as in paper 000 eq. 2: it opposes τ_m), Nm,
    /// at the current state; while stuck it is the holding torque (|τ_f| ≤ Fs).
    pub fn tau_f_nm(&self) -> f64 {
        self.tau_f_nm
    }

    /// Link-side gravity torque τ_g(θ_L) of paper 000 eq. (1), Nm (0 if gravity is off).
    pub fn tau_g_nm(&self) -> f64 {
        self.gravity_at(self.state.theta_l_rad)
    }

    /// Total mechanical energy: kinetic + spring + gravity potential `m·g·l_c·(1 − cos θ_L)`, J.
    pub fn mechanical_energy_j(&self) -> f64 {
        let p = &self.params;
        let s = &self.state;
        let defl = s.theta_m_rad / p.n - s.theta_l_rad;
        let grav = if p.gravity { p.mgl_nm * (1.0 - s.theta_l_rad.cos()) } else { 0.0 };
        0.5 * p.j_m_kgm2 * s.omega_m_rad_s * s.omega_m_rad_s
            + 0.5 * p.j_l_kgm2 * s.omega_l_rad_s * s.omega_l_rad_s
            + 0.5 * p.k_nm_per_rad * defl * defl
            + grav
    }

    /// Quantised sensors: motor encoder `floor(θ_m / (2π/counts))`; Torque Encoder channels
    /// `round(τ_t / resolution)` (half away from zero) of the true joint torque τ_t.
    /// Out-of-range values saturate at the i64 limits (NaN reads 0).
    pub fn registers(&self) -> JointARegisters {
        let p = &self.params;
        let q = p.motor_encoder_quantum_rad();
        JointARegisters {
            motor_encoder_counts: (self.state.theta_m_rad / q).floor() as i64,
            te_incremental_counts: (self.tau_t_nm / p.te_inc_resolution_nm).round() as i64,
            te_absolute_counts: (self.tau_t_nm / p.te_abs_resolution_nm).round() as i64,
        }
    }

    // ---- internals ----

    fn saturate(&mut self, cmd: f64) -> f64 {
        let (tau, sat) = saturate_symmetric(cmd, self.params.tau_m_max_nm);
        self.tau_m_applied_nm = tau;
        self.saturated = sat;
        tau
    }

    #[inline]
    fn gravity_at(&self, theta_l: f64) -> f64 {
        if self.params.gravity {
            gravity_torque_nm(self.params.mgl_nm, theta_l)
        } else {
            0.0
        }
    }

    /// Paper 000 eq. (3) plus the structural damping:
    /// `τ_t = K·(θ_m/N − θ_L) + D·(θ̇_m/N − θ̇_L)` (link side, Nm).
    #[inline]
    fn joint_torque(&self, s: &JointAState) -> f64 {
        let p = &self.params;
        p.k_nm_per_rad * (s.theta_m_rad / p.n - s.theta_l_rad)
            + p.d_nms_per_rad * (s.omega_m_rad_s / p.n - s.omega_l_rad_s)
    }

    /// The motor-side friction model.
    #[inline]
    fn friction(&self) -> MotorFriction {
        let p = &self.params;
        MotorFriction::new(p.fc_nm, p.fs_nm, p.b_nms_per_rad, p.vs_rad_s, p.friction)
    }

    /// Velocity half-kick of both masses over `h` with forces evaluated at `s`: paper 000
    /// paper 000 eq. (1), `J_L·θ̈_L = τ_t + τ_ext − τ_g(θ_L)`, and eq. (2),
    /// `J_m·θ̈_m = τ_m − τ_t/N − τ_f` (the friction, with stick, in [`MotorFriction::kick`]).
    /// `tau_g`: the gravity torque at `s.theta_l_rad`.
    #[inline]
    fn kick(&self, s: &mut JointAState, tau_m: f64, tau_ext: f64, tau_g: f64, h: f64) {
        let p = &self.params;
        let tau_t = self.joint_torque(s);
        // Paper 000 eq. (1).
        s.omega_l_rad_s += h * (tau_t + tau_ext - tau_g) / p.j_l_kgm2;
        // Paper 000 eq. (2).
        s.kick_motor(&self.friction(), tau_m - tau_t / p.n, p.j_m_kgm2, h);
    }

    fn update_outputs(&mut self) {
        let p = self.params;
        let s = self.state;
        self.tau_t_nm = self.joint_torque(&s);
        let tau_drive = self.tau_m_applied_nm - self.tau_t_nm / p.n;
        self.tau_f_nm = self.friction().acting(s.omega_m_rad_s, tau_drive);
    }
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    const TS: f64 = 500e-6;

    fn sign_changes(prev: &mut f64, w: f64, count: &mut u32) {
        if w != 0.0 {
            if *prev != 0.0 && (w > 0.0) != (*prev > 0.0) {
                *count += 1;
            }
            *prev = w;
        }
    }

    /// Joint A with the default parameters but gravity off, at rest (stuck).
    fn joint_without_gravity() -> JointA {
        JointA::new(JointAParams { gravity: false, ..JointAParams::default() })
    }

    #[test]
    fn damping_default_reproduces_notes() {
        let p = JointAParams::default();
        assert!((p.d_nms_per_rad - 1.556).abs() < 5e-4, "D = {}", p.d_nms_per_rad);
        // Series stiffness of HD and sensor.
        let ks = 1.0 / (1.0 / K_SENSOR_NM_PER_RAD + 1.0 / K_HD_NM_PER_RAD);
        assert!((ks - p.k_nm_per_rad).abs() / ks < 1e-3);
        assert!((p.joint_mode_rad_s() - 800.9).abs() < 1.0);
        assert!((p.rigid_link_inertia_kgm2() - 0.3148).abs() < 1e-9);
    }

    #[test]
    fn rest_hanging_down_stays_stuck() {
        let mut j = JointA::new(JointAParams::default());
        assert!(j.state().stuck);
        for _ in 0..4000 {
            j.step(TS, 0.0, 0.0);
            assert!(j.state().stuck);
        }
        let s = j.state();
        assert_eq!(s.theta_m_rad, 0.0);
        assert_eq!(s.theta_l_rad, 0.0);
        assert_eq!(s.omega_m_rad_s, 0.0);
        assert_eq!(s.omega_l_rad_s, 0.0);
        assert_eq!(j.tau_f_nm(), 0.0);
    }

    #[test]
    fn pre_deflected_at_rest_zero_command_holds_by_friction() {
        // τ_t/N at 0.3 rad is 2.3e-3 Nm < Fs: zero command, the motor stays stuck.
        let mut j = JointA::new_at_rest(JointAParams::default(), 0.3);
        let s0 = j.state();
        for _ in 0..4000 {
            j.step(TS, 0.0, 0.0);
            assert!(j.state().stuck);
        }
        let s = j.state();
        assert_eq!(s.theta_m_rad, s0.theta_m_rad);
        assert!((s.theta_l_rad - 0.3).abs() < 1e-9);
        assert!((j.tau_f_nm() + j.tau_t_nm() / 100.0).abs() < 1e-12);
    }

    #[test]
    fn below_static_friction_does_not_move() {
        let mut j = joint_without_gravity();
        for _ in 0..2000 {
            j.step(TS, 0.035, 0.0);
            assert!(j.state().stuck);
        }
        assert_eq!(j.state().theta_m_rad, 0.0);
        assert_eq!(j.state().omega_m_rad_s, 0.0);
        assert!((j.tau_f_nm() - 0.035).abs() < 1e-12);
    }

    #[test]
    fn above_static_friction_moves_without_chatter() {
        let mut j = joint_without_gravity();
        let (mut prev, mut changes) = (0.0, 0u32);
        for _ in 0..2000 {
            j.step(TS, 0.05, 0.0);
            sign_changes(&mut prev, j.state().omega_m_rad_s, &mut changes);
        }
        let s = j.state();
        assert!(!s.stuck);
        assert!(s.theta_m_rad > 1.0 && s.omega_m_rad_s > 0.0, "{s:?}");
        assert!(changes <= 2, "sign changes {changes}");
    }

    #[test]
    fn coasting_motor_stops_and_sticks_without_chatter() {
        let mut j = joint_without_gravity();
        j.set_state(JointAState { omega_m_rad_s: 20.0, omega_l_rad_s: 0.2, ..JointAState::default() });
        let (mut prev, mut changes) = (0.0, 0u32);
        let mut stick_events = 0u32;
        let mut was_stuck = false;
        for _ in 0..2000 {
            j.step(TS, 0.0, 0.0);
            sign_changes(&mut prev, j.state().omega_m_rad_s, &mut changes);
            let st = j.state().stuck;
            if st && !was_stuck {
                stick_events += 1;
            }
            was_stuck = st;
        }
        assert!(j.state().stuck);
        assert_eq!(j.state().omega_m_rad_s, 0.0);
        assert!(changes <= 2 && stick_events <= 3, "changes {changes}, sticks {stick_events}");
    }

    #[test]
    fn sinusoidal_command_reversals_do_not_chatter() {
        let mut j = joint_without_gravity();
        let (mut prev, mut changes) = (0.0, 0u32);
        // 1 Hz, 0.06 Nm amplitude for 2 s: about 4 reversals expected.
        for k in 0..4000 {
            let t = k as f64 * TS;
            j.step(TS, 0.06 * (2.0 * PI * t).sin(), 0.0);
            sign_changes(&mut prev, j.state().omega_m_rad_s, &mut changes);
        }
        assert!((2..=6).contains(&changes), "sign changes {changes}");
    }

    #[test]
    fn gravity_compensated_equilibrium_holds() {
        for friction in [true, false] {
            let mut p = JointAParams::default();
            p.friction = friction;
            let mut j = JointA::new_at_rest(p, 0.5);
            assert!((j.tau_t_nm() - j.tau_g_nm()).abs() < 1e-12);
            let cmd = gravity_torque_nm(p.mgl_nm, 0.5) / p.n;
            for _ in 0..4000 {
                j.step(TS, cmd, 0.0);
                assert!((j.state().theta_l_rad - 0.5).abs() < 1e-3);
            }
            assert!((j.state().theta_l_rad - 0.5).abs() < 1e-6, "friction {friction}");
        }
    }

    #[test]
    fn frictionless_free_joint_acceleration_matches_eq14() {
        let mut p = JointAParams::default();
        p.friction = false;
        p.gravity = false;
        let mut j = JointA::new(p);
        let tau = 2.0;
        let mut w1 = 0.0;
        for k in 1..=1000 {
            j.step(TS, 0.0, tau);
            if k == 600 {
                w1 = j.state().omega_l_rad_s;
            }
        }
        let acc = (j.state().omega_l_rad_s - w1) / (400.0 * TS);
        let expected = tau / (p.j_m_kgm2 * p.n * p.n + p.j_l_kgm2);
        assert!(((acc - expected) / expected).abs() < 0.01, "acc {acc}, expected {expected}");
        // Motor follows the link (rigid-body mode): θ_m ≈ N·θ_L.
        let s = j.state();
        assert!((s.omega_m_rad_s / p.n - s.omega_l_rad_s).abs() < 1e-3 * s.omega_l_rad_s.abs());
    }

    #[test]
    fn saturation_applied_and_reported() {
        let mut p = JointAParams::default();
        p.gravity = false;
        p.friction = false;
        let mut j = JointA::new(p);
        j.step(TS, 2.5, 0.0);
        assert!(j.saturated());
        assert_eq!(j.tau_m_applied_nm(), 1.0);
        let w_sat = j.state().omega_m_rad_s;
        let mut j2 = JointA::new(p);
        j2.step(TS, 1.0, 0.0);
        assert!(!j2.saturated());
        assert_eq!(j2.state().omega_m_rad_s, w_sat);
        j.step(TS, -7.0, 0.0);
        assert!(j.saturated());
        assert_eq!(j.tau_m_applied_nm(), -1.0);
        j.step(TS, 0.3, 0.0);
        assert!(!j.saturated());
        assert_eq!(j.tau_m_applied_nm(), 0.3);
        j.step(TS, f64::NAN, f64::NAN);
        assert!(j.saturated());
        assert_eq!(j.tau_m_applied_nm(), 0.0);
        assert!(j.state().theta_m_rad.is_finite());
        j.step(TS, f64::INFINITY, 0.0);
        assert_eq!(j.tau_m_applied_nm(), 1.0);
    }

    /// H = T + V_spring + V_grav − τ_m·θ_m − τ_ext·θ_L; non-increasing for a constant input
    /// with dissipative damping and friction.
    fn storage(j: &JointA, tau_m: f64, tau_ext: f64) -> f64 {
        let s = j.state();
        j.mechanical_energy_j() - tau_m * s.theta_m_rad - tau_ext * s.theta_l_rad
    }

    #[test]
    fn stiff_sensor_only_variant_is_stable() {
        for (friction, zeta) in [(true, ZETA_JOINT), (false, ZETA_JOINT), (false, 0.0)] {
            let mut p = JointAParams::sensor_only();
            p.friction = friction;
            p.d_nms_per_rad = JointAParams::damping_from_zeta(p.k_nm_per_rad, p.j_m_kgm2, p.n, p.j_l_kgm2, zeta);
            assert_eq!(p.substeps, 20);
            let mut j = JointA::new(p);
            // Step command. Frictionless: the pendulum swings about sin θ = 0.6/0.765.
            // With friction it must exceed Fs, so the link swings over and spins up.
            let cmd = if friction { 0.05 } else { 0.006 };
            let h0 = storage(&j, cmd, 0.0);
            let mut e_max: f64 = 0.0;
            let mut h_max = h0;
            for _ in 0..4000 {
                j.step(TS, cmd, 0.0);
                let s = j.state();
                assert!(s.theta_m_rad.is_finite() && s.omega_m_rad_s.is_finite());
                e_max = e_max.max(j.mechanical_energy_j());
                h_max = h_max.max(storage(&j, cmd, 0.0));
            }
            // Bounded: the stored energy never exceeds the input work (passivity) by more
            // than a small integration error.
            assert!(e_max > 0.1 && e_max.is_finite(), "e_max {e_max}");
            assert!(h_max - h0 < 1e-3 * e_max, "friction {friction} zeta {zeta}: {}", h_max - h0);
            // Big step, saturated: still finite and at the rigid-body acceleration.
            let mut j = JointA::new(p);
            for _ in 0..4000 {
                j.step(TS, 5.0, 0.0);
            }
            let s = j.state();
            let w_bound = p.n * p.tau_m_max_nm * 2.0 / p.rigid_link_inertia_kgm2();
            assert!(s.omega_l_rad_s.is_finite() && s.omega_l_rad_s > 0.0);
            assert!(s.omega_l_rad_s < 1.01 * w_bound, "{s:?}");
            // Quasi-static joint torque: at most N·τ_m,max plus gravity, no resonance build-up.
            assert!(j.tau_t_nm().abs() < p.n * p.tau_m_max_nm + 1.0, "tau_t {}", j.tau_t_nm());
        }
    }

    #[test]
    fn register_quantisation() {
        let p = JointAParams::default();
        let q = 2.0 * PI / 1000.0;
        let k = p.k_nm_per_rad;
        let mut j = JointA::new(p);
        let mut set = |theta_m: f64, tau_t: f64| {
            // θ_L chosen so that the spring torque is tau_t (at rest, damper term zero).
            j.set_state(JointAState {
                theta_m_rad: theta_m,
                theta_l_rad: theta_m / p.n - tau_t / k,
                ..JointAState::default()
            });
            assert!((j.tau_t_nm() - tau_t).abs() < 1e-9);
            j.registers()
        };
        let r = set(0.0, 0.0);
        assert_eq!(r, JointARegisters::default());
        let r = set(2.5 * q, 0.1);
        assert_eq!((r.motor_encoder_counts, r.te_incremental_counts, r.te_absolute_counts), (2, 2, 0));
        let r = set(-0.001, -0.1);
        assert_eq!((r.motor_encoder_counts, r.te_incremental_counts, r.te_absolute_counts), (-1, -2, 0));
        let r = set(-2.5 * q, -0.2);
        assert_eq!((r.motor_encoder_counts, r.te_incremental_counts, r.te_absolute_counts), (-3, -3, -1));
        let r = set(-0.4 * q, 0.03); // 0.476 of a quantum rounds to 0
        assert_eq!((r.motor_encoder_counts, r.te_incremental_counts, r.te_absolute_counts), (-1, 0, 0));
        let r = set(1000.5 * q, 5.0); // one turn + half a count; 79.37 / 15.6
        assert_eq!((r.motor_encoder_counts, r.te_incremental_counts, r.te_absolute_counts), (1000, 79, 16));
        let r = set(0.0, -5.0);
        assert_eq!((r.te_incremental_counts, r.te_absolute_counts), (-79, -16));
    }

    #[test]
    fn registers_include_damper_torque() {
        let p = JointAParams::default();
        let j = JointA::with_state(p, JointAState { omega_l_rad_s: -0.1, ..JointAState::default() });
        assert!((j.tau_t_nm() - 0.1 * p.d_nms_per_rad).abs() < 1e-12);
        assert_eq!(j.registers().te_incremental_counts, 2); // 0.1556 / 0.063 = 2.47
    }

    #[test]
    fn open_loop_energy_conserved() {
        // Default series spring and the sensor-only spring (worst case, ω·h ≈ 0.1).
        for k in [K_SERIES_NM_PER_RAD, K_SENSOR_NM_PER_RAD] {
            let mut p = JointAParams::default();
            p.friction = false;
            p.gravity = false;
            p.d_nms_per_rad = 0.0;
            p.k_nm_per_rad = k;
            // Initial spring deflection of 5 Nm, both masses at rest.
            let mut j = JointA::with_state(p, JointAState { theta_m_rad: p.n * 5.0 / k, ..JointAState::default() });
            let e0 = j.mechanical_energy_j();
            assert!((e0 - 0.5 * 25.0 / k).abs() < 1e-12);
            let mut dev: f64 = 0.0;
            for _ in 0..2000 {
                j.step(TS, 0.0, 0.0);
                dev = dev.max(((j.mechanical_energy_j() - e0) / e0).abs());
            }
            assert!(dev < 5e-3, "K {k}: max relative energy deviation {dev}");
            // Momentum (link coordinates) is conserved: J_m·N·ω_m + J_L·ω_L = 0.
            let s = j.state();
            let l = p.j_m_kgm2 * p.n * s.omega_m_rad_s + p.j_l_kgm2 * s.omega_l_rad_s;
            assert!(l.abs() < 1e-12, "K {k}: momentum {l}");
        }
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let mut p = JointAParams::default();
        p.substeps = 0;
        p.encoder_counts_per_rev = 0;
        p.tau_m_max_nm = f64::NAN;
        p.vs_rad_s = 0.0;
        let mut j = JointA::new(p);
        j.step(TS, 0.5, 0.0);
        j.step(-1.0, 0.5, 0.0);
        j.step(f64::NAN, 0.5, 1e300);
        let _ = j.registers();
        let _ = JointA::new_at_rest(JointAParams { k_nm_per_rad: 0.0, ..JointAParams::default() }, 1.0);
        let _ = JointAParams::damping_from_zeta(-1.0, 0.0, 0.0, 0.0, 0.05);
    }
}
