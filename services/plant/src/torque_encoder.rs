//! The Torque Encoder as hardware: paper 000 (Kawakami et al.), sections II.C–II.E.
//!
//! Two linear encoders read the relative angle between the sensor's two plates, i.e. the true
//! joint torque `τ_t` plus the sensor's imperfections, quantised to counts:
//!
//! * **incremental channel** (Renishaw RGH24, 10 nm → 6.3e-2 Nm/count): counts from an unknown
//!   zero at power-up, hysteresis ±2 Nm, a "wave" against the load torque, white noise;
//! * **absolute channel** (Nikon SAL-40A, 60 nm → 3.2e-1 Nm/count): reads from the true zero,
//!   hysteresis ±3 Nm, no wave, white noise (independent stream).
//!
//! Both channels also see a reproducible torque offset that depends on the link angle
//! (II.E, Exp. 2, Fig. 7: "about ±2 Nm", "reproducible against the joint angle").
//!
//! # Model (one `sample()` call)
//!
//! ```text
//! x_inc = h_Hinc(τ_t) + wave(τ_t) + offset(θ_L) + n_inc + drift_inc
//! x_abs = h_Habs(τ_t)             + offset(θ_L) + n_abs + bias_abs
//! inc counts = round(x_inc / q_inc) + zero_counts + miscount_counts
//! abs counts = round(x_abs / q_abs)
//! ```
//!
//! * Hysteresis `h_H(τ_t)` is built on a play (backlash) operator `P_r` on the torque, whose
//!   output stays within `τ_t ± r` and only moves when `τ_t` pushes it:
//!   `h_H(τ) = τ + k·(P_r(τ) − τ)`, with `r = max(H, span/2)` and `k = H/r`. The error
//!   `k·(P_r(τ) − τ)` is bounded by ±H, is −H on a long rising load and +H on a long falling
//!   load (the loop of Fig. 6) and depends on the load history; after a reversal it swings
//!   from ∓H to ±H over a load change of `span` (`hysteresis_span_nm`). `span ≤ 2H` gives the
//!   literal play of half-width H (k = 1), which is deaf to any load change smaller than 2H
//!   after a reversal (4 Nm for the incremental channel, more than the link's whole gravity
//!   torque, 0.77 Nm). The default span is 80 Nm, a quarter of Exp. 1's ±160 Nm sweep: small
//!   load changes are then read with gain 1 − k = 0.95 (incremental) / 0.925 (absolute), as the
//!   paper's low-load trace (Fig. 2) suggests, and Exp. 1's loop still opens to ±H. Both
//!   channels measure the same plates, so both lag the load (same sign); their disagreement
//!   from hysteresis alone is then bounded by `|H_abs − H_inc|` = 1 Nm for any load history
//!   (with the default span both channels share the same play state). The play starts centred
//!   on the first sampled torque (the simulated sensor's history begins at the first sample).
//! * `wave(τ) = A·sin(2π·τ/P)`, default A = 0.2 Nm, P = 40 Nm: eight periods over the ±160 Nm
//!   of Exp. 1, about three incremental counts peak (3.6× the noise std), a tenth of the
//!   hysteresis, so it reads as a ripple on the ±2 Nm loop, as Fig. 6 describes it.
//! * `offset(θ_L) = O·(0.7·sin θ_L + 0.3·sin(2θ_L + 0.6))`, default O = 2 Nm (amplitudes add to
//!   2 Nm, so |offset| ≤ 2 Nm): a once-per-revolution term (eccentricity of the output bearing /
//!   plates) plus a twice-per-revolution term (ellipticity). It is a fixed function of θ_L, the
//!   same for every seed, so a calibration map made once stays valid (II.E: reproducible).
//! * `n_inc`, `n_abs`: Gaussian white noise, std 5.5e-2 Nm each (II.C, the encoder's measured
//!   std dev), by Box–Muller over two independent SplitMix64 streams derived from `seed`.
//! * `zero_counts`: the incremental counter's power-up offset, uniform in ±`inc_zero_range_nm`
//!   (default ±20 Nm = ±317 counts, 10 % of the 200 Nm range: where the read head happens to
//!   sit relative to the scale's reference at power-up, after assembly preload), drawn once per
//!   run from its own stream of `seed`.
//! * Test hooks: `drift_inc` integrates `inc_drift_nm_per_s` over sample time; `miscount_counts`
//!   accumulates [`TorqueEncoder::inject_miscount`]; `bias_abs` = `abs_bias_nm` makes the
//!   channels disagree persistently. All three are zero by default and can be switched at run
//!   time.
//!
//! [`TorqueEncoderParams::ideal`] turns every imperfection off: then the channels read
//! `round(τ_t / q)` exactly, with a zero incremental offset.
//!
//! `sample()` is O(1), does not allocate and does not panic: a non-finite torque, angle or time
//! is replaced by the last finite one (the sensor keeps reading its last physical state), and
//! the count conversion saturates.

use crate::rng::{stream_seed, Gaussian, SplitMix64};
use std::f64::consts::PI;

/// Relative weight of the once-per-revolution term of the angle offset.
const OFFSET_W1: f64 = 0.7;
/// Relative weight of the twice-per-revolution term of the angle offset.
const OFFSET_W2: f64 = 0.3;
/// Phase of the twice-per-revolution term, rad.
const OFFSET_PHASE2_RAD: f64 = 0.6;

/// Parameters of the simulated Torque Encoder. Every imperfection has its own switch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueEncoderParams {
    /// Incremental channel resolution, Nm/count (II.D: 6.3e-2).
    pub inc_resolution_nm: f64,
    /// Absolute channel resolution, Nm/count (II.D: 3.2e-1).
    pub abs_resolution_nm: f64,
    /// Seed of all random draws (incremental zero, both noise streams).
    pub seed: u64,
    /// Incremental counter starts from a random zero at power-up.
    pub random_incremental_zero: bool,
    /// Half-range of the uniform power-up zero, Nm.
    pub inc_zero_range_nm: f64,
    /// Play-operator hysteresis on both channels.
    pub hysteresis: bool,
    /// Incremental channel hysteresis half-width, Nm (II.E: ±2).
    pub inc_hysteresis_nm: f64,
    /// Absolute channel hysteresis half-width, Nm (II.E: ±3).
    pub abs_hysteresis_nm: f64,
    /// Load change after a reversal that swings the hysteresis error from ∓H to ±H, Nm;
    /// `≤ 2H` (e.g. 0) is the literal play operator of half-width H.
    pub hysteresis_span_nm: f64,
    /// Periodic error of the incremental channel against the load torque.
    pub wave: bool,
    /// Wave amplitude, Nm.
    pub wave_amplitude_nm: f64,
    /// Wave period in load torque, Nm.
    pub wave_period_nm: f64,
    /// Joint-angle-dependent torque offset, common to both channels.
    pub angle_offset: bool,
    /// Bound of the angle offset (sum of the two harmonics' amplitudes), Nm.
    pub angle_offset_nm: f64,
    /// Gaussian white noise on both channels (independent streams).
    pub noise: bool,
    /// Noise standard deviation per channel, Nm (II.C: 5.5e-2).
    pub noise_std_nm: f64,
    /// Test hook: drift rate of the incremental channel, Nm/s (0 = off).
    pub inc_drift_nm_per_s: f64,
    /// Test hook: constant bias of the absolute channel, Nm (0 = off).
    pub abs_bias_nm: f64,
}

impl Default for TorqueEncoderParams {
    /// Paper values, every imperfection on, test hooks off.
    fn default() -> Self {
        TorqueEncoderParams {
            inc_resolution_nm: 6.3e-2,
            abs_resolution_nm: 3.2e-1,
            seed: 0x0BAC_D21E_0000_0000,
            random_incremental_zero: true,
            inc_zero_range_nm: 20.0,
            hysteresis: true,
            inc_hysteresis_nm: 2.0,
            abs_hysteresis_nm: 3.0,
            hysteresis_span_nm: 80.0,
            wave: true,
            wave_amplitude_nm: 0.2,
            wave_period_nm: 40.0,
            angle_offset: true,
            angle_offset_nm: 2.0,
            noise: true,
            noise_std_nm: 5.5e-2,
            inc_drift_nm_per_s: 0.0,
            abs_bias_nm: 0.0,
        }
    }
}

impl TorqueEncoderParams {
    /// Paper resolutions, every imperfection and hook off: exact quantisation of `τ_t`.
    pub fn ideal() -> Self {
        TorqueEncoderParams {
            random_incremental_zero: false,
            hysteresis: false,
            wave: false,
            angle_offset: false,
            noise: false,
            inc_drift_nm_per_s: 0.0,
            abs_bias_nm: 0.0,
            ..Self::default()
        }
    }
}

/// Play (backlash) operator of half-width `h`: output within `input ± h`.
#[derive(Debug, Clone, Copy, Default)]
struct Play {
    y: f64,
    started: bool,
}

impl Play {
    fn apply(&mut self, u: f64, h: f64) -> f64 {
        if !self.started {
            self.y = u;
            self.started = true;
        }
        let h = if h.is_finite() { h.abs() } else { 0.0 };
        if u - self.y > h {
            self.y = u - h;
        } else if self.y - u > h {
            self.y = u + h;
        }
        self.y
    }

    /// `τ + k·(P_r(τ) − τ)` with `r = max(H, span/2)`, `k = H/r`: error within ±H.
    fn hysteretic(&mut self, u: f64, h: f64, span: f64) -> f64 {
        let h = if h.is_finite() { h.abs() } else { 0.0 };
        let half_span = if span.is_finite() { 0.5 * span.abs() } else { 0.0 };
        let r = h.max(half_span);
        let y = self.apply(u, r);
        if r > 0.0 {
            u + (h / r) * (y - u)
        } else {
            u
        }
    }
}

/// Quantises `x` to counts of `q` (saturating; non-finite or non-positive `q` reads 0).
fn to_counts(x: f64, q: f64) -> i64 {
    if q > 0.0 && q.is_finite() {
        (x / q).round() as i64 // `as` saturates, NaN → 0
    } else {
        0
    }
}

/// The simulated Torque Encoder: both channels, sampled once per control cycle.
#[derive(Debug, Clone)]
pub struct TorqueEncoder {
    p: TorqueEncoderParams,
    /// Power-up zero drawn for this seed (applied only if `random_incremental_zero`).
    drawn_zero_counts: i64,
    noise_inc: Gaussian,
    noise_abs: Gaussian,
    play_inc: Play,
    play_abs: Play,
    drift_acc_nm: f64,
    miscount_counts: i64,
    last_tau_nm: f64,
    last_theta_rad: f64,
    last_t_s: Option<f64>,
}

impl TorqueEncoder {
    pub fn new(p: TorqueEncoderParams) -> Self {
        let mut zero_rng = SplitMix64::new(stream_seed(p.seed, 1));
        let u = 2.0 * zero_rng.next_open01() - 1.0; // (−1, 1]
        let range = if p.inc_zero_range_nm.is_finite() { p.inc_zero_range_nm.abs() } else { 0.0 };
        let drawn_zero_counts = to_counts(u * range, p.inc_resolution_nm);
        TorqueEncoder {
            p,
            drawn_zero_counts,
            noise_inc: Gaussian::new(stream_seed(p.seed, 2)),
            noise_abs: Gaussian::new(stream_seed(p.seed, 3)),
            play_inc: Play::default(),
            play_abs: Play::default(),
            drift_acc_nm: 0.0,
            miscount_counts: 0,
            last_tau_nm: 0.0,
            last_theta_rad: 0.0,
            last_t_s: None,
        }
    }

    /// Samples both channels for the true joint torque and link angle at time t_s; returns
    /// (incremental counts, absolute counts).
    pub fn sample(&mut self, tau_t_nm: f64, theta_l_rad: f64, t_s: f64) -> (i64, i64) {
        let p = self.p;
        if tau_t_nm.is_finite() {
            self.last_tau_nm = tau_t_nm;
        }
        if theta_l_rad.is_finite() {
            self.last_theta_rad = theta_l_rad;
        }
        let tau = self.last_tau_nm;
        let theta = self.last_theta_rad;

        // Drift hook: integrate the current rate over sample time (so it can be switched).
        if t_s.is_finite() {
            if let Some(t0) = self.last_t_s {
                let dt = t_s - t0;
                if dt > 0.0 && p.inc_drift_nm_per_s.is_finite() {
                    self.drift_acc_nm += p.inc_drift_nm_per_s * dt;
                }
            }
            self.last_t_s = Some(t_s);
        }

        let (y_inc, y_abs) = if p.hysteresis {
            (
                self.play_inc.hysteretic(tau, p.inc_hysteresis_nm, p.hysteresis_span_nm),
                self.play_abs.hysteretic(tau, p.abs_hysteresis_nm, p.hysteresis_span_nm),
            )
        } else {
            (tau, tau)
        };
        let offset = self.angle_offset_nm(theta);
        let wave = if p.wave && p.wave_period_nm != 0.0 && p.wave_period_nm.is_finite() {
            p.wave_amplitude_nm * (2.0 * PI * tau / p.wave_period_nm).sin()
        } else {
            0.0
        };
        let (n_inc, n_abs) = if p.noise {
            (p.noise_std_nm * self.noise_inc.next(), p.noise_std_nm * self.noise_abs.next())
        } else {
            (0.0, 0.0)
        };
        let bias = if p.abs_bias_nm.is_finite() { p.abs_bias_nm } else { 0.0 };

        let x_inc = y_inc + wave + offset + n_inc + self.drift_acc_nm;
        let x_abs = y_abs + offset + n_abs + bias;
        let inc = to_counts(x_inc, p.inc_resolution_nm)
            .saturating_add(self.incremental_zero_counts())
            .saturating_add(self.miscount_counts);
        let abs = to_counts(x_abs, p.abs_resolution_nm);
        (inc, abs)
    }

    /// Test hook: a one-off jump of the incremental count by `counts` (accumulates).
    pub fn inject_miscount(&mut self, counts: i64) {
        self.miscount_counts = self.miscount_counts.saturating_add(counts);
    }

    /// Test hook: sets the incremental drift rate, Nm/s, from now on (0 switches it off; the
    /// drift accumulated so far stays).
    pub fn inject_incremental_drift_nm_per_s(&mut self, rate_nm_per_s: f64) {
        self.p.inc_drift_nm_per_s = rate_nm_per_s;
    }

    /// Test hook: sets a constant bias of the absolute channel, Nm (0 switches it off).
    pub fn inject_absolute_bias_nm(&mut self, bias_nm: f64) {
        self.p.abs_bias_nm = bias_nm;
    }

    /// The hidden power-up offset added to the incremental counts, for tests (0 when the random
    /// zero is off). A fusion that finds the zero must arrive at `−zero · q_inc` Nm.
    pub fn incremental_zero_counts(&self) -> i64 {
        if self.p.random_incremental_zero {
            self.drawn_zero_counts
        } else {
            0
        }
    }

    /// The true angle-offset map (0 when the offset is off), Nm, for tests.
    pub fn angle_offset_nm(&self, theta_l_rad: f64) -> f64 {
        if !self.p.angle_offset || !theta_l_rad.is_finite() {
            return 0.0;
        }
        self.p.angle_offset_nm
            * (OFFSET_W1 * theta_l_rad.sin() + OFFSET_W2 * (2.0 * theta_l_rad + OFFSET_PHASE2_RAD).sin())
    }

    /// Drift of the incremental channel accumulated so far, Nm, for tests.
    pub fn incremental_drift_nm(&self) -> f64 {
        self.drift_acc_nm
    }

    /// Miscounts injected so far, counts, for tests.
    pub fn miscount_counts(&self) -> i64 {
        self.miscount_counts
    }

    /// The current parameters (including hooks switched at run time).
    pub fn params(&self) -> &TorqueEncoderParams {
        &self.p
    }

    /// Replaces the parameters at run time; the sensor's state (power-up zero drawn for the
    /// original seed, hysteresis, noise streams, accumulated drift and miscounts) is kept.
    pub fn set_params(&mut self, p: TorqueEncoderParams) {
        self.p = p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q_INC: f64 = 6.3e-2;
    const Q_ABS: f64 = 3.2e-1;

    fn only_hysteresis() -> TorqueEncoderParams {
        TorqueEncoderParams { hysteresis: true, ..TorqueEncoderParams::ideal() }
    }

    fn literal_play() -> TorqueEncoderParams {
        TorqueEncoderParams { hysteresis_span_nm: 0.0, ..only_hysteresis() }
    }

    /// Triangle 0 → +a → −a → +a in steps of `step`.
    fn triangle(a: f64, step: f64) -> impl Iterator<Item = (f64, bool)> {
        let n = (a / step).round() as i64;
        let up1 = (0..=n).map(move |i| (i as f64 * step, true));
        let down = (0..=2 * n).map(move |i| (a - i as f64 * step, false));
        let up2 = (0..=2 * n).map(move |i| (-a + i as f64 * step, true));
        up1.chain(down).chain(up2)
    }

    #[test]
    fn ideal_gives_exact_quantisation() {
        let mut te = TorqueEncoder::new(TorqueEncoderParams::ideal());
        assert_eq!(te.incremental_zero_counts(), 0);
        for i in -2000..=2000 {
            let tau = i as f64 * 0.0917;
            let theta = i as f64 * 1e-3;
            let (inc, abs) = te.sample(tau, theta, i as f64 * 5e-4);
            assert_eq!(inc, (tau / Q_INC).round() as i64, "tau {tau}");
            assert_eq!(abs, (tau / Q_ABS).round() as i64, "tau {tau}");
        }
    }

    #[test]
    fn hysteresis_error_bounded_and_shows_the_loop() {
        for base in [only_hysteresis(), literal_play()] {
            let (h_inc, h_abs) = (2.0, 3.0);
            let mut te =
                TorqueEncoder::new(TorqueEncoderParams { inc_resolution_nm: 1e-6, abs_resolution_nm: 1e-6, ..base });
            let (mut rising0, mut falling0) = (None, None);
            let mut max_diff = 0.0f64;
            for (k, (tau, up)) in triangle(160.0, 0.05).enumerate() {
                let (inc, abs) = te.sample(tau, 0.0, k as f64 * 5e-4);
                let e_inc = inc as f64 * 1e-6 - tau;
                let e_abs = abs as f64 * 1e-6 - tau;
                assert!(e_inc.abs() <= h_inc + 1e-6, "inc error {e_inc} at {tau}");
                assert!(e_abs.abs() <= h_abs + 1e-6, "abs error {e_abs} at {tau}");
                max_diff = max_diff.max((e_abs - e_inc).abs());
                if tau.abs() < 1e-6 && k > 10 {
                    if up {
                        rising0 = Some((e_inc, e_abs));
                    } else {
                        falling0 = Some((e_inc, e_abs));
                    }
                }
            }
            let (ri, ra) = rising0.unwrap();
            let (fi, fa) = falling0.unwrap();
            // Long ramps saturate the loop: −H rising, +H falling.
            assert!((ri + h_inc).abs() < 1e-5 && (fi - h_inc).abs() < 1e-5, "{ri} {fi}");
            assert!((ra + h_abs).abs() < 1e-5 && (fa - h_abs).abs() < 1e-5, "{ra} {fa}");
            // Same-signed channels: hysteresis alone never makes them disagree by > 1 Nm.
            assert!(max_diff <= h_abs - h_inc + 1e-5, "{max_diff}");
        }
    }

    #[test]
    fn hysteresis_depends_on_history_not_only_on_torque() {
        for (base, small_reversal_error) in [(literal_play(), -1.0), (only_hysteresis(), -1.95)] {
            let mut te = TorqueEncoder::new(TorqueEncoderParams { inc_resolution_nm: 1e-6, ..base });
            let mut t = 0.0;
            let mut at = |te: &mut TorqueEncoder, tau: f64| {
                t += 5e-4;
                te.sample(tau, 0.0, t).0 as f64 * 1e-6 - tau
            };
            let mut e_first_at_3 = 0.0;
            for i in 0..=100 {
                let e = at(&mut te, i as f64);
                if i == 3 {
                    e_first_at_3 = e;
                }
            }
            assert!((at(&mut te, 100.0) + 2.0).abs() < 1e-5);
            // A 1 Nm reversal: the literal play is stuck (error −2 → −1); the default model
            // reads it with gain 1 − k = 0.95 (error −2 → −1.95).
            let e = at(&mut te, 99.0);
            assert!((e - small_reversal_error).abs() < 1e-5, "{e}");
            // Same torque, different history, different reading.
            let e = at(&mut te, 100.0);
            assert!((e + 2.0).abs() < 1e-5, "{e}");
            for i in (0..=100).rev() {
                at(&mut te, i as f64);
            }
            for i in 0..=3 {
                at(&mut te, i as f64);
            }
            let e_after_dip = at(&mut te, 3.0);
            assert!((e_after_dip - e_first_at_3).abs() > 0.5, "{e_first_at_3} {e_after_dip}");
        }
    }

    #[test]
    fn noise_std_within_ten_percent() {
        let p = TorqueEncoderParams {
            noise: true,
            inc_resolution_nm: 1e-7,
            abs_resolution_nm: 1e-7,
            ..TorqueEncoderParams::ideal()
        };
        let mut te = TorqueEncoder::new(p);
        let n = 10_000;
        let (mut s_i, mut s2_i, mut s_a, mut s2_a, mut s_ia) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for k in 0..n {
            let (i, a) = te.sample(10.0, 0.0, k as f64 * 5e-4);
            let (ei, ea) = (i as f64 * 1e-7 - 10.0, a as f64 * 1e-7 - 10.0);
            s_i += ei;
            s2_i += ei * ei;
            s_a += ea;
            s2_a += ea * ea;
            s_ia += ei * ea;
        }
        let nf = n as f64;
        let std_i = (s2_i / nf - (s_i / nf).powi(2)).sqrt();
        let std_a = (s2_a / nf - (s_a / nf).powi(2)).sqrt();
        assert!((std_i / 5.5e-2 - 1.0).abs() < 0.1, "inc std {std_i}");
        assert!((std_a / 5.5e-2 - 1.0).abs() < 0.1, "abs std {std_a}");
        assert!((s_i / nf).abs() < 3.0 * 5.5e-2 / nf.sqrt() * 1.5, "inc mean {}", s_i / nf);
        let corr = (s_ia / nf - s_i * s_a / (nf * nf)) / (std_i * std_a);
        assert!(corr.abs() < 0.05, "channels correlated: {corr}");
    }

    #[test]
    fn noise_std_at_paper_resolution_is_near_the_paper_value() {
        // With the real 6.3e-2 Nm quantisation the reading's std is √(σ² + q²/12) ≈ 5.8e-2.
        let p = TorqueEncoderParams { noise: true, ..TorqueEncoderParams::ideal() };
        let mut te = TorqueEncoder::new(p);
        let (mut s, mut s2) = (0.0, 0.0);
        for k in 0..10_000 {
            let e = te.sample(0.01, 0.0, k as f64 * 5e-4).0 as f64 * Q_INC - 0.01;
            s += e;
            s2 += e * e;
        }
        let std = (s2 / 1e4 - (s / 1e4).powi(2)).sqrt();
        assert!((std / 5.5e-2 - 1.0).abs() < 0.1, "std {std}");
    }

    #[test]
    fn random_zero_differs_between_seeds_and_is_reproducible() {
        let mk = |seed| TorqueEncoder::new(TorqueEncoderParams { seed, ..TorqueEncoderParams::default() });
        let zeros: Vec<i64> = (0..16u64).map(|s| mk(s).incremental_zero_counts()).collect();
        let max = (20.0 / Q_INC).round() as i64;
        for &z in &zeros {
            assert!(z.abs() <= max, "{z}");
        }
        let mut distinct = zeros.clone();
        distinct.sort();
        distinct.dedup();
        assert!(distinct.len() >= 14, "{zeros:?}");
        assert_eq!(mk(7).incremental_zero_counts(), mk(7).incremental_zero_counts());
        // The whole sample stream is reproducible for a seed.
        let (mut a, mut b) = (mk(42), mk(42));
        for k in 0..1000 {
            let tau = 30.0 * (k as f64 * 0.01).sin();
            assert_eq!(a.sample(tau, 0.1, k as f64 * 5e-4), b.sample(tau, 0.1, k as f64 * 5e-4));
        }
        // The random zero shows in the counts and nowhere else.
        let mut te = TorqueEncoder::new(TorqueEncoderParams {
            random_incremental_zero: true,
            seed: 3,
            ..TorqueEncoderParams::ideal()
        });
        let z = te.incremental_zero_counts();
        assert_ne!(z, 0);
        assert_eq!(te.sample(12.6, 0.0, 0.0), ((12.6 / Q_INC).round() as i64 + z, 39));
    }

    #[test]
    fn angle_offset_is_smooth_bounded_common_and_seed_independent() {
        let a = TorqueEncoder::new(TorqueEncoderParams { seed: 1, ..Default::default() });
        let b = TorqueEncoder::new(TorqueEncoderParams { seed: 2, ..Default::default() });
        let mut max = 0.0f64;
        for i in -3142..=3142 {
            let th = i as f64 * 1e-3;
            let o = a.angle_offset_nm(th);
            assert_eq!(o, b.angle_offset_nm(th));
            assert!(o.abs() <= 2.0);
            max = max.max(o.abs());
        }
        assert!(max > 1.5, "{max}");
        let mut te = TorqueEncoder::new(TorqueEncoderParams {
            angle_offset: true,
            inc_resolution_nm: 1e-6,
            abs_resolution_nm: 1e-6,
            ..TorqueEncoderParams::ideal()
        });
        let (i, ab) = te.sample(5.0, 1.0, 0.0);
        let o = te.angle_offset_nm(1.0);
        assert!((i as f64 * 1e-6 - 5.0 - o).abs() < 1e-5);
        assert!((ab as f64 * 1e-6 - 5.0 - o).abs() < 1e-5);
        assert_eq!(TorqueEncoder::new(TorqueEncoderParams::ideal()).angle_offset_nm(1.0), 0.0);
    }

    #[test]
    fn wave_is_periodic_in_load_and_only_on_incremental() {
        let mut te = TorqueEncoder::new(TorqueEncoderParams {
            wave: true,
            inc_resolution_nm: 1e-6,
            abs_resolution_nm: 1e-6,
            ..TorqueEncoderParams::ideal()
        });
        let (i, a) = te.sample(10.0, 0.0, 0.0); // quarter period: peak
        assert!((i as f64 * 1e-6 - 10.2).abs() < 1e-5);
        assert!((a as f64 * 1e-6 - 10.0).abs() < 1e-5);
        let (i, _) = te.sample(50.0, 0.0, 0.0);
        assert!((i as f64 * 1e-6 - 50.2).abs() < 1e-5);
        let (i, _) = te.sample(20.0, 0.0, 0.0);
        assert!((i as f64 * 1e-6 - 20.0).abs() < 1e-5);
    }

    #[test]
    fn hooks_drift_miscount_and_bias() {
        let mut te =
            TorqueEncoder::new(TorqueEncoderParams { inc_drift_nm_per_s: 0.63, ..TorqueEncoderParams::ideal() });
        assert_eq!(te.sample(0.0, 0.0, 0.0), (0, 0));
        assert_eq!(te.sample(0.0, 0.0, 1.0).0, 10);
        te.inject_incremental_drift_nm_per_s(0.0);
        assert_eq!(te.sample(0.0, 0.0, 5.0).0, 10);
        te.inject_miscount(100);
        assert_eq!(te.sample(0.0, 0.0, 5.5).0, 110);
        te.inject_miscount(-30);
        assert_eq!(te.sample(0.0, 0.0, 6.0).0, 80);
        assert_eq!(te.miscount_counts(), 70);
        te.inject_absolute_bias_nm(3.2);
        assert_eq!(te.sample(0.0, 0.0, 6.5), (80, 10));
        te.inject_absolute_bias_nm(0.0);
        assert_eq!(te.sample(0.0, 0.0, 7.0).1, 0);
    }

    #[test]
    fn non_finite_inputs_do_not_panic_and_hold_last_state() {
        let mut te = TorqueEncoder::new(TorqueEncoderParams::default());
        let _ = te.sample(10.0, 0.2, 0.0);
        for &x in &[f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let _ = te.sample(x, x, x);
        }
        let mut ideal = TorqueEncoder::new(TorqueEncoderParams::ideal());
        assert_eq!(ideal.sample(10.0, 0.0, 0.0), ideal.sample(f64::NAN, f64::NAN, f64::NAN));
        assert_eq!(ideal.sample(1e300, 0.0, 0.0), (i64::MAX, i64::MAX));
        let mut bad = TorqueEncoder::new(TorqueEncoderParams {
            inc_resolution_nm: 0.0,
            abs_resolution_nm: f64::NAN,
            wave_period_nm: 0.0,
            noise_std_nm: f64::INFINITY,
            ..TorqueEncoderParams::default()
        });
        let _ = bad.sample(1.0, 1.0, 1.0);
        bad.inject_miscount(i64::MAX);
        bad.inject_miscount(i64::MAX);
        let _ = bad.sample(1.0, 1.0, 2.0);
    }
}
