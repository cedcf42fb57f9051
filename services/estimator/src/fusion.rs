//! Torque Encoder fusion: the fine incremental channel, anchored to the coarse absolute one.
//!
//! Paper 000 (Kawakami et al.), II.D: "the torque measurements with the absolute encoder can
//! get the origin without measuring the zero offset at the time of startup". The incremental
//! channel (6.3e-2 Nm/count) counts from an unknown zero; the absolute channel (3.2e-1 Nm/count)
//! reads from the true zero. [`TorqueEncoderFusion`] combines them once per control cycle:
//!
//! 1. **Start-up** (first `startup_cycles` cycles): `zero` = mean of `τ_abs − τ_inc`. The output
//!    is flagged not ready. At rest the mean removes the noise (σ√2/√200 ≈ 5.5e-3 Nm); what is
//!    left is the absolute channel's quantisation bias (noise of 0.17 count hardly dithers it:
//!    ≲ 0.08 Nm) and the incremental channel's wave at the resting load (≤ 0.2 Nm), so the zero
//!    is found within one absolute resolution (0.32 Nm).
//! 2. **Output**: `τ_t = τ_inc + zero − offset_map(θ_L)`, at the incremental resolution.
//! 3. **Drift / miscount correction**: residual `r = τ_abs − (τ_inc + zero)`, low-passed with
//!    time constant `residual_time_constant_s` → `r_f`. A Schmitt trigger starts a correction
//!    when `|r_f| > deadband_nm` and stops it when `|r_f| ≤ release` (`release` =
//!    min(abs_resolution/2, deadband/2): the residual is then inside the absolute channel's
//!    quantum, nothing more to learn). While correcting, `zero` moves towards `r_f` by at most
//!    `max_correction_nm_per_s · dt` per cycle, and the same step is taken off `r_f` (the
//!    filter state stays the residual of the *current* zero, so the loop does not overshoot).
//!    Why this does not chase hysteresis: both channels measure the same plates, so their
//!    hysteresis errors have the same sign and their difference is bounded by
//!    |H_abs − H_inc| = 1 Nm for any load history; adding the wave (≤ ±0.2 Nm, relative to the
//!    start-up load up to 0.4 Nm) and the absolute quantisation (≤ 0.16 Nm) gives 1.56 Nm only
//!    if every term peaks at once; the low-pass removes the short, alternating transients at
//!    load reversals, and over ±100 Nm triangles of 2–60 s period (10 seeds) `|r_f|` stayed
//!    ≤ 1.16 Nm. The deadband (1.5 Nm) sits above that and well below what a drift or a
//!    miscount soon produces.
//! 4. **Disagreement**: `disagree` is raised after `|r_f| > disagreement_nm` for more than
//!    `disagreement_cycles` consecutive cycles, and cleared as soon as `|r_f|` is back below.
//!    Correction continues meanwhile (the absolute channel is the only origin the sensor has),
//!    so a persistent fault of either channel is slowly absorbed at the bounded rate;
//!    [`TorqueEncoderFusion::correction_total_nm`] shows how much.
//! 5. **Untrusted torque**: when `disagree` has persisted for more than
//!    `untrusted_after_cycles` (`estimator.disagree_cycles`), `untrusted` is raised and
//!    **latched** (until restart): one of the two channels is wrong by more than the sensor's
//!    accuracy, the fusion cannot tell which, and the slow correction would eventually hide
//!    the fault by adopting either. The estimator then publishes invalid estimates
//!    (`TORQUE_UNTRUSTED`), so no torque feedback, friction estimate or motor command is built
//!    on that torque.
//!
//! The angle-dependent torque offset (II.E, Exp. 2) is common to both channels, so it cancels
//! in the residual; it is removed from the output with a calibrated [`TorqueOffsetMap`].
//!
//! `update()` is O(1), allocation-free and never panics: non-finite or absurd (|x| > 1e12 Nm)
//! torques leave the state untouched and repeat the last output with `held` set; a non-finite
//! angle is replaced by the last finite one; a non-finite or non-positive `dt` freezes the
//! filter and the correction for that cycle, and `dt` is capped at 0.1 s.

mod offset_map;
pub use offset_map::*;

/// Torque inputs beyond this magnitude are treated as invalid, Nm.
const INPUT_LIMIT_NM: f64 = 1e12;
/// Largest `dt` honoured per update, s (a longer gap is treated as this).
const MAX_DT_S: f64 = 0.1;

/// Parameters of [`TorqueEncoderFusion`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionParams {
    /// Cycles averaged at start-up to find the incremental zero (0 is treated as 1).
    pub startup_cycles: u32,
    /// Incremental channel resolution, Nm/count (the output's resolution; informational).
    pub inc_resolution_nm: f64,
    /// Absolute channel resolution, Nm/count (sets the correction's release band).
    pub abs_resolution_nm: f64,
    /// Time constant of the residual low-pass, s (≤ 0: no filtering).
    pub residual_time_constant_s: f64,
    /// |filtered residual| that starts a correction, Nm.
    pub deadband_nm: f64,
    /// Largest rate at which the zero is corrected, Nm/s.
    pub max_correction_nm_per_s: f64,
    /// |filtered residual| beyond which the channels disagree, Nm.
    pub disagreement_nm: f64,
    /// Consecutive cycles beyond `disagreement_nm` before `disagree` is raised.
    pub disagreement_cycles: u32,
    /// Cycles `disagree` may persist before `untrusted` is raised and latched
    /// (`estimator.disagree_cycles`).
    pub untrusted_after_cycles: u32,
}

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            // 0.1 s at 2 kHz: the noise mean is down to 5.5e-3 Nm, far below 0.32 Nm.
            startup_cycles: 200,
            // Paper 000 II.D.
            inc_resolution_nm: 6.3e-2,
            abs_resolution_nm: 3.2e-1,
            // Long against a hysteresis transient at a reversal (6 Nm at 20 Nm/s = 0.3 s) and
            // the noise; short enough that a 0.2 Nm/s drift lags by only 0.2 Nm.
            residual_time_constant_s: 1.0,
            // Just above the worst static channel disagreement from hysteresis + wave + abs
            // quantisation (1 + 0.4 + 0.16 Nm, typically ≈ 1.2 Nm).
            deadband_nm: 1.5,
            // Faster than any drift worth correcting (0.2 Nm/s), slow enough that a correction
            // looks like a slow bias change to the torque loop, never like a step.
            max_correction_nm_per_s: 0.5,
            // Paper: accurate to 2.5 % of the 200 Nm range = 5 Nm, which covers the absolute
            // channel's ±3 Nm hysteresis + 0.32 Nm resolution; a residual the absolute
            // channel's accuracy cannot explain is a disagreement.
            disagreement_nm: 5.0,
            // 0.5 s at 2 kHz: a fault, not a transient, while still flagged within ~1.2 s of a
            // 10 Nm step.
            disagreement_cycles: 1000,
            // 10 ms at 2 kHz: the flag is already debounced by `disagreement_cycles`; a torque
            // known to be wrong by more than the sensor's accuracy may drive the loop only as
            // long as the controller would hold a lost input.
            untrusted_after_cycles: 20,
        }
    }
}

/// Status of one fusion update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FusionStatus {
    /// The start-up zero search is complete.
    pub ready: bool,
    /// A drift / miscount correction of the zero is in progress.
    pub correcting: bool,
    /// The channels have disagreed by more than `disagreement_nm` for too long.
    pub disagree: bool,
    /// `disagree` has persisted for more than `untrusted_after_cycles`: the torque output
    /// must not be used (latched).
    pub untrusted: bool,
    /// This cycle's input was invalid; the last output is repeated, the state is unchanged.
    pub held: bool,
}

fn finite_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        fallback
    }
}

fn nonneg(x: f64) -> f64 {
    if x.is_finite() && x > 0.0 {
        x
    } else {
        0.0
    }
}

/// Torque Encoder fusion of the incremental and absolute channels (see the module docs).
#[derive(Debug, Clone)]
pub struct TorqueEncoderFusion {
    p: FusionParams,
    map: Option<TorqueOffsetMap>,
    // Sanitised parameters.
    startup_cycles: u32,
    time_constant_s: f64,
    deadband_nm: f64,
    release_nm: f64,
    max_rate_nm_per_s: f64,
    disagreement_nm: f64,
    disagreement_cycles: u32,
    untrusted_after_cycles: u32,
    // State.
    cycles: u64,
    startup_sum_nm: f64,
    startup_n: u32,
    zero_nm: f64,
    residual_f_nm: f64,
    correction_total_nm: f64,
    disagree_count: u32,
    status: FusionStatus,
    last_theta_rad: f64,
    last_out_nm: f64,
}

impl TorqueEncoderFusion {
    pub fn new(p: FusionParams, map: Option<TorqueOffsetMap>) -> Self {
        let deadband_nm = nonneg(p.deadband_nm);
        let half_abs = 0.5 * nonneg(p.abs_resolution_nm);
        let release_nm = if half_abs > 0.0 { half_abs.min(0.5 * deadband_nm) } else { 0.5 * deadband_nm };
        let disagreement_nm = if p.disagreement_nm.is_nan() { f64::INFINITY } else { p.disagreement_nm.abs() };
        TorqueEncoderFusion {
            p,
            map,
            startup_cycles: p.startup_cycles.max(1),
            time_constant_s: nonneg(p.residual_time_constant_s),
            deadband_nm,
            release_nm,
            max_rate_nm_per_s: nonneg(p.max_correction_nm_per_s),
            disagreement_nm,
            disagreement_cycles: p.disagreement_cycles,
            untrusted_after_cycles: p.untrusted_after_cycles,
            cycles: 0,
            startup_sum_nm: 0.0,
            startup_n: 0,
            zero_nm: 0.0,
            residual_f_nm: 0.0,
            correction_total_nm: 0.0,
            disagree_count: 0,
            status: FusionStatus::default(),
            last_theta_rad: 0.0,
            last_out_nm: 0.0,
        }
    }

    /// One control cycle: incremental torque (counts × q_inc, unknown zero), absolute torque
    /// (true zero), link angle, time since the previous update. Returns the fused joint torque
    /// and the status.
    pub fn update(&mut self, tau_inc_nm: f64, tau_abs_nm: f64, theta_l_rad: f64, dt_s: f64) -> (f64, FusionStatus) {
        if theta_l_rad.is_finite() {
            self.last_theta_rad = theta_l_rad;
        }
        let valid = tau_inc_nm.is_finite()
            && tau_abs_nm.is_finite()
            && tau_inc_nm.abs() <= INPUT_LIMIT_NM
            && tau_abs_nm.abs() <= INPUT_LIMIT_NM;
        if !valid {
            self.status.held = true;
            return (self.last_out_nm, self.status);
        }
        self.status.held = false;
        self.cycles = self.cycles.saturating_add(1);
        let dt = if dt_s.is_finite() && dt_s > 0.0 { dt_s.min(MAX_DT_S) } else { 0.0 };

        if !self.status.ready {
            self.startup_sum_nm += tau_abs_nm - tau_inc_nm;
            self.startup_n = self.startup_n.saturating_add(1);
            self.zero_nm = self.startup_sum_nm / f64::from(self.startup_n);
            if self.startup_n >= self.startup_cycles {
                self.status.ready = true;
                self.residual_f_nm = 0.0;
            }
        } else {
            let r = tau_abs_nm - (tau_inc_nm + self.zero_nm);
            let alpha = if self.time_constant_s > 0.0 { dt / (self.time_constant_s + dt) } else { 1.0 };
            self.residual_f_nm += alpha * (r - self.residual_f_nm);

            let mag = self.residual_f_nm.abs();
            if !self.status.correcting && mag > self.deadband_nm {
                self.status.correcting = true;
            } else if self.status.correcting && mag <= self.release_nm {
                self.status.correcting = false;
            }
            if self.status.correcting {
                let max_step = self.max_rate_nm_per_s * dt;
                let step = self.residual_f_nm.clamp(-max_step, max_step);
                self.zero_nm += step;
                self.residual_f_nm -= step;
                self.correction_total_nm += step;
            }

            if self.residual_f_nm.abs() > self.disagreement_nm {
                self.disagree_count = self.disagree_count.saturating_add(1);
            } else {
                self.disagree_count = 0;
            }
            self.status.disagree = self.disagree_count > self.disagreement_cycles;
            let persisted = u64::from(self.disagreement_cycles) + u64::from(self.untrusted_after_cycles);
            if u64::from(self.disagree_count) > persisted {
                self.status.untrusted = true;
            }
        }

        let offset = match &self.map {
            Some(m) => m.offset_nm(self.last_theta_rad),
            None => 0.0,
        };
        let out = tau_inc_nm + self.zero_nm - offset;
        if out.is_finite() {
            self.last_out_nm = out;
        }
        (self.last_out_nm, self.status)
    }

    /// Current incremental zero: add it to `τ_inc` to read from the true zero, Nm.
    pub fn zero_nm(&self) -> f64 {
        self.zero_nm
    }

    /// Sum of all drift / miscount corrections applied to the zero since start-up, Nm.
    pub fn correction_total_nm(&self) -> f64 {
        self.correction_total_nm
    }

    /// Low-passed residual `τ_abs − (τ_inc + zero)`, Nm.
    pub fn filtered_residual_nm(&self) -> f64 {
        self.residual_f_nm
    }

    /// Status of the last update.
    pub fn status(&self) -> FusionStatus {
        self.status
    }

    /// The parameters as given.
    pub fn params(&self) -> &FusionParams {
        &self.p
    }

    /// The offset map in use.
    pub fn map(&self) -> Option<&TorqueOffsetMap> {
        self.map.as_ref()
    }

    /// Replaces the offset map (not for the cycle path: the old map is dropped here).
    pub fn set_map(&mut self, map: Option<TorqueOffsetMap>) -> Option<TorqueOffsetMap> {
        std::mem::replace(&mut self.map, map)
    }

    /// Fixed-size state for a hot-swap hand-over: `[zero_nm, filtered residual, correction
    /// total, cycles, start-up sum, start-up count, disagreement count, flags]`, flags =
    /// ready·1 + correcting·2 + disagree·4 + untrusted·8. The map and parameters are not
    /// included.
    pub fn snapshot(&self) -> [f64; 8] {
        let flags = u8::from(self.status.ready)
            | u8::from(self.status.correcting) << 1
            | u8::from(self.status.disagree) << 2
            | u8::from(self.status.untrusted) << 3;
        [
            self.zero_nm,
            self.residual_f_nm,
            self.correction_total_nm,
            self.cycles as f64,
            self.startup_sum_nm,
            f64::from(self.startup_n),
            f64::from(self.disagree_count),
            f64::from(flags),
        ]
    }

    /// Restores a [`snapshot`](Self::snapshot). Non-finite or out-of-range entries are
    /// replaced by 0 (counts are clamped), so any array is accepted without panicking.
    pub fn restore(&mut self, s: &[f64; 8]) {
        let count = |x: f64| -> f64 {
            if x.is_finite() && x > 0.0 {
                x.floor()
            } else {
                0.0
            }
        };
        self.zero_nm = finite_or(s[0], 0.0);
        self.residual_f_nm = finite_or(s[1], 0.0);
        self.correction_total_nm = finite_or(s[2], 0.0);
        self.cycles = count(s[3]).min(u64::MAX as f64) as u64;
        self.startup_sum_nm = finite_or(s[4], 0.0);
        self.startup_n = count(s[5]).min(f64::from(u32::MAX)) as u32;
        self.disagree_count = count(s[6]).min(f64::from(u32::MAX)) as u32;
        let flags = count(s[7]).min(15.0) as u8;
        self.status = FusionStatus {
            ready: flags & 1 != 0,
            correcting: flags & 2 != 0,
            disagree: flags & 4 != 0,
            untrusted: flags & 8 != 0,
            held: false,
        };
        if !self.status.ready && self.startup_n > 0 {
            self.zero_nm = self.startup_sum_nm / f64::from(self.startup_n);
        }
        self.last_out_nm = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use plant::torque_encoder::{TorqueEncoder, TorqueEncoderParams};

    const DT: f64 = 5e-4;
    const Q_INC: f64 = 6.3e-2;
    const Q_ABS: f64 = 3.2e-1;

    /// Plant sensor + sensor-reader conversion + fusion, one call per 500 µs cycle.
    struct Rig {
        te: TorqueEncoder,
        fusion: TorqueEncoderFusion,
        t: f64,
    }

    impl Rig {
        fn new(te: TorqueEncoderParams, fp: FusionParams, map: Option<TorqueOffsetMap>) -> Self {
            Rig { te: TorqueEncoder::new(te), fusion: TorqueEncoderFusion::new(fp, map), t: 0.0 }
        }

        fn with_seed(seed: u64) -> Self {
            Self::new(TorqueEncoderParams { seed, ..Default::default() }, Default::default(), None)
        }

        /// Returns (fused torque, status).
        fn step(&mut self, tau: f64, theta: f64) -> (f64, FusionStatus) {
            let (inc, abs) = self.te.sample(tau, theta, self.t);
            self.t += DT;
            self.fusion.update(inc as f64 * Q_INC, abs as f64 * Q_ABS, theta, DT)
        }

        /// The zero the fusion should find, Nm.
        fn true_zero(&self) -> f64 {
            -(self.te.incremental_zero_counts() as f64) * Q_INC
        }
    }

    #[test]
    fn startup_finds_the_zero_within_one_absolute_resolution_at_rest() {
        for &load in &[0.0, 50.0, -50.0] {
            for seed in 0..20u64 {
                let mut rig = Rig::with_seed(seed);
                for k in 0..200 {
                    let (_, st) = rig.step(load, 0.0);
                    assert_eq!(st.ready, k == 199, "ready at cycle {k}");
                }
                let err = rig.fusion.zero_nm() - rig.true_zero();
                assert!(err.abs() < Q_ABS, "load {load} seed {seed}: zero error {err}");
            }
        }
    }

    #[test]
    fn fused_output_has_incremental_resolution_and_true_zero_after_startup() {
        let mut rig = Rig::new(
            TorqueEncoderParams { random_incremental_zero: true, ..TorqueEncoderParams::ideal() },
            FusionParams::default(),
            None,
        );
        for _ in 0..200 {
            rig.step(0.0, 0.0);
        }
        assert!((rig.fusion.zero_nm() - rig.true_zero()).abs() < 1e-9);
        // A 1-count change is visible in the output.
        let (a, _) = rig.step(1.0 * Q_INC, 0.0);
        let (b, _) = rig.step(2.0 * Q_INC, 0.0);
        assert!((b - a - Q_INC).abs() < 1e-9);
        assert!((b - 2.0 * Q_INC).abs() < 1e-9);
    }

    #[test]
    fn corrects_an_injected_drift_and_converges_back() {
        let mut rig = Rig::with_seed(11);
        for _ in 0..2000 {
            rig.step(0.0, 0.0);
        }
        let truth = |rig: &Rig| rig.te.angle_offset_nm(0.0);
        let err0 = rig.step(0.0, 0.0).0 - truth(&rig);
        rig.te.inject_incremental_drift_nm_per_s(0.2);
        let mut max_err = 0.0f64;
        let mut corrected = false;
        for _ in 0..40_000 {
            let (out, st) = rig.step(0.0, 0.0);
            max_err = max_err.max((out - truth(&rig)).abs());
            corrected |= st.correcting;
            assert!(!st.disagree);
        }
        let drift = rig.te.incremental_drift_nm();
        assert!((drift - 4.0).abs() < 1e-6, "{drift}");
        assert!(corrected);
        // Uncorrected, the error would be 4 Nm; the correction keeps it near the deadband.
        assert!(max_err < 2.0 + err0.abs(), "max error {max_err} with 4 Nm of drift");
        rig.te.inject_incremental_drift_nm_per_s(0.0);
        let mut max_after = 0.0f64;
        for k in 0..40_000 {
            let (out, st) = rig.step(0.0, 0.0);
            if k > 20_000 {
                max_after = max_after.max((out - truth(&rig)).abs());
                assert!(!st.correcting);
            }
        }
        assert!(max_after < 1.5, "after the drift stopped: {max_after}");
        let total = rig.fusion.correction_total_nm();
        assert!((total + 4.0).abs() < 1.5, "correction total {total}");
    }

    #[test]
    fn corrects_a_miscount_at_the_bounded_rate() {
        let fp = FusionParams::default();
        let mut rig = Rig::with_seed(5);
        for _ in 0..2000 {
            rig.step(0.0, 0.0);
        }
        let truth = rig.te.angle_offset_nm(0.0);
        let err_before = rig.step(0.0, 0.0).0 - truth;
        rig.te.inject_miscount(100);
        let max_step = fp.max_correction_nm_per_s * DT * (1.0 + 1e-9);
        let mut zero_prev = rig.fusion.zero_nm();
        let mut first_correction = None;
        let mut done = None;
        for k in 0..60_000 {
            let (out, st) = rig.step(0.0, 0.0);
            let dz = rig.fusion.zero_nm() - zero_prev;
            zero_prev = rig.fusion.zero_nm();
            assert!(dz.abs() <= max_step, "cycle {k}: zero moved {dz}");
            if st.correcting && first_correction.is_none() {
                first_correction = Some(k);
            }
            if first_correction.is_some() && !st.correcting && done.is_none() {
                done = Some(k);
                assert!((out - truth).abs() < 0.5, "after the correction: {}", out - truth);
            }
        }
        let (start, end) = (first_correction.unwrap(), done.unwrap());
        // 6.3 Nm at ≤ 0.5 Nm/s takes at least 12.6 s minus the deadband's share.
        let min_cycles = ((100.0 * Q_INC - fp.deadband_nm) / fp.max_correction_nm_per_s / DT) as usize;
        assert!(end - start >= min_cycles, "{start}..{end}");
        assert!(end < 2000 + 40_000, "{end}");
        let total = rig.fusion.correction_total_nm();
        assert!((total + 100.0 * Q_INC).abs() < 0.4, "{total}");
        let err_after = rig.step(0.0, 0.0).0 - truth;
        assert!(err_after.abs() < err_before.abs() + 0.3, "{err_before} {err_after}");
    }

    #[test]
    fn flags_a_persistent_disagreement_within_the_stated_cycles() {
        let fp = FusionParams::default();
        let mut rig = Rig::with_seed(9);
        for _ in 0..4000 {
            assert!(!rig.step(0.0, 0.0).1.disagree);
        }
        rig.te.inject_absolute_bias_nm(10.0);
        let mut flagged_at = None;
        let mut flagged_cycles = 0;
        for k in 0..20_000usize {
            let st = rig.step(0.0, 0.0).1;
            if st.disagree {
                flagged_at.get_or_insert(k);
                flagged_cycles += 1;
            }
        }
        let at = flagged_at.expect("never flagged");
        // The filtered residual needs T·ln 2 ≈ 0.7 s to pass 5 Nm of a 10 Nm step, then
        // disagreement_cycles more: stated bound 2·T + disagreement_cycles.
        let bound = (2.0 * fp.residual_time_constant_s / DT) as usize + fp.disagreement_cycles as usize;
        assert!(at > fp.disagreement_cycles as usize, "{at}");
        assert!(at <= bound, "flagged after {at} cycles, bound {bound}");
        assert!(flagged_cycles > 4000, "flag held only {flagged_cycles} cycles");
    }

    /// A 10 Nm bias of the absolute channel, twice the Torque Encoder's accuracy (2.5 % of its
    /// 200 Nm range, paper 000 conclusion 2): once `disagree` has persisted for
    /// `untrusted_after_cycles`, the torque is untrusted, and it stays so after the slow
    /// correction has absorbed the bias and `disagree` has cleared.
    #[test]
    fn a_persistent_disagreement_untrusts_the_torque_and_latches() {
        let fp = FusionParams { untrusted_after_cycles: 20, ..Default::default() };
        let mut rig = Rig::new(TorqueEncoderParams { seed: 9, ..Default::default() }, fp, None);
        for _ in 0..4000 {
            let st = rig.step(0.0, 0.0).1;
            assert!(!st.disagree && !st.untrusted);
        }
        rig.te.inject_absolute_bias_nm(10.0);
        let (mut disagree_at, mut untrusted_at, mut cleared_at) = (None, None, None);
        for k in 0..60_000usize {
            let st = rig.step(0.0, 0.0).1;
            if st.disagree {
                disagree_at.get_or_insert(k);
            }
            if st.untrusted {
                untrusted_at.get_or_insert(k);
            } else {
                assert!(untrusted_at.is_none(), "cycle {k}: untrusted must latch");
            }
            if disagree_at.is_some() && !st.disagree {
                cleared_at.get_or_insert(k);
            }
        }
        let d = disagree_at.expect("never disagreed");
        let u = untrusted_at.expect("never untrusted");
        assert_eq!(u, d + 20, "untrusted 20 cycles (10 ms) after TORQUE_DISAGREE was raised");
        assert!(cleared_at.is_some(), "the correction absorbs the bias, the disagreement clears");
        assert!(rig.fusion.status().untrusted);
        // The latch survives a hot-swap hand-over.
        let mut other = TorqueEncoderFusion::new(fp, None);
        other.restore(&rig.fusion.snapshot());
        assert!(other.status().untrusted);
    }

    #[test]
    fn no_disagreement_or_correction_during_a_slow_hysteresis_triangle() {
        for seed in 0..4u64 {
            let mut rig = Rig::with_seed(seed);
            for _ in 0..400 {
                rig.step(0.0, 0.0);
            }
            // ±100 Nm triangle, 20 s period (20 Nm/s), three periods, joint fixed.
            let period = 20.0;
            let n = (3.0 * period / DT) as usize;
            let mut max_r = 0.0f64;
            let mut max_err = 0.0f64;
            for k in 0..n {
                let ph = (k as f64 * DT / period).fract();
                let tau = 100.0
                    * if ph < 0.25 {
                        4.0 * ph
                    } else if ph < 0.75 {
                        2.0 - 4.0 * ph
                    } else {
                        4.0 * ph - 4.0
                    };
                let (out, st) = rig.step(tau, 0.0);
                assert!(!st.disagree && !st.untrusted, "seed {seed} cycle {k}");
                assert!(!st.correcting, "seed {seed} cycle {k}: r_f {}", rig.fusion.filtered_residual_nm());
                max_r = max_r.max(rig.fusion.filtered_residual_nm().abs());
                max_err = max_err.max((out - tau - rig.te.angle_offset_nm(0.0)).abs());
            }
            assert!(max_r < FusionParams::default().deadband_nm, "{max_r}");
            // The output keeps the incremental channel's accuracy (±2 Nm hysteresis + wave).
            assert!(max_err < 2.0 + 0.2 + 0.4, "{max_err}");
        }
    }

    #[test]
    fn map_fit_recovers_the_offset_from_a_calibration_sweep() {
        // Slow sweep of θ_L over ±π/2 and back with the link's gravity as the load; the fusion
        // (no map yet) measures τ_t; the fit subtracts the ideal gravity torque.
        let mgl = 0.765;
        let mut rig = Rig::with_seed(21);
        for _ in 0..2000 {
            rig.step(0.0, 0.0);
        }
        let mut samples = Vec::new();
        let n = 200_000; // 100 s
        for k in 0..n {
            let ph = k as f64 / n as f64;
            let tri = if ph < 0.25 {
                4.0 * ph
            } else if ph < 0.75 {
                2.0 - 4.0 * ph
            } else {
                4.0 * ph - 4.0
            };
            let th = 1.5 * tri;
            let tau_g = mgl * th.sin();
            let (out, st) = rig.step(tau_g, th);
            assert!(st.ready && !st.disagree);
            samples.push((th, out, tau_g));
        }
        let map =
            TorqueOffsetMap::from_file(backdrive_ident::fit_torque_offset_map("A", &samples, 30).unwrap()).unwrap();
        assert_eq!(map.points().len(), 30);
        for i in -14..=14 {
            let th = i as f64 * 0.1;
            let e = map.offset_nm(th) - rig.te.angle_offset_nm(th);
            assert!(e.abs() < 0.15, "θ {th}: map error {e}");
        }
        // The map subtracted in the estimator leaves the gravity torque.
        let mut fused = TorqueEncoderFusion::new(FusionParams::default(), Some(map.clone()));
        fused.restore(&rig.fusion.snapshot());
        let (inc, abs) = rig.te.sample(mgl * 1.0f64.sin(), 1.0, rig.t);
        let (out, _) = fused.update(inc as f64 * Q_INC, abs as f64 * Q_ABS, 1.0, DT);
        assert!((out - mgl * 1.0f64.sin()).abs() < 0.4, "{out}");
        // The TOML round trip of a fitted map is exact.
        assert_eq!(TorqueOffsetMap::parse(&map.to_toml(), "A").unwrap(), map);
        let one = backdrive_ident::fit_torque_offset_map("A", &[(0.5, 1.0, 0.25), (0.5, 2.0, 0.25)], 8).unwrap();
        let one = TorqueOffsetMap::from_file(one).unwrap();
        assert_eq!(one.points(), &[(0.5, 1.25)]);
    }

    #[test]
    fn map_offset_is_subtracted_from_the_output() {
        let map = TorqueOffsetMap::from_points("A", vec![(0.0, 1.0), (1.0, 2.0)]).unwrap();
        let mut f = TorqueEncoderFusion::new(FusionParams::default(), Some(map));
        let (out, st) = f.update(10.0, 10.0, 0.5, DT);
        assert!(!st.ready);
        assert!((out - 8.5).abs() < 1e-12);
    }

    #[test]
    fn snapshot_restore_hands_over_exactly() {
        let mut rig = Rig::with_seed(3);
        rig.te.inject_incremental_drift_nm_per_s(0.3);
        let mut inputs = Vec::new();
        for k in 0..30_000 {
            let tau = 20.0 * (k as f64 * 1e-3).sin();
            let (inc, abs) = rig.te.sample(tau, 0.1, k as f64 * DT);
            inputs.push((inc as f64 * Q_INC, abs as f64 * Q_ABS));
        }
        let mut a = TorqueEncoderFusion::new(FusionParams::default(), None);
        for &(i, ab) in &inputs[..15_000] {
            a.update(i, ab, 0.1, DT);
        }
        let mut b = TorqueEncoderFusion::new(FusionParams::default(), None);
        b.restore(&a.snapshot());
        assert_eq!(a.snapshot(), b.snapshot());
        for &(i, ab) in &inputs[15_000..] {
            assert_eq!(a.update(i, ab, 0.1, DT), b.update(i, ab, 0.1, DT));
        }
        assert!(a.correction_total_nm().abs() > 1.0);
        // Mid-start-up hand-over too.
        let mut c = TorqueEncoderFusion::new(FusionParams::default(), None);
        for &(i, ab) in &inputs[..50] {
            c.update(i, ab, 0.1, DT);
        }
        let mut d = TorqueEncoderFusion::new(FusionParams::default(), None);
        d.restore(&c.snapshot());
        for &(i, ab) in &inputs[50..400] {
            assert_eq!(c.update(i, ab, 0.1, DT), d.update(i, ab, 0.1, DT));
        }
        // Garbage snapshots are accepted without panicking.
        d.restore(&[f64::NAN, f64::INFINITY, -1.0, -5.0, f64::NAN, 1e30, 1e30, 99.0]);
        let (out, _) = d.update(1.0, 1.0, 0.0, DT);
        assert!(out.is_finite());
    }

    #[test]
    fn non_finite_inputs_hold_the_output_and_never_panic() {
        let mut f = TorqueEncoderFusion::new(FusionParams::default(), None);
        for _ in 0..300 {
            f.update(5.0, 7.0, 0.0, DT);
        }
        let (good, _) = f.update(5.0, 7.0, 0.0, DT);
        let snap = f.snapshot();
        let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e13];
        for &x in &bad {
            for &(i, a) in &[(x, 7.0), (5.0, x), (x, x)] {
                let (out, st) = f.update(i, a, x, x);
                assert_eq!(out, good);
                assert!(st.held && st.ready);
            }
            let (out, st) = f.update(5.0, 7.0, x, x);
            assert!(out.is_finite() && !st.held);
        }
        assert_eq!(f.snapshot()[0], snap[0]);
        // Degenerate parameters do not panic either.
        let mut g = TorqueEncoderFusion::new(
            FusionParams {
                startup_cycles: 0,
                inc_resolution_nm: f64::NAN,
                abs_resolution_nm: -1.0,
                residual_time_constant_s: f64::NAN,
                deadband_nm: f64::NEG_INFINITY,
                max_correction_nm_per_s: f64::INFINITY,
                disagreement_nm: f64::NAN,
                disagreement_cycles: u32::MAX,
                untrusted_after_cycles: u32::MAX,
            },
            None,
        );
        for k in 0..100 {
            let (out, _) = g.update(k as f64, 0.0, 0.0, DT);
            assert!(out.is_finite());
        }
    }
}
