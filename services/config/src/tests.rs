//! The configuration's unit tests: parsing, errors with key and line, validation, overrides.

use super::*;
use backdrive_types::StageId;

fn err(text: &str) -> ConfigError {
    LaunchConfig::parse(text, "launch.toml").unwrap_err()
}

/// The error of `text`, which must name `key`.
fn err_at(text: &str, key: &str) -> ConfigError {
    let e = err(text);
    assert_eq!(e.key, key, "{e}");
    e
}

#[test]
fn empty_file_gives_the_defaults() {
    let c = LaunchConfig::parse("", "launch.toml").unwrap();
    assert_eq!(c.period_ns(), 500_000);
    assert_eq!(c, LaunchConfig::default());
}

/// Every section present but empty: each omitted key still gets its `Default` value (the
/// struct-level `#[serde(default)]`).
#[test]
fn empty_sections_give_the_defaults() {
    let text = "[pipeline]\n[stages.plant]\n[stages.sensor-reader]\n[stages.estimator]\n\
                [stages.controller]\n[stages.actuator-writer]\n[stages.recorder]\n[plant]\n\
                [plant.torque_encoder]\n[sensor]\n[joint]\n[estimator]\n[controller]\n[actuator]\n\
                [joint_b]\n[joint_b.identify]\n[swap]\n[supervision]\n";
    let c = LaunchConfig::parse(text, "launch.toml").unwrap();
    let want = LaunchConfig {
        joint_b: JointBConfig { identify: Some(IdentifyConfig::default()), ..Default::default() },
        ..Default::default()
    };
    assert_eq!(c, want);
    let id = c.joint_b.identify.unwrap();
    assert_eq!((id.dwell_s, id.max_duty_pct, id.moving_rad_s), (0.1, 64.0, 5.0));
    assert_eq!((c.plant.substeps, c.plant.deadline_us, c.sensor.rate_latch_samples), (20, 400, 3));
    assert!(c.plant.torque_encoder.noise && c.estimator.fusion && c.controller.gravity_compensation);
}

#[test]
fn shipped_launch_toml_is_valid() {
    let text = include_str!("../../../launch.toml");
    LaunchConfig::parse(text, "launch.toml").unwrap();
}

#[test]
fn unknown_key_is_named_with_its_line() {
    let e = err_at("[pipeline]\nperiod_us = 500\n\n[stages.plant]\ncore = 0\nbogus = 3\n", "stages.plant.bogus");
    assert_eq!(e.line, Some(6), "{e}");
}

#[test]
fn wrong_type_is_named_with_its_line() {
    let e = err_at("[pipeline]\nperiod_us = \"fast\"\n", "pipeline.period_us");
    assert_eq!(e.line, Some(2), "{e}");
}

#[test]
fn period_out_of_range() {
    let e = err("[pipeline]\n\nperiod_us = 5\n");
    assert_eq!(e.key, "pipeline.period_us");
    assert_eq!(e.line, Some(3));
    assert!(e.message.contains("out of range"));
}

#[test]
fn core_that_does_not_exist() {
    let e = err("[stages.estimator]\ncore = 4096\n");
    assert_eq!(e.key, "stages.estimator.core");
    assert_eq!(e.line, Some(2));
    assert!(e.message.contains("does not exist"), "{e}");
}

#[test]
fn unknown_stage_is_refused() {
    err_at("[stages.planner]\ncore = 0\n", "stages.planner");
}

#[test]
fn phases_must_follow_the_pipeline() {
    let e = err_at(
        "[stages.estimator]\nphase_us = 100\n[stages.controller]\nphase_us = 50\n",
        "stages.controller.phase_us",
    );
    assert_eq!(e.line, Some(4));
}

#[test]
fn the_plant_has_a_deadline_not_a_phase() {
    let e = err_at("[stages.plant]\ncore = 0\nphase_us = 400\n", "stages.plant.phase_us");
    assert_eq!(e.line, Some(3));
    assert!(e.message.contains("plant.deadline_us"), "{e}");
    err_at("[plant]\ndeadline_us = 490\ndrive_latency_us = 20\n", "plant.deadline_us");
    err_at("[stages.actuator-writer]\nphase_us = 420\n", "plant.deadline_us");
    err_at("[pipeline]\nactuation_delay_us = 500\n", "pipeline.actuation_delay_us");
}

#[test]
fn the_default_chain_is_event_triggered_with_deadlines() {
    let c = LaunchConfig::default();
    for (id, deadline) in [(StageId::Estimator, 250), (StageId::Controller, 300), (StageId::ActuatorWriter, 350)] {
        assert_eq!(c.trigger_of(id), Trigger::Event);
        assert_eq!(c.phase_us_of(id), deadline);
    }
    assert_eq!(c.trigger_of(StageId::SensorReader), Trigger::Time);
    assert_eq!(c.phase_us_of(StageId::Plant), 400);
    let t = LaunchConfig::parse("[pipeline]\ntrigger = \"time\"\n", "x").unwrap();
    assert_eq!(t.phase_us_of(StageId::Controller), 200);
}

#[test]
fn spin_is_refused_on_a_shared_core() {
    let e = err_at(
        "[stages.controller]\ncore = 0\ntrigger = \"spin\"\n[stages.plant]\ncore = 0\n",
        "stages.controller.trigger",
    );
    assert_eq!(e.line, Some(3));
    assert!(e.message.contains("stages.plant.core"), "{e}");
    let e = err_at("[stages.controller]\ntrigger = \"spin\"\n", "stages.controller.trigger");
    assert!(e.message.contains("stages.controller.core"), "{e}");
    // Alone on its core: accepted.
    LaunchConfig::parse("[stages.controller]\ncore = 0\ntrigger = \"spin\"\n", "x").unwrap();
}

/// Values the loop cannot survive are refused at start, each naming its key and line.
#[test]
fn values_that_would_break_the_loop_are_refused() {
    for (text, key) in [
        ("[actuator]\ne_max_v = -1.0\n", "actuator.e_max_v"),
        ("[actuator]\ne_max_v = nan\n", "actuator.e_max_v"),
        ("[estimator]\nmax_correction_nm_per_s = -0.5\n", "estimator.max_correction_nm_per_s"),
        ("[controller]\nhold_cycles = 4294967295\n", "controller.hold_cycles"),
        ("[actuator]\nmax_stale_cycles = 4294967295\n", "actuator.max_stale_cycles"),
        ("[sensor]\nencoder_counts_per_rev = 0\n", "sensor.encoder_counts_per_rev"),
        ("[sensor]\nmax_abs_tau_t_nm = nan\n", "sensor.max_abs_tau_t_nm"),
        ("[joint]\nmgl_nm = nan\n", "joint.mgl_nm"),
        ("[joint_b]\nr_ohm = 0.0\n", "joint_b.r_ohm"),
        ("[controller.reference]\nkind = \"constant\"\nvalue_rad = inf\n", "controller.reference"),
        ("[sensor]\nmax_motor_speed_rad_per_s = 0.0\n", "sensor.max_motor_speed_rad_per_s"),
        ("[sensor]\nmax_torque_rate_nm_per_s = inf\n", "sensor.max_torque_rate_nm_per_s"),
        ("[sensor]\nmax_torque_rate_nm_per_s = -1.0\n", "sensor.max_torque_rate_nm_per_s"),
        ("[sensor]\nrate_latch_samples = 0\n", "sensor.rate_latch_samples"),
        ("[sensor]\nrate_latch_samples = 201\n", "sensor.rate_latch_samples"),
        ("[estimator]\ndisagree_cycles = 201\n", "estimator.disagree_cycles"),
        ("[plant]\nencoder_jump_rad = nan\n", "plant.encoder_jump_rad"),
        ("[plant]\nencoder_jump_at_s = -1.0\n", "plant.encoder_jump_at_s"),
    ] {
        let e = err(text);
        assert_eq!(e.key, key, "{text}: {e}");
        assert!(e.line.is_some(), "{text}: {e}");
    }
    // 100 ms of hold is the limit: 200 cycles at 500 µs pass, 201 do not.
    LaunchConfig::parse("[controller]\nhold_cycles = 200\n", "x").unwrap();
    assert_eq!(err("[controller]\nhold_cycles = 201\n").key, "controller.hold_cycles");
}

#[test]
fn swap_overrides_change_estimator_keys_only() {
    let owner = SetOrigin::LaunchToml;
    let c = with_overrides(
        "[estimator]\nobserver_gain_per_s = 30.0\n",
        &["estimator.observer_gain_per_s=60".into()],
        "x",
        owner,
    )
    .unwrap();
    assert_eq!(c.estimator.observer_gain_per_s, 60.0);
    let c = with_overrides("", &["estimator.inject_fault = abort".into()], "x", owner).unwrap();
    assert_eq!(c.estimator.inject_fault, InjectFault::Abort);
    let c = with_overrides("", &["estimator.inject_fault=nan".into()], "x", owner).unwrap();
    assert_eq!(c.estimator.inject_fault, InjectFault::Nan);
    let e = with_overrides("", &["pipeline.period_us=250".into()], "x", owner).unwrap_err();
    assert_eq!(e.key, "pipeline.period_us");
    assert!(e.message.contains("only estimator"), "{e}");
    let e = with_overrides("", &["estimator.observer_gain_per_s=9000".into()], "x", owner).unwrap_err();
    assert_eq!(e.key, "estimator.observer_gain_per_s", "{e}");
    let e = with_overrides("", &["estimator.bogus=1".into()], "x", owner).unwrap_err();
    assert_eq!(e.key, "estimator.bogus", "{e}");
}

/// A user's `--set` (replay, swap) never reaches a test hook: issue #25 item 7 (`backdrive
/// replay RUN --set estimator.inject_fault=abort` aborted the replay).
#[test]
fn a_users_overrides_never_reach_a_test_hook() {
    let user = SetOrigin::User;
    let c = with_overrides("", &["estimator.observer_gain_per_s=60".into()], "x", user).unwrap();
    assert_eq!(c.estimator.observer_gain_per_s, 60.0);
    for set in ["estimator.inject_fault=abort", "estimator.inject_after_cycles = 3", "stages.estimator.core=1"] {
        let e = with_overrides("", &[set.into()], "x", user).unwrap_err();
        assert_eq!((e.file.as_str(), e.key.as_str()), ("--set", key_of_set(set)), "{set}: {e}");
        assert!(e.message.contains("launch.toml only"), "{set}: {e}");
    }
    assert!(client_settable_key("estimator.observer_gain_per_s"));
    assert!(!client_settable_key("estimator.inject_fault"));
    // the owner's launch.toml keeps the wider set (tests use the hooks)
    assert!(swappable_key("estimator.inject_fault") && swappable_key("stages.estimator.priority"));
}

#[test]
fn the_default_ipc_root_is_per_user() {
    let r = default_ipc_root();
    assert!(r.len() <= MAX_IPC_ROOT_BYTES, "{r}");
    assert_ne!(r, "/tmp/backdrive");
    // SAFETY: no preconditions.
    let uid = unsafe { libc::geteuid() };
    let xdg = std::env::var("XDG_RUNTIME_DIR").ok();
    let per_user = r.ends_with(&format!("backdrive-{uid}"))
        || (uid == 0 && r == "/run/backdrive")
        || xdg.is_some_and(|x| r == format!("{x}/backdrive"));
    assert!(per_user, "{r}");
}

/// `select_ipc_root`'s branches with controlled inputs (pipeline.rs's doc of
/// `default_ipc_root`): `$XDG_RUNTIME_DIR/backdrive` only for an absolute directory of ours
/// whose result fits, `/run/backdrive` only for root, the first candidate on a RAM file system,
/// else the first that is not `/dev/shm`.
#[test]
fn the_ipc_root_selection_takes_each_documented_branch() {
    use crate::pipeline::select_ipc_root;
    use std::path::Path;
    let owned_by = |uid: u32| move |_: &Path| Some(uid);
    let ram_in = |dirs: &'static [&'static str]| move |d: &Path| dirs.iter().any(|x| Path::new(x) == d);
    const ALL: &[&str] = &["/run/user/1000", "/run/user/0", "/run", "/dev/shm", "/tmp"];
    let xdg = Some(Path::new("/run/user/1000"));
    // XDG_RUNTIME_DIR of ours on a RAM file system: taken first.
    assert_eq!(select_ipc_root(1000, xdg, owned_by(1000), ram_in(ALL)), "/run/user/1000/backdrive");
    // ... and also as the fallback when nothing is on RAM.
    assert_eq!(select_ipc_root(1000, xdg, owned_by(1000), ram_in(&[])), "/run/user/1000/backdrive");
    // Someone else's, not a directory, relative or too long: skipped.
    let shm = "/dev/shm/backdrive-1000";
    assert_eq!(select_ipc_root(1000, xdg, owned_by(1001), ram_in(ALL)), shm);
    assert_eq!(select_ipc_root(1000, xdg, |_: &Path| None, ram_in(ALL)), shm);
    assert_eq!(select_ipc_root(1000, Some(Path::new("run/user/1000")), owned_by(1000), |_: &Path| true), shm);
    let long = format!("/{}", "x".repeat(MAX_IPC_ROOT_BYTES - "/backdrive".len()));
    let fits = format!("/{}", "x".repeat(MAX_IPC_ROOT_BYTES - "/backdrive".len() - 1));
    assert_eq!(select_ipc_root(1000, Some(Path::new(&long)), owned_by(1000), |_: &Path| true), shm);
    let r = select_ipc_root(1000, Some(Path::new(&fits)), owned_by(1000), |_: &Path| true);
    assert_eq!((r.len(), r), (MAX_IPC_ROOT_BYTES, format!("{fits}/backdrive")));
    // XDG_RUNTIME_DIR on a disk: a later candidate on RAM wins.
    assert_eq!(select_ipc_root(1000, xdg, owned_by(1000), ram_in(&["/dev/shm", "/tmp"])), shm);
    // Without XDG_RUNTIME_DIR.
    assert_eq!(select_ipc_root(1000, None, owned_by(1000), ram_in(ALL)), shm);
    assert_eq!(select_ipc_root(1000, None, owned_by(1000), ram_in(&["/tmp"])), "/tmp/backdrive-1000");
    assert_eq!(select_ipc_root(1000, None, owned_by(1000), ram_in(&[])), "/tmp/backdrive-1000");
    // /run/backdrive for root only: on RAM, or as the fallback (before /tmp).
    assert_eq!(select_ipc_root(1000, None, owned_by(1000), ram_in(&["/run"])), "/tmp/backdrive-1000");
    assert_eq!(select_ipc_root(0, None, owned_by(0), ram_in(ALL)), "/run/backdrive");
    assert_eq!(select_ipc_root(0, None, owned_by(0), ram_in(&[])), "/run/backdrive");
    assert_eq!(select_ipc_root(0, None, owned_by(0), ram_in(&["/dev/shm"])), "/dev/shm/backdrive-0");
    let root_xdg = Some(Path::new("/run/user/0"));
    assert_eq!(select_ipc_root(0, root_xdg, owned_by(0), ram_in(ALL)), "/run/user/0/backdrive");
}

/// Every row of the validated-ranges table (`ranges::RULES`, the README's table) is inclusive
/// at both ends: through the table's own check, the bound is accepted and the next value
/// beyond it refused, for every key.
#[test]
fn each_validated_range_is_inclusive_at_both_ends() {
    use crate::ranges::{check, RULES};
    fn table(k: &str, v: toml::Value) -> toml::Value {
        toml::Value::Table([(k.to_string(), v)].into_iter().collect())
    }
    fn doc(key: &str, x: f64) -> toml::Value {
        // `*` is a table name, `[]` an array element (of tables when more keys follow).
        let mut parts: Vec<&str> = key.split('.').collect();
        let leaf = parts.pop().unwrap();
        let mut v = if let Some(name) = leaf.strip_suffix("[]") {
            table(name, toml::Value::Array(vec![toml::Value::Float(x)]))
        } else {
            table(leaf, toml::Value::Float(x))
        };
        for p in parts.into_iter().rev() {
            let p = if p == "*" { "plant" } else { p };
            v = match p.strip_suffix("[]") {
                Some(name) => table(name, toml::Value::Array(vec![v])),
                None => table(p, v),
            };
        }
        v
    }
    let refused = |key: &str, x: f64| {
        let v = check(&doc(key, x));
        assert!(v.len() <= 1, "{key} = {x}: {v:?}");
        v.first().map(|e| e.message.clone())
    };
    assert!(RULES.len() > 100);
    for r in RULES {
        assert!(r.min < r.max, "{}", r.key);
        for bound in [r.min, r.max] {
            assert_eq!(refused(r.key, bound), None, "{} = {bound}", r.key);
        }
        let (above, below) = (r.max.next_up(), r.min.next_down());
        let m = refused(r.key, above).unwrap_or_else(|| panic!("{} = {above:e} (max + ε) accepted", r.key));
        assert!(m.contains("out of range"), "{}: {m}", r.key);
        let m = refused(r.key, below).unwrap_or_else(|| panic!("{} = {below:e} (min − ε) accepted", r.key));
        assert!(m.contains("out of range"), "{}: {m}", r.key);
    }
}

/// `statfs` tells a RAM file system from a disk: /dev/shm is tmpfs on every Linux host this
/// runs on, `/proc` is neither.
#[test]
fn a_ram_file_system_is_recognised() {
    assert!(crate::pipeline::is_ram_fs(std::path::Path::new("/dev/shm")));
    assert!(!crate::pipeline::is_ram_fs(std::path::Path::new("/proc")));
    assert!(!crate::pipeline::is_ram_fs(std::path::Path::new("/no/such/dir")));
}

#[test]
fn scheduled_swaps_must_fall_inside_the_run() {
    let e = err("[pipeline]\nduration_s = 2.0\n[swap]\nswap_at_s = [1.0, 0.5]\n");
    assert_eq!(e.key, "swap.swap_at_s");
    assert_eq!(e.line, Some(4));
}

#[test]
fn effective_config_round_trips() {
    let mut c = LaunchConfig::default();
    c.pipeline.clock = ClockMode::Sim;
    let back = LaunchConfig::parse(&c.to_toml(), "x").unwrap();
    assert_eq!(back, c);
}

/// `[hardware]`: loopback by default; the EtherCAT table exactly with its back-end, each
/// mistake named with its key and line.
#[test]
fn hardware_backend_is_loopback_by_default_and_ethercat_needs_its_table() {
    let c = LaunchConfig::parse("", "launch.toml").unwrap();
    assert_eq!(c.hardware.backend, Backend::Loopback);
    assert!((c.motor_rad_per_count() - std::f64::consts::TAU / 1000.0).abs() < 1e-15);

    let e = err_at("[pipeline]\nperiod_us = 500\n[hardware]\nbackend = \"ethercat\"\n", "hardware.backend");
    assert_eq!(e.line, Some(4), "{e}");
    assert!(e.message.contains("[hardware.ethercat]"), "{e}");

    let e = err_at("[hardware]\n\n[hardware.ethercat]\ninterface = \"eth0\"\n", "hardware.ethercat");
    assert_eq!(e.line, Some(3), "{e}");
    assert!(e.message.contains("loopback"), "{e}");

    let e = err_at("[hardware]\nbackend = \"can\"\n", "hardware.backend");
    assert_eq!(e.line, Some(2), "{e}");

    let e = err_at(
        "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\nvendor_id = 2\n",
        "hardware.ethercat.interface",
    );
    assert_eq!(e.line, Some(3), "{e}: the table's line when the key is missing");

    let e = err_at(
        "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"a/b\"\n",
        "hardware.ethercat.interface",
    );
    assert_eq!(e.line, Some(4), "{e}");

    let e = err_at(
        "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"eth0\"\ngear_ratio = 0.0\n",
        "hardware.ethercat.gear_ratio",
    );
    assert_eq!(e.line, Some(5), "{e}");

    let e = err_at(
        "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"eth0\"\n\
         joint_torque = { index = 0x6077, nm_per_count = 0.01 }\n",
        "hardware.ethercat.joint_torque.index",
    );
    assert_eq!(e.line, Some(5), "{e}");
    assert!(e.message.contains("out of range"), "{e}");

    let e = err_at(
        "[plant]\nmodel = \"joint-b\"\n[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"eth0\"\n",
        "plant.model",
    );
    assert_eq!(e.line, Some(2), "{e}");

    let e = err_at("[hardware.ethercat]\nbogus = 1\n", "hardware.ethercat.bogus");
    assert_eq!(e.line, Some(2), "{e}");
}

#[test]
fn the_ethercat_scaling_sets_the_motor_angle_per_count() {
    let text = "[pipeline]\nclock = \"sim\"\n[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\n\
                vendor_id = 0x9a\nproduct_code = 0x30924\nencoder_counts_per_rev = 4096\ngear_ratio = 100.0\n\
                rated_torque_nm = 0.5\n";
    let c = LaunchConfig::parse(text, "launch.toml").unwrap();
    let e = c.hardware.ethercat.as_ref().unwrap();
    assert_eq!((e.vendor_id, e.product_code, e.interface.as_str()), (0x9a, 0x30924, ""));
    assert!((c.motor_rad_per_count() - std::f64::consts::TAU * 100.0 / 4096.0).abs() < 1e-15);
    // The effective config round-trips through what the children read.
    assert_eq!(LaunchConfig::parse(&c.to_toml(), "effective").unwrap(), c);
}

/// The emulator's fault hook is for the simulated clock only, and its kind is one of four.
#[test]
fn the_ethercat_sim_fault_hook_is_simulated_clock_only() {
    let e = err_at(
        "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"eth0\"\n\
         sim_fault = { kind = \"drive\", at_s = 1.0 }\n",
        "hardware.ethercat.sim_fault",
    );
    assert!(e.message.contains("simulated clock"), "{e}");
    let text = "[pipeline]\nclock = \"sim\"\n[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\n\
                sim_fault = { kind = \"lost-frame\", at_s = 1.5, frames = 3 }\n";
    let c = LaunchConfig::parse(text, "t").unwrap();
    let f = c.hardware.ethercat.unwrap().sim_fault.unwrap();
    assert_eq!((f.kind, f.at_s, f.frames, f.error_code), (crate::SimFaultKind::LostFrame, 1.5, 3, 0x2310));
    err_at(
        "[pipeline]\nclock = \"sim\"\n[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\n\
         sim_fault = { kind = \"smoke\", at_s = 1.0 }\n",
        "hardware.ethercat.sim_fault.kind",
    );
}

/// The cycle's wait for its EtherCAT reply ends by the next release: the frame goes out at
/// `plant.deadline_us` (400 µs of 500), so 100 µs is the largest budget, 101 is refused, and a
/// give-up time below the budget is refused.
#[test]
fn the_ethercat_reply_budget_ends_by_the_next_release() {
    let ec = "[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\ninterface = \"eth0\"\n";
    let c = LaunchConfig::parse(&format!("{ec}reply_budget_us = 100\n"), "x").unwrap();
    assert_eq!(c.hardware.ethercat.unwrap().reply_budget_us, 100);
    let e = err_at(&format!("{ec}reply_budget_us = 101\n"), "hardware.ethercat.reply_budget_us");
    assert!(e.message.contains("next cycle's release"), "{e}");
    LaunchConfig::parse(&format!("[plant]\ndeadline_us = 360\n{ec}reply_budget_us = 140\n"), "x").unwrap();
    err_at(&format!("{ec}reply_budget_us = 50\nreply_give_up_us = 49\n"), "hardware.ethercat.reply_give_up_us");
}
