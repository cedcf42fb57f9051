//! `backdrive replay RUN [--set key=value …] [--tolerance X] [--bin PATH]`: a recorded run's
//! estimator inputs through the current build's estimator (in process), or with `--bin`
//! another build's estimator as a process on the simulated clock (fed the recording through
//! iceoryx2; a build of another sample layout is refused with the rebuild message), then this
//! build's controller on the replayed estimates; compares τ̂_f, the fused joint torque and the command with the
//! recording and writes `RUN/replay/<UTC time>.json` and a PNG of recorded against replayed
//! command. Exit 0: completed (within the tolerance); 1: the commands leave `--tolerance`;
//! 2: bad arguments (no run folder, a bad `--set`, an unreadable recording).

use backdrive_runner::replay::{self, QUANTITIES};
use std::path::{Path, PathBuf};

/// The command difference (Nm or V) `backdrive replay` accepts when no `--tolerance` is given.
pub const DEFAULT_TOLERANCE: f64 = 1e-3;

/// Why a replay could not run (exit 2).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{run}: not a run folder (no launch.toml): {source}")]
    NoRun { run: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Config(#[from] backdrive_config::ConfigError),
    #[error("--tolerance {0}: must be a finite number ≥ 0")]
    Tolerance(f64),
    #[error("replay of {run}: {source}")]
    Replay { run: PathBuf, source: replay::ReplayError },
    #[error("{path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    /// The recorded run's own `launch.toml` sets a test hook the replay would run (a user's
    /// `--set` never reaches one: that is a [`ReplayError::Config`]).
    #[error(
        "{run}: its launch.toml sets the test hook estimator.inject_fault = {fault:?}, which a replay does not \
         run (it would end the replay, not a stage)"
    )]
    TestHook { run: PathBuf, fault: backdrive_config::InjectFault },
    /// `--bin`: the binary is refused, it refused to start (another sample layout: the
    /// rebuild message), or it stopped answering.
    #[error("{0}")]
    Bin(String),
}

/// The outcome written to `RUN/replay/<UTC time>.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ReplayReport {
    pub run: String,
    pub set: Vec<String>,
    /// The recording replayed: `RUN/run.mcap` (the estimator's side, the default) or
    /// `RUN/inputs.csv` (the plant's side, the fallback).
    pub recording: String,
    /// run.mcap: replayed estimates differing from the recorded ones in any value or flag, and
    /// inputs the recording lacks (a replay over them cannot be exact).
    pub estimates_differing: u64,
    pub missing_inputs: u64,
    /// run.mcap: estimates the recorder lost (a starved real-time recorder), replayed as an
    /// ordinary cycle from the recorded input and applied command, and not compared.
    pub lost_estimates: u64,
    /// Every compared value is bit-for-bit the recorded one.
    pub identical: bool,
    /// Cycles fed through the estimator, and those compared (the plant applied their own
    /// command).
    pub cycles: u64,
    pub compared_cycles: u64,
    pub max_abs_tau_f_hat_nm: f64,
    pub rms_tau_f_hat_nm: f64,
    pub max_abs_tau_t_nm: f64,
    pub rms_tau_t_nm: f64,
    /// The command: τ_m (Nm), or e (V) for a voltage-driven joint.
    pub max_abs_command: f64,
    pub rms_command: f64,
    pub tolerance: f64,
    pub within_tolerance: bool,
    /// The first compared cycle that differs (None: identical).
    pub first_difference_cycle: Option<u64>,
    pub png: String,
}

/// Runs the replay; returns the report and the exit code (0 or 1).
pub fn run(
    run: &Path,
    sets: &[String],
    tolerance: Option<f64>,
    bin: Option<&Path>,
) -> Result<(ReplayReport, i32), ReplayError> {
    let tolerance = tolerance.unwrap_or(DEFAULT_TOLERANCE);
    if !(tolerance.is_finite() && tolerance >= 0.0) {
        return Err(ReplayError::Tolerance(tolerance));
    }
    let cfg_path = run.join("launch.toml");
    let text = backdrive_config::read_regular(&cfg_path)
        .map_err(|source| ReplayError::NoRun { run: run.to_path_buf(), source })?;
    // A user's --set: never a test hook (backdrive_config::keys).
    let cfg = backdrive_config::with_overrides(
        &text,
        sets,
        &cfg_path.display().to_string(),
        backdrive_config::SetOrigin::User,
    )?;
    if cfg.estimator.inject_fault != backdrive_config::InjectFault::None {
        return Err(ReplayError::TestHook { run: run.to_path_buf(), fault: cfg.estimator.inject_fault });
    }
    let recording = replay::recording_of_run(run);
    let rep = match bin {
        None => replay::replay(&cfg, recording.as_ref()),
        Some(bin) => {
            let side = match recording.read() {
                Ok(replay::Recorded::EstimatorSide(side)) => side,
                Ok(replay::Recorded::PlantSide(_)) => {
                    return Err(ReplayError::Bin(format!(
                        "--bin {}: needs the run's run.mcap (the estimator's side of the recording)",
                        bin.display()
                    )))
                }
                Err(e) => {
                    return Err(ReplayError::Replay {
                        run: run.to_path_buf(),
                        source: replay::ReplayError::Recording(e),
                    })
                }
            };
            let estimates = candidate_estimates(run, &cfg, &side, bin)?;
            replay::replay_candidate(&cfg, &side, &estimates)
        }
    }
    .map_err(|source| ReplayError::Replay { run: run.to_path_buf(), source })?;
    let d = rep.differences();
    let dir = run.join("replay");
    std::fs::create_dir_all(&dir).map_err(|source| ReplayError::Write { path: dir.clone(), source })?;
    let stamp = crate::runfolder::utc_stamp();
    let png = dir.join(format!("{stamp}.png"));
    let xs: Vec<f64> = rep.compared.iter().map(|c| c.cycle as f64 * cfg.period_ns() as f64 * 1e-9).collect();
    let fig = crate::plot::Figure::single(
        crate::plot::Panel::new(
            format!("replay of {}: command", run.display()),
            "t (s)",
            if cfg.plant.model == backdrive_config::PlantModel::JointB { "e (V)" } else { "τ_m (Nm)" },
            vec![
                crate::plot::Series::line("recorded", xs.clone(), rep.compared.iter().map(|c| c.recorded[2]).collect()),
                crate::plot::Series::dashed("replayed", xs, rep.compared.iter().map(|c| c.replayed[2]).collect()),
            ],
        ),
        (1000, 500),
    );
    if let Err(e) = crate::plot::render_png(&fig, &png) {
        backdrive_rt::elogln!("backdrive: plot {}: {e}", png.display());
    }
    let within = d.max_abs[2] <= tolerance;
    let report = ReplayReport {
        run: run.display().to_string(),
        set: sets.to_vec(),
        recording: recording.source(),
        estimates_differing: rep.estimates_differing,
        missing_inputs: rep.missing,
        lost_estimates: rep.lost_estimates,
        identical: d.identical,
        cycles: rep.fed,
        compared_cycles: rep.compared.len() as u64,
        max_abs_tau_f_hat_nm: d.max_abs[0],
        rms_tau_f_hat_nm: d.rms[0],
        max_abs_tau_t_nm: d.max_abs[1],
        rms_tau_t_nm: d.rms[1],
        max_abs_command: d.max_abs[2],
        rms_command: d.rms[2],
        tolerance,
        within_tolerance: within,
        first_difference_cycle: rep
            .compared
            .iter()
            .find(|c| (0..3).any(|i| c.recorded[i].to_bits() != c.replayed[i].to_bits()))
            .map(|c| c.cycle),
        png: png.display().to_string(),
    };
    debug_assert_eq!(QUANTITIES.len(), 3);
    // Per cycle, for finding where a replay departs from the recording.
    let csv = dir.join(format!("{stamp}.csv"));
    let mut rows = String::from("cycle,recorded_tau_f_hat_nm,replayed_tau_f_hat_nm,recorded_tau_t_nm,replayed_tau_t_nm,recorded_command,replayed_command\n");
    for c in &rep.compared {
        use std::fmt::Write as _;
        let (a, b) = (c.recorded, c.replayed);
        let _ = writeln!(rows, "{},{},{},{},{},{},{}", c.cycle, a[0], b[0], a[1], b[1], a[2], b[2]);
    }
    // Atomic (a temporary file, then a rename): a replay stopped by a signal, or a full disk,
    // leaves no half-written result that reads as a complete one.
    backdrive_rt::fsio::write_atomic(&csv, rows.as_bytes())
        .map_err(|source| ReplayError::Write { path: csv.clone(), source })?;
    let json = dir.join(format!("{stamp}.json"));
    let text = serde_json::to_string_pretty(&report).unwrap_or_default();
    backdrive_rt::fsio::write_atomic(&json, text.as_bytes())
        .map_err(|source| ReplayError::Write { path: json.clone(), source })?;
    backdrive_rt::outln!("{text}");
    backdrive_rt::outln!(
        "replay: {} ({} cycles, {} compared), max |Δ command| {} (tolerance {tolerance}); {}",
        if d.identical { "identical" } else { "different" },
        report.cycles,
        report.compared_cycles,
        d.max_abs[2],
        json.display()
    );
    Ok((report, if within { crate::exit::OK } else { crate::exit::PIPELINE_FAILED }))
}

/// `--bin`: runs `bin` (another build's `backdrive` or estimator binary) as the estimator
/// process of a simulated-clock pipeline of its own (a run folder under `RUN/replay/`, its own
/// iceoryx2 domain), in which this process plays the sensor-reader and the actuator-writer: for
/// every recorded estimate it publishes the applied commands and the inputs that estimate
/// consumed, and takes the candidate's estimates. The topics are created here first, with this
/// build's sample types: a binary whose sample layout differs cannot open them and exits with
/// the rebuild message, which is the refusal.
fn candidate_estimates(
    run: &Path,
    cfg: &backdrive_config::LaunchConfig,
    side: &replay::EstimatorSide,
    bin: &Path,
) -> Result<std::collections::BTreeMap<u64, backdrive_types::Estimate>, ReplayError> {
    use backdrive_rt::ipc::{Ipc, Pub, Qos, Sub};
    use backdrive_types::{marked_cycles, topic, Command, Estimate, SensorRegisters};
    use std::io::{BufRead, Write};
    use std::process::Stdio;
    let exe = crate::hotswap::check_bin(bin).map_err(|e| ReplayError::Bin(e.to_string()))?;
    let mut sim = cfg.clone();
    sim.pipeline.clock = backdrive_config::ClockMode::Sim;
    let root = Path::new(&sim.pipeline.ipc_root);
    crate::runfolder::prepare_ipc_root(root).map_err(|e| ReplayError::Bin(e.to_string()))?;
    let out = run.join("replay");
    let folder = crate::runfolder::RunFolder::create(&sim, &out)
        .map_err(|source| ReplayError::Write { path: out.clone(), source })?;
    let bin_err = |what: &str| ReplayError::Bin(format!("--bin {}: {what}", bin.display()));
    let result = (|| {
        let ipc = Ipc::with_transport("replay", &folder.iceoryx2_toml, sim.event_transport())
            .map_err(|e| bin_err(&e.to_string()))?;
        let mut sensor: Pub<SensorRegisters> =
            ipc.publisher(topic::SENSOR, Qos::Control).map_err(|e| bin_err(&e.to_string()))?;
        let mut applied: Pub<Command> =
            ipc.publisher(topic::ACTUATOR, Qos::Control).map_err(|e| bin_err(&e.to_string()))?;
        let mut estimates: Sub<Estimate> =
            ipc.subscriber(topic::ESTIMATE, Qos::Control).map_err(|e| bin_err(&e.to_string()))?;
        let mut child = std::process::Command::new(&exe)
            .args(["stage", "estimator", "--run-dir"])
            .arg(&folder.dir)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| bin_err(&format!("cannot start it: {e}")))?;
        let stderr = child.stderr.take().map(|e| {
            std::thread::spawn(move || {
                let mut t = String::new();
                let _ = std::io::Read::read_to_string(&mut { e }, &mut t);
                t
            })
        });
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        if let Some(o) = child.stdout.take() {
            std::thread::spawn(move || {
                for line in std::io::BufReader::new(o).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        let stop = |child: &mut std::process::Child| {
            // SAFETY: a signal to our own child, by its pid
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let until = std::time::Instant::now() + std::time::Duration::from_secs(3);
            while std::time::Instant::now() < until {
                if let Ok(Some(_)) = child.try_wait() {
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            let _ = child.kill();
            let _ = child.wait();
        };
        // READY, or FAIL with its reason (another layout: the rebuild message), or an exit
        let ready = loop {
            match rx.recv_timeout(std::time::Duration::from_secs(30)) {
                Ok(l) if l.starts_with(backdrive_rt::child::READY) => break Ok(()),
                Ok(l) if l.starts_with(backdrive_rt::child::FAIL) => {
                    break Err(l[backdrive_rt::child::FAIL.len()..].trim().to_string());
                }
                Ok(_) => continue,
                Err(_) => {
                    let _ = child.wait();
                    let why = stderr.map(|t| t.join().unwrap_or_default()).unwrap_or_default();
                    break Err(format!("exited before it was ready: {}", why.trim()));
                }
            }
        };
        if let Err(why) = ready {
            stop(&mut child);
            return Err(bin_err(&format!("refused: {why}")));
        }
        sensor.update_connections();
        applied.update_connections();
        estimates.update_connections();
        if let Some(i) = child.stdin.as_mut() {
            let _ = writeln!(i, "start 0");
            let _ = i.flush();
        }
        let mut got = std::collections::BTreeMap::new();
        let mut failure = None;
        for r in &side.estimates {
            for c in marked_cycles(r.applied_cycle, r.applied_mask) {
                if let Some(cmd) = side.applied.get(&c) {
                    applied.publish(cmd);
                }
            }
            // on the simulated clock the candidate computes one cycle per new input, in order
            let mut expect = 0;
            for c in marked_cycles(r.taken_cycle, r.taken_mask) {
                if let Some(s) = side.sensor.get(&c) {
                    sensor.publish(s);
                    expect += 1;
                }
            }
            let until = std::time::Instant::now() + std::time::Duration::from_secs(5);
            let mut n = 0;
            while n < expect {
                while let Some(e) = estimates.next() {
                    got.insert(e.header.cycle, e);
                    n += 1;
                }
                if n >= expect {
                    break;
                }
                if std::time::Instant::now() > until {
                    failure = Some(format!("no estimate of cycle {} within 5 s", r.header.cycle));
                    break;
                }
                estimates.wait(std::time::Duration::from_millis(10));
            }
            if failure.is_some() {
                break;
            }
        }
        stop(&mut child);
        match failure {
            Some(f) => Err(bin_err(&f)),
            None => Ok(got),
        }
    })();
    folder.remove_ipc();
    result
}
