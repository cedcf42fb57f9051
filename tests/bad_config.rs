//! A bad `launch.toml` gives exit code 2 and a message naming the key and its line.

use backdrive_e2e::*;

fn refuse(name: &str, replace: &[(&str, &str)], extra: &str, key: &str, line_hint: Option<&str>) {
    let dir = tmpdir(name);
    let cfg = config(&dir, replace, extra);
    let (o, run) = launch(&cfg, &dir.join("out"), &[]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{name}: {t}");
    assert!(t.contains(&format!("key `{key}`")), "{name}: message must name `{key}`: {t}");
    if let Some(l) = line_hint {
        assert!(t.contains(l), "{name}: message must give the line ({l}): {t}");
    }
    assert!(run.is_none(), "{name}: nothing may start");
    let _ = std::fs::remove_dir_all(&dir);
}

fn line_of(needle: &str) -> String {
    let text = std::fs::read_to_string(root().join("launch.toml")).unwrap();
    let n = text.lines().position(|l| l.starts_with(needle)).expect(needle) + 1;
    format!("launch.toml:{n}:")
}

#[test]
fn wrong_type() {
    refuse(
        "wrong-type",
        &[("period_us = 500 ", "period_us = \"fast\" ")],
        "",
        "pipeline.period_us",
        Some(&line_of("period_us")),
    );
}

#[test]
fn unknown_key() {
    refuse("unknown-key", &[("substeps = 20", "substeps = 20\nsubstep_count = 3")], "", "plant.substep_count", None);
}

#[test]
fn core_that_does_not_exist() {
    refuse(
        "bad-core",
        &[("[stages.estimator]\ncore = 1", "[stages.estimator]\ncore = 64")],
        "",
        "stages.estimator.core",
        None,
    );
}

#[test]
fn period_out_of_range() {
    refuse(
        "bad-period",
        &[("period_us = 500 ", "period_us = 5 ")],
        "",
        "pipeline.period_us",
        Some(&line_of("period_us")),
    );
}

#[test]
fn duration_out_of_range_on_the_command_line() {
    let dir = tmpdir("bad-duration");
    let cfg = config(&dir, &[], "");
    let (o, _) = launch(&cfg, &dir.join("out"), &["--duration=-1"]);
    exited_with(&o, 2);
    assert!(text(&o).contains("--duration"), "{}", text(&o));
}

/// A spinning stage must own its core: on the default config's shared core 1 it is refused
/// with exit 2, naming the trigger key and its line.
#[test]
fn spin_on_a_shared_core() {
    refuse(
        "spin-shared",
        &[("phase_us = 300           # deadline", "phase_us = 300           # deadline\ntrigger = \"spin\"")],
        "",
        "stages.controller.trigger",
        Some("launch.toml:37:"),
    );
}

/// On the real-time clock the EtherCAT back-end needs the segment's interface: refused at
/// validation, before any raw socket is opened.
#[test]
fn ethercat_backend_in_real_time_needs_an_interface() {
    refuse(
        "ethercat-no-interface",
        &[],
        "\n[hardware]\nbackend = \"ethercat\"\n[hardware.ethercat]\nvendor_id = 2\n",
        "hardware.ethercat.interface",
        None,
    );
}
