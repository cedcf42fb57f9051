//! Paper 001 eq. (14): the reference prefilter C_FF of the 2-DOF servo, its continuous
//! design ([`prefilter_frequency_response`]) and its discretisation ([`ReferencePrefilter`]).
//!
//! # Discretisation (Ts = 500 µs)
//!
//! **C_FF** (5 poles, 3 zeros: eq. (14) is 3rd over 5th order) is split into three sections,
//! each with DC gain 1: A = the 2nd/2nd-order T⁻¹-like factor, B = the lead `(s+αω_n)/(s+αω'_n)`
//! scaled to unit DC gain, C = `ω'_n²/(s²+2ζω'_n s+ω'_n²)`; the product of the three is exactly
//! eq. (14). Each is discretised with **Tustin, pre-warped at the section's pole frequency**
//! (√(α/(2ζ+α))·ω_n, αω'_n, ω'_n). Why Tustin: it maps the left half plane into the unit disc
//! (a stable C_FF gives a stable filter for any Ts), keeps s = 0 at z = 1 (DC gain 1), has a
//! closed form per section, and at ω·Ts ≤ 0.025 its frequency warping is < 1e-4 (the
//! discrete C_FF matches eq. (14) to < 1e-3 up to 100 rad/s). A ZOH/matched discretisation
//! would need a separate DC normalisation and gives no advantage at this ω·Ts. The discrete
//! loop follows G_ref to 0.25 % of a step (test `closed_loop_follows_g_ref`); the residual is
//! the ≈ half-sample lag of the ZOH and of the backward-difference derivative in the band
//! where the loop gain is small (|P·C_FB| ≈ 0.27 at ω'_n), which the prefilter does not model.
//!
//! **DC gain exactly 1 by construction**: each section is implemented as
//! `y = x + G(z)·x` with `G(z) = (1 − z⁻¹)·(d0 + d1·z⁻¹)/(1 + a1·z⁻¹ + a2·z⁻²)` (the Tustin
//! image of H(s) − 1, which has a zero at s = 0). The `(1 − z⁻¹)` factor is applied as the
//! exact difference `x[k] − x[k−1]`, the rest is a direct form II transposed section. A
//! constant input therefore gives a zero difference and the output equals the input
//! bit-for-bit (after [`ReferencePrefilter::reset`], immediately). State: per section the
//! previous input and the DF2T states, 3 + 2 + 3 = 8 values (snapshot layout below).

use super::ServoParams;

/// Tustin constant K in s = K·(1 − z⁻¹)/(1 + z⁻¹), pre-warped at `w0` (rad/s):
/// `K = w0/tan(w0·Ts/2)`, so that z = e^{j·w0·Ts} maps to s = j·w0 exactly (the discrete
/// response at w0 equals the continuous one). Pre-warped only for a finite `w0` with
/// `0 < w0·Ts/2 < 1.5` rad (bounds exclusive; near π/2, i.e. Nyquist, `tan` steepens and K
/// tends to 0); otherwise the plain bilinear `K = 2/Ts`, which is also the limit w0 → 0.
fn tustin_k(w0: f64, ts: f64) -> f64 {
    let half = 0.5 * w0 * ts;
    if w0.is_finite() && half > 0.0 && half < 1.5 {
        w0 / half.tan()
    } else {
        2.0 / ts
    }
}

/// Second-order section with DC gain 1: `y = x + (1 − z⁻¹)(d0 + d1 z⁻¹)/(1 + a1 z⁻¹ + a2 z⁻²)·x`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct UnitDcBiquad {
    d0: f64,
    d1: f64,
    a1: f64,
    a2: f64,
    x_prev: f64,
    s1: f64,
    s2: f64,
}

impl UnitDcBiquad {
    /// Tustin image (pre-warped at `w0`) of `(n2 s² + n1 s + m0)/(m2 s² + m1 s + m0)`.
    fn tustin(n2: f64, n1: f64, m2: f64, m1: f64, m0: f64, w0: f64, ts: f64) -> Self {
        let k = tustin_k(w0, ts);
        let (e2, e1) = (n2 - m2, n1 - m1);
        let a0 = m2 * k * k + m1 * k + m0;
        UnitDcBiquad {
            d0: k * (e2 * k + e1) / a0,
            d1: k * (e1 - e2 * k) / a0,
            a1: (2.0 * m0 - 2.0 * m2 * k * k) / a0,
            a2: (m2 * k * k - m1 * k + m0) / a0,
            x_prev: 0.0,
            s1: 0.0,
            s2: 0.0,
        }
    }

    #[inline]
    fn step(&mut self, x: f64) -> f64 {
        let v = x - self.x_prev;
        self.x_prev = x;
        let w = self.d0 * v + self.s1;
        self.s1 = self.d1 * v - self.a1 * w + self.s2;
        self.s2 = -self.a2 * w;
        x + w
    }

    fn reset(&mut self, x: f64) {
        self.x_prev = x;
        self.s1 = 0.0;
        self.s2 = 0.0;
    }

    /// Poles (re, im) of 1 + a1 z⁻¹ + a2 z⁻².
    fn poles(&self) -> [(f64, f64); 2] {
        let disc = self.a1 * self.a1 - 4.0 * self.a2;
        if disc >= 0.0 {
            let r = disc.sqrt();
            [(0.5 * (-self.a1 + r), 0.0), (0.5 * (-self.a1 - r), 0.0)]
        } else {
            let i = (-disc).sqrt();
            [(-0.5 * self.a1, 0.5 * i), (-0.5 * self.a1, -0.5 * i)]
        }
    }

    fn response(&self, q: (f64, f64)) -> (f64, f64) {
        // q = z⁻¹
        let q2 = cmul(q, q);
        let num = cmul((1.0 - q.0, -q.1), (self.d0 + self.d1 * q.0, self.d1 * q.1));
        let den = (1.0 + self.a1 * q.0 + self.a2 * q2.0, self.a1 * q.1 + self.a2 * q2.1);
        let g = cdiv(num, den);
        (1.0 + g.0, g.1)
    }
}

/// First-order section with DC gain 1: `y = x + (1 − z⁻¹)·d0/(1 + a1 z⁻¹)·x`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct UnitDcFirstOrder {
    d0: f64,
    a1: f64,
    x_prev: f64,
    s1: f64,
}

impl UnitDcFirstOrder {
    /// Tustin image (pre-warped at `w0`) of `(n1 s + m0)/(m1 s + m0)`.
    fn tustin(n1: f64, m1: f64, m0: f64, w0: f64, ts: f64) -> Self {
        let k = tustin_k(w0, ts);
        let a0 = m1 * k + m0;
        UnitDcFirstOrder { d0: (n1 - m1) * k / a0, a1: (m0 - m1 * k) / a0, x_prev: 0.0, s1: 0.0 }
    }

    #[inline]
    fn step(&mut self, x: f64) -> f64 {
        let v = x - self.x_prev;
        self.x_prev = x;
        let w = self.d0 * v + self.s1;
        self.s1 = -self.a1 * w;
        x + w
    }

    fn reset(&mut self, x: f64) {
        self.x_prev = x;
        self.s1 = 0.0;
    }

    fn response(&self, q: (f64, f64)) -> (f64, f64) {
        let num = (self.d0 * (1.0 - q.0), -self.d0 * q.1);
        let den = (1.0 + self.a1 * q.0, self.a1 * q.1);
        let g = cdiv(num, den);
        (1.0 + g.0, g.1)
    }
}

fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

fn cdiv(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let d = b.0 * b.0 + b.1 * b.1;
    ((a.0 * b.0 + a.1 * b.1) / d, (a.1 * b.0 - a.0 * b.1) / d)
}

/// Paper 001 eq. (14), the continuous reference prefilter `C_FF(jω)` (real, imaginary) of
/// `p` at `omega_rad_s`: the design that [`ReferencePrefilter`] discretises (configuration
/// and tests; not on the real-time path).
pub fn prefilter_frequency_response(p: &ServoParams, omega_rad_s: f64) -> (f64, f64) {
    let (w, wr, z, a) = (p.omega_n, p.omega_n_ref, p.zeta, p.alpha);
    let om = omega_rad_s;
    let poly2 = |c1: f64, c0: f64| (c0 - om * om, c1 * om);
    let n = cmul(poly2(2.0 * z * w, w * w), (a * w, om));
    let n = (n.0 * a * wr * wr * wr / ((2.0 * z + a) * w), n.1 * a * wr * wr * wr / ((2.0 * z + a) * w));
    let d = cmul(
        cmul(poly2((2.0 * a * z + 1.0) / (2.0 * z + a) * w, a / (2.0 * z + a) * w * w), (a * wr, om)),
        poly2(2.0 * z * wr, wr * wr),
    );
    cdiv(n, d)
}

/// C_FF(s) of paper 001 eq. (14) ([`prefilter_frequency_response`]), discretised (Tustin,
/// pre-warped per section; module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePrefilter {
    /// c·(s²+2ζω_n s+ω_n²)/(s²+p1 s+p0), c = p0/ω_n².
    a: UnitDcBiquad,
    /// (ω'_n/ω_n)·(s+αω_n)/(s+αω'_n).
    b: UnitDcFirstOrder,
    /// ω'_n²/(s²+2ζω'_n s+ω'_n²).
    c: UnitDcBiquad,
}

impl ReferencePrefilter {
    pub fn new(p: &ServoParams) -> Self {
        let (w, wr, z, al, ts) = (p.omega_n, p.omega_n_ref, p.zeta, p.alpha, p.period_s);
        let p1 = (2.0 * al * z + 1.0) / (2.0 * z + al) * w;
        let p0 = al / (2.0 * z + al) * w * w;
        let c = p0 / (w * w);
        let a = UnitDcBiquad::tustin(c, c * 2.0 * z * w, 1.0, p1, p0, p0.sqrt(), ts);
        let b = UnitDcFirstOrder::tustin(wr / w, 1.0, al * wr, al * wr, ts);
        let cc = UnitDcBiquad::tustin(0.0, 0.0, 1.0, 2.0 * z * wr, wr * wr, wr, ts);
        ReferencePrefilter { a, b, c: cc }
    }

    /// One sample: filtered reference C_FF·r. Non-finite `r`: returns NaN, state unchanged.
    #[inline]
    pub fn step(&mut self, r: f64) -> f64 {
        if !r.is_finite() {
            return f64::NAN;
        }
        let y = self.a.step(r);
        let y = self.b.step(y);
        self.c.step(y)
    }

    /// Steady state at the constant input `r` (the next `step(r)` returns `r` exactly).
    pub fn reset(&mut self, r: f64) {
        let r = if r.is_finite() { r } else { 0.0 };
        self.a.reset(r);
        self.b.reset(r);
        self.c.reset(r);
    }

    /// State, layout `[A.x_prev, A.s1, A.s2, B.x_prev, B.s1, C.x_prev, C.s1, C.s2]`.
    pub fn snapshot(&self) -> [f64; 8] {
        [self.a.x_prev, self.a.s1, self.a.s2, self.b.x_prev, self.b.s1, self.c.x_prev, self.c.s1, self.c.s2]
    }

    /// Restores a [`snapshot`](Self::snapshot).
    pub fn restore(&mut self, s: &[f64; 8]) {
        [self.a.x_prev, self.a.s1, self.a.s2, self.b.x_prev, self.b.s1, self.c.x_prev, self.c.s1, self.c.s2] = *s;
    }

    /// The 5 poles (re, im) in the z plane.
    pub fn poles(&self) -> [(f64, f64); 5] {
        let [p0, p1] = self.a.poles();
        let [p3, p4] = self.c.poles();
        [p0, p1, (-self.b.a1, 0.0), p3, p4]
    }

    /// Frequency response H(e^{jωTs}) as (re, im); ω = 0 gives exactly (1, 0).
    pub fn frequency_response(&self, omega_rad_s: f64, period_s: f64) -> (f64, f64) {
        let ph = -omega_rad_s * period_s;
        let q = (ph.cos(), ph.sin());
        cmul(cmul(self.a.response(q), self.b.response(q)), self.c.response(q))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefilter_dc_gain_is_one_and_poles_are_stable() {
        let p = ServoParams::default();
        let mut f = ReferencePrefilter::new(&p);
        assert_eq!(f.frequency_response(0.0, p.period_s), (1.0, 0.0));
        for (re, im) in f.poles() {
            let m = (re * re + im * im).sqrt();
            assert!(m < 1.0, "pole |z| = {m}");
        }
        // Slowest pole ≈ exp(−ω·Ts) of the section-A poles (ω ≈ 2 rad/s, ζ ≈ 0.91).
        let slowest = f.poles().iter().map(|(re, im)| (re * re + im * im).sqrt()).fold(0.0, f64::max);
        assert!(slowest > 0.998 && slowest < 0.9995, "{slowest}");
        // After reset the output equals a constant input bit-for-bit.
        f.reset(3.7);
        for _ in 0..100 {
            assert_eq!(f.step(3.7), 3.7);
        }
        // From rest, a constant input converges to itself.
        f.reset(0.0);
        let mut y = 0.0;
        for _ in 0..40_000 {
            y = f.step(2.5);
        }
        assert!((y - 2.5).abs() < 1e-12, "{y}");
    }

    #[test]
    fn prefilter_matches_continuous_eq_14() {
        let p = ServoParams::default();
        let f = ReferencePrefilter::new(&p);
        for om in [0.1, 1.0, 2.0, 4.5, 10.0, 30.0, 50.0, 100.0, 300.0] {
            let hc = prefilter_frequency_response(&p, om);
            let hd = f.frequency_response(om, p.period_s);
            let err = ((hd.0 - hc.0).powi(2) + (hd.1 - hc.1).powi(2)).sqrt() / (hc.0 * hc.0 + hc.1 * hc.1).sqrt();
            // Tustin error grows as (ω·Ts)²: at 300 rad/s, ω·Ts = 0.15.
            let tol = if om > 100.0 { 1e-2 } else { 1e-3 };
            assert!(err < tol, "ω = {om}: |ΔH|/|H| = {err}");
        }
    }

    /// Continuous `(n2 s² + n1 s + n0)/(m2 s² + m1 s + m0)` at s = j·ω.
    fn continuous(n: [f64; 3], m: [f64; 3], om: f64) -> (f64, f64) {
        cdiv((n[2] - n[0] * om * om, n[1] * om), (m[2] - m[0] * om * om, m[1] * om))
    }

    fn rel_err(a: (f64, f64), b: (f64, f64)) -> f64 {
        ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt() / (b.0 * b.0 + b.1 * b.1).sqrt()
    }

    /// z⁻¹ = e^{−jωTs}.
    fn q_at(om: f64, ts: f64) -> (f64, f64) {
        ((om * ts).cos(), -(om * ts).sin())
    }

    /// The three factors of paper 001 eq. (14), written from the equation (section docs of
    /// [`ReferencePrefilter`]), as (numerator, denominator, pre-warp frequency).
    fn sections(p: &ServoParams) -> [([f64; 3], [f64; 3], f64); 3] {
        let (w, wr, z, al) = (p.omega_n, p.omega_n_ref, p.zeta, p.alpha);
        let p1 = (2.0 * al * z + 1.0) / (2.0 * z + al) * w;
        let p0 = al / (2.0 * z + al) * w * w;
        let c = p0 / (w * w);
        [
            ([c, c * 2.0 * z * w, c * w * w], [1.0, p1, p0], p0.sqrt()),
            ([0.0, wr / w, wr / w * al * w], [0.0, 1.0, al * wr], al * wr),
            ([0.0, 0.0, wr * wr], [1.0, 2.0 * z * wr, wr * wr], wr),
        ]
    }

    /// Pre-warped Tustin: each section's discrete response at its pre-warp frequency w0 is the
    /// continuous factor's value at j·w0 (closed form: z = e^{j·w0·Ts} ↦ s = j·w0), and at any
    /// ω it is the continuous factor at j·K·tan(ωTs/2). Without the pre-warp (K = 2/Ts) the
    /// gap at w0 is far above the tolerance: the pre-warp is measurable there.
    #[test]
    fn each_section_matches_eq_14_exactly_at_its_prewarp_frequency() {
        let other = ServoParams { omega_n: 7.0, zeta: 0.8, alpha: 1.3, omega_n_ref: 120.0, ..Default::default() };
        for p in [ServoParams::default(), other] {
            let ts = p.period_s;
            let f = ReferencePrefilter::new(&p);
            let s = sections(&p);
            let discrete = |i: usize, q: (f64, f64)| match i {
                0 => f.a.response(q),
                1 => f.b.response(q),
                _ => f.c.response(q),
            };
            for (i, &(n, m, w0)) in s.iter().enumerate() {
                let hc = continuous(n, m, w0);
                let hd = discrete(i, q_at(w0, ts));
                let e = rel_err(hd, hc);
                assert!(e < 1e-9, "section {i} at w0 = {w0}: |ΔH|/|H| = {e}");
                // Without pre-warping the same point maps to s = j·(2/Ts)·tan(w0·Ts/2).
                let unwarped = continuous(n, m, 2.0 / ts * (0.5 * w0 * ts).tan());
                assert!(rel_err(unwarped, hc) > 1e-8, "section {i}: the pre-warp is not measurable");
                let k = w0 / (0.5 * w0 * ts).tan();
                for om in [0.3, 3.0, 30.0, 300.0, 3000.0] {
                    let hd = discrete(i, q_at(om, ts));
                    let hc = continuous(n, m, k * (0.5 * om * ts).tan());
                    let e = rel_err(hd, hc);
                    assert!(e < 1e-9, "section {i} at {om} rad/s: {e}");
                }
            }
        }
    }

    /// tustin_k's documented domain: pre-warped for finite w0 with 0 < w0·Ts/2 < 1.5
    /// (exclusive), 2/Ts otherwise.
    #[test]
    fn tustin_k_prewarps_only_inside_its_domain() {
        let ts = 0.5; // binary fractions: w0·Ts/2 is exact below
        let plain = 2.0 / ts;
        for w0 in [0.0, -0.0, -1.0, -4.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 6.0, 8.0, 12.0] {
            assert_eq!(tustin_k(w0, ts), plain, "w0 = {w0}");
        }
        for w0 in [1e-300, 0.01, 1.0, 4.0, 6.0 - 6.0 * f64::EPSILON] {
            let k = tustin_k(w0, ts);
            assert!((k * (0.5 * w0 * ts).tan() - w0).abs() <= 1e-15 * w0, "w0 = {w0}: K = {k}");
        }
        // Just inside 1.5 rad the pre-warped K is well away from 2/Ts.
        assert!(tustin_k(6.0 - 6.0 * f64::EPSILON, ts) < 0.3 * plain);
    }

    /// The poles are the Tustin images z = (K + s)/(K − s) of the continuous poles of eq. (14)'s
    /// factors (complex for section A, real for section C at the paper's ζ = 1.2, complex at
    /// ζ = 0.8), each with the K of its section's pre-warp.
    #[test]
    fn poles_are_the_tustin_images_of_the_continuous_poles() {
        let other = ServoParams { omega_n: 7.0, zeta: 0.8, alpha: 1.3, omega_n_ref: 120.0, ..Default::default() };
        for p in [ServoParams::default(), other] {
            let ts = p.period_s;
            let s = sections(&p);
            let mut want = Vec::new();
            for &(_, m, w0) in &s {
                let k = w0 / (0.5 * w0 * ts).tan();
                let roots: Vec<(f64, f64)> = if m[0] == 0.0 {
                    vec![(-m[2] / m[1], 0.0)]
                } else {
                    let disc = m[1] * m[1] - 4.0 * m[0] * m[2];
                    let (re, r) = (-m[1] / (2.0 * m[0]), disc.abs().sqrt() / (2.0 * m[0]));
                    if disc >= 0.0 {
                        vec![(re + r, 0.0), (re - r, 0.0)]
                    } else {
                        vec![(re, r), (re, -r)]
                    }
                };
                want.extend(roots.into_iter().map(|sp| cdiv((k + sp.0, sp.1), (k - sp.0, -sp.1))));
            }
            let got = ReferencePrefilter::new(&p).poles();
            // layout of poles(): A's two, B's, C's two; a pair with +im (or the larger) first
            for (i, z) in got.into_iter().enumerate() {
                let w = want[i];
                assert!((z.0 - w.0).abs() < 1e-12 && (z.1 - w.1).abs() < 1e-12, "pole {i}: {z:?} vs {w:?}");
            }
        }
    }

    /// A second-order section written with another scale of numerator and denominator (m2 ≠ 1)
    /// is the same filter: its discrete response is the continuous one at j·K·tan(ωTs/2).
    #[test]
    fn a_section_with_a_scaled_denominator_is_the_same_filter() {
        let ts = 5e-4;
        let (n, m, w0) = ([0.5, 3.0, 10.0], [2.0, 8.0, 10.0], 3.0);
        let f = UnitDcBiquad::tustin(n[0], n[1], m[0], m[1], m[2], w0, ts);
        let k = w0 / (0.5 * w0 * ts).tan();
        for om in [0.0, 1.0, 3.0, 30.0, 300.0] {
            let e = rel_err(f.response(q_at(om, ts)), continuous(n, m, k * (0.5 * om * ts).tan()));
            assert!(e < 1e-9, "{om} rad/s: {e}");
        }
    }
}
