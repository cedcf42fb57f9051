//! Bad input at the boundary (issue #25 items 4, 6, 7): a user's `--set` never reaches a test
//! hook, a file that is not a regular file is refused without blocking, and an implausible
//! model or calibration file is refused; each with exit 2 and a message naming the key.

use backdrive_e2e::*;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Runs `backdrive args…` from the repository root; `None` if it had not ended after `limit`
/// (then it is killed: a hang is a failure, never a stuck test).
fn backdrive_within(args: &[&std::ffi::OsStr], limit: Duration) -> Option<Output> {
    let mut child = Command::new(backdrive())
        .current_dir(root())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run backdrive");
    let end = Instant::now() + limit;
    while child.try_wait().expect("wait").is_none() {
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Some(child.wait_with_output().expect("output"))
}

fn os<'a>(args: &[&'a str]) -> Vec<&'a std::ffi::OsStr> {
    args.iter().map(|a| std::ffi::OsStr::new(*a)).collect()
}

/// Exit 2 within `limit`, the message naming `` key `KEY` `` (and `also`); returns the message.
fn refused_with_2(args: &[&std::ffi::OsStr], limit: Duration, key: &str, also: &str) -> String {
    let o =
        backdrive_within(args, limit).unwrap_or_else(|| panic!("backdrive {args:?} hangs (killed after {limit:?})"));
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "backdrive {args:?}: {t}");
    assert!(t.contains(&format!("key `{key}`")), "backdrive {args:?}: the message must name `{key}`: {t}");
    assert!(t.contains(also), "backdrive {args:?}: the message must say `{also}`: {t}");
    t
}

/// Item 7: `backdrive replay RUN --set estimator.inject_fault=abort` aborted the replay (rc
/// 134, no message). Every test hook is refused wherever a user's `--set` reaches: the replay,
/// the preflight replay of `swap --preflight`, and `swap` itself (before it looks for a
/// launcher: none runs here, that would be exit 3). The recorded run's own `launch.toml` with
/// a hook is refused by the replay too. The replay with a plain parameter still runs.
#[test]
fn a_users_set_never_reaches_a_test_hook() {
    let (dir, cfg, out) = fresh_run("hook-set", "");
    // the processes runner: the in-process runner refuses estimator.inject_fault by itself
    let (o, run) = launch(&cfg, &out, &["--sim", "--duration", "0.05"]);
    exited_with(&o, 0);
    let run = run.unwrap();
    let limit = Duration::from_secs(60);
    for (set, key) in [
        ("estimator.inject_fault=abort", "estimator.inject_fault"),
        ("estimator.inject_after_cycles = 1", "estimator.inject_after_cycles"),
        ("plant.encoder_jump_rad=1", "plant.encoder_jump_rad"),
        ("hardware.ethercat.sim_fault.at_s=1", "hardware.ethercat.sim_fault.at_s"),
    ] {
        let r = run.as_os_str();
        let mut replay = os(&["replay"]);
        replay.push(r);
        replay.extend(os(&["--set", set]));
        refused_with_2(&replay, limit, key, "launch.toml only");
        let mut preflight = os(&["swap", "estimator", "--set", set, "--preflight"]);
        preflight.push(r);
        refused_with_2(&preflight, limit, key, "launch.toml only");
        let swap = os(&["swap", "estimator", "--socket", "/nonexistent/control.sock", "--set", set]);
        refused_with_2(&swap, limit, key, "launch.toml only");
    }
    let mut ok = os(&["replay"]);
    ok.push(run.as_os_str());
    ok.extend(os(&["--set", "estimator.observer_gain_per_s=60", "--tolerance", "1000"]));
    let o = backdrive_within(&ok, limit).expect("replay ends");
    exited_with(&o, 0);
    // the run's own launch.toml with the hook (a run made with it): the replay would abort
    let toml = run.join("launch.toml");
    let text = std::fs::read_to_string(&toml).unwrap();
    assert!(text.contains("inject_fault = \"none\""), "{text}");
    std::fs::write(&toml, text.replace("inject_fault = \"none\"", "inject_fault = \"abort\"")).unwrap();
    let mut replay = os(&["replay"]);
    replay.push(run.as_os_str());
    let o = backdrive_within(&replay, limit).expect("replay ends");
    let t = exited_with(&o, 2);
    assert!(t.contains("estimator.inject_fault"), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn mkfifo(p: &std::path::Path) {
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", p.display());
}

/// Item 6: a FIFO as `estimator.offset_map` hung the launch (the open blocks without a
/// writer). Any path that is not a regular file is refused with exit 2 naming the key, at
/// once: the offset map (a FIFO, /dev/zero, a folder), `--config` itself, and a run folder's
/// `launch.toml` for the replay. Each run is killed after 60 s, so a hang fails the test.
#[test]
fn a_file_that_is_not_a_regular_file_is_refused_without_blocking() {
    let dir = tmpdir("not-regular");
    let fifo = dir.join("map.fifo");
    mkfifo(&fifo);
    let limit = Duration::from_secs(60);
    let map_line = "# offset_map = \"calibration/torque-offset.map\"";
    for (name, path) in [("fifo", fifo.as_path()), ("zero", Path::new("/dev/zero")), ("dir", dir.as_path())] {
        let cfg = dir.join(format!("{name}.toml"));
        let text = std::fs::read_to_string(root().join("launch.toml")).unwrap();
        let text = edited_config(text, "launch.toml", &[(map_line, &format!("offset_map = {:?}", path))], "");
        std::fs::write(&cfg, text).unwrap();
        let mut args = os(&["launch", "--sim", "--duration", "0.05", "--config"]);
        args.push(cfg.as_os_str());
        args.extend(os(&["--out"]));
        let out = dir.join(format!("out-{name}"));
        args.push(out.as_os_str());
        let t = refused_with_2(&args, limit, "estimator.offset_map", "not a regular file");
        assert!(t.contains(&path.display().to_string()), "{name}: the message names the file: {t}");
        assert!(run_dir(&out).is_none(), "{name}: nothing may start");
    }
    // --config itself
    let mut args = os(&["launch", "--sim", "--config"]);
    args.push(fifo.as_os_str());
    let o =
        backdrive_within(&args, limit).unwrap_or_else(|| panic!("backdrive {args:?} hangs (killed after {limit:?})"));
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "--config FIFO: {t}");
    assert!(t.contains("cannot read the configuration") && t.contains("not a regular file (a FIFO)"), "{t}");
    assert!(t.contains(&fifo.display().to_string()), "the message names the file: {t}");
    // a run folder whose launch.toml is a FIFO
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    mkfifo(&run.join("launch.toml"));
    let mut args = os(&["replay"]);
    args.push(run.as_os_str());
    let o = backdrive_within(&args, limit).expect("replay of a FIFO launch.toml hangs");
    let t = exited_with(&o, 2);
    assert!(t.contains("not a regular file (a FIFO)"), "{t}");
    // a run folder whose recording is a FIFO: run.mcap, then the fallback inputs.csv
    std::fs::remove_file(run.join("launch.toml")).unwrap();
    std::fs::copy(root().join("launch.toml"), run.join("launch.toml")).unwrap();
    for recording in ["run.mcap", "inputs.csv"] {
        let _ = std::fs::remove_file(run.join("run.mcap"));
        mkfifo(&run.join(recording));
        let o = backdrive_within(&args, limit).unwrap_or_else(|| panic!("replay of a FIFO {recording} hangs"));
        let t = exited_with(&o, 2);
        assert!(t.contains(recording) && t.contains("not a regular file (a FIFO)"), "{t}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Item 4: a joint-B friction model with E_c = 11.5 V (near the 12 V supply), E_c = 1e300 V or
/// E_v = 1e6 V·s/rad was accepted (86 cycles at full voltage, verdict OK). Every coefficient of
/// every model and calibration file has its plausible range (`backdrive_config::plausible`):
/// each is refused at launch with exit 2, the message naming the key, the file, the
/// coefficient, the value and the bound. The notes' model (E_c = 1.8295 V, E_v = 0.030374
/// V·s/rad) still launches.
#[test]
fn an_implausible_model_file_is_refused_at_launch() {
    let dir = tmpdir("implausible-model");
    let base = std::fs::read_to_string(root().join("configs/joint-b.toml")).unwrap();
    let limit = Duration::from_secs(120);
    let launch_with = |name: &str, key: &str, file_text: &str| -> (Option<Output>, std::path::PathBuf) {
        let file = dir.join(format!("{name}.toml-file"));
        std::fs::write(&file, file_text).unwrap();
        let line = format!("step_at_s = 0.5\n{} = \"{}\"", key.trim_start_matches("joint_b."), file.display());
        let cfg = dir.join(format!("{name}.toml"));
        std::fs::write(&cfg, edited_config(base.clone(), "joint-b.toml", &[("step_at_s = 0.5", &line)], "")).unwrap();
        let out = dir.join(format!("out-{name}"));
        let mut args = os(&["launch", "--sim", "--duration", "0.05", "--config"]);
        args.push(cfg.as_os_str());
        args.push(std::ffi::OsStr::new("--out"));
        args.push(out.as_os_str());
        (backdrive_within(&args, limit), file)
    };
    let model =
        |e_c: &str, e_v: &str| format!("version = 1\njoint = \"joint-b\"\ne_c_v = {e_c}\ne_v_vs_per_rad = {e_v}\n");
    let (o, _) = launch_with("nominal", "joint_b.friction_model", &model("1.8295", "0.030374"));
    exited_with(&o.expect("the nominal run ends"), 0);
    for (name, key, file_text, want) in [
        (
            "ec-near-supply",
            "joint_b.friction_model",
            model("11.5", "0.030374"),
            "`e_c_v`: e_c_v = 11.5 V is implausible: allowed 0 ..= 6 V",
        ),
        ("ec-huge", "joint_b.friction_model", model("1e300", "0.030374"), "`e_c_v`: e_c_v = 1e300 V is implausible"),
        (
            "ev-huge",
            "joint_b.friction_model",
            model("1.8295", "1e6"),
            "`e_v_vs_per_rad`: e_v_vs_per_rad = 1000000 V·s/rad is implausible",
        ),
        (
            "cal-offset",
            "joint_b.torque_calibration",
            "version = 1\njoint = \"joint-b\"\na_nm_per_v = 6.53\nb_nm = 50.0\n".to_string(),
            "`b_nm`: b_nm = 50 Nm is implausible: allowed ±2 Nm",
        ),
    ] {
        let (o, file) = launch_with(name, key, &file_text);
        let o = o.unwrap_or_else(|| panic!("{name}: the launch hangs"));
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {t}");
        assert!(t.contains(&format!("key `{key}`")), "{name}: names the key: {t}");
        assert!(t.contains(&file.display().to_string()) && t.contains("line "), "{name}: names the file and line: {t}");
        assert!(t.contains(want), "{name}: names the value and the bound ({want}): {t}");
        assert!(run_dir(&dir.join(format!("out-{name}"))).is_none(), "{name}: nothing may start");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
