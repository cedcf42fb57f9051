//! Sampled-data stability check of paper 000's torque loop, eq. (4), (12), (13) with the
//! friction observer of eq. (6)–(7) (start-up only; allocates, uses nalgebra).
//!
//! [`spectral_radius`] builds the exact sampled-data closed loop of the real pipeline, linear:
//!
//! * plant: two-mass joint, eq. (1)–(3) plus the joint damping D,
//!   `J_m·θ̈_m = τ_m − τ_t/N`, `J_L·θ̈_L = τ_t`, `τ_t = K(θ_m/N − θ_L) + D(θ̇_m/N − θ̇_L)`
//!   (the measured torque is this τ_t, as in the loopback plant). **No friction, no
//!   quantisation, no saturation, and gravity ignored**: the linear model has no τ_g, neither
//!   in the plant nor in the controller, which is the linearisation at θ_L = 0 with the
//!   compensation exactly cancelling the plant's gravity (the assumption of eq. 14). The
//!   residual of evaluating τ_g at θ_m/N instead of θ_L, a negative stiffness of
//!   (m·g·l_c)²/K ≈ 4.7e-5 Nm/rad at the link (time constant ≈ 80 s), is left out.
//! * timing: sensors sampled at `t_k = k·Ts`; the command `u_k` takes effect at `t_k + φ`
//!   (`0 ≤ φ < Ts`) and is held (ZOH): `x_{k+1} = Φ(Ts)·x_k + Φ(Ts−φ)·Γ(φ)·u_{k−1} +
//!   Γ(Ts−φ)·u_k`, with Φ, Γ from the matrix exponential of `[[A, B], [0, 0]]·h`.
//! * velocity by encoder difference, `ω_k = (θ_m(k) − θ_m(k−1))/Ts`.
//! * the friction observer (estimator crate, `friction_observer.rs`) if `observer_l_per_s` is
//!   `Some` and `friction_compensation` is on: `d_k = τ̄_m − τ_t(k)/N − J_m(ω_k − ω_{k−1})/Ts`,
//!   `τ̂_f(k) = τ̂_f(k−1) + g·(d_k − τ̂_f(k−1))`, `g = L·Ts` (1 if `L·Ts ≥ 2`), where
//!   `τ̄_m = (φ/Ts)·u_{k−2} + (1 − φ/Ts)·u_{k−1}` is the mean torque applied over
//!   `[t_{k−1}, t_k)`, as the estimator passes it (`JointAEstimator::applied_torque_nm`).
//!   With the observer, the compensation `+τ̂_f(k)` closes a second loop. (Passing the bare
//!   `u_{k−1}` instead changes the bounds below by < 0.001 in K_t.)
//!
//! Augmented state, in this order: `θ_m, ω_m, θ_L, ω_L` (plant at t_k), `u_{k−1}`,
//! `θ_m(k−1)`, and with the observer `θ_m(k−2)`, `τ̂_f(k−1)`, `u_{k−2}` (6 or 9 states).
//!
//! **Rigid-body modes.** Without position feedback (K_p = 0, always so in TorqueOnly) the
//! loop does not see the absolute angle: "everything shifted by c" is an exact eigenvector with
//! eigenvalue 1, and with K_d = 0 as well constant-velocity motion is a second one (a Jordan
//! pair: the link floats, eq. 14). Numerically such a defective pair at 1 would be smeared to
//! `1 ± √ε ≈ 1 ± 1e-8`, so it is not left to the eigen-solver: each known eigenvector `v` is
//! checked (`‖Mv − v‖∞ ≤ 1e-9·‖v‖∞`, i.e. |λ − 1| ≤ 1e-9, marginally stable) and then deflated
//! exactly by the similarity `T = I` with column i replaced by v (i = argmax |v_i|), dropping
//! row and column i. Only the remaining (flexible, observer, delay) modes decide the returned
//! spectral radius. With position feedback nothing is deflated.
//!
//! # Bounds for joint A (TorqueOnly, eq. 13; `stable_kt_range`, test `stability_bounds_regression`)
//!
//! | spring | φ | observer | kt_max | ratio_min |
//! |---|---|---|---|---|
//! | series 1.246e4 | 400 µs | L = 30 | 0.0367 | 0.2144 |
//! | series 1.246e4 | 400 µs | none | 0.0374 | 0.2111 |
//! | series 1.246e4 | 0 | L = 30 | 0.1477 | 0.0634 |
//! | series 1.246e4 | 0 | none | 0.1531 | 0.0613 |
//! | sensor 3.0e5 | 400 µs | L = 30 | 0.0231 | 0.3017 |
//! | sensor 3.0e5 | 400 µs | none | 0.0232 | 0.3016 |
//! | sensor 3.0e5 | 0 | L = 30 | 0.0238 | 0.2960 |
//! | sensor 3.0e5 | 0 | none | 0.0240 | 0.2942 |
//!
//! With φ = 0 this reproduces the reading notes (series spring stable to K_t ≈ 0.15; sensor
//! spring needs ζ ≳ 0.06 for K_t = 0.03). The pipeline's 400 µs actuation delay cuts the series
//! bound to K_t ≈ 0.037: the paper's 1/4 (K_t = 0.03) stays stable (ρ = 0.9965) but with
//! little margin, and K_t = 0.09 is unstable unless φ < ≈ 81 µs. With the sensor-only spring
//! 1/4 is unstable at any φ (its torque mode sits near Nyquist, so its bound is not monotone
//! in φ; the series bound is).

use nalgebra::linalg::balancing::balance_parlett_reinsch;
use nalgebra::linalg::Schur;
use nalgebra::{Complex, DMatrix, DVector, SMatrix, SVector};

use super::{ControlMode, InertiaScaling, TorqueControlParams};
use backdrive_types::observer_gain::step_gain;

/// The plant and timing the stability check uses (linear: no friction, no quantisation, no
/// saturation; gravity ignored, i.e. exactly compensated — see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopModel {
    /// Motor-side inertia J_m (kg·m²).
    pub j_m_kgm2: f64,
    /// Link inertia J_L (kg·m²).
    pub j_l_kgm2: f64,
    /// Joint stiffness K (link coordinates, Nm/rad).
    pub k_nm_per_rad: f64,
    /// Joint damping D (link coordinates, Nm·s/rad).
    pub d_nms_per_rad: f64,
    /// Reduction ratio N.
    pub gear_ratio: f64,
    /// Sampling / control period Ts (s).
    pub period_s: f64,
    /// Actuation delay φ from the sample to the command taking effect (s), `0 ≤ φ < Ts`.
    pub delay_s: f64,
    /// Friction observer gain L (1/s) if the observer's compensation is in the loop.
    pub observer_l_per_s: Option<f64>,
}

impl LoopModel {
    /// Joint A: N = 100, J_m = 2.94e-5, J_L = 2.08e-2, series spring K = 1.246e4 Nm/rad with
    /// D for ζ = 0.05 (1.556 Nm·s/rad), Ts = 500 µs, φ = 400 µs, observer L = 30 1/s.
    pub fn joint_a_default() -> Self {
        let (j_m, j_l, n, k) = (2.94e-5, 2.08e-2, 100.0, 1.246e4);
        LoopModel {
            j_m_kgm2: j_m,
            j_l_kgm2: j_l,
            k_nm_per_rad: k,
            d_nms_per_rad: Self::damping_for_zeta(k, j_m, n, j_l, 0.05),
            gear_ratio: n,
            period_s: 5.0e-4,
            delay_s: 4.0e-4,
            observer_l_per_s: Some(30.0),
        }
    }

    /// Joint A with the sensor-only spring (Table I, K = 3.0e5 Nm/rad), D for ζ = 0.05.
    pub fn joint_a_sensor_only() -> Self {
        let mut m = Self::joint_a_default();
        m.k_nm_per_rad = 3.0e5;
        m.d_nms_per_rad = Self::damping_for_zeta(m.k_nm_per_rad, m.j_m_kgm2, m.gear_ratio, m.j_l_kgm2, 0.05);
        m
    }

    /// `D = 2ζ·sqrt(K·J_red)`, `J_red = J_m N² J_L/(J_m N² + J_L)` (link coordinates).
    pub fn damping_for_zeta(k: f64, j_m: f64, n: f64, j_l: f64, zeta: f64) -> f64 {
        let jr = j_m * n * n;
        let j_red = jr * j_l / (jr + j_l);
        2.0 * zeta * (k * j_red).sqrt()
    }

    fn is_valid(&self) -> bool {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        pos(self.j_m_kgm2)
            && pos(self.j_l_kgm2)
            && nonneg(self.k_nm_per_rad)
            && nonneg(self.d_nms_per_rad)
            && pos(self.gear_ratio)
            && pos(self.period_s)
            && nonneg(self.delay_s)
            && self.delay_s < self.period_s
            && match self.observer_l_per_s {
                Some(l) => nonneg(l),
                None => true,
            }
    }
}

/// Tolerance on |λ − 1| for the rigid-body eigenvalues (marginal stability).
pub const RIGID_MODE_TOL: f64 = 1e-9;
/// `stable_kt_range` searches K_t up to the ratio `J̃/J = RATIO_SEARCH_FLOOR`.
pub const RATIO_SEARCH_FLOOR: f64 = 1e-3;
/// Number of (log-spaced in the ratio) scan points before the bisection.
const KT_SCAN_POINTS: usize = 240;

/// Upper end of the K_t search: the K_t of the ratio [`RATIO_SEARCH_FLOOR`] (9.99 at N = 100).
pub fn kt_search_upper(gear_ratio: f64) -> f64 {
    InertiaScaling::kt_for_ratio(RATIO_SEARCH_FLOOR, gear_ratio)
}

/// Exact ZOH discretisation over `h`: (Φ(h), Γ(h)) via the exponential of `[[A, B], [0, 0]]·h`.
fn zoh(a: &SMatrix<f64, 4, 4>, b: &SVector<f64, 4>, h: f64) -> (SMatrix<f64, 4, 4>, SVector<f64, 4>) {
    if h <= 0.0 {
        return (SMatrix::<f64, 4, 4>::identity(), SVector::<f64, 4>::zeros());
    }
    let mut m = SMatrix::<f64, 5, 5>::zeros();
    m.fixed_view_mut::<4, 4>(0, 0).copy_from(&(a * h));
    m.fixed_view_mut::<4, 1>(0, 4).copy_from(&(b * h));
    let e = m.exp();
    (e.fixed_view::<4, 4>(0, 0).into_owned(), e.fixed_view::<4, 1>(0, 4).into_owned())
}

/// The closed-loop transition matrix `s_{k+1} = M·s_k` on the augmented state
/// `[θ_m, ω_m, θ_L, ω_L, u_{k−1}, θ_m(k−1)` (+ `θ_m(k−2), τ̂_f(k−1), u_{k−2}` with the
/// observer)`]`.
/// `None` for an invalid model or non-finite gains.
pub fn closed_loop_matrix(m: &LoopModel, p: &TorqueControlParams) -> Option<DMatrix<f64>> {
    if !(m.is_valid() && p.kp_nm_per_rad.is_finite() && p.kd_nms_per_rad.is_finite() && p.kt.is_finite()) {
        return None;
    }
    let (jm, jl, k, d, n) = (m.j_m_kgm2, m.j_l_kgm2, m.k_nm_per_rad, m.d_nms_per_rad, m.gear_ratio);
    let ts = m.period_s;
    let phi = m.delay_s;
    // τ_t = c_t · x
    let c_t = SVector::<f64, 4>::new(k / n, d / n, -k, -d);
    let mut a = SMatrix::<f64, 4, 4>::zeros();
    a[(0, 1)] = 1.0;
    a[(2, 3)] = 1.0;
    for j in 0..4 {
        a[(1, j)] = -c_t[j] / (n * jm);
        a[(3, j)] = c_t[j] / jl;
    }
    let b = SVector::<f64, 4>::new(0.0, 1.0 / jm, 0.0, 0.0);
    let (phi_t, _) = zoh(&a, &b, ts);
    let (phi_rest, gam_rest) = zoh(&a, &b, ts - phi);
    let (_, gam_delay) = zoh(&a, &b, phi);
    let g_prev = phi_rest * gam_delay; // effect of u_{k−1} during [t_k, t_k + φ)
    let g_new = gam_rest; // effect of u_k during [t_k + φ, t_{k+1})

    let observer = match (p.friction_compensation, m.observer_l_per_s) {
        (true, Some(l)) => Some(l),
        _ => None,
    };
    let ns = if observer.is_some() { 9 } else { 6 };
    const TH: usize = 0;
    const U_PREV: usize = 4;
    const Z1: usize = 5;
    const Z2: usize = 6;
    const F: usize = 7;
    const U_PREV2: usize = 8;

    // Row vectors (over the augmented state) of the measured quantities at t_k.
    let mut tau_t_row = DVector::<f64>::zeros(ns);
    for j in 0..4 {
        tau_t_row[j] = c_t[j];
    }
    let mut omega_row = DVector::<f64>::zeros(ns); // encoder difference
    omega_row[TH] = 1.0 / ts;
    omega_row[Z1] = -1.0 / ts;

    let mut f_row = DVector::<f64>::zeros(ns);
    if let Some(l) = observer {
        let g = step_gain(l, ts);
        let mut omega_prev_row = DVector::<f64>::zeros(ns);
        omega_prev_row[Z1] = 1.0 / ts;
        omega_prev_row[Z2] = -1.0 / ts;
        let mut d_row = -&tau_t_row / n - (&omega_row - &omega_prev_row) * (jm / ts);
        // τ_m over [t_{k−1}, t_k): u_{k−2} until t_{k−1} + φ, then u_{k−1}.
        let w2 = phi / ts;
        d_row[U_PREV] += 1.0 - w2;
        d_row[U_PREV2] += w2;
        f_row = d_row * g;
        f_row[F] += 1.0 - g;
    }

    let mut u_row = DVector::<f64>::zeros(ns);
    let pd = |u: &mut DVector<f64>| {
        u[TH] -= p.kp_nm_per_rad;
        u.axpy(-p.kd_nms_per_rad, &omega_row, 1.0);
    };
    match p.mode {
        ControlMode::Full => {
            pd(&mut u_row);
            u_row.axpy(-p.kt, &tau_t_row, 1.0);
        }
        ControlMode::Position => pd(&mut u_row),
        ControlMode::TorqueOnly => u_row.axpy(-p.kt, &tau_t_row, 1.0),
    }
    if observer.is_some() {
        u_row += &f_row;
    }

    let mut mm = DMatrix::<f64>::zeros(ns, ns);
    for i in 0..4 {
        for j in 0..4 {
            mm[(i, j)] += phi_t[(i, j)];
        }
        mm[(i, U_PREV)] += g_prev[i];
        for j in 0..ns {
            mm[(i, j)] += g_new[i] * u_row[j];
        }
    }
    for j in 0..ns {
        mm[(U_PREV, j)] = u_row[j];
    }
    mm[(Z1, TH)] = 1.0;
    if observer.is_some() {
        mm[(Z2, Z1)] = 1.0;
        mm[(U_PREV2, U_PREV)] = 1.0;
        for j in 0..ns {
            mm[(F, j)] = f_row[j];
        }
    }
    if mm.iter().all(|x| x.is_finite()) {
        Some(mm)
    } else {
        None
    }
}

/// If `v` is an eigenvector of `mm` with eigenvalue 1 (|λ − 1| ≤ [`RIGID_MODE_TOL`]), deflate it
/// exactly and return the reduced matrix and the index removed.
fn deflate_unit_eigvec(mm: &DMatrix<f64>, v: &DVector<f64>) -> Option<(DMatrix<f64>, usize)> {
    let vmax = v.amax();
    if vmax == 0.0 {
        return None;
    }
    let resid = (mm * v - v).amax();
    if resid > RIGID_MODE_TOL * vmax {
        return None;
    }
    let i = v.iamax();
    let n = mm.nrows();
    // T = I + (v − e_i)·e_iᵀ, T⁻¹ = I − (v − e_i)·e_iᵀ / v_i.
    let mut t = DMatrix::<f64>::identity(n, n);
    t.set_column(i, v);
    let mut a_vec = v.clone();
    a_vec[i] -= 1.0;
    let mut t_inv = DMatrix::<f64>::identity(n, n);
    for r in 0..n {
        t_inv[(r, i)] -= a_vec[r] / v[i];
    }
    let tr = t_inv * mm * t;
    Some((tr.remove_row(i).remove_column(i), i))
}

fn transform_for_deflation(v: &DVector<f64>, w: &DVector<f64>, i: usize) -> DVector<f64> {
    // y = T⁻¹ w with T from v, component i dropped.
    let mut y = w.clone();
    let s = w[i] / v[i];
    for r in 0..w.len() {
        if r != i {
            y[r] -= v[r] * s;
        }
    }
    y.remove_row(i)
}

/// Eigenvalues of the closed loop with the rigid-body modes deflated (see the module docs),
/// and the number of rigid-body eigenvalues (each exactly 1 to [`RIGID_MODE_TOL`]) removed.
/// `None` for an invalid model or if the eigen-solver does not converge.
pub fn closed_loop_eigenvalues(m: &LoopModel, p: &TorqueControlParams) -> Option<(Vec<Complex<f64>>, usize)> {
    deflated_eigenvalues(closed_loop_matrix(m, p)?, m)
}

/// Rigid-body deflation and eigenvalues of a closed-loop matrix of [`closed_loop_matrix`]'s layout.
fn deflated_eigenvalues(mm: DMatrix<f64>, m: &LoopModel) -> Option<(Vec<Complex<f64>>, usize)> {
    let ns = mm.nrows();
    let n = m.gear_ratio;
    let ts = m.period_s;
    // Rigid shift: θ_m, θ_m(k−1), θ_m(k−2) = N·c, θ_L = c.
    let mut v_pos = DVector::<f64>::zeros(ns);
    v_pos[0] = n;
    v_pos[2] = 1.0;
    v_pos[5] = n;
    // Constant velocity c (θ_L = 0 now): ω_m = N·c, ω_L = c, θ_m(k−j) = −j·N·c·Ts.
    let mut w_vel = DVector::<f64>::zeros(ns);
    w_vel[1] = n;
    w_vel[3] = 1.0;
    w_vel[5] = -n * ts;
    if ns == 9 {
        v_pos[6] = n;
        w_vel[6] = -2.0 * n * ts;
    }
    let mut reduced = mm;
    let mut deflated = 0;
    if let Some((r1, i)) = deflate_unit_eigvec(&reduced, &v_pos) {
        deflated += 1;
        let w1 = transform_for_deflation(&v_pos, &w_vel, i);
        reduced = r1;
        if let Some((r2, _)) = deflate_unit_eigvec(&reduced, &w1) {
            deflated += 1;
            reduced = r2;
        }
    }
    let eig = eigenvalues(reduced)?;
    Some((eig, deflated))
}

fn eigenvalues(mut a: DMatrix<f64>) -> Option<Vec<Complex<f64>>> {
    if !a.iter().all(|x| x.is_finite()) {
        return None;
    }
    if a.nrows() == 0 {
        return Some(Vec::new());
    }
    balance_parlett_reinsch(&mut a);
    let schur = Schur::try_new(a, f64::EPSILON, 100_000)?;
    let ev = schur.complex_eigenvalues();
    Some(ev.iter().copied().collect())
}

/// Spectral radius of the sampled-data closed loop (two-mass plant discretised exactly with ZOH
/// via the matrix exponential, split at the actuation delay; controller in the given mode with
/// gains kp, kd, kt; encoder-difference velocity; friction observer included if
/// observer_l_per_s is Some and friction compensation is on). The marginal rigid-body modes
/// of a loop without position feedback are excluded (module docs). NaN for an invalid model
/// or non-finite gains. Stable iff the result is < 1.
pub fn spectral_radius(m: &LoopModel, p: &TorqueControlParams) -> f64 {
    match closed_loop_eigenvalues(m, p) {
        Some((ev, _)) => ev.iter().map(|z| z.norm()).fold(0.0, f64::max),
        None => f64::NAN,
    }
}

fn is_stable(m: &LoopModel, p: &TorqueControlParams) -> bool {
    spectral_radius(m, p) < 1.0
}

/// The stable range of K_t (and of the ratio J̃/J = 1/(1+N K_t)) for a mode/gains: returns
/// `(kt_max, ratio_min)`, found by bisection on `spectral_radius < 1` for kt in
/// `[0, kt_upper]`, `kt_upper` = [`kt_search_upper`] (ratio 1e-3).
///
/// The loop is scanned first on 240 K_t values log-spaced in the ratio (steps of 2.9 % in
/// the ratio) and the bisection (to 1e-12 relative) brackets the first unstable value, so
/// `kt_max` is the end of the stable interval that starts at K_t = 0. Returns
/// `(NaN, NaN)` if K_t = 0 is already unstable (or the model is invalid),
/// `(kt_upper, ratio at kt_upper)` if the whole search range is stable, and
/// `(∞, 0)` for a stable `Position` mode (K_t does not enter paper 000 eq. 12).
pub fn stable_kt_range(m: &LoopModel, p: &TorqueControlParams) -> (f64, f64) {
    let n = m.gear_ratio;
    let with_kt = |kt: f64| TorqueControlParams { kt, ..*p };
    if p.mode == ControlMode::Position {
        return if is_stable(m, p) { (f64::INFINITY, 0.0) } else { (f64::NAN, f64::NAN) };
    }
    if !is_stable(m, &with_kt(0.0)) {
        return (f64::NAN, f64::NAN);
    }
    let upper = kt_search_upper(n);
    if !upper.is_finite() {
        return (f64::NAN, f64::NAN);
    }
    let mut lo = 0.0;
    let mut hi = f64::NAN;
    for i in 1..=KT_SCAN_POINTS {
        let ratio = RATIO_SEARCH_FLOOR.powf(i as f64 / KT_SCAN_POINTS as f64);
        let kt = if i == KT_SCAN_POINTS { upper } else { InertiaScaling::kt_for_ratio(ratio, n) };
        if is_stable(m, &with_kt(kt)) {
            lo = kt;
        } else {
            hi = kt;
            break;
        }
    }
    if hi.is_nan() {
        return (upper, InertiaScaling::ratio_for_kt(upper, n));
    }
    for _ in 0..100 {
        if hi - lo <= 1e-12 * hi {
            break;
        }
        let mid = 0.5 * (lo + hi);
        if is_stable(m, &with_kt(mid)) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo, InertiaScaling::ratio_for_kt(lo, n))
}

/// An inertia ratio whose closed loop is unstable: K_t = `kt` gives spectral radius `rho` ≥ 1.
/// `bound` is the stable range (`kt_max`, `ratio_min`); `None` when no K_t ≥ 0 is stable for
/// these gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnstableRatio {
    pub ratio: f64,
    pub kt: f64,
    pub rho: f64,
    pub bound: Option<(f64, f64)>,
    pub model: LoopModel,
    pub params: TorqueControlParams,
}

/// Why [`validate_ratio`] refused a desired inertia ratio J̃_m/J_m.
#[derive(Debug, Clone, PartialEq)]
pub enum RatioError {
    /// Not finite, or not > 0.
    Invalid { ratio: f64 },
    /// Position mode (eq. 12) has no torque feedback to scale the inertia with.
    PositionMode { ratio: f64 },
    /// The ratio gives a non-finite K_t, or the loop model is invalid.
    InvalidModel { ratio: f64, model: LoopModel },
    /// The closed loop is unstable (boxed: the loop model and gains are large).
    Unstable(Box<UnstableRatio>),
}

impl std::fmt::Display for RatioError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RatioError::Invalid { ratio } => write!(f, "inertia ratio {ratio} is invalid: it must be finite and > 0"),
            RatioError::PositionMode { ratio } => write!(
                f,
                "inertia ratio {ratio} cannot be set in Position mode: eq. (12) has no torque \
                 feedback (use Full or TorqueOnly)"
            ),
            RatioError::InvalidModel { ratio, model } => {
                write!(f, "inertia ratio {ratio}: invalid loop model {model:?}")
            }
            RatioError::Unstable(u) => {
                let UnstableRatio { ratio, kt, rho, bound, model: m, params: p } = **u;
                let head = format!("inertia ratio {ratio} is unstable for this plant at {:.0} µs", m.period_s * 1e6);
                let gains = match p.mode {
                    ControlMode::Full => format!("Full mode, K_p {:e}, K_d {:e}", p.kp_nm_per_rad, p.kd_nms_per_rad),
                    _ => format!("{:?} mode", p.mode),
                };
                let observer = match (p.friction_compensation, m.observer_l_per_s) {
                    (true, Some(l)) => format!("observer L = {l} 1/s"),
                    _ => "no observer".to_string(),
                };
                let tail = format!(
                    "(K_t = {kt:.4} gives spectral radius {rho:.4}; {gains}, actuation delay {:.0} µs, \
                     K = {:e} Nm/rad, {observer})",
                    m.delay_s * 1e6,
                    m.k_nm_per_rad,
                );
                match bound {
                    None => write!(f, "{head}: no K_t ≥ 0 is stable for these gains {tail}"),
                    Some((kt_max, ratio_min)) => {
                        write!(f, "{head}: the stable range is ratio ≥ {ratio_min:.4} (K_t ≤ {kt_max:.4}) {tail}")
                    }
                }
            }
        }
    }
}

impl std::error::Error for RatioError {}

/// Validates a desired ratio J̃_m/J_m for the mode and gains in `p` (its `kt` is ignored):
/// Ok(K_t) if the closed loop with that K_t is stable, or Err with the stable range, whose
/// text reads e.g. "inertia ratio 0.02 is unstable for this plant at 500 µs: the stable range
/// is ratio ≥ 0.0623 (K_t ≤ 0.1505)".
pub fn validate_ratio(ratio: f64, m: &LoopModel, p: &TorqueControlParams) -> Result<f64, RatioError> {
    if !(ratio.is_finite() && ratio > 0.0) {
        return Err(RatioError::Invalid { ratio });
    }
    if p.mode == ControlMode::Position {
        return Err(RatioError::PositionMode { ratio });
    }
    let n = m.gear_ratio;
    let kt = InertiaScaling::kt_for_ratio(ratio, n);
    if !kt.is_finite() || !m.is_valid() {
        return Err(RatioError::InvalidModel { ratio, model: *m });
    }
    let rho = spectral_radius(m, &TorqueControlParams { kt, ..*p });
    if rho < 1.0 {
        return Ok(kt);
    }
    let (kt_max, ratio_min) = stable_kt_range(m, p);
    let bound = (!kt_max.is_nan()).then_some((kt_max, ratio_min));
    Err(RatioError::Unstable(Box::new(UnstableRatio { ratio, kt, rho, bound, model: *m, params: *p })))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::torque_control::TorqueController;

    const N: f64 = 100.0;

    fn exp_gains(kp: f64, kd: f64) -> TorqueControlParams {
        let mut p = TorqueControlParams::joint_a(ControlMode::Position);
        p.kp_nm_per_rad = kp;
        p.kd_nms_per_rad = kd;
        p
    }

    #[test]
    fn position_mode_exp1_exp2_gains_are_stable() {
        for m in [LoopModel::joint_a_default(), LoopModel { observer_l_per_s: None, ..LoopModel::joint_a_default() }] {
            for m in [m, LoopModel { delay_s: 0.0, ..m }] {
                for (kp, kd) in [(2.9e-3, 6.1e-4), (1.2e-1, 1.5e-4)] {
                    let rho = spectral_radius(&m, &exp_gains(kp, kd));
                    assert!(rho < 1.0, "{kp} {kd} {m:?}: {rho}");
                    // Position feedback: nothing is deflated.
                    assert_eq!(closed_loop_eigenvalues(&m, &exp_gains(kp, kd)).unwrap().1, 0);
                }
            }
        }
    }

    #[test]
    fn exp1_gains_are_critically_damped() {
        // Independent reference (paper 000, eq. 12 with gravity and friction compensated, rigid
        // joint): J·θ̈_m = K_p(θ_ref − θ_m) − K_d·θ̇_m, characteristic polynomial
        // J s² + K_d s + K_p, so ω_n = sqrt(K_p/J), ζ = K_d/(2·sqrt(K_p·J)).
        // K_p = 2.9e-3, K_d = 6.1e-4 (IV.B, Exp. 1), J_L = 2.08e-2, N = 100 (IV.A, Table II),
        // J_m = 2.94e-5 (reading notes: rotor 1.01e-5 + wave generator 1.93e-5).
        let (kp, kd, j_m, j_l, n): (f64, f64, f64, f64, f64) = (2.9e-3, 6.1e-4, 1.01e-5 + 1.93e-5, 2.08e-2, 100.0);
        let j = j_m + j_l / (n * n);
        let zeta_ref = kd / (2.0 * (kp * j).sqrt()); // 1.0095
        let wn_ref = (kp / j).sqrt(); // 9.598 rad/s
                                      // Printed gains have 2 significant digits: ±0.05 in the last digit is ±0.8 % of K_d
                                      // and ±1.7 % of K_p (±0.9 % of ζ), so a design for ζ = 1 lands within ±0.02.
        assert!((zeta_ref - 1.0).abs() < 0.02, "reference ζ {zeta_ref}");

        // The configured Exp. 1 gains and joint are the paper's.
        let p = TorqueControlParams::joint_a(ControlMode::Position);
        assert_eq!((p.kp_nm_per_rad, p.kd_nms_per_rad, p.gear_ratio), (kp, kd, n));
        let m = LoopModel { observer_l_per_s: None, delay_s: 0.0, ..LoopModel::joint_a_default() };

        // ζ and ω_n of the code's closed loop (flexible joint, sampled at 2 kHz): the slow pair
        // s = ln(z)/Ts, polynomial s² + a1·s + a0 with a1 = −(s1+s2), a0 = s1·s2.
        let (ev, _) = closed_loop_eigenvalues(&m, &p).unwrap();
        let slow: Vec<_> =
            ev.iter().map(|z| z.ln() / m.period_s).filter(|s| s.norm() < 50.0 && s.norm() > 1.0).collect();
        assert_eq!(slow.len(), 2, "{ev:?}");
        let a1 = -(slow[0] + slow[1]).re;
        let a0 = (slow[0] * slow[1]).re;
        let wn = a0.sqrt();
        let zeta = a1 / (2.0 * wn);
        backdrive_rt::outln!("ζ = {zeta:.5} (rigid {zeta_ref:.5}), ω_n = {wn:.4} (rigid {wn_ref:.4}) rad/s");
        // The model departs from the rigid continuous loop only by the 2 kHz sampling
        // (ω_n·Ts = 4.8e-3, a relative shift of that order) and the joint spring (torsion mode
        // sqrt(K/J_red) ≈ 800 rad/s, (ω_n/ω_t)² ≈ 1.4e-4): measured 0.4 % / 0.5 %; 1 % is the bound.
        assert!((zeta - zeta_ref).abs() < 0.01 * zeta_ref, "ζ {zeta} vs rigid {zeta_ref}: {slow:?}");
        assert!((wn - wn_ref).abs() < 0.01 * wn_ref, "ω_n {wn} vs rigid {wn_ref}: {slow:?}");
        // Critically damped, within the print rounding above.
        assert!((zeta - 1.0).abs() < 0.02, "ζ {zeta}");
    }

    #[test]
    fn torque_only_kt_003_stable_kt_009_only_with_small_delay() {
        // K_t = 0.03 (ratio 1/4, the paper's result): stable at φ = 0 and φ = 400 µs, with and
        // without the observer. K_t = 0.09 (ratio 0.1): stable with φ = 0 only — with the
        // pipeline's φ = 400 µs it is unstable (spectral radius ≈ 1.027; the bound there is
        // K_t ≈ 0.037) and it stays stable only for φ below ≈ 81 µs (86 µs without observer).
        let base = LoopModel::joint_a_default();
        let no_obs = LoopModel { observer_l_per_s: None, ..base };
        let p = |kt: f64| TorqueControlParams { kt, ..TorqueControlParams::joint_a(ControlMode::TorqueOnly) };
        for m in [base, no_obs] {
            for (kt, delay) in [(0.03, 0.0), (0.03, 4.0e-4), (0.09, 0.0), (0.09, 7.0e-5)] {
                let m = LoopModel { delay_s: delay, ..m };
                let (ev, deflated) = closed_loop_eigenvalues(&m, &p(kt)).unwrap();
                assert_eq!(deflated, 2, "the floating link's rigid-body pair");
                let rho = spectral_radius(&m, &p(kt));
                assert!(rho < 1.0, "kt {kt} {m:?}: {rho} {ev:?}");
            }
            let rho = spectral_radius(&m, &p(0.09));
            assert!(rho > 1.02 && rho < 1.04, "kt 0.09 at 400 µs: {rho}");
            // Every delay in [0, Ts) keeps the paper's 1/4 stable.
            for i in 0..50 {
                let m = LoopModel { delay_s: i as f64 * 1.0e-5, ..m };
                assert!(spectral_radius(&m, &p(0.03)) < 1.0, "{m:?}");
            }
        }
    }

    #[test]
    fn rigid_body_pair_is_exactly_marginal() {
        // Without deflation the closed-loop matrix has the (defective) pair at 1: check that
        // the two deflated eigenvalues are the only ones the full matrix has near 1.
        let m = LoopModel::joint_a_default();
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        let full = eigenvalues(closed_loop_matrix(&m, &p).unwrap()).unwrap();
        let (red, _) = closed_loop_eigenvalues(&m, &p).unwrap();
        let near_one = |v: &[Complex<f64>]| v.iter().filter(|z| (*z - 1.0).norm() < 1e-6).count();
        assert_eq!(near_one(&full), 2);
        assert_eq!(near_one(&red), 0);
        assert_eq!(full.len(), red.len() + 2);
        // The remaining ones agree with the full set (same multiset up to rounding).
        for z in &red {
            assert!(full.iter().any(|y| (y - z).norm() < 1e-9), "{z}");
        }
        // K_d alone (Position, K_p = 0): only the shift mode is deflated.
        let mut q = exp_gains(0.0, 6.1e-4);
        q.kp_nm_per_rad = 0.0;
        let (_, d) = closed_loop_eigenvalues(&m, &q).unwrap();
        assert_eq!(d, 1);
        assert!(spectral_radius(&m, &q) < 1.0);
    }

    #[test]
    fn unstable_kt_is_refused_with_the_bound() {
        let m = LoopModel::joint_a_default();
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        let ratio = InertiaScaling::ratio_for_kt(1.0, N);
        let err = validate_ratio(ratio, &m, &p).unwrap_err();
        let (kt_max, ratio_min) = stable_kt_range(&m, &p);
        assert!(matches!(&err, RatioError::Unstable(u) if u.bound == Some((kt_max, ratio_min))));
        let e = err.to_string();
        assert!(kt_max > 0.03 && kt_max < 1.0, "{kt_max}");
        assert!(e.contains("is unstable for this plant at 500 µs"), "{e}");
        assert!(e.contains(&format!("ratio ≥ {ratio_min:.4} (K_t ≤ {kt_max:.4})")), "{e}");
        // Accepted: the paper's 1/4, and values just inside the bound.
        assert!((validate_ratio(0.25, &m, &p).unwrap() - 0.03).abs() < 1e-15);
        assert!(validate_ratio(ratio_min * 1.001, &m, &p).is_ok());
        assert!(validate_ratio(ratio_min * 0.999, &m, &p).is_err());
        assert!(validate_ratio(1.0, &m, &p).is_ok());
        assert!(validate_ratio(0.0, &m, &p).is_err());
        assert!(validate_ratio(f64::NAN, &m, &p).is_err());
        assert!(validate_ratio(0.25, &m, &TorqueControlParams::joint_a(ControlMode::Position)).is_err());
    }

    #[test]
    fn kt_bound_is_a_sharp_stability_boundary() {
        let m = LoopModel::joint_a_default();
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        let (kt_max, ratio_min) = stable_kt_range(&m, &p);
        assert!((ratio_min - InertiaScaling::ratio_for_kt(kt_max, N)).abs() < 1e-15);
        let rho = |kt: f64| spectral_radius(&m, &TorqueControlParams { kt, ..p });
        assert!(rho(kt_max * (1.0 - 1e-6)) < 1.0);
        assert!(rho(kt_max * (1.0 + 1e-6)) >= 1.0);
        assert!((rho(kt_max) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn ratio_min_increases_with_delay() {
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        for base in [LoopModel::joint_a_default(), LoopModel { observer_l_per_s: None, ..LoopModel::joint_a_default() }]
        {
            let mut last = 0.0;
            for us in [0.0, 100.0, 200.0, 300.0, 400.0, 450.0, 499.0] {
                let m = LoopModel { delay_s: us * 1e-6, ..base };
                let (_, r) = stable_kt_range(&m, &p);
                assert!(r > last, "delay {us} µs: {r} after {last}");
                last = r;
            }
        }
    }

    #[test]
    fn invalid_models_are_reported_not_panicking() {
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        let b = LoopModel::joint_a_default();
        for m in [
            LoopModel { delay_s: b.period_s, ..b },
            LoopModel { delay_s: -1e-6, ..b },
            LoopModel { j_m_kgm2: 0.0, ..b },
            LoopModel { k_nm_per_rad: f64::NAN, ..b },
            LoopModel { observer_l_per_s: Some(f64::INFINITY), ..b },
        ] {
            assert!(spectral_radius(&m, &p).is_nan());
            assert!(stable_kt_range(&m, &p).0.is_nan());
            assert!(validate_ratio(0.25, &m, &p).is_err());
        }
        let mut q = p;
        q.kt = f64::NAN;
        assert!(spectral_radius(&b, &q).is_nan());
    }

    /// Time-domain cross-check of the sampled-data model: RK4 plant with substeps, the real
    /// `TorqueController::control`, encoder-difference velocity, the observer recursion of
    /// `estimator::friction_observer` (replicated here: the crates are separate) and the
    /// delayed ZOH. Returns the growth factor per sample of the joint torque envelope.
    fn simulate_growth(m: &LoopModel, p: &TorqueControlParams, steps: usize) -> f64 {
        let (jm, jl, k, d, n) = (m.j_m_kgm2, m.j_l_kgm2, m.k_nm_per_rad, m.d_nms_per_rad, m.gear_ratio);
        let ts = m.period_s;
        let deriv = |x: [f64; 4], u: f64| {
            let tt = k * (x[0] / n - x[2]) + d * (x[1] / n - x[3]);
            [x[1], (u - tt / n) / jm, x[3], tt / jl]
        };
        let rk4 = |x: [f64; 4], u: f64, h: f64| {
            let add =
                |a: [f64; 4], b: [f64; 4], s: f64| [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2], a[3] + s * b[3]];
            let k1 = deriv(x, u);
            let k2 = deriv(add(x, k1, h / 2.0), u);
            let k3 = deriv(add(x, k2, h / 2.0), u);
            let k4 = deriv(add(x, k3, h), u);
            let mut o = x;
            for i in 0..4 {
                o[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            o
        };
        let integrate = |mut x: [f64; 4], u: f64, t: f64| {
            let sub = 40;
            if t > 0.0 {
                for _ in 0..sub {
                    x = rk4(x, u, t / sub as f64);
                }
            }
            x
        };
        let mut q = *p;
        q.gravity_compensation = false; // the linear model has no gravity
        q.tau_m_max_nm = f64::INFINITY;
        let c = TorqueController::new(q);
        let obs_l = if p.friction_compensation { m.observer_l_per_s } else { None };
        // Initial joint deflection (torque 1e-3 Nm), at rest.
        let mut x = [0.0, 0.0, -1.0e-3 / k, 0.0];
        let (mut th_prev, mut w_prev, mut u_prev, mut u_prev2, mut f_hat) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut env = Vec::new();
        for _ in 0..steps {
            let tt = k * (x[0] / n - x[2]) + d * (x[1] / n - x[3]);
            let w = (x[0] - th_prev) / ts;
            if let Some(l) = obs_l {
                let g = step_gain(l, ts);
                // Mean applied torque over the last period, as the estimator passes it.
                let frac = m.delay_s / ts;
                let tau_m_mean = frac * u_prev2 + (1.0 - frac) * u_prev;
                let dd = tau_m_mean - tt / n - jm * (w - w_prev) / ts;
                f_hat += g * (dd - f_hat);
            }
            let u = c.control(0.0, x[0], w, tt, f_hat).tau_m_nm;
            th_prev = x[0];
            w_prev = w;
            x = integrate(x, u_prev, m.delay_s);
            x = integrate(x, u, ts - m.delay_s);
            u_prev2 = u_prev;
            u_prev = u;
            env.push(tt.abs());
        }
        // Envelope growth between the maxima of the second and last quarters.
        let q4 = steps / 4;
        let a = env[q4..2 * q4].iter().cloned().fold(0.0, f64::max);
        let b = env[3 * q4..].iter().cloned().fold(0.0, f64::max);
        (b / a).powf(1.0 / (2 * q4) as f64)
    }

    #[test]
    fn spectral_radius_matches_time_simulation_around_the_bound() {
        let series = LoopModel::joint_a_default();
        let sensor = LoopModel::joint_a_sensor_only();
        for base in [
            series,
            LoopModel { observer_l_per_s: None, ..series },
            LoopModel { delay_s: 0.0, ..series },
            LoopModel { delay_s: 0.0, ..sensor },
            sensor,
        ] {
            let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
            let (kt_max, _) = stable_kt_range(&base, &p);
            for kt in [0.9 * kt_max, 1.1 * kt_max] {
                let q = TorqueControlParams { kt, ..p };
                let rho = spectral_radius(&base, &q);
                // Long enough to separate ρ from 1, short enough to stay above rounding
                // (the envelope decays by ≈ e^-15 at most).
                let steps = ((20.0 / rho.ln().abs()) as usize).clamp(400, 4000);
                let growth = simulate_growth(&base, &q, steps);
                // The torque envelope follows the dominant (flexible) mode.
                // (Agreement is ≈ 1e-5: RK4 with 40 substeps against the exact ZOH model.)
                assert!((growth - rho).abs() < 1e-4, "kt {kt}: sim {growth} vs rho {rho}");
                assert_eq!(growth < 1.0, rho < 1.0);
            }
        }
    }

    #[test]
    fn stability_bounds_regression() {
        // TorqueOnly (eq. 13) bounds of this model: (K, φ, observer) → (kt_max, ratio_min).
        let p = TorqueControlParams::joint_a(ControlMode::TorqueOnly);
        let series = LoopModel::joint_a_default();
        let sensor = LoopModel::joint_a_sensor_only();
        let cases = [
            (series, 4.0e-4, Some(30.0), 0.0367, 0.2144),
            (series, 4.0e-4, None, 0.0374, 0.2111),
            (series, 0.0, Some(30.0), 0.1477, 0.0634),
            (series, 0.0, None, 0.1531, 0.0613),
            (sensor, 4.0e-4, Some(30.0), 0.0231, 0.3017),
            (sensor, 4.0e-4, None, 0.0232, 0.3016),
            (sensor, 0.0, Some(30.0), 0.0238, 0.2960),
            (sensor, 0.0, None, 0.0240, 0.2942),
        ];
        for (base, delay, obs, kt_ref, r_ref) in cases {
            let m = LoopModel { delay_s: delay, observer_l_per_s: obs, ..base };
            let (kt, r) = stable_kt_range(&m, &p);
            assert!((kt - kt_ref).abs() < 1e-4 && (r - r_ref).abs() < 1e-4, "{m:?}: {kt} {r}");
        }
        // Full mode (eq. 4) with the Exp. 2 gains, φ = 0, observer L = 30.
        let mut q = TorqueControlParams::joint_a(ControlMode::Full);
        q.kp_nm_per_rad = 1.2e-1;
        q.kd_nms_per_rad = 1.5e-4;
        let (kt, r) = stable_kt_range(&LoopModel { delay_s: 0.0, ..series }, &q);
        assert!((kt - 0.1502).abs() < 1e-4 && (r - 0.0624).abs() < 1e-4, "{kt} {r}");
        // Notes item 6: with the sensor-only spring, K_t = 0.03 needs ζ ≳ 0.06 (φ = 0).
        let damped = |zeta: f64| LoopModel {
            delay_s: 0.0,
            observer_l_per_s: None,
            d_nms_per_rad: LoopModel::damping_for_zeta(3.0e5, 2.94e-5, N, 2.08e-2, zeta),
            ..sensor
        };
        let p03 = TorqueControlParams { kt: 0.03, ..p };
        assert!(spectral_radius(&damped(0.060), &p03) > 1.0);
        assert!(spectral_radius(&damped(0.062), &p03) < 1.0);
    }
}
