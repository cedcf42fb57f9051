//! Motor-side consistency check of the measured joint torque (paper 000 eq. 2 and 6–8).
//!
//! The Torque Encoder's two channels read the same plates, so a fault common to both (a bias
//! the fusion adopts as its zero at start-up, `plant.torque_encoder.abs_bias_nm`) passes the
//! fusion's channel comparison. The motor side sees it: paper 000 eq. (2),
//! `J_m·θ̈_m + τ_f = τ_m − τ_t/N`, gives the joint torque the drive and the motor imply,
//! `τ_t = N·(τ_m − J_m·θ̈_m − τ_f)` (with the motor acceleration; `N²·J_m·θ̈_L` with the link's,
//! θ_m = N·θ_L), and the residual against the measured torque is, link side,
//!
//! ```text
//! r = τ_t,meas − N·(τ_m − J_m·θ̈_m − τ_f,model),   τ_f,model = 0 (the centre of the envelope)
//! ```
//!
//! # The observer's estimate is this residual, filtered
//!
//! τ̂_f cannot be the friction subtracted here: eq. (6) builds it from the same measured torque,
//! so a bias b makes it converge to `τ_f − b/N` (eq. 8 of a biased input) and `N·(τ_m − J_m·θ̈_m
//! − τ̂_f)` follows the measurement, bias and all. Instead the observer's own disturbance
//! estimate is used as the filtered residual: its input over a period is
//! `d_k = τ_m − τ_t,meas/N − J_m·(ω_k − ω_{k−1})/T_s` ([`friction_seen_over_period`](crate::friction_observer::friction_seen_over_period)), i.e.
//! `r = −N·d` with τ_f,model = 0, and eq. (6)–(7) filter it by `H = L/(s + L)` (forward Euler,
//! `H(z) = g/(1 − (1 − g)z⁻¹)`, `g = L·T_s`). So, with no re-derived θ̈_m and no extra noise,
//!
//! ```text
//! r_f = H[r] = −N·τ̂_f            (a bias b: r_f → b − N·H[τ_f])
//! ```
//!
//! With the friction observer off ([`MotorSideCheck::new`] with `own_observer_gain_per_s`) the check runs
//! its own [`FrictionObserver`] of the same L, whose τ̂_f is never published.
//!
//! # The bound (derived, not tuned)
//!
//! H has unit DC gain and a positive impulse response, so `|H[x]| ≤ H[|x|] ≤ max|x|`, and for a
//! difference, by summation by parts, `|H[x_k − x_{k−1}]| ≤ g·|x_k| + g·H[|x|]_{k−1}`. Write the
//! true motor side over period k (eq. 2 integrated) and subtract it from `d_k`: everything but
//! a sensor bias is one of the terms below, each bounded from quantities the estimator has
//! (`W = H[|ω|]`, `A = H[Δω/T_s]`, `E` the filtered sampling terms), all link side:
//!
//! | term | source | bound |
//! |---|---|---|
//! | Torque Encoder error | hysteresis, wave, angle offset, noise (paper 000 II.C–E) | `ε_τ` = its accuracy, 2.5 % of 200 Nm = 5 Nm (paper 000 V.2) |
//! | torque quantisation | incremental channel | `q_τ` = 6.3e-2 Nm (II.D) |
//! | drive torque error | the drive's current loop (motor side) | `N·ε_m` (0: the ideal torque source of the reading notes, item 7) |
//! | friction | eq. (2)'s τ_f: Stribeck + viscous, at rest ≤ F_s | `N·(F_s + b·(W + q_ω))`, `q_ω = q_θ/T_s` the velocity quantum |
//! | encoder quantisation | `J_m·H[Δε/T_s]`, ε the velocity's quantisation (|ε| < q_ω) | `N·(1 + 2g)·L·J_m·q_ω` |
//! | inertia model | `ΔJ·H[θ̈_m]`, `ΔJ = u_J·J_m` | `N·u_J·J_m·(|A| + (1 + 2g)·L·q_ω)` |
//! | forward-Euler sampling | the difference velocity is the period's mean, not the end value (`J·H[Δδ]`, `δ_k ≈ θ̈_m·T_s/2`), with `J_m·θ̈_m` of the observer's model, eq. (6): `S_k = |τ_m − τ_t,meas/N − τ̂_f|` (a bias cancels between its last two terms; τ̂_f's lag only enlarges it); τ_t is sampled at the period's end (`|Δτ_t|`) | `g·X_k + E_k`, `X = N·(1 + u_J)·S/2`, `E = H[g·X/(1 − g) + |Δτ_t|]` |
//!
//! `B = ε_τ + q_τ + N·ε_m + N·(F_s + b·(W + q_ω)) + N·(1 + 2g)·L·q_ω·(J_m + u_J·J_m) +
//! N·u_J·J_m·|A| + g·X + E`. For joint A at rest with the defaults: 5 + 0.063 + 0 + 4 + 0.25 +
//! 1.14 + 0.11 = 10.6 Nm; the quantisation terms scale with L (eq. 8's bandwidth). With ideal
//! sensors (q_θ, q_τ → 0) and at rest, 5 + 4 = 9 Nm.
//!
//! # Persistence and hysteresis
//!
//! Beyond the bound (`beyond`, `TORQUE_INCONSISTENT`) the time is summed; once it reaches
//! `persist_s` the torque is **untrusted**, latched until restart (`TORQUE_UNTRUSTED`, the
//! channel-disagreement fault's flag and reaction). The sum is cleared only when |r_f| falls
//! below `B − h`, `h` the residual's quantisation ripple (the encoder and torque quantisation
//! terms): a fault whose residual jitters about B keeps its count (it only pauses). Why 50 ms: the bound holds
//! for everything modelled; an unmodelled transient (a run of commands the drive did not apply)
//! decays from its peak with the observer's time constant 1/L, so it stays above B for
//! `ln(r_peak/B)/L`: 50 ms = 1.5/L rides out peaks up to e^1.5 = 4.5·B. A bias b is flagged
//! `−ln(1 − B/|b|)/L + persist_s` after the torque is ready (the observer starts from 0).
//!
//! # Real-time contract
//!
//! [`MotorSideCheck::update`] is O(1), allocates nothing and never panics; a non-finite input
//! leaves the state as it is for that cycle. The state for a hot-swap is
//! [`MotorSideCheck::snapshot`] (7 values; the private observer, used only without the
//! friction observer, restarts clean after a swap: it only delays a detection by its rise).

use crate::friction_observer::{step_gain, FrictionObserver, FrictionObserverParams};

/// Parameters of [`MotorSideCheck`] (the estimator's nominal model and sensor data sheet).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorSideParams {
    /// Reduction ratio N (`joint.gear_ratio`).
    pub gear_ratio: f64,
    /// Nominal motor-side inertia J_m, kg·m² (`joint.j_m_kgm2`).
    pub j_m_kgm2: f64,
    /// Relative uncertainty u_J of J_m (`estimator.motor_check_inertia_uncertainty`).
    pub inertia_uncertainty: f64,
    /// Largest friction at rest F_s (breakaway), motor side, Nm.
    pub static_friction_nm: f64,
    /// Viscous friction b, motor side, Nm·s/rad.
    pub viscous_friction_nms_per_rad: f64,
    /// Accuracy of the drive's torque ε_m, motor side, Nm.
    pub drive_torque_accuracy_nm: f64,
    /// Accuracy of the joint torque ε_τ, link side, Nm.
    pub torque_accuracy_nm: f64,
    /// Resolution of the joint torque q_τ, Nm (`sensor.te_incremental_resolution_nm`).
    pub torque_resolution_nm: f64,
    /// Motor encoder resolution q_θ, rad (2π / `sensor.encoder_counts_per_rev`).
    pub encoder_resolution_rad: f64,
    /// The control period T_s, s (the velocity quantum is q_θ/T_s).
    pub period_s: f64,
    /// Time beyond the bound before the torque is untrusted, s.
    pub persist_s: f64,
}

impl MotorSideParams {
    /// Joint A of paper 000 with the reading notes' values (N = 100, J_m = 2.94e-5 kg·m²,
    /// F_s = 0.04 Nm, b = 2e-4 Nm·s/rad, 1000 counts/rev, q_τ = 6.3e-2 Nm, 5 Nm accuracy),
    /// u_J = 10 %, an ideal torque source, T_s = 500 µs, 50 ms persistence.
    pub fn joint_a() -> Self {
        MotorSideParams {
            gear_ratio: 100.0,
            j_m_kgm2: 2.94e-5,
            inertia_uncertainty: 0.1,
            static_friction_nm: 0.04,
            viscous_friction_nms_per_rad: 2.0e-4,
            drive_torque_accuracy_nm: 0.0,
            torque_accuracy_nm: 5.0,
            torque_resolution_nm: 6.3e-2,
            encoder_resolution_rad: std::f64::consts::TAU / 1000.0,
            period_s: 5e-4,
            persist_s: 0.05,
        }
    }

    /// The velocity quantum of the encoder difference, q_θ/T_s (rad/s).
    pub fn velocity_quantum_rad_s(&self) -> f64 {
        self.encoder_resolution_rad / self.period_s
    }

    /// The bound's constant part (link side, Nm) at gain `l_per_s`: the module's B with the
    /// joint at rest (W = A = X = E = 0).
    pub fn rest_bound_nm(&self, l_per_s: f64) -> f64 {
        self.static_bound_nm(step_gain(l_per_s, self.period_s), l_per_s)
    }

    fn static_bound_nm(&self, g: f64, l: f64) -> f64 {
        let n = self.gear_ratio;
        let q_w = self.velocity_quantum_rad_s();
        self.torque_accuracy_nm
            + self.torque_resolution_nm
            + n * self.drive_torque_accuracy_nm
            + n * (self.static_friction_nm + self.viscous_friction_nms_per_rad * q_w)
            + n * (1.0 + 2.0 * g) * l * q_w * self.j_m_kgm2 * (1.0 + self.inertia_uncertainty)
    }

    /// The residual's quantisation ripple h (link side, Nm): the hysteresis of the count.
    fn ripple_nm(&self, g: f64, l: f64) -> f64 {
        let q_w = self.velocity_quantum_rad_s();
        self.torque_resolution_nm + self.gear_ratio * (1.0 + 2.0 * g) * l * q_w * self.j_m_kgm2
    }
}

/// What one [`MotorSideCheck::update`] found.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorSideStatus {
    /// |r_f| is beyond the bound this cycle (`TORQUE_INCONSISTENT`).
    pub beyond: bool,
    /// It stayed beyond for `persist_s`: the joint torque must not be used (latched).
    pub untrusted: bool,
    /// The filtered residual r_f, link side, Nm.
    pub residual_nm: f64,
    /// The bound B of this cycle, link side, Nm.
    pub bound_nm: f64,
}

/// The inputs of one cycle, as the friction observer gets them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorSideInputs {
    /// Motor torque applied over the last period, Nm (motor side).
    pub tau_m_nm: f64,
    /// Measured motor velocity (encoder difference), rad/s.
    pub omega_m_rad_s: f64,
    /// Measured joint torque, Nm (link side).
    pub tau_t_nm: f64,
    /// Time since the previous update, s.
    pub dt_s: f64,
}

/// The motor-side check (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorSideCheck {
    p: MotorSideParams,
    /// Without the estimator's friction observer: the check's own (same L), never published.
    own: Option<FrictionObserver>,
    /// `W = H[|ω|]`, rad/s.
    omega_abs_f: f64,
    /// `A = H[Δω/dt]`, rad/s².
    accel_f: f64,
    /// `E = H[g·X/(1 − g) + |Δτ_t|]`, Nm.
    sampling_f: f64,
    omega_prev: f64,
    tau_t_prev: f64,
    seeded: bool,
    beyond_s: f64,
    untrusted: bool,
    last: MotorSideStatus,
}

impl MotorSideCheck {
    /// A check with clean state; `own_observer_gain_per_s`: run a private friction observer of
    /// that gain (the estimator has none), else take the estimator's τ̂_f in `update`.
    pub fn new(p: MotorSideParams, own_observer_gain_per_s: Option<f64>) -> Self {
        let own = own_observer_gain_per_s.map(|l| {
            FrictionObserver::new(FrictionObserverParams { l_per_s: l, j_m_kgm2: p.j_m_kgm2, gear_ratio: p.gear_ratio })
        });
        MotorSideCheck {
            p,
            own,
            omega_abs_f: 0.0,
            accel_f: 0.0,
            sampling_f: 0.0,
            omega_prev: 0.0,
            tau_t_prev: 0.0,
            seeded: false,
            beyond_s: 0.0,
            untrusted: false,
            last: MotorSideStatus::default(),
        }
    }

    pub fn params(&self) -> &MotorSideParams {
        &self.p
    }

    /// Whether the check runs its own friction observer.
    pub fn has_own_observer(&self) -> bool {
        self.own.is_some()
    }

    /// One cycle. `observer`: the estimator's friction observer after its update of this
    /// cycle (its τ̂_f and gain L), or `None` to use the check's own. Returns the status.
    pub fn update(&mut self, x: &MotorSideInputs, observer: Option<&FrictionObserver>) -> MotorSideStatus {
        let own_tau_f = self.own.as_mut().map(|o| o.update(x.tau_m_nm, x.omega_m_rad_s, x.tau_t_nm, x.dt_s));
        let (tau_f_hat, l) = match (observer, &self.own) {
            (Some(o), _) => (o.tau_f_hat_nm(), o.gain_per_s()),
            (None, Some(o)) => (own_tau_f.unwrap_or(0.0), o.gain_per_s()),
            (None, None) => return self.last,
        };
        let finite = [x.tau_m_nm, x.omega_m_rad_s, x.tau_t_nm, tau_f_hat, l].iter().all(|v| v.is_finite());
        if !(finite && x.dt_s.is_finite() && x.dt_s > 0.0) {
            return self.last;
        }
        let p = self.p;
        let (n, b, u_j) = (p.gear_ratio, p.viscous_friction_nms_per_rad, p.inertia_uncertainty);
        let g = step_gain(l, x.dt_s);
        if self.seeded {
            let accel = (x.omega_m_rad_s - self.omega_prev) / x.dt_s;
            self.omega_abs_f += g * (x.omega_m_rad_s.abs() - self.omega_abs_f);
            self.accel_f += g * (accel - self.accel_f);
        }
        // Forward-Euler sampling: δ ≈ θ̈_m·T_s/2 with J_m·θ̈_m of the observer's model (eq. 6).
        let s = (x.tau_m_nm - x.tau_t_nm / n - tau_f_hat).abs();
        let x_nm = n * (1.0 + u_j) * s / 2.0;
        let d_tau = if self.seeded { (x.tau_t_nm - self.tau_t_prev).abs() } else { 0.0 };
        let e_in = if g < 1.0 { g * x_nm / (1.0 - g) } else { x_nm } + d_tau;
        self.sampling_f += g * (e_in - self.sampling_f);
        self.omega_prev = x.omega_m_rad_s;
        self.tau_t_prev = x.tau_t_nm;
        self.seeded = true;

        let bound = p.static_bound_nm(g, l)
            + n * b * self.omega_abs_f
            + n * u_j * p.j_m_kgm2 * self.accel_f.abs()
            + g * x_nm
            + self.sampling_f;
        let residual = -n * tau_f_hat;
        let beyond = residual.abs() > bound;
        if beyond {
            self.beyond_s += x.dt_s;
        } else if residual.abs() < bound - p.ripple_nm(g, l) {
            self.beyond_s = 0.0;
        }
        if self.beyond_s >= p.persist_s - 1e-3 * p.period_s {
            self.untrusted = true;
        }
        self.last = MotorSideStatus { beyond, untrusted: self.untrusted, residual_nm: residual, bound_nm: bound };
        self.last
    }

    /// Clears the filters and the time beyond (the torque is not ready: the friction observer
    /// restarts from τ̂_f = 0); the latch stays.
    pub fn reset(&mut self, omega_m_rad_s: f64) {
        if let Some(o) = &mut self.own {
            o.reset(omega_m_rad_s);
        }
        self.omega_abs_f = 0.0;
        self.accel_f = 0.0;
        self.sampling_f = 0.0;
        self.seeded = false;
        self.beyond_s = 0.0;
        self.last = MotorSideStatus { untrusted: self.untrusted, ..Default::default() };
    }

    /// Whether the torque has been untrusted (latched).
    pub fn untrusted(&self) -> bool {
        self.untrusted
    }

    /// Status of the last update.
    pub fn status(&self) -> MotorSideStatus {
        self.last
    }

    /// State for a hot-swap: `[W, A, E, ω_{k−1}, τ_t(k−1), time beyond, flags]`, flags =
    /// seeded·1 + untrusted·2. The private observer is not included (module docs).
    pub fn snapshot(&self) -> [f64; 7] {
        let flags = u8::from(self.seeded) | u8::from(self.untrusted) << 1;
        [
            self.omega_abs_f,
            self.accel_f,
            self.sampling_f,
            self.omega_prev,
            self.tau_t_prev,
            self.beyond_s,
            f64::from(flags),
        ]
    }

    /// Restores a [`Self::snapshot`]; non-finite or negative entries become 0 (a non-finite
    /// history clears `seeded`), so any array is accepted.
    pub fn restore(&mut self, s: &[f64; 7]) {
        let fin = |x: f64| if x.is_finite() { x } else { 0.0 };
        let flags = if s[6].is_finite() && (0.0..=3.0).contains(&s[6]) { s[6] as u8 } else { 0 };
        self.omega_abs_f = fin(s[0]).max(0.0);
        self.accel_f = fin(s[1]);
        self.sampling_f = fin(s[2]).max(0.0);
        self.omega_prev = fin(s[3]);
        self.tau_t_prev = fin(s[4]);
        self.beyond_s = fin(s[5]).max(0.0);
        self.seeded = flags & 1 != 0 && s[3].is_finite() && s[4].is_finite();
        self.untrusted = self.untrusted || flags & 2 != 0;
        self.last = MotorSideStatus { untrusted: self.untrusted, ..Default::default() };
    }
}

#[cfg(test)]
#[path = "motor_side_check_tests.rs"]
mod tests;
