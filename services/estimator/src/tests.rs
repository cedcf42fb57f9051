use super::*;
use backdrive_types::CycleHeader;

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
    // Over the period [t_1, t_2) the motor saw u(0) for the actuation delay d and u(1) for
    // the rest: the mean is (d/P)·u(0) + (1 − d/P)·u(1).
    let cmd = |k: u64, tau: f64| {
        let mut c = Command { tau_m_nm: tau, ..Default::default() };
        c.header.cycle = k;
        c
    };
    let mut cfg = LaunchConfig::default(); // d = 50 µs of 500 µs
    let mut e = JointAEstimator::from_config(&cfg).unwrap();
    e.on_applied_command(&cmd(0, 1.0));
    e.on_applied_command(&cmd(1, 0.5));
    assert!((e.applied_torque_nm(2) - (0.1 * 1.0 + 0.9 * 0.5)).abs() < 1e-12);
    cfg.pipeline.actuation_delay_us = 400;
    let mut e = JointAEstimator::from_config(&cfg).unwrap();
    e.on_applied_command(&cmd(0, 1.0));
    e.on_applied_command(&cmd(1, 0.5));
    e.on_applied_command(&cmd(1, 9.0)); // repeated cycle: ignored
    assert!((e.applied_torque_nm(2) - (0.8 * 1.0 + 0.2 * 0.5)).abs() < 1e-12);
    // a later command does not change what the input of cycle 2 used
    e.on_applied_command(&cmd(2, 7.0));
    assert!((e.applied_torque_nm(2) - (0.8 * 1.0 + 0.2 * 0.5)).abs() < 1e-12);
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

/// Channels 20 Nm apart (4× the Torque Encoder's 5 Nm accuracy) after start-up: the
/// estimate carries TORQUE_DISAGREE while still valid, then TORQUE_UNTRUSTED and is invalid
/// from `estimator.disagree_cycles` cycles later on.
#[test]
fn a_persistent_disagreement_invalidates_the_estimate() {
    let mut cfg = LaunchConfig::default();
    cfg.estimator.disagree_cycles = 20;
    let mut st = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1);
    for k in 0..400 {
        assert!(st.step(Some(&sample(k, 0.0, 3.0)), true).header.is_valid());
    }
    let (mut disagree_at, mut invalid_at) = (None, None);
    for k in 400..10_000u64 {
        let mut s = sample(k, 0.0, 3.0);
        s.tau_t_abs_nm = 23.0;
        let e = st.step(Some(&s), true);
        if e.header.flags & flags::TORQUE_DISAGREE != 0 {
            disagree_at.get_or_insert(k);
        }
        if !e.header.is_valid() {
            assert_ne!(e.header.flags & flags::TORQUE_UNTRUSTED, 0, "cycle {k}");
            invalid_at.get_or_insert(k);
        } else {
            assert!(invalid_at.is_none(), "cycle {k}: valid again after the torque was untrusted");
        }
    }
    let (d, i) = (disagree_at.expect("never disagreed"), invalid_at.expect("never invalid"));
    assert_eq!(i, d + 20, "disagree at {d}, invalid at {i}");
}

/// Sensor samples of a joint moving under friction: the observer and fusion have state.
fn moving(k: u64) -> SensorRegisters {
    let t = k as f64 * 5e-4;
    let mut s = sample(k, 20.0 * (3.0 * t).sin(), 1.0 + 0.5 * (2.0 * t).cos());
    s.tau_t_abs_nm = s.tau_t_inc_nm + 0.3; // the incremental zero differs
    s
}

fn applied(k: u64) -> Command {
    let mut c = Command { tau_m_nm: 0.02 * (k as f64 * 0.01).sin(), ..Default::default() };
    c.header.cycle = k;
    c
}

fn joint_a(l: f64) -> EstimatorStage<JointAEstimator> {
    let mut cfg = LaunchConfig::default();
    cfg.estimator.observer_gain_per_s = l;
    EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1)
}

/// The hot-swap's premise: a new estimator restored from the old one's snapshot produces
/// bit-identical estimates from the next cycle on.
#[test]
fn a_restored_estimator_continues_bit_identically() {
    let mut old = joint_a(30.0);
    let run = |st: &mut EstimatorStage<JointAEstimator>, k: u64| {
        st.on_applied_command(&applied(k.saturating_sub(1)));
        st.step(Some(&moving(k)), true)
    };
    for k in 0..600 {
        run(&mut old, k);
    }
    let snap = old.snapshot(599, 2);
    let mut new = EstimatorStage::new(JointAEstimator::from_config(&LaunchConfig::default()).unwrap(), 5e-4, 2);
    new.restore(&snap).unwrap();
    for k in 600..900 {
        let a = run(&mut old, k);
        let b = run(&mut new, k);
        assert_eq!(b.header.generation, 2);
        let (mut a2, mut b2) = (a, b);
        a2.header.generation = 0;
        b2.header.generation = 0;
        assert_eq!(a2, b2, "cycle {k}");
    }
}

/// A swap to L = 60: τ̂_f continues without a step at the hand-over.
#[test]
fn a_changed_observer_gain_takes_over_bumplessly() {
    let mut old = joint_a(30.0);
    let mut prev = 0.0;
    let mut max_step: f64 = 0.0;
    for k in 0..600u64 {
        old.on_applied_command(&applied(k.saturating_sub(1)));
        let e = old.step(Some(&moving(k)), true);
        if k > 400 {
            max_step = max_step.max((e.tau_f_hat_nm - prev).abs());
        }
        prev = e.tau_f_hat_nm;
    }
    let mut new = joint_a(60.0);
    new.restore(&old.snapshot(599, 2)).unwrap();
    new.on_applied_command(&applied(599));
    old.on_applied_command(&applied(599));
    let a = old.step(Some(&moving(600)), true);
    let b = new.step(Some(&moving(600)), true);
    assert!((b.tau_f_hat_nm - prev).abs() <= 2.0 * max_step + 1e-12, "step {} vs {max_step}", b.tau_f_hat_nm - prev);
    assert!((a.tau_f_hat_nm - b.tau_f_hat_nm).abs() < 1e-3);
    assert_eq!(new.algo.observer.as_ref().unwrap().gain_per_s(), 60.0);
}

#[test]
fn a_snapshot_of_another_kind_is_refused() {
    let mut st = joint_a(30.0);
    let mut snap = st.snapshot(0, 2);
    snap.kind = 2;
    assert!(st.restore(&snap).is_err());
    let mut snap = st.snapshot(0, 2);
    snap.version = 99;
    assert!(st.restore(&snap).is_err());
}

#[test]
fn a_map_for_another_joint_is_refused() {
    let dir = std::env::temp_dir().join(format!("bd-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let map = TorqueOffsetMap::from_points("joint-b", vec![(0.0, 1.0), (1.0, 2.0)]).unwrap();
    let p = dir.join("map.toml");
    std::fs::write(&p, map.to_toml()).unwrap();
    let mut cfg = LaunchConfig::default();
    cfg.estimator.offset_map = Some(p.display().to_string());
    let e = JointAEstimator::from_config(&cfg).err().unwrap();
    assert!(
        matches!(
            &e,
            JointAConfigError::OffsetMap(fusion::LoadMapError::Map { error: fusion::OffsetMapError::File(f), .. })
                if matches!(&f.problem, backdrive_ident::Problem::WrongJoint { file_joint, expected_joint }
                    if file_joint == "joint-b" && expected_joint == "joint-a")
        ),
        "{e:?}"
    );
    let e = e.to_string();
    assert!(e.contains("joint-a") && e.contains("joint-b"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A joint-A run's sensor sample and applied command of cycle `k`: a motor turning at a
/// varying speed against a varying joint torque, so every input moves the observer's state.
fn run_inputs(k: u64) -> (SensorRegisters, Command) {
    let t = k as f64 * 5e-4;
    let s = sample(k, 0.8 * (7.0 * t).sin() + 0.01 * (k % 3) as f64, 0.5 * (3.0 * t).cos());
    let mut c = Command { tau_m_nm: 0.05 * (5.0 * t).sin(), ..Default::default() };
    c.header.cycle = k;
    (s, c)
}

/// Two estimators of the same parameters on the same sensor stream. One runs every cycle; the
/// other stalls for `stall` cycles from cycle 500, after the fusion found its zero (each of those cycles a deadline wake, no
/// input) and then finds the queued inputs (at most the queue's depth: the oldest are lost).
/// Returns both estimates of every cycle from the stall's end on.
fn stalled_pair(stall: u64) -> Vec<(Estimate, Estimate)> {
    let cfg = LaunchConfig::default();
    let mut on_time = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1);
    let mut stalled = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1);
    let mut out = Vec::new();
    let mut queue: Vec<SensorRegisters> = Vec::new();
    for k in 0..800u64 {
        let (s, c) = run_inputs(k);
        on_time.on_applied_command(&c);
        let a = on_time.step(Some(&s), true);
        // the stalled one receives the same applied commands (they queue as well)
        stalled.on_applied_command(&c);
        if (500..500 + stall).contains(&k) {
            queue.push(s);
            if queue.len() > backdrive_rt::ipc::CONTROL_DEPTH {
                queue.remove(0); // the queue's safe overflow drops the oldest
            }
            stalled.step(None, false);
            continue;
        }
        for q in queue.drain(..) {
            stalled.backlog.insert(q);
        }
        stalled.backlog.insert(s);
        let b = stalled.step(Some(&s), true);
        if k >= 500 + stall {
            out.push((a, b));
        }
    }
    out
}

/// A stall of this estimator alone shorter than its queue: the queued inputs are folded in, in
/// order, so its state path is the one of an estimator that ran every cycle (bit for bit) and
/// no estimate claims an input gap. A hot-swap's two estimators therefore stay comparable.
#[test]
fn a_stalled_estimator_folds_the_queued_inputs_in_and_keeps_the_same_state() {
    let pairs = stalled_pair(5);
    assert_eq!(pairs.len(), 295);
    for (a, b) in &pairs {
        assert_eq!(a.header.flags & flags::TORQUE_NOT_READY, 0, "the observer runs");
        assert_ne!(a.tau_f_hat_nm, 0.0);
        assert_eq!(
            (a.tau_f_hat_nm.to_bits(), a.omega_m_rad_s.to_bits(), a.tau_t_nm.to_bits()),
            (b.tau_f_hat_nm.to_bits(), b.omega_m_rad_s.to_bits(), b.tau_t_nm.to_bits()),
            "cycle {}",
            a.header.cycle
        );
        assert_eq!(b.header.flags & flags::INPUT_GAP, 0);
    }
}

/// A stall longer than the queue loses inputs: the first estimate after it says so
/// (`INPUT_GAP`), and its state does differ from the on-time estimator's, which is why a
/// hot-swap trial does not judge such a cycle.
#[test]
fn a_stall_longer_than_the_queue_is_flagged_as_an_input_gap() {
    let pairs = stalled_pair(12);
    let (a, b) = pairs[0];
    assert_ne!(b.header.flags & flags::INPUT_GAP, 0, "{:#x}", b.header.flags);
    assert!(b.header.is_valid(), "a gap is not a fault");
    assert_eq!(a.header.flags & flags::INPUT_GAP, 0);
    assert_ne!(a.tau_f_hat_nm.to_bits(), b.tau_f_hat_nm.to_bits());
    // the cycles after it are contiguous again
    assert!(pairs[1..].iter().all(|(_, b)| b.header.flags & flags::INPUT_GAP == 0));
}

#[test]
fn the_backlog_keeps_the_newest_inputs_in_cycle_order() {
    let mut b = Backlog::default();
    for c in [5, 3, 4, 3, 9, 1, 2, 6, 7, 8, 10] {
        b.insert(sample(c, 0.0, 0.0));
    }
    // 8 slots: the two oldest (1, 2) made way for 8 and 10; 3 came twice and counts once
    let held: Vec<u64> = b.before(u64::MAX).map(|s| s.header.cycle).collect();
    assert_eq!(held, vec![3, 4, 5, 6, 7, 8, 9, 10]);
    // an input older than all of a full backlog is dropped
    b.insert(sample(0, 0.0, 0.0));
    assert_eq!(b.before(u64::MAX).next().map(|s| s.header.cycle), Some(3));
    assert_eq!(b.before(6).count(), 3);
    b.processed_up_to(7);
    assert_eq!(b.before(u64::MAX).map(|s| s.header.cycle).collect::<Vec<_>>(), vec![8, 9, 10]);
}

/// Issue #25 item 5 through the estimator: both channels 30 Nm above the truth (a common-mode
/// bias: the fusion adopts it as the zero and never disagrees) at rest with no motor torque.
/// The motor side implies 0 Nm, so eq. (6) sees −b/N and the motor-side check raises
/// `TORQUE_INCONSISTENT` once 30·(1 − (1 − L·T_s)^k) passes the 10.6 Nm rest bound (29 cycles),
/// then `TORQUE_UNTRUSTED` (invalid) 100 cycles (50 ms) later, latched; the latch survives a
/// hot-swap snapshot, and a snapshot of 25 slots (a build without the check) restarts it clean.
#[test]
fn a_common_mode_bias_is_untrusted_by_the_motor_side_and_the_latch_survives_a_swap() {
    let cfg = LaunchConfig::default();
    let mut st = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 1);
    let (mut beyond_at, mut untrusted_at) = (None, None);
    for k in 0..1000u64 {
        st.on_applied_command(&Command { header: CycleHeader::new(k, 0), ..Default::default() });
        let e = st.step(Some(&sample(k, 0.0, 30.0)), true);
        assert_eq!(e.header.flags & flags::TORQUE_DISAGREE, 0, "cycle {k}: the channels agree");
        if e.header.flags & flags::TORQUE_INCONSISTENT != 0 {
            beyond_at.get_or_insert(k);
        }
        if !e.header.is_valid() {
            assert_ne!(e.header.flags & flags::TORQUE_UNTRUSTED, 0, "cycle {k}");
            untrusted_at.get_or_insert(k);
        } else {
            assert!(untrusted_at.is_none(), "cycle {k}: valid again");
        }
    }
    // ready at cycle 199 (200 start-up cycles), the observer's first step at 200
    let g: f64 = 30.0 * 5e-4;
    let bound = motor_side_check::MotorSideParams::joint_a().rest_bound_nm(30.0);
    let steps = ((1.0 - bound / 30.0).ln() / (1.0 - g).ln()).ceil() as u64;
    let (b, u) = (beyond_at.expect("never inconsistent"), untrusted_at.expect("never untrusted"));
    assert!(b.abs_diff(199 + steps) <= 1, "beyond at {b}, derived {}", 199 + steps);
    assert_eq!(u, b + 99, "the 100th cycle beyond");

    let snap = st.snapshot(999, 2);
    let mut new = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 2);
    new.restore(&snap).unwrap();
    let e = new.step(Some(&sample(1000, 0.0, 0.0)), true);
    assert_ne!(e.header.flags & flags::TORQUE_UNTRUSTED, 0, "latched across the swap");
    let mut old_build = snap;
    old_build.len = 25;
    let mut clean = EstimatorStage::new(JointAEstimator::from_config(&cfg).unwrap(), 5e-4, 2);
    clean.restore(&old_build).unwrap();
    let e = clean.step(Some(&sample(1000, 0.0, 30.0)), true);
    assert_eq!(e.header.flags & flags::TORQUE_UNTRUSTED, 0, "a 25-slot snapshot restarts the check");
}
