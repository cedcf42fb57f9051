//! Tests of [`super::MotorSideCheck`] against closed-form motor-side physics (paper 000 eq. 2).

use super::*;
use std::f64::consts::TAU;

const TS: f64 = 5e-4;
const N: f64 = 100.0;
const J_M: f64 = 2.94e-5;
const L: f64 = 30.0;

fn observer() -> FrictionObserver {
    FrictionObserver::new(FrictionObserverParams { l_per_s: L, j_m_kgm2: J_M, gear_ratio: N })
}

/// The bound at rest from the module's table with joint A's numbers (link side, Nm).
fn rest_bound(p: &MotorSideParams) -> f64 {
    let g = L * TS;
    let q_w = p.encoder_resolution_rad / TS;
    p.torque_accuracy_nm
        + p.torque_resolution_nm
        + N * p.drive_torque_accuracy_nm
        + N * (p.static_friction_nm + p.viscous_friction_nms_per_rad * q_w)
        + N * (1.0 + 2.0 * g) * L * q_w * J_M * (1.0 + p.inertia_uncertainty)
}

/// A motor of inertia J_M under a held torque: exact (period-mean) difference velocities,
/// so the observer and the check see the true motion without quantisation.
struct Motor {
    theta: f64,
    v: f64,
    omega_meas: f64,
}

impl Motor {
    /// One period under the net torque `net_nm` (τ_m − τ_t/N − τ_f, held): returns ω_meas.
    fn step(&mut self, net_nm: f64, q_rad: Option<f64>) -> f64 {
        let a = net_nm / J_M;
        let th_prev = self.quantised(q_rad);
        self.theta += self.v * TS + 0.5 * a * TS * TS;
        self.v += a * TS;
        self.omega_meas = (self.quantised(q_rad) - th_prev) / TS;
        self.omega_meas
    }
    fn quantised(&self, q: Option<f64>) -> f64 {
        q.map_or(self.theta, |q| (self.theta / q).floor() * q)
    }
}

fn at_rest() -> Motor {
    Motor { theta: 0.0, v: 0.0, omega_meas: 0.0 }
}

/// A constant motor torque on the known inertia (no friction, τ_t held): θ̈_m = (τ_m − τ_t/N)/J_m
/// exactly; the check's filtered acceleration A goes to it as 1 − (1 − g)^k and the residual
/// is only the forward-Euler start: the first difference velocity from rest is the period's
/// mean, a·T_s/2, not a·T_s, so eq. (6) sees J_m·a/2 once, and the residual is
/// −N·g·J_m·(a/2)·(1 − g)^(k−1) (0.11 Nm, then decaying), inside the bound's sampling term.
#[test]
fn a_constant_torque_on_a_known_inertia_gives_its_acceleration_and_no_residual() {
    let (tau_m, tau_t) = (0.2, 5.0);
    let accel = (tau_m - tau_t / N) / J_M; // 5102 rad/s²
    let mut m = at_rest();
    let mut ob = observer();
    ob.reset(0.0);
    let mut c = MotorSideCheck::new(MotorSideParams::joint_a(), None);
    c.reset(0.0);
    let g = L * TS;
    for k in 1..=400 {
        let w = m.step(tau_m - tau_t / N, None);
        ob.update(tau_m, w, tau_t, TS);
        let st = c.update(&MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: w, tau_t_nm: tau_t, dt_s: TS }, Some(&ob));
        let start = -N * g * J_M * accel / 2.0 * (1.0 - g).powi(k - 1);
        assert!((st.residual_nm - start).abs() < 1e-9, "k={k}: {st:?} vs {start}");
        let sampling = g * N * 1.1 * (tau_m - tau_t / N - ob.tau_f_hat_nm()).abs() / 2.0;
        assert!(st.residual_nm.abs() <= sampling, "k={k}: {st:?}, sampling term {sampling}");
        assert!(!st.beyond && !st.untrusted);
        if k >= 2 {
            // the first difference velocity is half a period's motion from rest
            let want = accel * (1.0 - (1.0 - g).powi(k - 1));
            assert!((c.snapshot()[1] - want).abs() < 1e-6 * accel + 1.0, "k={k}: A {} vs {want}", c.snapshot()[1]);
        }
    }
}

/// A bias b on the measured torque: the observer's input is exactly −b/N per period (eq. 6),
/// so τ̂_f = −(b/N)(1 − (1 − g)^k) (eq. 8, forward Euler) and the residual is b(1 − (1 − g)^k),
/// which tends to b.
#[test]
fn a_bias_b_gives_the_residual_b() {
    for b in [30.0, -12.0, 3.0] {
        let (tau_m, tau_t) = (0.05, 1.0);
        let mut m = at_rest();
        let mut ob = observer();
        ob.reset(0.0);
        let mut c = MotorSideCheck::new(MotorSideParams::joint_a(), None);
        c.reset(0.0);
        let g = L * TS;
        m.step(tau_m - tau_t / N, None);
        let w0 = m.omega_meas;
        ob.reset(w0);
        c.reset(w0);
        let mut last = 0.0;
        for k in 1..=2000 {
            let w = m.step(tau_m - tau_t / N, None);
            ob.update(tau_m, w, tau_t + b, TS);
            let st = c.update(
                &MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: w, tau_t_nm: tau_t + b, dt_s: TS },
                Some(&ob),
            );
            let want = b * (1.0 - (1.0 - g).powi(k));
            assert!((st.residual_nm - want).abs() < 1e-6, "b={b} k={k}: {} vs {want}", st.residual_nm);
            last = st.residual_nm;
        }
        assert!((last - b).abs() < 1e-9 * b.abs() + 1e-9, "b={b}: {last}");
    }
}

/// Holds the observer at τ̂_f = −r/N with the motor at rest (ω = 0, S = 0) so that the
/// check's residual is `r`; returns the status of one update.
fn update_with_residual(c: &mut MotorSideCheck, r: f64) -> MotorSideStatus {
    let mut ob = observer();
    ob.restore(&[0.0, -r / N, 0.0, 1.0]);
    let tau_f = ob.tau_f_hat_nm();
    c.update(&MotorSideInputs { tau_m_nm: tau_f, omega_m_rad_s: 0.0, tau_t_nm: 0.0, dt_s: TS }, Some(&ob))
}

/// At rest the bound is the module's constant part, 10.6 Nm for joint A; a residual just
/// inside it never trips, one just outside trips after exactly `persist_s` (100 cycles).
#[test]
fn the_rest_bound_and_the_persistence_are_exact() {
    let p = MotorSideParams::joint_a();
    let b = rest_bound(&p);
    assert!((b - 10.57).abs() < 0.01, "{b}");
    assert!((p.rest_bound_nm(L) - b).abs() < 1e-9);
    let mut c = MotorSideCheck::new(p, None);
    c.reset(0.0);
    for _ in 0..10_000 {
        let st = update_with_residual(&mut c, -(b - 0.01));
        assert!(!st.beyond && !st.untrusted, "{st:?}");
        assert!((st.bound_nm - b).abs() < 1e-9, "{st:?}");
    }
    let mut c = MotorSideCheck::new(p, None);
    c.reset(0.0);
    for k in 1..=100 {
        let st = update_with_residual(&mut c, b + 0.01);
        assert!(st.beyond, "k={k}");
        assert_eq!(st.untrusted, k == 100, "k={k}: untrusted after 50 ms = 100 cycles");
    }
    // latched, whatever the residual does afterwards, and through a reset (not ready)
    assert!(update_with_residual(&mut c, 0.0).untrusted);
    c.reset(0.0);
    assert!(c.untrusted() && update_with_residual(&mut c, 0.0).untrusted);
}

/// Hysteresis: a residual that dips back inside the bound by less than its quantisation
/// ripple h keeps the time counting; one that falls below B − h starts it again.
#[test]
fn the_time_beyond_is_cleared_only_below_the_ripple_band() {
    let p = MotorSideParams::joint_a();
    let (b, g) = (rest_bound(&p), L * TS);
    let h = p.torque_resolution_nm + N * (1.0 + 2.0 * g) * L * p.velocity_quantum_rad_s() * J_M;
    assert!((h - 1.205).abs() < 1e-3, "{h}"); // 0.063 + 1.142 Nm
    let mut c = MotorSideCheck::new(p, None);
    c.reset(0.0);
    // 50 cycles beyond, 30 just inside (within h), 50 beyond: untrusted at the 100th beyond
    for k in 0..130 {
        let r = if (50..80).contains(&k) { b - 0.5 * h } else { b + 0.1 };
        let st = update_with_residual(&mut c, r);
        assert_eq!(st.untrusted, k == 129, "k={k}");
    }
    let mut c = MotorSideCheck::new(p, None);
    c.reset(0.0);
    for k in 0..300 {
        let r = if k % 90 < 80 { b + 0.1 } else { b - 1.5 * h };
        assert!(!update_with_residual(&mut c, r).untrusted, "k={k}: cleared every 90 cycles");
    }
}

/// No false positive at the friction envelope: a motor at constant speed against the
/// largest friction the bound admits (F_s + b·|ω|, against the motion), seen through the
/// 1000-count encoder (velocity quantum 12.6 rad/s), speeds up to joint A's 628 rad/s.
#[test]
fn friction_at_its_envelope_with_a_quantised_encoder_stays_inside() {
    let p = MotorSideParams::joint_a();
    let q = TAU / 1000.0;
    for speed in [3.0, 20.0, 97.0, 250.0, 628.0] {
        let tau_f = p.static_friction_nm + p.viscous_friction_nms_per_rad * speed;
        let tau_t = 0.765; // the link's weight at 90°
        let tau_m = tau_t / N + tau_f; // constant speed: net torque 0
        let mut m = Motor { theta: 0.1234, v: speed, omega_meas: speed };
        let mut ob = observer();
        ob.reset(speed);
        let mut c = MotorSideCheck::new(p, None);
        c.reset(speed);
        let mut worst: f64 = 0.0;
        for k in 0..20_000 {
            let w = m.step(0.0, Some(q));
            ob.update(tau_m, w, tau_t, TS);
            let st =
                c.update(&MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: w, tau_t_nm: tau_t, dt_s: TS }, Some(&ob));
            assert!(!st.beyond, "speed {speed}, k={k}: {st:?}");
            if k > 2000 {
                worst = worst.max(st.residual_nm.abs() / st.bound_nm);
            }
        }
        // the mean residual is N·τ_f (eq. 8 unbiased), inside the envelope; ripple on top
        assert!(worst < 1.0, "speed {speed}: {worst}");
    }
}

/// The check's own observer (the estimator runs none) sees a bias as the estimator's would.
#[test]
fn the_private_observer_gives_the_same_residual() {
    let p = MotorSideParams::joint_a();
    let mut ext = MotorSideCheck::new(p, None);
    let mut own = MotorSideCheck::new(p, Some(L));
    assert!(own.has_own_observer() && !ext.has_own_observer());
    let mut ob = observer();
    let mut m = at_rest();
    let (tau_m, tau_t, b) = (0.02, 0.0, 20.0);
    for k in 0..1000 {
        let w = m.step(tau_m, None);
        let x = MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: w, tau_t_nm: tau_t + b, dt_s: TS };
        ob.update(tau_m, w, tau_t + b, TS);
        let (a, o) = (ext.update(&x, Some(&ob)), own.update(&x, None));
        assert_eq!(a.residual_nm, o.residual_nm, "k={k}");
        assert_eq!(a.untrusted, o.untrusted, "k={k}");
    }
    assert!(own.untrusted());
    // without any observer the check does nothing
    let mut none = MotorSideCheck::new(p, None);
    let x = MotorSideInputs { tau_m_nm: 1.0, omega_m_rad_s: 0.0, tau_t_nm: 100.0, dt_s: TS };
    assert_eq!(none.update(&x, None), MotorSideStatus::default());
}

#[test]
fn snapshot_restore_round_trip_and_sanitising() {
    let p = MotorSideParams::joint_a();
    let mut a = MotorSideCheck::new(p, None);
    let mut ob = observer();
    let mut m = at_rest();
    let step = |m: &mut Motor, ob: &mut FrictionObserver, k: usize| {
        // the motor sees τ_m alone (τ_t = 0): the measured 30 Nm is a bias
        let tau_m = 1e-3 * ((k as f64) * 0.01).sin();
        let w = m.step(tau_m, Some(TAU / 1000.0));
        ob.update(tau_m, w, 30.0, TS);
        MotorSideInputs { tau_m_nm: tau_m, omega_m_rad_s: w, tau_t_nm: 30.0, dt_s: TS }
    };
    for k in 0..700 {
        let x = step(&mut m, &mut ob, k);
        a.update(&x, Some(&ob));
    }
    let mut b = MotorSideCheck::new(p, None);
    b.restore(&a.snapshot());
    assert_eq!(a.snapshot(), b.snapshot());
    assert!(a.untrusted() && b.untrusted(), "a 30 Nm bias is beyond the bound");
    for k in 700..900 {
        let x = step(&mut m, &mut ob, k);
        assert_eq!(a.update(&x, Some(&ob)), b.update(&x, Some(&ob)), "k={k}");
    }
    let mut c = MotorSideCheck::new(p, None);
    c.restore(&[f64::NAN, f64::INFINITY, -1.0, f64::NAN, 0.0, f64::NAN, 7.0]);
    let s = c.snapshot();
    assert!(s.iter().all(|v| v.is_finite()) && s[6] == 0.0 && !c.untrusted(), "{s:?}");
    // non-finite inputs leave the state as it is
    let before = b.snapshot();
    let bad = MotorSideInputs { tau_m_nm: f64::NAN, omega_m_rad_s: 0.0, tau_t_nm: 0.0, dt_s: TS };
    b.update(&bad, Some(&ob));
    let bad = MotorSideInputs { tau_m_nm: 0.0, omega_m_rad_s: 0.0, tau_t_nm: 0.0, dt_s: 0.0 };
    b.update(&bad, Some(&ob));
    assert_eq!(b.snapshot(), before);
}
