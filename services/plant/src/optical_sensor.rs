//! Low-cost optical torque sensor of joint B (paper 001, IV.B, Figs. 4, 5, 9): a torsion bar whose
//! twist moves a douser between two photo-interrupters (RPI-243), a third photo-interrupter with a
//! fixed douser for temperature compensation, an adder, an instrumentation amplifier (LT1167) and a
//! 16-bit ADC. Input: the true sensor torque τ (joint B's `tau_sensor_nm`); output: ADC counts of
//! the voltage e_τest, which the controller converts with eq. (11), `τ_est = 6.53·e_meas + 0.20`.
//!
//! # Signal chain (one [`OpticalSensor::sample`] call)
//!
//! 1. **Hysteresis** (torsion-bar viscoelasticity): a play operator of full width `hysteresis_nm`,
//!    `τ_h` follows τ with a dead band of ±`hysteresis_nm`/2 (loop width ≈ 1e-3 Nm, IV.B).
//! 2. **Photo-interrupters** (Fig. 5): after the I/V converters each measuring channel is a
//!    saturating curve of the douser displacement (∝ τ_h),
//!    `e_i = g_i·V_ch·(1 + tanh((τ_h − τ_i)/τ_w))/2`, with swing `V_ch` = [`CHANNEL_SWING_V`],
//!    width `τ_w` = [`CURVE_WIDTH_NM`] and operating points `τ_1 = +c·τ_w`, `τ_2 = −c·τ_w`
//!    (`c` = [`OPERATING_POINT`]): channel 1 sits on the lower shoulder, channel 2 on the upper
//!    one, so in their average the even-order curvature cancels and the odd-order one is reduced
//!    (`c = 0.658` would cancel the cubic term exactly; 0.5 leaves a mild S-shape). Channel 2 has
//!    the gain `g_2` = [`CHANNEL2_GAIN`] (device dispersion, the reason for averaging).
//!    With `nonlinearity = false` `tanh(z)` is replaced by `z` (the linearised curve).
//! 3. **Temperature**: all channels get an additive drift `δ(t) ∝ t` (a temperature ramp); the
//!    fixed channel `e_T` sees `(1 − m)·δ` with the mismatch `m` = [`TEMP_COMP_MISMATCH`], so the
//!    subtraction removes 95 % of it. `drift_nm_per_s` is the *uncompensated* drift rate in torque
//!    units; the residual after compensation is `m·drift_nm_per_s` (5e-5 Nm/s by default, i.e.
//!    ≈ 1e-3 Nm over a 20 s experiment as in IV.B).
//! 4. **Adder + LT1167**: `e_raw = G·((e_1 + e_2)/2 − e_T)`.
//! 5. **Bandwidth**: first order `bandwidth_rad_s` (exact discretisation for a held input,
//!    `y += (1 − exp(−ω·dt))·(e_raw − y)`; the first sample initialises `y = e_raw`).
//! 6. **Noise** (if `noise`): white Gaussian `noise_std_nm` per sample plus `mains_nm·sin(2π·50·t)`,
//!    both in torque units converted with `gain_nm_per_v` (PWM / mains pick-up at the ADC input).
//! 7. **ADC**: `adc_bits` over the full span `adc_range_v` (±`adc_range_v`/2), round to nearest,
//!    clamped to `[−2^(bits−1), 2^(bits−1) − 1]`; 10 V/65536 = 0.153 mV ≈ 1.0e-3 Nm.
//!
//! # Calibration (how eq. 11 is reproduced)
//!
//! At construction the noise-free, hysteresis-free curve `a(τ) = (e_1 + e_2)/2` is sampled at
//! [`CAL_POINTS`] points over ±[`CAL_SPAN_NM`] and the least-squares line `τ = m_0·a + q_0` is
//! fitted. The amplifier gain `G = m_0/gain_nm_per_v` and the fixed channel's level
//! `e_T = (offset_nm − q_0)/m_0` then make the least-squares line of τ on e_τest exactly
//! `τ = gain_nm_per_v·e + offset_nm` (6.53 Nm/V, 0.20 Nm): the paper's offset is the level
//! difference between the fixed (compensation) channel and the measuring channels at zero load.
//! With the defaults `G ≈ 3.24` and the fit residual over ±2 Nm is ≈ 1.0e-2 Nm RMS, 3.2e-2 Nm max
//! (test `default_curve_fit_residual`). With `nonlinearity = false` the fit is exact, so
//! [`OpticalSensorParams::ideal`] is the exact inverse of eq. (11).
//!
//! `sample()` is O(1), does not allocate and does not panic on any input.

use std::f64::consts::PI;

/// Output swing of one photo-interrupter channel after its I/V converter, V.
pub const CHANNEL_SWING_V: f64 = 0.5;
/// Width τ_w of the photo-interrupter curve in torque units, Nm.
pub const CURVE_WIDTH_NM: f64 = 4.0;
/// Operating point c of the two measuring channels (±c·τ_w), dimensionless.
pub const OPERATING_POINT: f64 = 0.5;
/// Relative gain of measuring channel 2 (device dispersion); channel 1 is 1.0.
pub const CHANNEL2_GAIN: f64 = 0.96;
/// Fraction of the common temperature drift that the fixed channel does not see.
pub const TEMP_COMP_MISMATCH: f64 = 0.05;
/// Mains frequency of the noisy variant, Hz.
pub const MAINS_HZ: f64 = 50.0;
/// Half span of the calibration sweep, Nm.
pub const CAL_SPAN_NM: f64 = 2.0;
/// Number of calibration points over ±CAL_SPAN_NM.
pub const CAL_POINTS: u32 = 401;

/// Sensor parameters. Defaults: the realistic sensor (nonlinear curve, drift, 300 rad/s, 16-bit
/// ±5 V ADC, 1e-3 Nm hysteresis, noise off); [`OpticalSensorParams::ideal`]: exact inverse of
/// paper 001 eq. (11); [`OpticalSensorParams::noisy`]: the default plus the notes' noisy variant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpticalSensorParams {
    /// Calibration slope of paper 001 eq. (11), Nm/V.
    pub gain_nm_per_v: f64,
    /// Calibration offset of paper 001 eq. (11), Nm.
    pub offset_nm: f64,
    /// Photo-interrupter curves nonlinear (tanh); `false` uses the linearised curves.
    pub nonlinearity: bool,
    /// Common temperature drift on all three channels.
    pub temperature_drift: bool,
    /// Uncompensated drift rate in torque units (the compensated residual is 5 % of it), Nm/s.
    pub drift_nm_per_s: f64,
    /// First-order bandwidth of the analog chain, rad/s (`None`: unlimited).
    pub bandwidth_rad_s: Option<f64>,
    /// ADC resolution, bits (clamped to 1..=48).
    pub adc_bits: u32,
    /// ADC full span (peak to peak, bipolar ±span/2), V.
    pub adc_range_v: f64,
    /// `true`: [`OpticalSensor::e_meas_v`] is the quantised ADC voltage; `false`: the analog
    /// voltage (unquantised, unclipped). `sample()` always returns ADC counts.
    pub quantise: bool,
    /// Full width of the hysteresis loop (play operator on the torque), Nm.
    pub hysteresis_nm: f64,
    /// White noise and mains pick-up on.
    pub noise: bool,
    /// Standard deviation of the white noise per sample, Nm.
    pub noise_std_nm: f64,
    /// Amplitude of the 50 Hz mains pick-up, Nm.
    pub mains_nm: f64,
    /// Seed of the SplitMix64 generator.
    pub seed: u64,
}

impl Default for OpticalSensorParams {
    fn default() -> Self {
        Self {
            gain_nm_per_v: 6.53,
            offset_nm: 0.20,
            nonlinearity: true,
            temperature_drift: true,
            drift_nm_per_s: 1.0e-3,
            bandwidth_rad_s: Some(300.0),
            adc_bits: 16,
            adc_range_v: 10.0,
            quantise: true,
            hysteresis_nm: 1.0e-3,
            noise: false,
            noise_std_nm: 5.0e-3,
            mains_nm: 5.0e-3,
            seed: 0x001B_4A55_CE9C_1837,
        }
    }
}

impl OpticalSensorParams {
    /// Exact linear inverse of paper 001 eq. (11): `e = (τ − 0.20)/6.53`, no nonlinearity, drift,
    /// hysteresis, bandwidth limit or noise; 16-bit ±5 V ADC (set `quantise = false` to read the
    /// analog voltage through [`OpticalSensor::e_meas_v`]).
    pub fn ideal() -> Self {
        Self {
            nonlinearity: false,
            temperature_drift: false,
            bandwidth_rad_s: None,
            hysteresis_nm: 0.0,
            noise: false,
            ..Self::default()
        }
    }

    /// The notes' noisy variant: default sensor plus 5e-3 Nm white noise and 5e-3 Nm 50 Hz mains.
    pub fn noisy() -> Self {
        Self { noise: true, noise_std_nm: 5.0e-3, mains_nm: 5.0e-3, ..Self::default() }
    }
}

/// Simulated optical torque sensor with its electronics and ADC.
#[derive(Debug, Clone)]
pub struct OpticalSensor {
    params: OpticalSensorParams,
    amp_gain: f64,
    e_t_level_v: f64,
    vpc: f64,
    count_min: i64,
    count_max: i64,
    rng: crate::rng::Gaussian,
    initialised: bool,
    tau_h: f64,
    filt_v: f64,
    e_analog_v: f64,
    counts: i64,
    channels: (f64, f64, f64),
}

impl OpticalSensor {
    /// New sensor; calibrates amplifier gain and fixed-channel level (see the module docs).
    pub fn new(p: OpticalSensorParams) -> Self {
        let bits = p.adc_bits.clamp(1, 48);
        let levels = (1u64 << bits) as f64;
        let half = 1i64 << (bits - 1);
        let mut s = Self {
            params: p,
            amp_gain: 1.0,
            e_t_level_v: 0.0,
            vpc: p.adc_range_v / levels,
            count_min: -half,
            count_max: half - 1,
            rng: crate::rng::Gaussian::new(p.seed),
            initialised: false,
            tau_h: 0.0,
            filt_v: 0.0,
            e_analog_v: 0.0,
            counts: 0,
            channels: (0.0, 0.0, 0.0),
        };
        s.calibrate();
        s
    }

    /// Advances the sensor by dt with the true sensor torque; returns the ADC counts of e_τest
    /// (signed, `adc_bits` range). `t_s` is the absolute time (drift and mains phase). A
    /// non-finite τ holds the previous torque; a non-positive or non-finite `dt_s` does not
    /// advance the bandwidth filter.
    pub fn sample(&mut self, tau_nm: f64, t_s: f64, dt_s: f64) -> i64 {
        let p = self.params;
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        // 1. Hysteresis (play operator).
        if tau_nm.is_finite() {
            if !self.initialised {
                self.tau_h = tau_nm;
            } else {
                let hw = 0.5 * p.hysteresis_nm.abs();
                if tau_nm > self.tau_h + hw {
                    self.tau_h = tau_nm - hw;
                } else if tau_nm < self.tau_h - hw {
                    self.tau_h = tau_nm + hw;
                }
            }
        }
        // 2.–3. Channels with drift.
        let (mut e1, mut e2) = self.measuring_channels(self.tau_h);
        let mut e_t = self.e_t_level_v;
        if p.temperature_drift {
            let d = p.drift_nm_per_s * t / (p.gain_nm_per_v * self.amp_gain);
            if d.is_finite() {
                e1 += d;
                e2 += d;
                e_t += (1.0 - TEMP_COMP_MISMATCH) * d;
            }
        }
        self.channels = (e1, e2, e_t);
        // 4. Adder + instrumentation amplifier.
        let e_raw = self.amp_gain * (0.5 * (e1 + e2) - e_t);
        // 5. Bandwidth.
        if !self.initialised || !self.filt_v.is_finite() {
            self.filt_v = e_raw;
        } else if let Some(w) = p.bandwidth_rad_s {
            if dt_s.is_finite() && dt_s > 0.0 && w.is_finite() && w > 0.0 {
                self.filt_v += (1.0 - (-w * dt_s).exp()) * (e_raw - self.filt_v);
            }
        } else {
            self.filt_v = e_raw;
        }
        self.initialised = true;
        // 6. Noise.
        let mut e = self.filt_v;
        if p.noise {
            let n = p.noise_std_nm * self.rng.next() + p.mains_nm * (2.0 * PI * MAINS_HZ * t).sin();
            e += n / p.gain_nm_per_v;
        }
        self.e_analog_v = e;
        // 7. ADC.
        let c = (e / self.vpc).round();
        self.counts = if c.is_nan() { 0 } else { (c.max(self.count_min as f64).min(self.count_max as f64)) as i64 };
        self.counts
    }

    /// ADC resolution, V per count (10 V / 65536 = 1.526e-4 by default).
    pub fn volts_per_count(&self) -> f64 {
        self.vpc
    }

    /// The voltage e_meas of a count value.
    pub fn counts_to_volts(&self, counts: i64) -> f64 {
        counts as f64 * self.vpc
    }

    /// Paper 001 eq. (11) applied to a count value, `gain·e_meas + offset`, Nm (the shared
    /// [`backdrive_types::torque_sensor::calibrated_torque_nm`]).
    pub fn counts_to_tau_nm(&self, counts: i64) -> f64 {
        backdrive_types::torque_sensor::calibrated_torque_nm(
            self.params.gain_nm_per_v,
            self.params.offset_nm,
            self.counts_to_volts(counts),
        )
    }

    /// Last measured voltage: the ADC value if `quantise`, else the analog voltage, V.
    pub fn e_meas_v(&self) -> f64 {
        if self.params.quantise {
            self.counts_to_volts(self.counts)
        } else {
            self.e_analog_v
        }
    }

    /// Last analog voltage at the ADC input (after bandwidth and noise), V.
    pub fn e_analog_v(&self) -> f64 {
        self.e_analog_v
    }

    /// Last ADC counts.
    pub fn counts(&self) -> i64 {
        self.counts
    }

    /// Last channel voltages `(e_τ1, e_τ2, e_T)` including drift, V.
    pub fn channel_voltages(&self) -> (f64, f64, f64) {
        self.channels
    }

    /// Calibrated instrumentation-amplifier gain G.
    pub fn amp_gain(&self) -> f64 {
        self.amp_gain
    }

    /// Parameters in use.
    pub fn params(&self) -> &OpticalSensorParams {
        &self.params
    }

    // ---- internals ----

    /// Noise-free measuring channels (e_τ1, e_τ2) at torque `tau`, V.
    #[inline]
    fn measuring_channels(&self, tau: f64) -> (f64, f64) {
        let z1 = (tau - OPERATING_POINT * CURVE_WIDTH_NM) / CURVE_WIDTH_NM;
        let z2 = (tau + OPERATING_POINT * CURVE_WIDTH_NM) / CURVE_WIDTH_NM;
        let (s1, s2) = if self.params.nonlinearity { (z1.tanh(), z2.tanh()) } else { (z1, z2) };
        (0.5 * CHANNEL_SWING_V * (1.0 + s1), CHANNEL2_GAIN * 0.5 * CHANNEL_SWING_V * (1.0 + s2))
    }

    /// Least-squares fit `τ = m0·a + q0` of the averaged curve over ±CAL_SPAN_NM; sets G and e_T.
    fn calibrate(&mut self) {
        let n = CAL_POINTS.max(2);
        let (mut sa, mut st, mut saa, mut sat) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..n {
            let tau = -CAL_SPAN_NM + 2.0 * CAL_SPAN_NM * k as f64 / (n - 1) as f64;
            let (e1, e2) = self.measuring_channels(tau);
            let a = 0.5 * (e1 + e2);
            sa += a;
            st += tau;
            saa += a * a;
            sat += a * tau;
        }
        let nf = n as f64;
        let m0 = (nf * sat - sa * st) / (nf * saa - sa * sa);
        let q0 = (st - m0 * sa) / nf;
        self.amp_gain = m0 / self.params.gain_nm_per_v;
        self.e_t_level_v = (self.params.offset_nm - q0) / m0;
    }
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    const TS: f64 = 500e-6;

    /// Least squares `y = m·x + q`; returns (m, q, rms residual, max residual).
    fn fit(xs: &[f64], ys: &[f64]) -> (f64, f64, f64, f64) {
        let n = xs.len() as f64;
        let mx = xs.iter().sum::<f64>() / n;
        let my = ys.iter().sum::<f64>() / n;
        let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
        let sxy: f64 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
        let m = sxy / sxx;
        let q = my - m * mx;
        let (mut ss, mut mx_r) = (0.0f64, 0.0f64);
        for (x, y) in xs.iter().zip(ys) {
            let r = y - (m * x + q);
            ss += r * r;
            mx_r = mx_r.max(r.abs());
        }
        (m, q, (ss / n).sqrt(), mx_r)
    }

    #[test]
    fn adc_resolution() {
        let s = OpticalSensor::new(OpticalSensorParams::default());
        assert!((s.volts_per_count() - 10.0 / 65536.0).abs() < 1e-15);
        assert!((s.volts_per_count() - 0.1526e-3).abs() < 1e-7);
        assert!((s.counts_to_volts(1000) - 0.152587890625).abs() < 1e-12);
        // One count is ≈ 1.0e-3 Nm through eq. (11).
        assert!((s.counts_to_tau_nm(1) - s.counts_to_tau_nm(0) - 0.9964e-3).abs() < 1e-6);
    }

    #[test]
    fn ideal_inverts_eq11_to_one_count() {
        let mut s = OpticalSensor::new(OpticalSensorParams::ideal());
        let lsb_nm = 6.53 * s.volts_per_count();
        let mut t = 0.0;
        for k in 0..=4000 {
            let tau = -20.0 + 40.0 * k as f64 / 4000.0;
            let c = s.sample(tau, t, TS);
            t += TS;
            let exact = (tau - 0.20) / 6.53 / s.volts_per_count();
            assert!((c as f64 - exact).abs() <= 0.5 + 1e-9, "τ = {tau}: {c} vs {exact}");
            assert!((s.counts_to_tau_nm(c) - tau).abs() <= 0.5 * lsb_nm + 1e-12);
        }
        // Unquantised voltage is the exact inverse.
        let mut p = OpticalSensorParams::ideal();
        p.quantise = false;
        let mut s = OpticalSensor::new(p);
        for &tau in &[-3.0, -0.2, 0.0, 0.2, 1.234, 2.0] {
            s.sample(tau, 0.0, TS);
            assert!((6.53 * s.e_meas_v() + 0.20 - tau).abs() < 1e-12);
        }
    }

    #[test]
    fn adc_clamps_to_16_bit_range() {
        let mut s = OpticalSensor::new(OpticalSensorParams::ideal());
        assert_eq!(s.sample(1e3, 0.0, TS), 32767);
        assert_eq!(s.sample(-1e3, 0.0, TS), -32768);
    }

    #[test]
    fn default_curve_fit_residual() {
        // Static curve without hysteresis/drift/bandwidth: LSQ over ±2 Nm is exactly eq. (11).
        let mut p = OpticalSensorParams::default();
        p.temperature_drift = false;
        p.bandwidth_rad_s = None;
        p.hysteresis_nm = 0.0;
        p.quantise = false;
        let mut s = OpticalSensor::new(p);
        let (mut es, mut ts) = (Vec::new(), Vec::new());
        for k in 0..401 {
            let tau = -2.0 + 4.0 * k as f64 / 400.0;
            s.sample(tau, 0.0, TS);
            es.push(s.e_meas_v());
            ts.push(tau);
        }
        let (m, q, rms, max) = fit(&es, &ts);
        backdrive_rt::outln!(
            "G = {:.4}, fit τ = {m:.5}·e + {q:.5}, residual rms {rms:.3e} Nm, max {max:.3e} Nm",
            s.amp_gain()
        );
        assert!((m - 6.53).abs() < 1e-9 && (q - 0.20).abs() < 1e-9);
        assert!(rms > 1e-3 && rms < 2e-2, "mildly nonlinear: rms {rms}");
        assert!(max < 5e-2);
    }

    #[test]
    fn default_sweep_lsq_matches_eq11_with_hysteresis() {
        let mut s = OpticalSensor::new(OpticalSensorParams::default());
        let (mut es, mut ts) = (Vec::new(), Vec::new());
        // Triangle 0 → +2 → −2 → 0 Nm at 0.5 Nm/s (16 s).
        let n = (16.0 / TS) as usize;
        for k in 0..=n {
            let t = k as f64 * TS;
            let tau = if t < 4.0 {
                0.5 * t
            } else if t < 12.0 {
                2.0 - 0.5 * (t - 4.0)
            } else {
                -2.0 + 0.5 * (t - 12.0)
            };
            let c = s.sample(tau, t, TS);
            es.push(s.counts_to_volts(c));
            ts.push(tau);
        }
        let (m, q, rms, _) = fit(&es, &ts);
        backdrive_rt::outln!("sweep fit τ = {m:.5}·e + {q:.5}, rms {rms:.3e}");
        assert!(((m - 6.53) / 6.53).abs() < 0.02, "slope {m}");
        assert!((q - 0.20).abs() < 0.02, "offset {q}");
    }

    #[test]
    fn hysteresis_visible_at_1e3_nm() {
        let mut p = OpticalSensorParams::default();
        p.temperature_drift = false;
        p.bandwidth_rad_s = None;
        p.quantise = false;
        let mut s = OpticalSensor::new(p);
        let (from_below, from_above) = readings_at_half_nm_from_below_and_above(&mut s);
        let width_nm = 6.53 * (from_above - from_below);
        assert!((width_nm - 1e-3).abs() < 0.15e-3, "loop width {width_nm} Nm");
        // Inside the dead band nothing changes.
        s.sample(0.5004, 0.0, TS);
        assert_eq!(s.e_meas_v(), from_above);
        // Without hysteresis the two approaches agree.
        p.hysteresis_nm = 0.0;
        let mut s = OpticalSensor::new(p);
        let (from_below, from_above) = readings_at_half_nm_from_below_and_above(&mut s);
        assert!((from_above - from_below).abs() < 1e-15);
    }

    /// The sensor's voltage at 0.5 Nm approached from below (0 → 0.5 Nm), then from above
    /// (1 → 0.5 Nm), at rest: `(from_below, from_above)`, V.
    fn readings_at_half_nm_from_below_and_above(s: &mut OpticalSensor) -> (f64, f64) {
        s.sample(0.0, 0.0, TS);
        s.sample(0.5, 0.0, TS);
        let from_below = s.e_meas_v();
        s.sample(1.0, 0.0, TS);
        s.sample(0.5, 0.0, TS);
        (from_below, s.e_meas_v())
    }

    #[test]
    fn temperature_compensation_removes_most_drift() {
        let mut p = OpticalSensorParams::default();
        p.bandwidth_rad_s = None;
        p.hysteresis_nm = 0.0;
        p.quantise = false;
        p.drift_nm_per_s = 0.1;
        let mut s = OpticalSensor::new(p);
        s.sample(0.3, 0.0, TS);
        let (a1, a2, _) = s.channel_voltages();
        let e0 = s.e_meas_v();
        s.sample(0.3, 10.0, TS);
        let (b1, b2, _) = s.channel_voltages();
        let uncompensated_nm = 6.53 * s.amp_gain() * (0.5 * (b1 + b2) - 0.5 * (a1 + a2));
        let compensated_nm = 6.53 * (s.e_meas_v() - e0);
        assert!((uncompensated_nm - 1.0).abs() < 1e-9, "uncompensated {uncompensated_nm}");
        let removed = 1.0 - compensated_nm.abs() / uncompensated_nm.abs();
        assert!(removed >= 0.9, "removed {removed}");
        assert!((removed - (1.0 - TEMP_COMP_MISMATCH)).abs() < 1e-9);
    }

    #[test]
    fn first_order_bandwidth_time_constant() {
        let mut p = OpticalSensorParams::ideal();
        p.bandwidth_rad_s = Some(300.0);
        p.quantise = false;
        let mut s = OpticalSensor::new(p);
        let dt = 1e-6;
        s.sample(0.2, 0.0, dt);
        let e0 = s.e_meas_v();
        let e_final = 1.0 / 6.53;
        let target = e0 + (1.0 - (-1.0f64).exp()) * (e_final - e0);
        let mut prev = e0;
        let mut t63 = None;
        for k in 1..20000 {
            s.sample(1.2, k as f64 * dt, dt);
            let e = s.e_meas_v();
            if prev < target && e >= target {
                let frac = (target - prev) / (e - prev);
                t63 = Some((k as f64 - 1.0 + frac) * dt);
                break;
            }
            prev = e;
        }
        let tc = t63.expect("reaches 63 %");
        assert!(((tc - 1.0 / 300.0) * 300.0).abs() < 0.05, "time constant {tc}");
        // Converges to the static value.
        for k in 0..20000 {
            s.sample(1.2, 0.02 + k as f64 * 1e-5, 1e-5);
        }
        assert!((s.e_meas_v() - e_final).abs() < 1e-9);
    }

    #[test]
    fn noisy_variant_statistics_and_seed() {
        let mut s = OpticalSensor::new(OpticalSensorParams::noisy());
        let n = 40000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for k in 0..n {
            let t = k as f64 * TS;
            let c = s.sample(0.5, t, TS);
            let tau = s.counts_to_tau_nm(c);
            sum += tau;
            sum2 += tau * tau;
        }
        let mean = sum / n as f64;
        let std = (sum2 / n as f64 - mean * mean).sqrt();
        // sqrt(5e-3² + (5e-3)²/2) = 6.12e-3 Nm (plus ADC quantisation, curve nonlinearity).
        assert!((std - 6.12e-3).abs() < 0.6e-3, "std {std}");
        let run = |seed: u64| {
            let mut p = OpticalSensorParams::noisy();
            p.seed = seed;
            let mut s = OpticalSensor::new(p);
            (0..100).map(|k| s.sample(0.0, k as f64 * TS, TS)).collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        for p in [OpticalSensorParams::default(), OpticalSensorParams::noisy(), OpticalSensorParams::ideal()] {
            let mut s = OpticalSensor::new(p);
            for &tau in &[0.0, f64::NAN, f64::INFINITY, -f64::INFINITY, 1e300] {
                for &t in &[0.0, f64::NAN, f64::INFINITY, -1.0, 1e12] {
                    for &dt in &[0.0, -1.0, f64::NAN, f64::INFINITY, 1e-9] {
                        let c = s.sample(tau, t, dt);
                        assert!((-32768..=32767).contains(&c));
                    }
                }
            }
        }
        let mut p = OpticalSensorParams::default();
        p.adc_bits = 0;
        p.gain_nm_per_v = 0.0;
        p.adc_range_v = 0.0;
        p.bandwidth_rad_s = Some(f64::NAN);
        let mut s = OpticalSensor::new(p);
        let _ = s.sample(1.0, 1.0, TS);
        p.adc_bits = 200;
        let mut s = OpticalSensor::new(p);
        let _ = (s.sample(1.0, 1.0, TS), s.counts_to_volts(i64::MAX), s.e_meas_v());
    }
}
