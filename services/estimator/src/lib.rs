//! estimator: the joint state estimate from the validated sensor sample.
//!
//! This stage of the project implements the paper 000 baseline (IV.A): motor velocity by
//! encoder difference and the joint torque from the Torque Encoder's incremental channel.
//! The friction observer (eq. 6–7) and the Torque Encoder fusion plug in behind
//! [`JointEstimator`].

use backdrive_rt::histo::Counters;
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, topic, Estimate, SensorRegisters, StageId};

/// Estimation algorithm of the estimator process (no IPC; one call per cycle).
pub trait JointEstimator {
    /// Updates from a valid, fresh sensor sample; `dt_s` is the time since the previous one.
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate);
}

/// Velocity by encoder difference, joint torque from the incremental Torque Encoder channel.
#[derive(Debug, Clone, Default)]
pub struct DifferenceEstimator {
    gear_ratio: f64,
    last_theta_m_rad: Option<f64>,
}

impl DifferenceEstimator {
    pub fn new(gear_ratio: f64) -> Self {
        DifferenceEstimator {
            gear_ratio,
            last_theta_m_rad: None,
        }
    }
}

impl JointEstimator for DifferenceEstimator {
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) {
        out.theta_m_rad = s.theta_m_rad;
        out.omega_m_rad_s = match self.last_theta_m_rad {
            Some(prev) if dt_s > 0.0 => (s.theta_m_rad - prev) / dt_s,
            _ => 0.0,
        };
        self.last_theta_m_rad = Some(s.theta_m_rad);
        out.tau_t_nm = s.tau_t_inc_nm;
        out.tau_f_hat_nm = 0.0;
        out.theta_l_rad = s.theta_m_rad / self.gear_ratio;
    }
}

/// The estimator stage: validity handling around a [`JointEstimator`].
pub struct EstimatorStage<E: JointEstimator> {
    pub algo: E,
    period_s: f64,
    last_cycle: Option<u64>,
    last: Estimate,
    generation: u32,
}

impl<E: JointEstimator> EstimatorStage<E> {
    pub fn new(algo: E, period_s: f64, generation: u32) -> Self {
        EstimatorStage {
            algo,
            period_s,
            last_cycle: None,
            last: Estimate::default(),
            generation,
        }
    }

    /// One cycle. An invalid input yields an invalid estimate carrying the fault bits; a stale
    /// input repeats the last estimate flagged `STALE_INPUT`.
    pub fn step(&mut self, input: Option<&SensorRegisters>, fresh: bool) -> Estimate {
        let mut out = self.last;
        out.header.generation = self.generation;
        match input {
            Some(s) if fresh && s.header.is_valid() => {
                let gap = self
                    .last_cycle
                    .map_or(1, |c| s.header.cycle.saturating_sub(c).max(1));
                self.algo.update(s, gap as f64 * self.period_s, &mut out);
                self.last_cycle = Some(s.header.cycle);
                out.header.flags = flags::VALID;
                self.last = out;
            }
            Some(s) if fresh => {
                out.header.flags = s.header.flags & !flags::VALID;
            }
            _ => out.header.flags = (self.last.header.flags & !flags::VALID) | flags::STALE_INPUT,
        }
        out
    }
}

impl<E: JointEstimator> Stage for EstimatorStage<E> {
    type In = SensorRegisters;
    type Out = Estimate;
    const ID: StageId = StageId::Estimator;
    const UPSTREAM: StageId = StageId::SensorReader;
    const IN_TOPIC: &'static str = topic::SENSOR;
    const OUT_TOPIC: &'static str = topic::ESTIMATE;

    fn cycle(
        &mut self,
        _k: u64,
        input: Option<&SensorRegisters>,
        fresh: bool,
        c: &mut Counters,
    ) -> Estimate {
        let e = self.step(input, fresh);
        if e.header.flags & flags::ANY_FAULT != 0 {
            c.faults += 1;
        }
        e
    }
}

/// The estimator process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let period_s = ctx.config.period_ns() as f64 * 1e-9;
    let stage = EstimatorStage::new(
        DifferenceEstimator::new(ctx.config.joint.gear_ratio),
        period_s,
        1,
    );
    backdrive_rt::stage::run(ctx, stage)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(cycle: u64, theta: f64, tau: f64) -> SensorRegisters {
        let mut s = SensorRegisters {
            theta_m_rad: theta,
            tau_t_inc_nm: tau,
            ..Default::default()
        };
        s.header.cycle = cycle;
        s.header.flags = flags::VALID;
        s
    }

    #[test]
    fn velocity_is_the_encoder_difference_over_the_period() {
        let mut st = EstimatorStage::new(DifferenceEstimator::new(100.0), 5e-4, 1);
        st.step(Some(&sample(0, 0.0, 0.0)), true);
        let e = st.step(Some(&sample(1, 0.01, 1.5)), true);
        assert!((e.omega_m_rad_s - 20.0).abs() < 1e-9);
        assert_eq!(e.tau_t_nm, 1.5);
        assert!((e.theta_l_rad - 1e-4).abs() < 1e-15);
        assert!(e.header.is_valid());
        // a skipped cycle divides by two periods
        let e = st.step(Some(&sample(3, 0.03, 0.0)), true);
        assert!((e.omega_m_rad_s - 20.0).abs() < 1e-9);
    }

    #[test]
    fn invalid_or_stale_input_gives_an_invalid_estimate() {
        let mut st = EstimatorStage::new(DifferenceEstimator::new(100.0), 5e-4, 1);
        st.step(Some(&sample(0, 0.0, 0.0)), true);
        let mut bad = sample(1, f64::NAN, 0.0);
        bad.header.flags = flags::FAULT_NAN;
        let e = st.step(Some(&bad), true);
        assert!(!e.header.is_valid());
        assert_ne!(e.header.flags & flags::FAULT_NAN, 0);
        let e = st.step(Some(&sample(1, 0.0, 0.0)), false);
        assert!(!e.header.is_valid());
        assert_ne!(e.header.flags & flags::STALE_INPUT, 0);
    }
}
