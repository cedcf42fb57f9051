//! The in-process runner against the multi-process simulated clock (the reference): the same
//! `trace.csv`, `inputs.csv` and `run.mcap`, byte for byte, for every shipped configuration
//! and every scenario variant.

use backdrive_config::{ClockMode, LaunchConfig};
use backdrive_e2e::*;
use std::path::Path;

/// Short runs (0.3 s simulated, 600 cycles) keep the multi-process side fast; every stage,
/// the plant and the recorder's rows are exercised from cycle 0 on.
const DURATION_S: f64 = 0.3;

/// The first line where two traces differ, for the failure message.
fn first_difference(a: &[u8], b: &[u8]) -> String {
    let (a, b) = (String::from_utf8_lossy(a), String::from_utf8_lossy(b));
    for (i, (x, y)) in a.lines().zip(b.lines()).enumerate() {
        if x != y {
            return format!("line {}:\n  processes:  {x}\n  in process: {y}", i + 1);
        }
    }
    format!("lengths {} vs {} lines", a.lines().count(), b.lines().count())
}

fn both_runners(dir: &Path, label: &str, mut cfg: LaunchConfig) {
    cfg.pipeline.clock = ClockMode::Sim;
    cfg.pipeline.duration_s = DURATION_S;
    let stem = label.replace(['/', '.'], "_");
    let path = dir.join(format!("{stem}.toml"));
    std::fs::write(&path, cfg.to_toml()).unwrap();
    let (o, run) = launch(&path, &dir.join(format!("{stem}-processes")), &["--sim"]);
    let code = o.status.code();
    let run = run.unwrap_or_else(|| panic!("{label}: no run folder: {}", text(&o)));
    let (o2, run2) = launch(&path, &dir.join(format!("{stem}-inproc")), &["--sim", "--in-process"]);
    assert_eq!(o2.status.code(), code, "{label}: the same verdict's exit code\n{}\n{}", text(&o), text(&o2));
    let run2 = run2.unwrap_or_else(|| panic!("{label}: no in-process run folder: {}", text(&o2)));
    assert!(text(&o2).contains("simulated seconds per second, in process"), "{label}: {}", text(&o2));
    let (i1, i2) = (std::fs::read(run.join("inputs.csv")).unwrap(), std::fs::read(run2.join("inputs.csv")).unwrap());
    assert!(i1 == i2, "{label}: inputs.csv differs at {}", first_difference(&i1, &i2));
    let (a, b) = (std::fs::read(run.join("trace.csv")).unwrap(), std::fs::read(run2.join("trace.csv")).unwrap());
    let rows = a.iter().filter(|&&c| c == b'\n').count();
    assert_eq!(rows, 1 + (DURATION_S / 5e-4).round() as usize, "{label}: header and one row per cycle");
    assert!(a == b, "{label}: the traces differ at {}", first_difference(&a, &b));
    // run.mcap: the same bytes, the summary included (the recorder's writer, fed by the
    // recorder's taps in one case and by the runner in the other; see recorder::mcap_out)
    let (m1, m2) = (std::fs::read(run.join("run.mcap")).unwrap(), std::fs::read(run2.join("run.mcap")).unwrap());
    assert!(m1.len() > 1000, "{label}: a run.mcap with messages");
    if m1 != m2 {
        let at = m1.iter().zip(&m2).position(|(x, y)| x != y).unwrap_or(m1.len().min(m2.len()));
        panic!("{label}: run.mcap differs at byte {at} (lengths {} and {})", m1.len(), m2.len());
    }
    let (r1, r2) = (report(&run), report(&run2));
    assert_eq!(r1.cycles, r2.cycles, "{label}");
    assert_eq!(r1.plant_observed_misses, r2.plant_observed_misses, "{label}");
    let (x1, x2) = (&r1.stages.recorder.as_ref().unwrap().extra, &r2.stages.recorder.as_ref().unwrap().extra);
    assert_eq!(x1.mcap_messages, x2.mcap_messages, "{label}: the report counts the same messages");
    assert_eq!((x1.mcap_error.as_ref(), x2.mcap_error.as_ref()), (None, None), "{label}");
}

#[test]
fn both_runners_write_byte_identical_traces_for_the_shipped_configs() {
    let dir = tmpdir("inproc-configs");
    for file in ["launch.toml", "configs/joint-b.toml"] {
        let cfg = LaunchConfig::load(&root().join(file)).unwrap();
        both_runners(&dir, file, cfg);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn both_runners_write_byte_identical_traces_for_every_scenario_variant() {
    let dir = tmpdir("inproc-scenarios");
    let base = LaunchConfig::load(&root().join("launch.toml")).unwrap();
    let mut n = 0;
    for (i, (name, _)) in launcher::scenario::SCENARIOS.iter().enumerate() {
        // `--ideal` changes parameters, not code paths: once is enough.
        for ideal in if i == 0 { vec![false, true] } else { vec![false] } {
            for v in launcher::scenario::variants(name, &base, ideal).unwrap() {
                let label = format!("{name}/{}{}", v.name, if ideal { " (ideal)" } else { "" });
                both_runners(&dir, &label, v.cfg);
                n += 1;
            }
        }
    }
    assert!(n >= 10, "{n} variants");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `pipeline.runner = "in-process"` is the simulated clock's: a real-time launch with it is a
/// configuration error naming the key.
#[test]
fn the_in_process_runner_refuses_the_real_time_clock() {
    let (dir, cfg, out) = fresh_run("inproc-realtime", "");
    let (o, _) = launch(&cfg, &out, &["--in-process", "--duration", "0.1"]);
    let t = exited_with(&o, 2);
    assert!(t.contains("pipeline.runner"), "{t}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--no-mcap` (`pipeline.mcap = false`), both runners: no `run.mcap`, and the same
/// `trace.csv` and `inputs.csv` bytes as with it.
#[test]
fn no_mcap_writes_no_recording_and_the_same_trace() {
    let dir = tmpdir("inprocess-no-mcap");
    let cfg = root().join("launch.toml");
    for (label, runner) in [("processes", &["--sim"][..]), ("in-process", &["--sim", "--in-process"][..])] {
        let with: Vec<&str> = runner.iter().copied().chain(["--duration", "0.5"]).collect();
        let without: Vec<&str> = with.iter().copied().chain(["--no-mcap"]).collect();
        let (o1, a) = launch(&cfg, &dir.join(format!("{label}-mcap")), &with);
        let (o2, b) = launch(&cfg, &dir.join(format!("{label}-no-mcap")), &without);
        let a = a.unwrap_or_else(|| panic!("{label}: {}", text(&o1)));
        let b = b.unwrap_or_else(|| panic!("{label}: {}", text(&o2)));
        assert!(o1.status.success() && o2.status.success(), "{label}: {}\n{}", text(&o1), text(&o2));
        assert!(a.join("run.mcap").exists(), "{label}: run.mcap by default");
        assert!(!b.join("run.mcap").exists(), "{label}: --no-mcap wrote run.mcap");
        for f in ["trace.csv", "inputs.csv"] {
            let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
            assert!(x == y, "{label}: {f} differs without run.mcap: {}", first_difference(&x, &y));
        }
    }
}

/// The in-process runner has no processes: it refuses a scheduled hot-swap (`swap.swap_at_s`)
/// and the estimator's fault hook (`estimator.inject_fault`, which would end the runner, not a
/// stage), each a bad configuration (exit 2) naming the key, before any run folder is made.
#[test]
fn the_in_process_runner_refuses_a_scheduled_swap_and_a_fault_hook() {
    let _slot = sim_slot();
    let dir = tmpdir("inprocess-refusals");
    let swap = config(&dir, &[], "\n[swap]\nswap_at_s = [0.1]\n");
    let swap_cfg = dir.join("swap.toml");
    std::fs::rename(&swap, &swap_cfg).unwrap();
    let fault = config_with_estimator_fault(&dir, "offset", 10, "");
    for (cfg, key, out) in [(&swap_cfg, "swap.swap_at_s", "out-swap"), (&fault, "estimator.inject_fault", "out-fault")]
    {
        let out = dir.join(out);
        let (o, run) = launch(cfg, &out, &["--sim", "--in-process", "--duration", "0.2"]);
        let t = exited_with(&o, 2);
        assert!(t.contains(key) && t.contains("in-process"), "{key}: {t}");
        assert!(t.contains("pipeline.runner") && t.contains("\"processes\""), "{key}: the way out: {t}");
        assert!(run.is_none(), "{key}: no run folder for a refused configuration");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
