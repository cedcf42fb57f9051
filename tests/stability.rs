//! The K_t refusal bound (`controller.torque_feedback_gain`, paper 000 eq. 13) checked against
//! an independent computation: the bound comes from the eigenvalues of the sampled-data loop
//! model (`torque_control::closed_loop_matrix`, matrix exponentials of a 4-state linear model);
//! here the same loop is run through the stages' own code and the plant crate's integrator
//! (substeps, the actuation delay, the estimator's differentiation and friction observer), in
//! process and deterministically, and the joint's torsion mode is watched decay or grow.

use backdrive_config::{ControllerMode, LaunchConfig, Reference, TorqueEncoderConfig};
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::Stage;
use backdrive_types::Command;
use controller::torque_control::stable_kt_range;

/// Scenario a3's set-up (paper 000 Fig. 12): torque mode, reference 0, 0.2 Nm on the link
/// from 0.5 s for 1 s, on the ideal plant (no friction, ideal Torque Encoder: the loop model
/// is linear and friction would damp a marginal mode).
fn a3_config() -> LaunchConfig {
    let mut c = LaunchConfig::default();
    c.controller.mode = ControllerMode::Torque;
    c.controller.reference = Reference::Constant { value_rad: 0.0 };
    c.plant.external_torque_nm = 0.2;
    c.plant.external_from_s = 0.5;
    c.plant.external_for_s = 1.0;
    c.plant.friction = false;
    c.plant.torque_encoder = TorqueEncoderConfig::ideal();
    c
}

/// Runs `seconds` of the loop with torque-feedback gain `kt` (set directly: the launcher
/// would refuse an unstable one) and returns the true joint torque τ_t of every cycle.
fn joint_torque_with_kt(cfg: &LaunchConfig, kt: f64, seconds: f64) -> Vec<f64> {
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let mut p = controller::params_from_config(cfg).unwrap();
    p.kt = kt;
    let mut plant = plant::process::LoopbackPlant::from_config(cfg);
    let mut sup = plant::process::CommandSupervisor::new(cfg.plant.watchdog_cycles);
    let mut sensor = sensor_reader::SensorReader::new(cfg.sensor.clone()).with_period_s(period_s);
    let mut est = estimator::EstimatorStage::new(estimator::JointAEstimator::from_config(cfg).unwrap(), period_s, 1);
    let mut ctl = controller::ControllerStage::new(controller::PaperController::new(p), &cfg.controller, period_s);
    let mut act = actuator_writer::ActuatorWriter::new(cfg.actuator.clone());
    let mut c = Counters::default();
    let mut cmd = Command::default();
    let mut tau_t = Vec::new();
    let p_ns = cfg.period_ns();
    for k in 0..(seconds / period_s) as u64 {
        let (u, f) = sup.apply(k, (k > 0).then_some(cmd));
        tau_t.push(plant.truth(k, k * p_ns, u, sup.held(), f).tau_t_nm);
        plant.advance(k, u);
        let regs = plant.registers(k + 1, (k + 1) * p_ns);
        let s = sensor.cycle(k + 1, Some(&regs), true, &mut c);
        let mut e = est.cycle(k + 1, Some(&s), true, &mut c);
        e.header.cycle = k + 1;
        let mut kc = controller::ControlStep::step(&mut ctl, k + 1, Some(&e), true, &mut c);
        kc.header.cycle = k + 1;
        cmd = act.cycle(k + 1, Some(&kc), true, &mut c);
        cmd.header.cycle = k + 1;
        est.on_applied_command(&cmd);
    }
    tau_t
}

/// Peak-to-peak of τ_t over cycles `from..to`.
fn swing(tau: &[f64], from: usize, to: usize) -> f64 {
    let w = &tau[from..to];
    w.iter().cloned().fold(f64::MIN, f64::max) - w.iter().cloned().fold(f64::MAX, f64::min)
}

/// The largest peak-to-peak of τ_t over the 0.1 s windows of cycles `from..to`.
fn largest_swing(tau: &[f64], from: usize, to: usize) -> f64 {
    (from..to).step_by(200).map(|i| swing(tau, i, (i + 200).min(to))).fold(0.0, f64::max)
}

/// 10 % inside the bound, the torsion mode excited by the push (and by its removal at 1.5 s)
/// stays bounded; 10 % beyond it, it grows exponentially until the motor saturates. Measured
/// here (ideal plant, 3 s, swing per 0.1 s window): 0.9·K_t,max stays within 0.17–0.51 Nm;
/// 1.1·K_t,max grows 0.31 → 0.43 → 0.75 → 1.25 → 2.1 Nm per window, to the 21 Nm at which
/// the motor saturates. (±10 %: the loop model leaves out the sensors' quantisation and the
/// plant's substep integration; at ±5 % the two still differ, 0.95 staying below 0.8 Nm and
/// 1.05 growing to 20 Nm, but with a narrow margin on the stable side.)
#[test]
fn the_kt_refusal_bound_is_where_the_simulated_joint_turns_unstable() {
    let cfg = a3_config();
    let p = controller::params_from_config(&cfg).unwrap();
    let (kt_max, ratio_min) = stable_kt_range(&controller::loop_model(&cfg), &p);
    // At the 50 µs actuation delay every gain of Fig. 12 (K_t ≤ 0.09) is inside the bound.
    assert!(kt_max > 0.09 && kt_max < 1.0, "K_t max {kt_max} (ratio {ratio_min})");
    let inside = joint_torque_with_kt(&cfg, 0.9 * kt_max, 3.0);
    let beyond = joint_torque_with_kt(&cfg, 1.1 * kt_max, 3.0);
    assert!(inside.iter().chain(&beyond).all(|t| t.is_finite()));
    // the push starts at cycle 1000 (0.5 s); before it nothing moves
    assert!(largest_swing(&inside, 0, 1000) < 1e-9 && largest_swing(&beyond, 0, 1000) < 1e-9);
    let first = |t: &[f64]| swing(t, 1000, 1200);
    let (i0, b0) = (first(&inside), first(&beyond));
    let (i_max, b_late) = (largest_swing(&inside, 1000, 6000), largest_swing(&beyond, 5000, 6000));
    // Inside: bounded, within 3 × its first window and well below the motor's limit.
    assert!(i_max < 3.0 * i0 && i_max < 1.0, "0.9 K_t max: swing {i0:.3e} first, {i_max:.3e} at most");
    // Beyond: it grows to the saturated amplitude, over 20 × its first window.
    assert!(b_late > 20.0 * b0 && b_late > 10.0, "1.1 K_t max: swing {b0:.3e} first, {b_late:.3e} at the end");
}
