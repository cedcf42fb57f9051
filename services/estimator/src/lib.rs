//! estimator: the joint state estimate from the validated sensor sample (paper 000).
//!
//! - motor velocity by encoder difference (IV.A);
//! - joint torque from the Torque Encoder: [`fusion::TorqueEncoderFusion`] finds the
//!   incremental channel's zero from the absolute one at start-up, runs at the incremental
//!   resolution, corrects drift at a bounded rate, flags disagreement, and subtracts the
//!   calibrated angle-dependent offset map (II.D–II.E);
//! - friction estimate τ̂_f by [`friction_observer::FrictionObserver`], eq. (6)–(7), from the
//!   torque applied to the motor over the last period.

pub mod friction_observer;
pub mod fusion;
pub mod joint_b;

use backdrive_rt::config::LaunchConfig;
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::Stage;
use backdrive_types::{flags, topic, Command, Estimate, SensorRegisters, StageId};
use friction_observer::{FrictionObserver, FrictionObserverParams};
use fusion::{FusionParams, TorqueEncoderFusion, TorqueOffsetMap};

/// Estimation algorithm of the estimator process (no IPC; one call per cycle).
pub trait JointEstimator {
    /// Updates from a valid, fresh sensor sample; `dt_s` is the time since the previous one.
    /// Returns extra flag bits for the estimate (e.g. `TORQUE_NOT_READY`).
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32;
    /// The command applied by the actuator in its cycle.
    fn on_applied_command(&mut self, _cmd: &Command) {}
}

/// Velocity by encoder difference, joint torque from the incremental Torque Encoder channel.
#[derive(Debug, Clone, Default)]
pub struct DifferenceEstimator {
    gear_ratio: f64,
    last_theta_m_rad: Option<f64>,
}

impl DifferenceEstimator {
    pub fn new(gear_ratio: f64) -> Self {
        DifferenceEstimator { gear_ratio, last_theta_m_rad: None }
    }
}

impl JointEstimator for DifferenceEstimator {
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        out.theta_m_rad = s.theta_m_rad;
        out.omega_m_rad_s = match self.last_theta_m_rad {
            Some(prev) if dt_s > 0.0 => (s.theta_m_rad - prev) / dt_s,
            _ => 0.0,
        };
        self.last_theta_m_rad = Some(s.theta_m_rad);
        out.tau_t_nm = s.tau_t_inc_nm;
        out.tau_f_hat_nm = 0.0;
        out.theta_l_rad = s.theta_m_rad / self.gear_ratio;
        0
    }
}

/// The paper 000 estimator: encoder difference + Torque Encoder fusion + friction observer.
pub struct JointAEstimator {
    diff: DifferenceEstimator,
    pub fusion: Option<TorqueEncoderFusion>,
    pub observer: Option<FrictionObserver>,
    /// Fraction of a period before a new command takes effect (the actuation phase / P).
    delay_fraction: f64,
    /// Applied commands u(k−1) and u(k−2), with the cycle of u(k−1).
    applied: (f64, f64),
    applied_cycle: Option<u64>,
}

impl JointAEstimator {
    pub fn from_config(cfg: &LaunchConfig) -> Result<Self, String> {
        let e = &cfg.estimator;
        let j = &cfg.joint;
        let fusion = if e.fusion {
            let map = match &e.offset_map {
                Some(path) => Some(TorqueOffsetMap::load_file(std::path::Path::new(path), &j.id)?),
                None => None,
            };
            let p = FusionParams {
                inc_resolution_nm: cfg.sensor.te_incremental_resolution_nm,
                abs_resolution_nm: cfg.sensor.te_absolute_resolution_nm,
                max_correction_nm_per_s: e.max_correction_nm_per_s,
                disagreement_nm: e.disagreement_nm,
                ..Default::default()
            };
            Some(TorqueEncoderFusion::new(p, map))
        } else {
            None
        };
        let observer = if e.friction_observer {
            let p = FrictionObserverParams {
                l_per_s: e.observer_gain_per_s,
                j_m_kgm2: j.j_m_kgm2,
                gear_ratio: j.gear_ratio,
            };
            p.validate(cfg.period_ns() as f64 * 1e-9)?;
            Some(FrictionObserver::new(p))
        } else {
            None
        };
        let delay_fraction = cfg.phase_us_of(StageId::Plant) as f64 / cfg.pipeline.period_us as f64;
        Ok(JointAEstimator {
            diff: DifferenceEstimator::new(j.gear_ratio),
            fusion,
            observer,
            delay_fraction,
            applied: (0.0, 0.0),
            applied_cycle: None,
        })
    }

    /// Mean motor torque over the last period: u(k−2) until the actuation delay, then u(k−1).
    pub fn applied_torque_nm(&self) -> f64 {
        self.delay_fraction * self.applied.1 + (1.0 - self.delay_fraction) * self.applied.0
    }
}

impl JointEstimator for JointAEstimator {
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        self.diff.update(s, dt_s, out);
        let mut f = 0;
        let mut torque_ready = true;
        if let Some(fu) = &mut self.fusion {
            let (tau, st) = fu.update(s.tau_t_inc_nm, s.tau_t_abs_nm, out.theta_l_rad, dt_s);
            out.tau_t_nm = tau;
            torque_ready = st.ready;
            if !st.ready {
                f |= flags::TORQUE_NOT_READY;
            }
            if st.disagree {
                f |= flags::TORQUE_DISAGREE;
            }
            if st.correcting {
                f |= flags::TORQUE_CORRECTING;
            }
            out.diag[1] = fu.zero_nm();
            out.diag[2] = fu.correction_total_nm();
        }
        let tau_m = self.applied_torque_nm();
        if let Some(ob) = &mut self.observer {
            if torque_ready {
                out.tau_f_hat_nm = ob.update(tau_m, out.omega_m_rad_s, out.tau_t_nm, dt_s);
            } else {
                ob.reset(out.omega_m_rad_s);
                out.tau_f_hat_nm = 0.0;
            }
            out.diag[0] = ob.omega_hat_rad_s();
        }
        f
    }

    fn on_applied_command(&mut self, cmd: &Command) {
        let (cycle, tau_m_nm) = (cmd.header.cycle, cmd.tau_m_nm);
        if self.applied_cycle.is_some_and(|c| cycle <= c) {
            return;
        }
        let tau = if tau_m_nm.is_finite() { tau_m_nm } else { 0.0 };
        self.applied = (tau, self.applied.0);
        self.applied_cycle = Some(cycle);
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
        EstimatorStage { algo, period_s, last_cycle: None, last: Estimate::default(), generation }
    }

    /// One cycle. An invalid input yields an invalid estimate carrying the fault bits; a stale
    /// input repeats the last estimate flagged `STALE_INPUT`.
    pub fn step(&mut self, input: Option<&SensorRegisters>, fresh: bool) -> Estimate {
        let mut out = self.last;
        out.header.generation = self.generation;
        match input {
            Some(s) if fresh && s.header.is_valid() => {
                let gap = self.last_cycle.map_or(1, |c| s.header.cycle.saturating_sub(c).max(1));
                let extra = self.algo.update(s, gap as f64 * self.period_s, &mut out);
                self.last_cycle = Some(s.header.cycle);
                out.header.flags = flags::VALID | extra;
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
    const READS_APPLIED_COMMAND: bool = true;

    fn on_applied_command(&mut self, cmd: &Command) {
        self.algo.on_applied_command(cmd);
    }

    fn cycle(&mut self, _k: u64, input: Option<&SensorRegisters>, fresh: bool, c: &mut Counters) -> Estimate {
        let e = self.step(input, fresh);
        if e.header.flags & flags::ANY_FAULT != 0 {
            c.faults += 1;
        }
        e
    }
}

/// The paper 001 estimator: encoder-difference velocity, the calibrated optical torque
/// sensor (eq. 11), the feed-forward kinetic friction ê_f (Fig. 2, eq. 4) and the
/// disturbance observer Δê_f (eq. 8). Outputs: `tau_t_nm` = τ̂_e, `diag` = [ê_f, Δê_f, τ̂_e, ω].
pub struct JointBEstimator {
    diff: DifferenceEstimator,
    calibration: joint_b::TorqueSensorCalibration,
    ff: joint_b::FrictionFeedForward,
    dob: joint_b::DisturbanceObserver,
    /// The controller adds ê_f (conditions b, d): then the DOB's plant input is e − ê_f.
    ff_applied: bool,
    applied_e_v: f64,
    applied_cycle: Option<u64>,
    last_ef_v: f64,
}

impl JointBEstimator {
    pub fn from_config(cfg: &LaunchConfig) -> Result<Self, String> {
        use backdrive_rt::config::Condition;
        let jb = &cfg.joint_b;
        let id = &cfg.joint.id;
        let ts = cfg.period_ns() as f64 * 1e-9;
        let calibration = match &jb.torque_calibration {
            Some(p) => joint_b::TorqueSensorCalibration::parse(
                &std::fs::read_to_string(p).map_err(|e| format!("{p}: {e}"))?,
                id,
            )
            .map_err(|e| format!("{p}: {e}"))?,
            None => joint_b::TorqueSensorCalibration::paper_001(id)?,
        };
        let model = match &jb.friction_model {
            Some(p) => joint_b::FrictionModel::parse(&std::fs::read_to_string(p).map_err(|e| format!("{p}: {e}"))?, id)
                .map_err(|e| format!("{p}: {e}"))?,
            None => joint_b::FrictionModel::joint_b(id)?,
        };
        let ff = joint_b::FrictionFeedForward::from_model(&model, ts, jb.e_max_v)?;
        let dob = joint_b::DisturbanceObserver::new(joint_b::DobConfig {
            ts_s: ts,
            r_ohm: jb.r_ohm,
            kt_nm_per_a: jb.kt_nm_per_a,
            jn_kgm2: jb.jn_kgm2,
            gamma: jb.gamma,
            omega_l1: jb.omega_l_rad_s,
            omega_l2: jb.omega_l_rad_s,
            e_max_v: jb.e_max_v,
            ..joint_b::DobConfig::joint_b()
        })?;
        Ok(JointBEstimator {
            diff: DifferenceEstimator::new(jb.gamma),
            calibration,
            ff,
            dob,
            ff_applied: matches!(jb.condition, Condition::B | Condition::D),
            applied_e_v: 0.0,
            applied_cycle: None,
            last_ef_v: 0.0,
        })
    }
}

impl JointEstimator for JointBEstimator {
    fn update(&mut self, s: &SensorRegisters, dt_s: f64, out: &mut Estimate) -> u32 {
        self.diff.update(s, dt_s, out);
        let tau_e = self.calibration.torque_nm(s.aux_si[0]);
        let ef = self.ff.update(s.theta_m_rad);
        let ef_prev = if self.ff_applied { self.last_ef_v } else { 0.0 };
        let d_ef = self.dob.update(s.theta_m_rad, tau_e, self.applied_e_v, ef_prev);
        self.last_ef_v = ef;
        out.tau_t_nm = tau_e;
        out.tau_f_hat_nm = 0.0;
        out.diag = [ef, d_ef, tau_e, out.omega_m_rad_s];
        0
    }

    fn on_applied_command(&mut self, cmd: &Command) {
        if self.applied_cycle.is_some_and(|c| cmd.header.cycle <= c) {
            return;
        }
        self.applied_e_v = if cmd.e_v.is_finite() { cmd.e_v } else { 0.0 };
        self.applied_cycle = Some(cmd.header.cycle);
    }
}

/// The estimator process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let period_s = ctx.config.period_ns() as f64 * 1e-9;
    if ctx.config.plant.model == backdrive_rt::config::PlantModel::JointB {
        let algo = JointBEstimator::from_config(&ctx.config).unwrap_or_else(|e| ctx.fail(&e));
        return backdrive_rt::stage::run(ctx, EstimatorStage::new(algo, period_s, 1));
    }
    let algo = JointAEstimator::from_config(&ctx.config).unwrap_or_else(|e| ctx.fail(&e));
    let stage = EstimatorStage::new(algo, period_s, 1);
    backdrive_rt::stage::run(ctx, stage)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(cycle: u64, theta: f64, tau: f64) -> SensorRegisters {
        let mut s = SensorRegisters { theta_m_rad: theta, tau_t_inc_nm: tau, tau_t_abs_nm: tau, ..Default::default() };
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

    #[test]
    fn applied_torque_is_the_period_mean_with_the_actuation_delay() {
        let cfg = LaunchConfig::default(); // plant phase 400 of 500 µs
        let mut e = JointAEstimator::from_config(&cfg).unwrap();
        let cmd = |k: u64, tau: f64| {
            let mut c = Command { tau_m_nm: tau, ..Default::default() };
            c.header.cycle = k;
            c
        };
        e.on_applied_command(&cmd(0, 1.0));
        e.on_applied_command(&cmd(1, 0.5));
        e.on_applied_command(&cmd(1, 9.0)); // repeated cycle: ignored
        assert!((e.applied_torque_nm() - (0.8 * 1.0 + 0.2 * 0.5)).abs() < 1e-12);
    }

    #[test]
    fn torque_is_flagged_not_ready_until_the_fusion_found_the_zero() {
        let cfg = LaunchConfig::default();
        let mut st = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1);
        let first = st.step(Some(&sample(0, 0.0, 3.0)), true);
        assert_ne!(first.header.flags & flags::TORQUE_NOT_READY, 0);
        assert!(first.header.is_valid(), "position and velocity are usable meanwhile");
        let mut last = first;
        for k in 1..400 {
            last = st.step(Some(&sample(k, 0.0, 3.0)), true);
        }
        assert_eq!(last.header.flags & flags::TORQUE_NOT_READY, 0);
        assert!((last.tau_t_nm - 3.0).abs() < 0.32, "{}", last.tau_t_nm);
    }

    #[test]
    fn a_map_for_another_joint_is_refused() {
        let dir = std::env::temp_dir().join(format!("bd-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let map = TorqueOffsetMap::fit("joint-b", &[(0.0, 1.0, 0.0), (1.0, 2.0, 0.0)], 2).unwrap();
        let p = dir.join("map.txt");
        std::fs::write(&p, map.to_text()).unwrap();
        let mut cfg = LaunchConfig::default();
        cfg.estimator.offset_map = Some(p.display().to_string());
        let e = JointAEstimator::from_config(&cfg).err().unwrap();
        assert!(e.contains("joint-a") && e.contains("joint-b"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
