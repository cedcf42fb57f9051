//! sensor-reader: reads the joint's hardware registers once per cycle, converts counts to SI
//! units and validates them. A NaN, out-of-range or implausibly fast-changing value is flagged
//! (`FAULT_NAN`, `FAULT_RANGE`, `FAULT_RATE`) and clears `VALID`, so it never reaches the motor:
//! the estimator passes the fault on in an invalid estimate, and the controller and the
//! actuator-writer both refuse invalid inputs (hold for `hold_cycles`, then a safe zero).
//!
//! ## Rate-of-change plausibility
//!
//! A finite value within range can still be impossible: the motor angle cannot move faster than
//! the motor turns, the joint torque cannot change faster than the drive train allows
//! ([`backdrive_config::SensorConfig`] has the limits and their physics). Each channel
//! (motor encoder, Torque Encoder incremental and absolute) is compared with its **last
//! accepted** sample: implausible if |x − x_ref| > limit × P × (cycles since the previous
//! sample). A rejected sample does not move the reference, so
//!
//! * a spike (one or a few bad samples) is dropped: the next plausible sample is valid again;
//! * a step that does not come back (a lost burst of encoder counts, a Torque Encoder jump)
//!   stays implausible, and after `sensor.rate_latch_samples` consecutive rejects the fault
//!   **latches**: every later sample is `FAULT_RATE` until the pipeline is restarted. The
//!   reader cannot know which side of a step is true, and a re-acquired encoder offset would
//!   move the joint to a wrong position; a drive latches its encoder faults for the same
//!   reason. The joint stays in its safe, backdrivable zero-torque state.
//!
//! The first valid sample is accepted as the reference. A re-read of the same cycle (stale
//! input) repeats the previous verdict. Samples with another fault (NaN, range, upstream) leave
//! the rate state untouched. Everything is O(1) and allocation-free.

use backdrive_config::SensorConfig;
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::{Stage, StageLifecycle};
use backdrive_types::{flags, SensorRegisters, StageId};

/// Rate-of-change check of one channel against its last accepted sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RateCheck {
    /// Last accepted value and its cycle (None before the first).
    reference: Option<(f64, u64)>,
    /// Cycle of the previous sample checked (accepted or not) and its verdict.
    previous: Option<(u64, bool)>,
    /// Consecutive rejected samples.
    rejects: u32,
    latched: bool,
}

impl RateCheck {
    /// Checks `x` of cycle `cycle`: true if plausible. `max_step` is the largest plausible
    /// change per cycle; `latch_after` consecutive rejects latch the fault.
    pub fn check(&mut self, x: f64, cycle: u64, max_step: f64, latch_after: u32) -> bool {
        if self.latched {
            return false;
        }
        let cycles = match self.previous {
            Some((c, ok)) if c == cycle => return ok, // the same sample again
            Some((c, _)) if cycle > c => cycle - c,
            _ => 1,
        };
        let ok = match self.reference {
            None => true,
            // Not `>`: a NaN difference (never here, the reader checks finiteness first) or
            // an overflowing allowance must not pass.
            Some((r, _)) => (x - r).abs() <= max_step * cycles as f64,
        };
        if ok {
            self.reference = Some((x, cycle));
            self.rejects = 0;
        } else {
            self.rejects = self.rejects.saturating_add(1);
            self.latched = self.rejects >= latch_after.max(1);
        }
        self.previous = Some((cycle, ok));
        ok
    }

    /// The fault has latched.
    pub fn latched(&self) -> bool {
        self.latched
    }
}

/// Counts → SI conversion and validation (paper 000 joint: 1000-count motor encoder, Torque
/// Encoder incremental and absolute channels).
#[derive(Debug, Clone)]
pub struct SensorReader {
    cfg: SensorConfig,
    rad_per_count: f64,
    /// Largest plausible change per cycle: motor angle (rad), joint torque (Nm).
    max_dtheta_rad: f64,
    max_dtau_nm: f64,
    /// Motor encoder, Torque Encoder incremental and absolute channel.
    rate: [RateCheck; 3],
}

/// The control period the paper's joints run at (2 kHz) when none is given.
const DEFAULT_PERIOD_S: f64 = 5e-4;

impl SensorReader {
    /// A reader for `cfg` at the papers' period (500 µs); see [`SensorReader::with_period_s`].
    pub fn new(cfg: SensorConfig) -> Self {
        let rad_per_count = std::f64::consts::TAU / cfg.encoder_counts_per_rev as f64;
        let mut r =
            SensorReader { cfg, rad_per_count, max_dtheta_rad: 0.0, max_dtau_nm: 0.0, rate: [RateCheck::default(); 3] };
        r.set_period(DEFAULT_PERIOD_S);
        r
    }

    /// The motor encoder's angle per count (rad): the hardware back-end's scaling
    /// ([`backdrive_config::LaunchConfig::motor_rad_per_count`]; the EtherCAT drive's 0x6064
    /// counts, not `sensor.encoder_counts_per_rev`).
    pub fn with_rad_per_count(mut self, rad_per_count: f64) -> Self {
        self.rad_per_count = rad_per_count;
        self
    }

    /// The control period (s) the rate limits are scaled with (per-cycle allowance = limit × P).
    pub fn with_period_s(mut self, period_s: f64) -> Self {
        self.set_period(period_s);
        self
    }

    fn set_period(&mut self, period_s: f64) {
        self.max_dtheta_rad = self.cfg.max_motor_speed_rad_per_s * period_s;
        self.max_dtau_nm = self.cfg.max_torque_rate_nm_per_s * period_s;
    }

    /// Fills the SI fields of `r` from its counts.
    pub fn convert(&self, r: &mut SensorRegisters) {
        r.theta_m_rad = r.motor_encoder_counts as f64 * self.rad_per_count;
        r.tau_t_inc_nm = r.te_incremental_counts as f64 * self.cfg.te_incremental_resolution_nm;
        r.tau_t_abs_nm = r.te_absolute_counts as f64 * self.cfg.te_absolute_resolution_nm;
        for (si, counts) in r.aux_si.iter_mut().zip(r.aux_counts) {
            *si = counts as f64 * self.cfg.adc_volts_per_count;
        }
    }

    /// Fault bits for the SI values of `r` (0 = valid): finiteness and range (no state).
    pub fn validate(&self, r: &SensorRegisters) -> u32 {
        let mut f = 0;
        for v in [r.theta_m_rad, r.tau_t_inc_nm, r.tau_t_abs_nm] {
            if !v.is_finite() {
                f |= flags::FAULT_NAN;
            }
        }
        if f == 0 {
            if r.theta_m_rad.abs() > self.cfg.max_abs_theta_m_rad {
                f |= flags::FAULT_RANGE;
            }
            if r.tau_t_inc_nm.abs() > self.cfg.max_abs_tau_t_nm || r.tau_t_abs_nm.abs() > self.cfg.max_abs_tau_t_nm {
                f |= flags::FAULT_RANGE;
            }
        }
        f
    }

    /// `FAULT_RATE` if a channel of `r` (already finite and in range) changed implausibly fast
    /// since its last accepted sample, or a rate fault has latched; updates the references.
    /// Every channel is checked (each keeps its own reference), whatever the others say.
    pub fn check_rates(&mut self, r: &SensorRegisters) -> u32 {
        let (k, n) = (r.header.cycle, self.cfg.rate_latch_samples);
        let m = self.rate[0].check(r.theta_m_rad, k, self.max_dtheta_rad, n);
        let i = self.rate[1].check(r.tau_t_inc_nm, k, self.max_dtau_nm, n);
        let a = self.rate[2].check(r.tau_t_abs_nm, k, self.max_dtau_nm, n);
        if m && i && a {
            0
        } else {
            flags::FAULT_RATE
        }
    }

    /// A rate fault has latched on some channel (motor encoder, incremental, absolute).
    pub fn rate_latched(&self) -> [bool; 3] {
        [self.rate[0].latched(), self.rate[1].latched(), self.rate[2].latched()]
    }

    /// One cycle on the newest registers: the validated sample for the estimator.
    pub fn read(&mut self, regs: Option<&SensorRegisters>, fresh: bool) -> SensorRegisters {
        let Some(regs) = regs else {
            return SensorRegisters::default();
        };
        let mut s = *regs;
        self.convert(&mut s);
        let mut faults = self.validate(&s) | (regs.header.flags & flags::ANY_FAULT);
        if faults == 0 && regs.header.flags & flags::VALID != 0 {
            faults |= self.check_rates(&s);
        }
        s.header.flags = faults;
        if faults == 0 && regs.header.flags & flags::VALID != 0 {
            s.header.flags |= flags::VALID;
        }
        if !fresh {
            s.header.flags |= flags::STALE_INPUT;
        }
        s
    }
}

impl Stage for SensorReader {
    type In = SensorRegisters;
    type Out = SensorRegisters;
    const ID: StageId = StageId::SensorReader;

    fn cycle(&mut self, _k: u64, input: Option<&SensorRegisters>, fresh: bool, c: &mut Counters) -> SensorRegisters {
        let s = self.read(input, fresh);
        if s.header.flags & flags::ANY_FAULT != 0 {
            c.faults += 1;
        }
        s
    }
}

impl StageLifecycle for SensorReader {}

/// The sensor-reader process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let s = SensorReader::new(ctx.config.sensor.clone())
        .with_period_s(ctx.config.period_ns() as f64 * 1e-9)
        .with_rad_per_count(ctx.config.motor_rad_per_count());
    backdrive_rt::stage::run(ctx, s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn regs(enc: i64, inc: i64, abs: i64) -> SensorRegisters {
        let mut r = SensorRegisters {
            motor_encoder_counts: enc,
            te_incremental_counts: inc,
            te_absolute_counts: abs,
            ..Default::default()
        };
        r.header.flags = flags::VALID;
        r
    }

    #[test]
    fn counts_become_si_units() {
        let s = SensorReader::new(SensorConfig::default()).read(Some(&regs(500, 10, -2)), true);
        assert!((s.theta_m_rad - std::f64::consts::PI).abs() < 1e-12);
        assert!((s.tau_t_inc_nm - 0.63).abs() < 1e-12);
        assert!((s.tau_t_abs_nm + 0.64).abs() < 1e-12);
        assert!(s.header.is_valid());
    }

    #[test]
    fn the_back_ends_encoder_scaling_is_used() {
        // A 4096-count encoder on the link of a 1:100 joint (EtherCAT 0x6064): one count is
        // 2π·100/4096 rad at the motor.
        let q = std::f64::consts::TAU * 100.0 / 4096.0;
        let s = SensorReader::new(SensorConfig::default()).with_rad_per_count(q).read(Some(&regs(3, 0, 0)), true);
        assert!((s.theta_m_rad - 3.0 * q).abs() < 1e-12, "{}", s.theta_m_rad);
    }

    #[test]
    fn out_of_range_torque_is_flagged_invalid() {
        let s = SensorReader::new(SensorConfig::default()).read(Some(&regs(0, 10_000, 0)), true);
        assert_ne!(s.header.flags & flags::FAULT_RANGE, 0);
        assert!(!s.header.is_valid());
    }

    #[test]
    fn nan_is_flagged_invalid() {
        let r = SensorReader::new(SensorConfig::default());
        let mut s = regs(0, 0, 0);
        r.convert(&mut s);
        s.tau_t_inc_nm = f64::NAN;
        assert_ne!(r.validate(&s) & flags::FAULT_NAN, 0);
        let bad = SensorConfig { te_incremental_resolution_nm: f64::INFINITY, ..Default::default() };
        let s = SensorReader::new(bad).read(Some(&regs(0, 1, 0)), true);
        assert_ne!(s.header.flags & flags::FAULT_NAN, 0);
        assert!(!s.header.is_valid());
    }

    /// Registers of cycle `k` with the joint-A scales: θ_m in rad (→ counts of 1000/rev), the
    /// incremental and absolute torque in Nm (→ counts of 6.3e-2 and 3.2e-1 Nm).
    fn at(k: u64, theta_m_rad: f64, tau_inc_nm: f64, tau_abs_nm: f64) -> SensorRegisters {
        let mut r = regs(
            (theta_m_rad / (std::f64::consts::TAU / 1000.0)).round() as i64,
            (tau_inc_nm / 6.3e-2).round() as i64,
            (tau_abs_nm / 3.2e-1).round() as i64,
        );
        r.header.cycle = k;
        r
    }

    #[test]
    fn a_torque_encoder_jump_of_63_nm_within_range_is_flagged() {
        let mut r = SensorReader::new(SensorConfig::default());
        for k in 0..10 {
            assert!(r.read(Some(&at(k, 0.0, 10.0, 10.0)), true).header.is_valid(), "cycle {k}");
        }
        // 1000 incremental counts = 63 Nm in one 500 µs cycle (1.26e5 Nm/s); 73 Nm is within
        // the 200 Nm range.
        let s = r.read(Some(&at(10, 0.0, 73.0, 10.0)), true);
        assert_eq!(s.header.flags & flags::FAULT_RANGE, 0);
        assert_ne!(s.header.flags & flags::FAULT_RATE, 0, "{:#x}", s.header.flags);
        assert!(!s.header.is_valid());
        // The jump does not come back: after 3 implausible samples the fault has latched, and
        // the old value is not accepted again either.
        for k in 11..13 {
            assert!(!r.read(Some(&at(k, 0.0, 73.0, 10.0)), true).header.is_valid(), "cycle {k}");
        }
        assert_eq!(r.rate_latched(), [false, true, false]);
        for k in 13..100 {
            let s = r.read(Some(&at(k, 0.0, 10.0, 10.0)), true);
            assert_ne!(s.header.flags & flags::FAULT_RATE, 0, "cycle {k}: latched");
        }
    }

    #[test]
    fn normal_motion_at_the_papers_speeds_is_not_flagged() {
        // Paper 000 Table II: 60 rpm no-load output speed × N = 100 → 628 rad/s at the motor
        // (0.314 rad = 50 counts per cycle), for 1 s; meanwhile the fastest physical torque
        // change: the drive train's mode (√(K/J_L + K/(J_m N²)) ≈ 800 rad/s) ringing at the
        // motor's full 100 Nm, 8.0e4 Nm/s peak, on both channels.
        let mut r = SensorReader::new(SensorConfig::default());
        let w_m = 60.0 / 60.0 * std::f64::consts::TAU * 100.0;
        let w_r = (1.246e4_f64 * (1.0 / 2.08e-2 + 1.0 / (2.94e-5 * 1e4))).sqrt();
        assert!((790.0..810.0).contains(&w_r), "{w_r}");
        for k in 0..2000u64 {
            let t = k as f64 * 5e-4;
            let theta = w_m * t; // ≤ 628 rad, inside max_abs_theta_m_rad
            let tau = 100.0 * (w_r * t).sin();
            let s = r.read(Some(&at(k, theta, tau, tau)), true);
            assert!(s.header.is_valid(), "cycle {k}: {:#x}", s.header.flags);
        }
    }

    #[test]
    fn a_motor_encoder_spike_is_dropped_and_a_step_latches() {
        let mut r = SensorReader::new(SensorConfig::default());
        assert!(r.read(Some(&at(0, 1.0, 0.0, 0.0)), true).header.is_valid());
        // 10 rad in one cycle is 2e4 rad/s, 32× the motor's no-load speed.
        let s = r.read(Some(&at(1, 11.0, 0.0, 0.0)), true);
        assert_ne!(s.header.flags & flags::FAULT_RATE, 0);
        assert!(!s.header.is_valid());
        // The stale re-read of the same sample keeps its verdict.
        assert!(!r.read(Some(&at(1, 11.0, 0.0, 0.0)), false).header.is_valid());
        // Back to the true angle: valid again (a spike).
        assert!(r.read(Some(&at(2, 1.01, 0.0, 0.0)), true).header.is_valid());
        assert_eq!(r.rate_latched(), [false; 3]);
        // A step that stays: three rejects latch it.
        for k in 3..6 {
            assert!(!r.read(Some(&at(k, 11.0, 0.0, 0.0)), true).header.is_valid(), "cycle {k}");
        }
        assert_eq!(r.rate_latched(), [true, false, false]);
        assert!(!r.read(Some(&at(6, 1.01, 0.0, 0.0)), true).header.is_valid());
    }

    #[test]
    fn the_allowance_scales_with_the_period_and_skipped_cycles() {
        // At 1 kHz the allowance per cycle doubles: 2500 rad/s × 1 ms = 2.5 rad.
        let mut r = SensorReader::new(SensorConfig::default()).with_period_s(1e-3);
        assert!(r.read(Some(&at(0, 0.0, 0.0, 0.0)), true).header.is_valid());
        assert!(r.read(Some(&at(1, 2.4, 0.0, 0.0)), true).header.is_valid());
        assert!(!r.read(Some(&at(2, 5.0, 0.0, 0.0)), true).header.is_valid());
        // Two cycles later (one missed sample): 5 rad of allowance from the last sample.
        let mut r = SensorReader::new(SensorConfig::default());
        assert!(r.read(Some(&at(0, 0.0, 0.0, 0.0)), true).header.is_valid());
        assert!(r.read(Some(&at(2, 2.4, 0.0, 0.0)), true).header.is_valid());
    }

    #[test]
    fn upstream_faults_and_staleness_propagate() {
        let mut r = SensorReader::new(SensorConfig::default());
        let mut raw = regs(0, 0, 0);
        raw.header.flags |= flags::FAULT_RANGE;
        assert!(!r.read(Some(&raw), true).header.is_valid());
        let s = r.read(Some(&regs(0, 0, 0)), false);
        assert_ne!(s.header.flags & flags::STALE_INPUT, 0);
        assert!(!r.read(None, false).header.is_valid());
    }
}
