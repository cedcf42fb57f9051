//! sensor-reader: reads the joint's hardware registers once per cycle, converts counts to SI
//! units and validates them. A NaN or out-of-range value is flagged (`FAULT_NAN`,
//! `FAULT_RANGE`) and clears `VALID`, so it never reaches the motor: the controller and the
//! actuator-writer both refuse invalid inputs.

use backdrive_rt::config::SensorConfig;
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, topic, SensorRegisters, StageId};

/// Counts → SI conversion and validation (paper 000 joint: 1000-count motor encoder, Torque
/// Encoder incremental and absolute channels).
#[derive(Debug, Clone)]
pub struct SensorReader {
    cfg: SensorConfig,
    rad_per_count: f64,
}

impl SensorReader {
    pub fn new(cfg: SensorConfig) -> Self {
        let rad_per_count = std::f64::consts::TAU / cfg.encoder_counts_per_rev as f64;
        SensorReader { cfg, rad_per_count }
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

    /// Fault bits for the SI values of `r` (0 = valid).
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

    /// One cycle on the newest registers: the validated sample for the estimator.
    pub fn read(&self, regs: Option<&SensorRegisters>, fresh: bool) -> SensorRegisters {
        let Some(regs) = regs else {
            return SensorRegisters::default();
        };
        let mut s = *regs;
        self.convert(&mut s);
        let faults = self.validate(&s) | (regs.header.flags & flags::ANY_FAULT);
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
    const UPSTREAM: StageId = StageId::Plant;
    const IN_TOPIC: &'static str = topic::REGISTERS;
    const OUT_TOPIC: &'static str = topic::SENSOR;

    fn cycle(&mut self, _k: u64, input: Option<&SensorRegisters>, fresh: bool, c: &mut Counters) -> SensorRegisters {
        let s = self.read(input, fresh);
        if s.header.flags & flags::ANY_FAULT != 0 {
            c.faults += 1;
        }
        s
    }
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

    #[test]
    fn upstream_faults_and_staleness_propagate() {
        let r = SensorReader::new(SensorConfig::default());
        let mut raw = regs(0, 0, 0);
        raw.header.flags |= flags::FAULT_RANGE;
        assert!(!r.read(Some(&raw), true).header.is_valid());
        let s = r.read(Some(&regs(0, 0, 0)), false);
        assert_ne!(s.header.flags & flags::STALE_INPUT, 0);
        assert!(!r.read(None, false).header.is_valid());
    }
}

/// The sensor-reader process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let s = SensorReader::new(ctx.config.sensor.clone());
    backdrive_rt::stage::run(ctx, s)
}
