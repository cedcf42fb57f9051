//! `backdrive replay`: a recorded run's estimator inputs through this build's estimator and
//! the controller on the replayed estimates; `swap --preflight` refuses on a bad replay.

use backdrive_e2e::*;
use std::path::Path;
use std::process::Command;

fn replay(run: &Path, args: &[&str]) -> (std::process::Output, Option<serde_json::Value>) {
    let o = Command::new(backdrive()).current_dir(root()).arg("replay").arg(run).args(args).output().unwrap();
    let json = std::fs::read_dir(run.join("replay"))
        .ok()
        .and_then(|d| {
            let mut v: Vec<_> =
                d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "json")).collect();
            v.sort();
            v.pop()
        })
        .map(|p| serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap());
    (o, json)
}

fn f(j: &serde_json::Value, key: &str) -> f64 {
    j[key].as_f64().unwrap_or_else(|| panic!("{key} in {j}"))
}

/// A simulated run (the multi-process reference, and the in-process runner) replays bit for
/// bit: every τ̂_f, fused torque and command is the recorded one. With a changed observer gain
/// L the replay differs (τ̂_f first, then the command), and the exit code follows --tolerance.
#[test]
fn a_simulated_run_replays_identically_and_a_changed_gain_differs() {
    let _slot = sim_slot();
    let (dir, cfg, _) = fresh_run("replay-sim", "");
    for (i, args) in [&["--sim"][..], &["--sim", "--in-process"][..]].iter().enumerate() {
        let out = dir.join(format!("out{i}"));
        let mut a = args.to_vec();
        a.extend(["--duration", "0.5"]);
        let (o, run) = launch(&cfg, &out, &a);
        exited_with(&o, 0);
        let run = run.unwrap();
        let (o, j) = replay(&run, &[]);
        exited_with(&o, 0);
        let j = j.expect("replay json");
        assert_eq!(j["identical"], true, "{j}");
        assert!(j["recording"].as_str().unwrap().ends_with("run.mcap"), "run.mcap is the default: {j}");
        // every estimate of the plant's 1000 cycles, and the one the stages computed from the
        // registers of cycle 1000 the plant published before it stopped
        assert_eq!(j["cycles"], 1001, "{j}");
        assert_eq!(j["compared_cycles"], 1001, "{j}");
        assert_eq!((j["estimates_differing"].as_u64(), j["missing_inputs"].as_u64()), (Some(0), Some(0)), "{j}");
        for k in ["max_abs_tau_f_hat_nm", "max_abs_tau_t_nm", "max_abs_command", "rms_command"] {
            assert_eq!(f(&j, k), 0.0, "{k}: {j}");
        }
        assert!(Path::new(j["png"].as_str().unwrap()).exists(), "{j}");
        let (o, j) = replay(&run, &["--set", "estimator.observer_gain_per_s=60", "--tolerance", "10"]);
        exited_with(&o, 0);
        let j = j.unwrap();
        assert_eq!(j["identical"], false, "{j}");
        assert!(f(&j, "max_abs_tau_f_hat_nm") > 0.0 && f(&j, "rms_tau_f_hat_nm") > 0.0, "{j}");
        assert!(f(&j, "max_abs_command") > 0.0, "{j}");
        assert_eq!(f(&j, "max_abs_tau_t_nm"), 0.0, "L does not touch the fused torque: {j}");
        let (o, _) = replay(&run, &["--set", "estimator.observer_gain_per_s=60", "--tolerance", "0"]);
        exited_with(&o, 1);
        // swap --preflight refuses before looking for a launcher (none runs here: it would be 3).
        let o = Command::new(backdrive())
            .current_dir(root())
            .args(["swap", "estimator", "--set", "estimator.observer_gain_per_s=60", "--tolerance", "0", "--preflight"])
            .arg(&run)
            .output()
            .unwrap();
        let t = exited_with(&o, 1);
        assert!(t.contains("refused by the preflight"), "{t}");
        // without run.mcap: the plant's side, inputs.csv, replays identically too
        std::fs::remove_file(run.join("run.mcap")).unwrap();
        let (o, j) = replay(&run, &[]);
        exited_with(&o, 0);
        let j = j.unwrap();
        assert!(j["recording"].as_str().unwrap().ends_with("inputs.csv"), "the fallback: {j}");
        assert_eq!(
            (&j["identical"], &j["cycles"], &j["compared_cycles"]),
            (&true.into(), &1000.into(), &1000.into()),
            "{j}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad arguments are exit 2: no run folder, a key a swap may not change, a negative tolerance.
#[test]
fn bad_replay_arguments_exit_2() {
    let _slot = sim_slot();
    let dir = tmpdir("replay-bad");
    let (o, _) = replay(&dir.join("nope"), &[]);
    assert!(exited_with(&o, 2).contains("not a run folder"));
    let (dir2, cfg, out) = fresh_run("replay-bad-run", "");
    let (o, run) = launch(&cfg, &out, &["--sim", "--in-process", "--duration", "0.05"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let (o, _) = replay(&run, &["--set", "controller.kp_nm_per_rad=1"]);
    assert!(exited_with(&o, 2).contains("controller.kp_nm_per_rad"));
    let (o, _) = replay(&run, &["--tolerance=-1"]);
    assert!(exited_with(&o, 2).contains("--tolerance"));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
}

/// SIGCONT (Linux), to let a stopped stage go on.
const SIGCONT: i32 = 18;

/// What a run's `run.mcap` says the replay must find, from the recorded data alone (the first
/// estimator generation): the estimates that folded in a backlog (took more than one input from
/// their queue); the inputs and applied commands recorded estimates consumed that the recording
/// lacks (an applied command is also in the plant's truth of the cycle that applied it), and
/// those whose own input is absent (`missing_inputs` counts those); the lost estimates a
/// stand-in is made for (no recorded estimate of the cycle, between two recorded ones, its input
/// recorded and consumed by no recorded estimate); and the holes (such a cycle whose input was
/// not recorded either: the replay cannot be exact over it).
#[derive(Debug, Default)]
struct Expected {
    backlog: u64,
    estimates: u64,
    missing: u64,
    lost_estimates: u64,
    holes: u64,
}

fn expected_of(run: &Path) -> Expected {
    use std::collections::BTreeSet;
    let bytes = std::fs::read(run.join("run.mcap")).unwrap();
    let (mut sensors, mut applied) = (BTreeSet::new(), BTreeSet::new());
    let mut estimates: Vec<(u64, u64, Vec<u64>, Vec<u64>)> = Vec::new();
    let marked = |v: &serde_json::Value, newest: &str, mask: &str| -> Vec<u64> {
        let (n, m) = (v[newest].as_u64().unwrap(), v[mask].as_u64().unwrap());
        (0..64u64).filter(|i| n != u64::MAX && m & (1 << i) != 0 && *i <= n).map(|i| n - i).collect()
    };
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let cycle = v["header"]["cycle"].as_u64().unwrap();
        match m.channel.topic.as_str() {
            "/backdrive/joint/sensor" => {
                sensors.insert(cycle);
            }
            "/backdrive/plant/actuator" => {
                applied.insert(cycle);
            }
            "/backdrive/plant/truth" if v["cmd_flags"].as_u64().unwrap() & 1 != 0 => {
                applied.insert(v["cmd_cycle"].as_u64().unwrap());
            }
            "/backdrive/joint/estimate"
                if v["header"]["generation"].as_u64() == Some(backdrive_rt::child::FIRST_GENERATION as u64) =>
            {
                let taken = marked(&v, "taken_cycle", "taken_mask");
                estimates.push((
                    cycle,
                    v["input_cycle"].as_u64().unwrap(),
                    taken,
                    marked(&v, "applied_cycle", "applied_mask"),
                ));
            }
            _ => {}
        }
    }
    let mut x = Expected { estimates: estimates.len() as u64, ..Default::default() };
    let consumed: BTreeSet<u64> = estimates.iter().flat_map(|e| e.2.iter().copied()).collect();
    for (_, input, taken, drained) in &estimates {
        x.backlog += (taken.len() >= 2) as u64;
        x.missing += taken.iter().filter(|c| !sensors.contains(c)).count() as u64;
        x.missing += drained.iter().filter(|c| !applied.contains(c)).count() as u64;
        x.missing += (*input != u64::MAX && !sensors.contains(input)) as u64;
    }
    for w in estimates.windows(2) {
        for c in w[0].0 + 1..w[1].0 {
            if !consumed.contains(&c) {
                if sensors.contains(&c) {
                    x.lost_estimates += 1;
                } else {
                    x.holes += 1;
                }
            }
        }
    }
    x
}

/// A short real-time run replays exactly, misses or not: run.mcap says which inputs and applied
/// commands every estimate consumed (a stalled estimator folds in a backlog, a late one runs on
/// a stale input) and which estimate every command was computed from, and the replay feeds
/// exactly that sequence. The estimator is stopped for 3 ms (SIGSTOP, SIGCONT) half-way, so the
/// run has a backlog whatever the host's load (the estimate after the stop took the inputs
/// queued meanwhile, about 6: `taken_mask`), which the replay must fold in as the estimator did. With a
/// changed observer gain the replay differs. No wall-clock assert. The one exception to
/// identity: a recorder starved for more than its taps' 4 ms loses samples; then the replay
/// reports exactly the inputs the recording lacks that an estimate consumed (`missing_inputs`,
/// counted here from run.mcap: a spurious one fails), replays each lost estimate from a
/// stand-in (`lost_estimates`, likewise counted), and may differ only then.
#[test]
fn a_short_real_time_run_replays_identically_and_a_changed_gain_differs() {
    let _slot = real_time_slot();
    let (dir, cfg, out) = fresh_run("replay-rt", "");
    let (child, pids, _) = launch_and_signal(&cfg, &out, &["--duration", "1"], 500, "estimator", SIGSTOP);
    std::thread::sleep(std::time::Duration::from_millis(3));
    send_signal(pid_of(&pids, "estimator"), SIGCONT);
    let o = child.wait_with_output().unwrap();
    let run = run_dir(&out).unwrap_or_else(|| panic!("{}", text(&o)));
    let rep = report(&run);
    let (o, j) = replay(&run, &["--tolerance", "1000"]);
    exited_with(&o, 0);
    let j = j.unwrap();
    eprintln!(
        "real-time run: {:?} plant-observed misses; replay identical: {}",
        rep.plant_observed_misses, j["identical"]
    );
    assert!(j["recording"].as_str().unwrap().ends_with("run.mcap"), "{j}");
    assert!(j["cycles"].as_u64().unwrap() > 1000 && j["compared_cycles"].as_u64().unwrap() > 1000, "{j}");
    // the run had a backlog (the stop), so the replay's `taken_mask` path ran
    let x = expected_of(&run);
    eprintln!("from run.mcap: {x:?}; replay: {j}");
    assert!(x.backlog >= 1, "no estimate folded in a backlog: {x:?}");
    assert_eq!(j["cycles"].as_u64(), Some(x.estimates + x.lost_estimates), "every estimate and stand-in fed: {x:?}");
    // the losses the replay reports are the recording's, exactly (the command pass may add
    // one: a command whose estimate is not in the recording ends the comparison)
    let missing = j["missing_inputs"].as_u64().unwrap();
    assert!(missing == x.missing || missing == x.missing + 1, "missing_inputs {missing}, the recording lacks {x:?}");
    assert_eq!(j["lost_estimates"].as_u64(), Some(x.lost_estimates), "{x:?}");
    if x.missing + x.lost_estimates + x.holes == 0 {
        // nothing lost that an estimate consumed: bit for bit
        assert_eq!((j["estimates_differing"].as_u64(), missing), (Some(0), 0), "{x:?}: {j}");
        assert_eq!(j["identical"], true, "{j}");
    } else {
        eprintln!("the recorder lost samples the replay needs ({x:?}): identical {}", j["identical"]);
        if j["identical"] == true {
            assert_eq!((j["estimates_differing"].as_u64(), missing), (Some(0), 0), "{j}");
        }
    }
    let (o, j) = replay(&run, &["--set", "estimator.observer_gain_per_s=60", "--tolerance", "1000"]);
    exited_with(&o, 0);
    let j = j.unwrap();
    assert_eq!(j["identical"], false, "{j}");
    assert!(f(&j, "max_abs_tau_f_hat_nm") > 0.0 && f(&j, "max_abs_command") > 0.0, "{j}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The example stand-in for another build of another sample layout, built on first use.
fn foreign_layout_estimator() -> std::path::PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let st = Command::new(cargo)
        .current_dir(root())
        .args(["build", "-q", "--example", "foreign_layout_estimator"])
        .status()
        .expect("run cargo build");
    assert!(st.success(), "building the example failed");
    let p = backdrive().parent().unwrap().join("examples").join("foreign_layout_estimator");
    assert!(p.is_file(), "{}", p.display());
    p
}

/// `replay --bin`: another build's estimator as a process on the simulated clock, fed the
/// recording through iceoryx2. This build's own binary replays a simulated run bit for bit
/// (the same build, the same parameters), and differs with a changed L; a build whose samples
/// have another layout is refused with the rebuild message (exit 2), and so is a relative path.
#[test]
fn replay_bin_runs_another_build_as_a_process_and_refuses_another_layout() {
    let _slot = sim_slot();
    let (dir, cfg, out) = fresh_run("replay-bin", "");
    let (o, run) = launch(&cfg, &out, &["--sim", "--in-process", "--duration", "0.3"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let own = backdrive().canonicalize().unwrap();
    let own = own.to_str().unwrap();
    let (o, j) = replay(&run, &["--bin", own]);
    exited_with(&o, 0);
    let j = j.unwrap();
    assert_eq!(j["identical"], true, "{j}");
    assert_eq!((j["cycles"].as_u64(), j["compared_cycles"].as_u64()), (Some(601), Some(601)), "{j}");
    let (o, j) = replay(&run, &["--bin", own, "--set", "estimator.observer_gain_per_s=60", "--tolerance", "10"]);
    exited_with(&o, 0);
    let j = j.unwrap();
    assert_eq!(j["identical"], false, "{j}");
    assert!(f(&j, "max_abs_tau_f_hat_nm") > 0.0 && j["estimates_differing"].as_u64().unwrap() > 0, "{j}");
    let foreign = foreign_layout_estimator();
    // (report names are UTC seconds: two replays within a second share one)
    let jsons = || {
        std::fs::read_dir(run.join("replay"))
            .unwrap()
            .flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
            .map(|e| (e.path(), std::fs::read(e.path()).unwrap()))
            .collect::<Vec<_>>()
    };
    let before = jsons();
    let (o, _) = replay(&run, &["--bin", foreign.to_str().unwrap()]);
    let t = exited_with(&o, 2);
    assert!(t.contains("different sample layout") && t.contains("rebuild"), "{t}");
    assert!(t.contains("SensorRegisters"), "{t}");
    // no replay report written for a refused candidate (its scratch run folder only)
    assert!(jsons() == before, "a refused candidate writes no replay report");
    let (o, _) = replay(&run, &["--bin", "target/debug/backdrive"]);
    assert!(exited_with(&o, 2).contains("--bin"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `pipeline.mcap = false`: neither runner writes run.mcap (nor counts its messages), and the
/// replay reads inputs.csv instead, bit for bit.
#[test]
fn without_run_mcap_the_replay_reads_inputs_csv() {
    let _slot = sim_slot();
    let dir = tmpdir("replay-no-mcap");
    let cfg = config(&dir, &[("[pipeline]", "[pipeline]\nmcap = false")], "");
    for (i, args) in [&["--sim"][..], &["--sim", "--in-process"][..]].iter().enumerate() {
        let mut a = args.to_vec();
        a.extend(["--duration", "0.2"]);
        let (o, run) = launch(&cfg, &dir.join(format!("out{i}")), &a);
        exited_with(&o, 0);
        let run = run.unwrap();
        assert!(!run.join("run.mcap").exists(), "{args:?}");
        let rec = report(&run).stages.recorder.unwrap().extra;
        assert!(rec.mcap_messages.values().all(|n| *n == 0) && rec.mcap_error.is_none(), "{args:?}");
        let (o, j) = replay(&run, &[]);
        exited_with(&o, 0);
        let j = j.unwrap();
        assert!(j["recording"].as_str().unwrap().ends_with("inputs.csv"), "{j}");
        assert_eq!((&j["identical"], &j["cycles"]), (&true.into(), &400.into()), "{j}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
