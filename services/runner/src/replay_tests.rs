//! Unit tests of the replay, from below: recordings built in memory.
//!
//! A real-time run is played here by a small harness ([`record`]): the plant of the simulated
//! clock, the sensor-reader, the estimator built as a real-time process builds it (its backlog:
//! it takes every queued input), the controller and the actuator-writer, each called as the
//! stage loop calls it on the time trigger. The harness decides when the estimator stalls (it
//! skips a cycle: the next one takes two inputs, a backlog), and which samples the recorder
//! loses. It writes `run.mcap` with the recorder's own [`McapOut`] (real-time mode: stamps,
//! arrival order). The expected figures of each replay follow from that construction: the
//! estimates and commands the harness produced, the cycles it skipped, the samples it did not
//! record.

use super::*;
use backdrive_rt::stage::Stage;
use backdrive_types::{PlantTruth, StageId};
use recorder::mcap_out::{self, McapOut, Row};

/// A configuration file of the repository (`configs/…`), or the default (joint A).
fn config(file: Option<&str>, clock: ClockMode) -> LaunchConfig {
    let mut cfg = match file {
        Some(f) => {
            let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(f);
            LaunchConfig::parse(&std::fs::read_to_string(&p).unwrap(), f).unwrap()
        }
        None => LaunchConfig::default(),
    };
    cfg.pipeline.clock = clock;
    cfg
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("runner-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// What the harness's run does besides ordinary cycles, and what its recorder loses.
#[derive(Default, Clone)]
struct Script {
    /// Cycles in which the estimator does not run (its inputs and applied commands queue up).
    stalls: Vec<u64>,
    /// Cycles whose sensor-reader output the recorder loses.
    lose_sensor: Vec<u64>,
    /// Cycles whose estimate the recorder loses.
    lose_estimate: Vec<u64>,
    /// Cycles whose actuator write the recorder loses.
    lose_actuator: Vec<u64>,
    /// Cycles whose plant truth the recorder loses.
    lose_truth: Vec<u64>,
    /// Cycles whose sensor sample reaches the estimator only after its cycle ran (late: that
    /// cycle runs on no new input, the next one takes it with its own).
    late: Vec<u64>,
}

/// What the harness produced: every sample the stages published (recorded or not).
#[derive(Default)]
struct Produced {
    sensor: Vec<SensorRegisters>,
    estimates: Vec<Estimate>,
    commands: Vec<Command>,
    actuator: Vec<Command>,
    truth: Vec<PlantTruth>,
}

/// Plays `n` cycles of a real-time run of `cfg` (see the module's doc) and writes its
/// `run.mcap` into `dir`.
fn record(cfg: &LaunchConfig, n: u64, script: &Script, dir: &Path) -> Produced {
    assert_eq!(cfg.pipeline.clock, ClockMode::Realtime);
    let first = backdrive_rt::child::FIRST_GENERATION;
    if cfg.plant.model == PlantModel::JointB {
        let est = estimator::stage_of(cfg, estimator::JointBEstimator::from_config(cfg).unwrap(), first, false);
        return record_chain(cfg, n, script, dir, est, controller::joint_b_stage(cfg));
    }
    let est = estimator::stage_of(cfg, estimator::JointAEstimator::from_config(cfg).unwrap(), first, false);
    record_chain(cfg, n, script, dir, est, controller::joint_a_stage(cfg).unwrap())
}

fn record_chain<E, C>(cfg: &LaunchConfig, n: u64, script: &Script, dir: &Path, mut est: E, mut ctl: C) -> Produced
where
    E: StageLifecycle + Stage<In = SensorRegisters, Out = Estimate>,
    C: StageLifecycle + Stage<In = Estimate, Out = Command>,
{
    let period_ns = cfg.period_ns();
    let sr = sensor_reader::SensorReader::new(cfg.sensor.clone())
        .with_period_s(period_ns as f64 * 1e-9)
        .with_rad_per_count(cfg.motor_rad_per_count());
    let mut sr = LockStep::new(sr);
    let mut act = LockStep::new(actuator_writer::ActuatorWriter::new(cfg.actuator.clone()));
    let (mut plant, mut sup) = plant::process::sim_plant(cfg);
    let mut mcap = McapOut::create(&dir.join("run.mcap"), false);
    let (est_inbox, est_applied) = (LocalInbox::<SensorRegisters>::default(), LocalInbox::<Command>::default());
    let (mut ce, mut cc) = (Counters::default(), Counters::default());
    let mut out = Produced::default();
    let mut newest_estimate: Option<Estimate> = None;
    let mut regs = plant.registers(0, 0);
    // distinct stamps, so that the header's stamps are read back too
    let stamp = |k: u64, id: StageId| 1_000_000_000 + k * 1_000 + id as u64;
    for k in 0..n {
        sr.input.push(regs);
        let s = sr.step(stamp(k, StageId::SensorReader)).expect("the sensor-reader's output");
        out.sensor.push(s);
        if !script.lose_sensor.contains(&k) {
            mcap.record(Row::Sensor(s));
        }
        if !script.late.contains(&k) {
            est_inbox.push(s);
        }
        if !script.stalls.contains(&k) {
            // the stage loop on the time trigger: take the input, drain the applied commands,
            // run the cycle, stamp the output
            let input = est.take_input(&est_inbox, Some(k));
            est_applied.drain_each(|c| est.on_applied_command(c));
            let fresh = input.is_some_and(|s| s.header.cycle == k);
            let mut e = est.cycle(k, input.as_ref(), fresh, &mut ce);
            stamp_output::<E>(
                &mut e,
                k,
                input.as_ref(),
                backdrive_config::Trigger::Time,
                k * period_ns,
                stamp(k, StageId::Estimator),
            );
            out.estimates.push(e);
            if !script.lose_estimate.contains(&k) {
                mcap.record(Row::Estimate(e));
            }
            newest_estimate = Some(e);
        }
        if script.late.contains(&k) {
            est_inbox.push(s);
        }
        let input = newest_estimate;
        let fresh = input.is_some_and(|e| e.header.cycle == k);
        let mut c = ctl.cycle(k, input.as_ref(), fresh, &mut cc);
        stamp_output::<C>(
            &mut c,
            k,
            input.as_ref(),
            backdrive_config::Trigger::Time,
            k * period_ns,
            stamp(k, StageId::Controller),
        );
        out.commands.push(c);
        mcap.record(Row::Command(c));
        act.input.push(c);
        let a = act.step(stamp(k, StageId::ActuatorWriter)).expect("the actuator-writer's output");
        out.actuator.push(a);
        if !script.lose_actuator.contains(&k) {
            mcap.record(Row::Actuator(a));
        }
        est_applied.push(a);
        let (truth, r) = plant::process::sim_cycle(&mut plant, &mut sup, k, period_ns, Some(a));
        out.truth.push(truth);
        if !script.lose_truth.contains(&k) {
            mcap.record(Row::Truth(truth));
        }
        regs = r;
        regs.header.stamp(StageId::Plant, stamp(k + 1, StageId::Plant));
    }
    mcap.finish();
    assert_eq!(mcap.error, None);
    out
}

fn side_of(dir: &Path) -> EstimatorSide {
    match McapRecording::of_run(dir).read().unwrap() {
        Recorded::EstimatorSide(s) => s,
        Recorded::PlantSide(_) => panic!("run.mcap is the estimator's side"),
    }
}

/// The cycles an estimate took from its queue (the harness's backlog is visible there).
fn taken(e: &Estimate) -> Vec<u64> {
    marked_cycles(e.taken_cycle, e.taken_mask).collect()
}

/// The recording replays through the estimator and controller of `cfg`.
fn replay_of(cfg: &LaunchConfig, dir: &Path) -> Replayed {
    replay(cfg, &McapRecording::of_run(dir)).unwrap()
}

/// Stalls at cycles 0, 210, 220–221 and 230 (the estimator then takes 2, 2, 3 and 2 inputs at
/// once): after cycle 199, when the Torque Encoder's fusion is ready and the friction observer
/// runs (τ̂_f and τ_m are not zero), and at 0 (the controller's first cycle has no estimate).
fn stalls() -> Vec<u64> {
    vec![0, 210, 220, 221, 230]
}

const N: u64 = 300;

/// A real-time run whose estimator stalled replays bit for bit: the recording says which inputs
/// each estimate took (a backlog: `taken_mask` with several bits), and the replay feeds them so.
/// Every estimate is compared (none lost), every command whose controller had an estimate
/// (cycle 0's had none: the estimator stalled there), and nothing is missing.
#[test]
fn a_stalled_estimators_backlog_replays_bit_for_bit() {
    let dir = tmp("backlog");
    let cfg = config(None, ClockMode::Realtime);
    let script = Script { stalls: stalls(), ..Default::default() };
    let p = record(&cfg, N, &script, &dir);
    // the recording: what the harness produced, field by field
    let side = side_of(&dir);
    assert_eq!(side.estimates, p.estimates, "no estimate lost, none added");
    assert_eq!(side.commands, p.commands);
    assert_eq!(side.sensor.values().copied().collect::<Vec<_>>(), p.sensor);
    assert_eq!(side.sensor.keys().copied().collect::<Vec<_>>(), (0..N).collect::<Vec<_>>());
    assert_eq!(side.applied.values().copied().collect::<Vec<_>>(), p.actuator);
    // the backlog the stalls made: the estimates after them took their own and the skipped inputs
    let by_cycle = |k: u64| p.estimates.iter().find(|e| e.header.cycle == k).unwrap();
    assert_eq!(taken(by_cycle(1)), [0, 1]);
    assert_eq!(taken(by_cycle(211)), [210, 211]);
    assert_eq!(taken(by_cycle(222)), [220, 221, 222]);
    assert_eq!(taken(by_cycle(231)), [230, 231]);
    assert_eq!(taken(by_cycle(205)), [205]);
    let drained = |k: u64| marked_cycles(by_cycle(k).applied_cycle, by_cycle(k).applied_mask).collect::<Vec<_>>();
    assert_eq!((drained(1), drained(205), drained(222)), (vec![0], vec![204], vec![219, 220, 221]));
    // the replay
    let r = replay_of(&cfg, &dir);
    assert_eq!(r.fed, N - 5, "one per recorded estimate");
    assert_eq!((r.estimates_differing, r.missing, r.lost_estimates), (0, 0, 0), "{r:?}");
    assert_eq!(r.compared.len() as u64, N - 1, "every command but cycle 0's (no estimate yet)");
    assert_eq!(r.compared.iter().map(|c| c.cycle).collect::<Vec<_>>(), (1..N).collect::<Vec<_>>());
    for c in &r.compared {
        let cmd = p.commands[c.cycle as usize];
        let e = p.estimates.iter().find(|e| e.header.cycle == cmd.input_cycle).unwrap();
        assert_eq!(c.recorded, [e.tau_f_hat_nm, e.tau_t_nm, cmd.tau_m_nm], "cycle {}", c.cycle);
        assert_eq!(c.recorded.map(f64::to_bits), c.replayed.map(f64::to_bits), "cycle {}", c.cycle);
    }
    // a stalled cycle's command ran on the estimate before it (stale)
    assert_eq!((p.commands[210].input_cycle, p.commands[221].input_cycle), (209, 219));
    let d = r.differences();
    assert_eq!(d, Differences { identical: true, max_abs: [0.0; 3], rms: [0.0; 3] });
    // the backlog matters: the replayed τ̂_f is not zero (the observer runs), and an estimator
    // fed only each estimate's newest input would not reproduce them
    assert!(p.estimates.iter().any(|e| e.tau_f_hat_nm != 0.0) && p.commands.iter().any(|c| c.tau_m_nm != 0.0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without the backlog's older inputs, the estimates after a stall differ: the stalls are
/// not invisible to the estimator (else the test above would pass without the `taken_mask` path).
#[test]
fn the_backlogs_older_inputs_change_the_estimate() {
    let dir = tmp("backlog-needed");
    let cfg = config(None, ClockMode::Realtime);
    record(&cfg, N, &Script { stalls: stalls(), ..Default::default() }, &dir);
    let mut side = side_of(&dir);
    for e in &mut side.estimates {
        (e.taken_cycle, e.taken_mask) = (e.input_cycle, if e.input_cycle == NO_CYCLE { 0 } else { 1 });
    }
    let r = replay(&cfg, &Mem(Recorded::EstimatorSide(side))).unwrap();
    assert_eq!(r.missing, 0);
    assert!(r.estimates_differing > 0, "{r:?}");
    assert!(!r.differences().identical);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A lost actuator write is taken from the plant's truth of the cycle that applied it (its
/// cycle, flags, generation, τ_m and e as the actuator-writer wrote them): the replay stays
/// exact and nothing is missing.
#[test]
fn a_lost_actuator_write_is_taken_from_the_truth() {
    let dir = tmp("lost-actuator");
    let cfg = config(None, ClockMode::Realtime);
    let script = Script { stalls: stalls(), lose_actuator: vec![207, 220], ..Default::default() };
    let p = record(&cfg, N, &script, &dir);
    let side = side_of(&dir);
    for k in [207u64, 220] {
        let a = p.actuator[k as usize];
        assert!(a.tau_m_nm != 0.0, "a write that matters: {a:?}");
        let got = side.applied[&k];
        assert_eq!(
            (got.header.cycle, got.header.flags, got.header.generation, got.tau_m_nm.to_bits(), got.e_v.to_bits()),
            (k, a.header.flags, a.header.generation, a.tau_m_nm.to_bits(), a.e_v.to_bits())
        );
    }
    assert_eq!(side.applied.len() as u64, N, "every write, recorded or from the truth");
    // a recorded write is the recorded one, not the truth's copy (which lacks u_m, the diag…)
    assert_eq!(side.applied[&208], p.actuator[208]);
    let r = replay_of(&cfg, &dir);
    assert_eq!((r.fed, r.estimates_differing, r.missing, r.lost_estimates), (N - 5, 0, 0, 0), "{r:?}");
    assert!(r.differences().identical);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A lost estimate whose input was recorded is replayed from a stand-in (an ordinary cycle: its
/// own input, the previous cycle's applied command), counted in `lost_estimates` and not
/// compared; the estimates after it replay exactly, and nothing is reported missing.
#[test]
fn lost_estimates_are_replayed_from_stand_ins_and_not_compared() {
    let dir = tmp("lost-estimate");
    let cfg = config(None, ClockMode::Realtime);
    let script = Script { stalls: stalls(), lose_estimate: vec![205, 240, 241], ..Default::default() };
    let p = record(&cfg, N, &script, &dir);
    let side = side_of(&dir);
    assert_eq!(side.estimates.len(), p.estimates.len(), "a stand-in for each lost one");
    for e in &side.estimates {
        let produced = p.estimates.iter().find(|x| x.header.cycle == e.header.cycle).unwrap();
        if [205, 240, 241].contains(&e.header.cycle) {
            let k = e.header.cycle;
            assert_eq!(e.header.flags, LOST_ESTIMATE);
            assert_eq!((e.input_cycle, taken(e)), (k, vec![k]), "its own input");
            assert_eq!(marked_cycles(e.applied_cycle, e.applied_mask).collect::<Vec<_>>(), [k - 1]);
            // what the lost estimate really consumed
            assert_eq!((produced.input_cycle, taken(produced)), (k, vec![k]));
        } else {
            assert_eq!(e, produced);
        }
    }
    let r = replay_of(&cfg, &dir);
    assert_eq!(r.fed, N - 5, "the stand-ins are fed");
    assert_eq!((r.lost_estimates, r.estimates_differing, r.missing), (3, 0, 0), "{r:?}");
    // the commands computed from a lost estimate have no recorded estimate to compare with
    let cycles: Vec<u64> = r.compared.iter().map(|c| c.cycle).collect();
    let want: Vec<u64> = (1..N).filter(|k| ![205, 240, 241].contains(&p.commands[*k as usize].input_cycle)).collect();
    assert_eq!(cycles, want);
    assert!(r.differences().identical, "{:?}", r.differences());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A lost input that an estimate consumed is reported (`missing_inputs`), once per lost input;
/// a complete recording reports none (above). An estimate whose backlog lacks one differs.
#[test]
fn a_lost_input_is_reported_missing() {
    let dir = tmp("lost-input");
    let cfg = config(None, ClockMode::Realtime);
    // cycle 210's input was taken by the estimate of 211 (the stall), 245's by its own
    let script = Script { stalls: stalls(), lose_sensor: vec![210, 245], ..Default::default() };
    record(&cfg, N, &script, &dir);
    let r = replay_of(&cfg, &dir);
    // 210: taken by 211's estimate (lost from its backlog); 245: its own estimate's input, which
    // then runs on no input at all (a second count: its input_cycle is not what it ran with)
    assert_eq!(r.missing, 3, "{r:?}");
    assert_eq!(r.lost_estimates, 0);
    assert!(r.estimates_differing > 0 && !r.differences().identical);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A recording's messages read back field by field: each field of the sample (distinct values)
/// is the one parsed from its `run.mcap` message, NaN as null, and an estimate without the
/// replay fields (an older build's) is refused.
#[test]
fn messages_are_read_back_field_by_field() {
    let msg = |row: Row| -> serde_json::Value {
        let mut b = Vec::new();
        mcap_out::encode(&row, true, &mut b);
        serde_json::from_slice(&b).unwrap()
    };
    let header = |base: u64| CycleHeader {
        cycle: base + 1,
        release_ns: base + 2,
        generation: base as u32 + 3,
        flags: base as u32 + 4,
        stamps_ns: [base + 5, base + 6, base + 7, base + 8, base + 9, base + 10],
    };
    let s = SensorRegisters {
        header: header(100),
        sampled_ns: 11,
        motor_encoder_counts: -12,
        te_incremental_counts: 13,
        te_absolute_counts: -14,
        aux_counts: [15, -16, 17, -18],
        theta_m_rad: 0.125,
        tau_t_inc_nm: -1.5,
        tau_t_abs_nm: 2.25,
        aux_si: [0.5, -0.75, 1.75, 3.5],
    };
    assert_eq!(sensor_of(&msg(Row::Sensor(s))), s);
    let e = Estimate {
        header: header(200),
        theta_m_rad: 0.25,
        omega_m_rad_s: -2.5,
        tau_t_nm: 3.75,
        tau_f_hat_nm: -0.0625,
        theta_l_rad: 4.5,
        diag: [-5.25, 6.125, -7.5, 8.25],
        input_cycle: 21,
        taken_cycle: 22,
        taken_mask: 0b101,
        applied_cycle: 24,
        applied_mask: 0b11,
    };
    assert_eq!(estimate_of(&msg(Row::Estimate(e))), Some(e));
    for k in ["input_cycle", "taken_cycle", "taken_mask", "applied_cycle", "applied_mask"] {
        let mut v = msg(Row::Estimate(e));
        v.as_object_mut().unwrap().remove(k);
        assert_eq!(estimate_of(&v), None, "without {k}: an older build's");
    }
    let c = Command {
        header: header(300),
        tau_m_nm: 0.375,
        ref_rad: -9.5,
        u_m_nm: 10.25,
        tau_f_hat_nm: -11.125,
        tau_t_meas_nm: 12.5,
        e_v: -13.75,
        diag: [14.5, -15.25, 16.125, -17.5],
        mode: 31,
        est_flags: 32,
        input_cycle: 33,
    };
    assert_eq!(command_of(&msg(Row::Command(c))), c);
    assert_eq!(command_of(&msg(Row::Actuator(c))), c);
    let mut v = msg(Row::Command(c));
    v.as_object_mut().unwrap().remove("input_cycle");
    assert_eq!(command_of(&v).input_cycle, NO_CYCLE, "an older build's command");
    // NaN and ±inf are null in the file, NaN when read back
    let nan = SensorRegisters { theta_m_rad: f64::NAN, aux_si: [f64::INFINITY, 1.0, 2.0, 3.0], ..s };
    let back = sensor_of(&msg(Row::Sensor(nan)));
    assert!(back.theta_m_rad.is_nan() && back.aux_si[0].is_nan() && back.aux_si[1] == 1.0);
}

/// A recording held in memory.
struct Mem(Recorded);

impl Recording for Mem {
    fn source(&self) -> String {
        "memory".into()
    }
    fn read(&self) -> Result<Recorded, String> {
        Ok(self.0.clone())
    }
}

/// A simulated-clock run of the in-process runner (`duration_s`), in `dir`.
fn sim_run(file: Option<&str>, duration_s: f64, dir: &Path) -> LaunchConfig {
    let mut cfg = config(file, ClockMode::Sim);
    cfg.pipeline.duration_s = duration_s;
    let r = crate::run(&cfg, dir).unwrap();
    assert_eq!(r.cycles, (duration_s / (cfg.period_ns() as f64 * 1e-9)).round() as u64);
    cfg
}

/// A simulated run replays identically from either recording: run.mcap (the 300 cycles'
/// estimates and the one of the registers of cycle 300 the plant published last) and
/// inputs.csv (300 cycles, each the plant applied its own command); a changed observer gain
/// changes τ̂_f and the command, not the fused torque.
#[test]
fn a_simulated_run_replays_identically_from_either_recording() {
    let dir = tmp("sim");
    let cfg = sim_run(None, 0.15, &dir);
    let mcap = recording_of_run(&dir);
    assert_eq!(mcap.source(), dir.join("run.mcap").display().to_string());
    let r = replay(&cfg, mcap.as_ref()).unwrap();
    assert_eq!((r.fed, r.compared.len(), r.estimates_differing, r.missing, r.lost_estimates), (301, 301, 0, 0, 0));
    assert!(r.differences().identical);
    let csv = CsvRecording::of_run(&dir);
    assert_eq!(csv.source(), dir.join("inputs.csv").display().to_string());
    let rows = match csv.read().unwrap() {
        Recorded::PlantSide(rows) => rows,
        Recorded::EstimatorSide(_) => panic!("inputs.csv is the plant's side"),
    };
    assert_eq!(rows.len(), 300);
    let r = replay(&cfg, &csv).unwrap();
    assert_eq!((r.fed, r.compared.len()), (300, 300));
    assert_eq!(r.compared.iter().map(|c| c.cycle).collect::<Vec<_>>(), (0..300).collect::<Vec<_>>());
    for c in &r.compared {
        let row = &rows[c.cycle as usize];
        assert_eq!(c.recorded, [row.tau_f_hat_nm, row.tau_t_meas_nm, row.cmd_tau_m_nm]);
    }
    assert_eq!(r.differences(), Differences { identical: true, ..Default::default() });
    assert!(rows.iter().any(|r| r.tau_f_hat_nm != 0.0 && r.cmd_tau_m_nm != 0.0), "the observer ran");
    let mut gain = cfg.clone();
    gain.estimator.observer_gain_per_s *= 0.5;
    for rec in [mcap.as_ref(), &csv as &dyn Recording] {
        let d = replay(&gain, rec).unwrap().differences();
        assert!(!d.identical && d.max_abs[0] > 0.0 && d.max_abs[2] > 0.0, "{}: {d:?}", rec.source());
        assert!(d.rms[0] > 0.0 && d.rms[0] <= d.max_abs[0] && d.rms[2] > 0.0, "{d:?}");
        assert_eq!(d.max_abs[1], 0.0, "L does not touch the fused torque");
    }
    let r = replay(&gain, mcap.as_ref()).unwrap();
    assert!(r.estimates_differing > 0 && r.estimates_differing <= 301);
    // without run.mcap, inputs.csv
    std::fs::remove_file(dir.join("run.mcap")).unwrap();
    assert_eq!(recording_of_run(&dir).source(), csv.source());
    let _ = std::fs::remove_dir_all(&dir);
}

/// inputs.csv: a cycle in which the plant held an older command (a miss: not its own cycle's,
/// or flagged MISSED) is replayed, not compared; a held command is drained once.
#[test]
fn inputs_csv_compares_only_the_cycles_whose_own_command_was_applied() {
    let dir = tmp("csv-miss");
    let cfg = sim_run(None, 0.15, &dir);
    let Recorded::PlantSide(mut rows) = CsvRecording::of_run(&dir).read().unwrap() else { panic!() };
    rows[250].flags |= flags::MISSED;
    rows[260].cmd_cycle = 259;
    let r = replay(&cfg, &Mem(Recorded::PlantSide(rows.clone()))).unwrap();
    assert_eq!(r.fed, 300);
    let cycles: Vec<u64> = r.compared.iter().map(|c| c.cycle).collect();
    assert_eq!(cycles, (0..300).filter(|k| *k != 250 && *k != 260).collect::<Vec<_>>());
    // a command held for a cycle (cycle 271 applied 270's again): the estimator drains it once,
    // as in a run without the miss, so the replay is still exact before the held cycle
    let mut held = rows.clone();
    let r0 = replay(&cfg, &Mem(Recorded::PlantSide(held.clone()))).unwrap();
    held[271].cmd_cycle = 270;
    (held[271].cmd_tau_m_nm, held[271].cmd_flags) = (held[270].cmd_tau_m_nm, held[270].cmd_flags);
    let r1 = replay(&cfg, &Mem(Recorded::PlantSide(held))).unwrap();
    let at = |r: &Replayed, k: u64| r.compared.iter().find(|c| c.cycle == k).copied();
    assert_eq!(at(&r1, 271), None, "not its own command");
    for k in 0..=271 {
        assert_eq!(at(&r0, k).map(|c| c.replayed), at(&r1, k).map(|c| c.replayed).or(at(&r0, k).map(|c| c.replayed)));
    }
    // the cycle after it had not drained 271's own command: it differs from the exact replay
    assert_ne!(at(&r0, 273).unwrap().replayed[0].to_bits(), at(&r1, 273).unwrap().replayed[0].to_bits());
    // an invalid held command (no VALID bit) is not drained at all
    let mut invalid = rows.clone();
    invalid[280].cmd_flags &= !flags::VALID;
    let r2 = replay(&cfg, &Mem(Recorded::PlantSide(invalid))).unwrap();
    assert_ne!(at(&r0, 282).unwrap().replayed[0].to_bits(), at(&r2, 282).unwrap().replayed[0].to_bits());
    assert_eq!(at(&r0, 280).unwrap().replayed, at(&r2, 280).unwrap().replayed);
    // nothing to replay
    assert!(matches!(replay(&cfg, &Mem(Recorded::PlantSide(Vec::new()))), Err(ReplayError::Empty)));
    assert!(matches!(replay(&cfg, &Mem(Recorded::EstimatorSide(Default::default()))), Err(ReplayError::Empty)));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `differences`: the largest absolute and the RMS difference per quantity over the compared
/// cycles (two NaN are no difference), identical only when every compared value is the same
/// bits and no estimate differed or input was missing.
#[test]
fn differences_are_max_abs_and_rms_per_quantity() {
    let cc = |cycle, recorded, replayed| ComparedCycle { cycle, recorded, replayed };
    let r = Replayed {
        compared: vec![
            cc(0, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]),
            cc(1, [1.0, f64::NAN, 3.0], [0.5, f64::NAN, 6.0]),
            cc(2, [1.0, 2.0, 3.0], [2.0, 2.0, 7.0]),
        ],
        ..Default::default()
    };
    let d = r.differences();
    assert!(!d.identical);
    assert_eq!(d.max_abs, [1.0, 0.0, 4.0]);
    let rms = |sq: f64| (sq / 3.0).sqrt();
    assert_eq!(d.rms, [rms(0.25 + 1.0), 0.0, rms(9.0 + 16.0)]);
    // NaN against NaN: no difference, and the same bits (the recording's null)
    let same = Replayed { compared: vec![cc(5, [f64::NAN, 1.0, -0.0], [f64::NAN, 1.0, -0.0])], ..Default::default() };
    assert_eq!(same.differences(), Differences { identical: true, ..Default::default() });
    // NaN against a number: a difference of unknown size (not identical, RMS NaN)
    let unknown = Replayed { compared: vec![cc(5, [f64::NAN, 1.0, 2.0], [0.5, 1.0, 2.0])], ..Default::default() };
    let d = unknown.differences();
    assert!(!d.identical && d.rms[0].is_nan() && d.rms[1] == 0.0, "{d:?}");
    // -0.0 against 0.0: no difference in value, not the same bits
    let signed = Replayed { compared: vec![cc(5, [0.0, 1.0, 2.0], [-0.0, 1.0, 2.0])], ..Default::default() };
    assert_eq!(signed.differences(), Differences { identical: false, ..Default::default() });
    for (differing, missing) in [(1, 0), (0, 1)] {
        let r = Replayed { estimates_differing: differing, missing, ..same.clone() };
        assert!(!r.differences().identical, "{differing} differing, {missing} missing");
    }
    assert_eq!(Replayed::default().differences(), Differences { identical: true, ..Default::default() });
}

/// The controller pass follows the recorded commands: one naming an estimate the replay does
/// not have (another generation's) is counted missing and ends the comparison there, since the
/// controller's state is not the recorded one's from then on. Estimates of another generation
/// in the recording are not replayed.
#[test]
fn a_command_of_an_estimate_not_replayed_ends_the_comparison() {
    let dir = tmp("other-generation");
    let cfg = config(None, ClockMode::Realtime);
    let p = record(&cfg, N, &Script { stalls: stalls(), ..Default::default() }, &dir);
    let mut side = side_of(&dir);
    side.commands[250].input_cycle = N + 7;
    let r = replay(&cfg, &Mem(Recorded::EstimatorSide(side.clone()))).unwrap();
    assert_eq!((r.missing, r.estimates_differing, r.fed), (1, 0, N - 5));
    assert_eq!(r.compared.iter().map(|c| c.cycle).collect::<Vec<_>>(), (1..250).collect::<Vec<_>>());
    // another generation's estimates in run.mcap (a hot-swap's candidate): ignored
    let dir2 = tmp("two-generations");
    let path = dir2.join("run.mcap");
    std::fs::copy(dir.join("run.mcap"), &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut m = McapOut::create(&path, false);
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        let v: serde_json::Value = serde_json::from_slice(&msg.data).unwrap();
        match msg.channel.topic.as_str() {
            "/backdrive/joint/sensor" => m.record(Row::Sensor(sensor_of(&v))),
            "/backdrive/joint/estimate" => {
                let e = estimate_of(&v).unwrap();
                m.record(Row::Estimate(e));
                let mut other = Estimate { tau_f_hat_nm: 99.0, theta_m_rad: -99.0, ..e };
                other.header.generation += 1;
                m.record(Row::Estimate(other));
            }
            "/backdrive/joint/command" => m.record(Row::Command(command_of(&v))),
            "/backdrive/plant/actuator" => m.record(Row::Actuator(command_of(&v))),
            _ => {}
        }
    }
    m.finish();
    let side2 = side_of(&dir2);
    assert_eq!(side2.estimates, p.estimates, "the first generation's only");
    let r = replay_of(&cfg, &dir2);
    assert_eq!((r.missing, r.estimates_differing, r.compared.len() as u64), (0, 0, N - 1));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
}

/// `replay --bin`'s comparison: the candidate's estimates by cycle against the recorded ones,
/// then this build's controller on them. The recorded estimates themselves are identical; a
/// changed one differs; a cycle the candidate did not produce is missing; a stand-in for a lost
/// estimate is counted and not compared.
#[test]
fn a_candidates_estimates_are_compared_with_the_recorded_ones() {
    let dir = tmp("candidate");
    let cfg = config(None, ClockMode::Realtime);
    record(&cfg, N, &Script { stalls: stalls(), lose_estimate: vec![240], ..Default::default() }, &dir);
    let side = side_of(&dir);
    let own: BTreeMap<u64, Estimate> = replay_side_estimates(&cfg, &side);
    let r = replay_candidate(&cfg, &side, &own).unwrap();
    assert_eq!((r.fed, r.estimates_differing, r.missing, r.lost_estimates), (N - 5, 0, 0, 1), "{r:?}");
    let cycles: Vec<u64> = r.compared.iter().map(|c| c.cycle).collect();
    assert_eq!(cycles, (1..N).filter(|k| side.commands[*k as usize].input_cycle != 240).collect::<Vec<_>>());
    assert!(r.differences().identical);
    let mut changed = own.clone();
    changed.get_mut(&260).unwrap().tau_f_hat_nm += 1e-9;
    let r = replay_candidate(&cfg, &side, &changed).unwrap();
    assert_eq!((r.estimates_differing, r.missing), (1, 0));
    let c = r.compared.iter().find(|c| c.cycle == 260).unwrap();
    let e260 = side.estimates.iter().find(|e| e.header.cycle == 260).unwrap();
    assert_eq!((c.recorded[0], c.replayed[0]), (e260.tau_f_hat_nm, own[&260].tau_f_hat_nm + 1e-9));
    let mut flagged = own.clone();
    flagged.get_mut(&261).unwrap().header.flags |= flags::STALE_INPUT;
    assert_eq!(replay_candidate(&cfg, &side, &flagged).unwrap().estimates_differing, 1, "a flag differs");
    let mut fewer = own.clone();
    fewer.remove(&270);
    let r = replay_candidate(&cfg, &side, &fewer).unwrap();
    assert_eq!((r.fed, r.missing), (N - 6, 2), "cycle 270's estimate, and the command that names it");
    assert_eq!(r.compared.last().unwrap().cycle, 269);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The estimates this build's estimator makes of a recording (what a candidate of the same
/// build returns), by cycle.
fn replay_side_estimates(cfg: &LaunchConfig, side: &EstimatorSide) -> BTreeMap<u64, Estimate> {
    let est = estimator::stage_of(
        cfg,
        estimator::JointAEstimator::from_config(cfg).unwrap(),
        backdrive_rt::child::FIRST_GENERATION,
        false,
    );
    let mut est = LockStep::new(est);
    let mut out = BTreeMap::new();
    for r in &side.estimates {
        for c in marked_cycles(r.applied_cycle, r.applied_mask) {
            est.stage.on_applied_command(&side.applied[&c]);
        }
        for c in marked_cycles(r.taken_cycle, r.taken_mask) {
            est.input.push(side.sensor[&c]);
        }
        let input = est.stage.take_input(&est.input, Some(r.header.cycle));
        let fresh = input.is_some_and(|s| s.header.cycle == r.header.cycle);
        let mut e = est.stage.cycle(r.header.cycle, input.as_ref(), fresh, &mut est.counters);
        e.header.cycle = r.header.cycle;
        out.insert(r.header.cycle, e);
    }
    out
}

/// Joint B (voltage-driven): the compared command is e (V), the recorded one and the replayed;
/// a real-time run with a backlog replays bit for bit, a simulated one from either recording.
#[test]
fn joint_b_compares_the_voltage() {
    let dir = tmp("joint-b");
    let cfg = config(Some("configs/joint-b.toml"), ClockMode::Realtime);
    let p = record(&cfg, N, &Script { stalls: stalls(), lose_actuator: vec![215], ..Default::default() }, &dir);
    assert!(p.commands.iter().any(|c| c.e_v != 0.0) && p.sensor.iter().all(|s| s.aux_counts[0] != 0));
    assert_eq!(side_of(&dir).sensor.values().copied().collect::<Vec<_>>(), p.sensor);
    let r = replay_of(&cfg, &dir);
    assert_eq!((r.fed, r.compared.len() as u64, r.estimates_differing, r.missing), (N - 5, N - 1, 0, 0));
    for c in &r.compared {
        assert_eq!(c.recorded[2].to_bits(), p.commands[c.cycle as usize].e_v.to_bits(), "e, not τ_m");
    }
    assert!(r.differences().identical);
    let sim = tmp("joint-b-sim");
    let scfg = sim_run(Some("configs/joint-b.toml"), 0.05, &sim);
    let Recorded::PlantSide(rows) = CsvRecording::of_run(&sim).read().unwrap() else { panic!() };
    for rec in [McapRecording::of_run(&sim).source(), CsvRecording::of_run(&sim).source()] {
        let rec: Box<dyn Recording> = if rec.ends_with("run.mcap") {
            Box::new(McapRecording::of_run(&sim))
        } else {
            Box::new(CsvRecording::of_run(&sim))
        };
        let r = replay(&scfg, rec.as_ref()).unwrap();
        assert!(r.differences().identical && r.compared.len() >= 100, "{}", rec.source());
    }
    let r = replay(&scfg, &CsvRecording::of_run(&sim)).unwrap();
    for c in &r.compared {
        assert_eq!(c.recorded[2].to_bits(), rows[c.cycle as usize].cmd_e_v.to_bits());
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&sim);
}

/// A stand-in is made only for a cycle whose input no recorded estimate consumed, from that
/// cycle on: an estimate that ran on no input (its input came late) and the lost estimate after
/// it (which took both) give one stand-in, of the lost cycle, taking its own input only. A
/// stand-in drains the previous cycle's applied command only when the recording has it: with
/// that actuator write and its truth both lost, it drains none (nothing reported missing).
#[test]
fn stand_ins_are_made_for_unconsumed_inputs_only_and_drain_what_was_recorded() {
    let dir = tmp("stand-ins");
    let cfg = config(None, ClockMode::Realtime);
    let script = Script {
        late: vec![250],
        lose_estimate: vec![251, 271],
        lose_actuator: vec![270],
        lose_truth: vec![270],
        ..Default::default()
    };
    let p = record(&cfg, N, &script, &dir);
    let by_cycle = |k: u64| p.estimates.iter().find(|e| e.header.cycle == k).unwrap();
    assert_eq!((by_cycle(250).input_cycle, taken(by_cycle(250))), (NO_CYCLE, vec![]), "250 ran on no input");
    assert_eq!(taken(by_cycle(251)), [250, 251], "251 took both");
    let side = side_of(&dir);
    let stand_ins: Vec<u64> =
        side.estimates.iter().filter(|e| e.header.flags == LOST_ESTIMATE).map(|e| e.header.cycle).collect();
    assert_eq!(stand_ins, [251, 271]);
    let s251 = side.estimates.iter().find(|e| e.header.cycle == 251).unwrap();
    assert_eq!(taken(s251), [251], "an ordinary cycle: its own input");
    let s271 = side.estimates.iter().find(|e| e.header.cycle == 271).unwrap();
    assert_eq!((s271.applied_cycle, s271.applied_mask), (NO_CYCLE, 0), "270's write is not in the recording");
    assert!(!side.applied.contains_key(&270));
    let r = replay_of(&cfg, &dir);
    assert_eq!((r.lost_estimates, r.missing), (2, 0), "{r:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// An actuator write the recorder lost is taken from the truth only when the truth says the
/// plant held a valid command (`cmd_flags` VALID): a truth without it gives none, and the
/// estimate that drained that write reports it missing.
#[test]
fn a_truth_without_a_valid_command_stands_in_for_no_write() {
    let dir = tmp("invalid-truth");
    let cfg = config(None, ClockMode::Realtime);
    let p = record(&cfg, N, &Script { lose_actuator: vec![260], ..Default::default() }, &dir);
    // the same recording, the truth of cycle 260 saying no valid command
    let path = dir.join("run.mcap");
    let mut m = McapOut::create(&path, false);
    for k in 0..N as usize {
        m.record(Row::Sensor(p.sensor[k]));
        m.record(Row::Estimate(p.estimates[k]));
        m.record(Row::Command(p.commands[k]));
        if k != 260 {
            m.record(Row::Actuator(p.actuator[k]));
        }
        let mut t = p.truth[k];
        if k == 260 {
            assert_eq!(t.cmd_cycle, 260);
            t.cmd_flags &= !flags::VALID;
        }
        m.record(Row::Truth(t));
    }
    m.finish();
    let side = side_of(&dir);
    assert!(!side.applied.contains_key(&260));
    let r = replay_of(&cfg, &dir);
    assert_eq!(r.missing, 1, "estimate 261 drained 260's write: {r:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The stand-ins' flag is no flag an estimator sets, so a recorded estimate is never taken for
/// one.
#[test]
fn the_stand_in_flag_is_no_estimators_flag() {
    assert_ne!(LOST_ESTIMATE, 0);
    let all = (0..31).map(|i| 1u32 << i).fold(0, |a, b| a | b);
    assert_eq!(LOST_ESTIMATE & all, 0, "bit 31 only");
    for f in [flags::VALID, flags::STALE_INPUT, flags::INPUT_GAP, flags::ANY_FAULT, flags::AWAITING_SNAPSHOT] {
        assert_eq!(LOST_ESTIMATE & f, 0);
    }
}
