//! `ethercat`: ethercrab's cyclic exchange over a veth pair against the drive emulator, beside
//! cyclictest. It makes a network namespace and a veth pair (`ethercat_sim::netns`), runs the
//! `ethercat-sim` binary inside the namespace on one end, takes the drive to OP through
//! ethercrab (`tx_rx_task_io_uring` on its own thread, the identity check and the SDO mapping
//! of `backdrive_ethercat::configure`), then runs the cyclic CST exchange at `--period-us`
//! (2 kHz by default) on `clock_nanosleep` absolute deadlines for `--duration-s`, with the CiA
//! 402 master enabling the drive and commanding zero torque. It prints, as hdrhistogram
//! percentiles (p50/p99/p99.9/max), the frame round-trip time (`group.tx_rx` from the call to
//! its return: the io_uring thread's send, the veth, the emulator's answer, the receive) and the
//! cycle thread's wake-up latency, and beside them cyclictest's wake-up latency over the same
//! window (if installed). A benchmark: it reports, it asserts nothing.
//!
//! `--pipeline`: instead of this binary's own cycle loop, the whole pipeline: `backdrive launch`
//! in real time on `--config` (default `configs/joint-a-ethercat.toml`) with `clock =
//! "realtime"` and `interface` = the veth end, the emulator with that config's joint-A physics,
//! cyclictest beside it. It prints the run's verdict, the pipeline's end-to-end latency
//! (sensor → actuator, from `report.json`) and the frame round trip measured inside the
//! back-end's `RtBus` (queued → reply processed, `extra.ethercat.reply_ns` of the plant's
//! stats), with the bus counters.
//!
//! Needs root (network namespace, raw sockets). Build the binaries first:
//! `cargo build --release -p ethercat-sim -p backdrive-bench -p launcher`, then
//! `target/release/ethercat --duration-s 60` or `target/release/ethercat --pipeline --duration-s 60`.

use backdrive_cia402::{CycleInput, Master, Scaling};
use backdrive_config::EthercatConfig;
use backdrive_ethercat::{check_image, configure, pack_outputs, unpack_inputs, EXPECTED_WKC};
use backdrive_rt::clock::{now_ns, sleep_until_ns};
use clap::Parser;
use ethercat_sim::netns::{self, ChildGuard, VethPair};
use ethercrab::{
    std::{ethercat_now, tx_rx_task_io_uring},
    MainDevice, MainDeviceConfig, PduStorage, Timeouts,
};
use futures_lite::future::block_on;
use hdrhistogram::Histogram;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(name = "ethercat")]
struct Args {
    /// Seconds of cyclic exchange measured.
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// Cycle period (µs); 500 = 2 kHz.
    #[arg(long, default_value_t = 500)]
    period_us: u64,
    /// Run cyclictest on this CPU beside the exchange (skipped if not installed).
    #[arg(long, default_value_t = 1)]
    ct_cpu: usize,
    /// SCHED_FIFO priority of the cycle thread, the io_uring thread and the emulator (0: leave
    /// them SCHED_OTHER). cyclictest runs at 80.
    #[arg(long, default_value_t = 80)]
    fifo_priority: i32,
    /// The emulator binary (default: `ethercat-sim` next to this binary).
    #[arg(long)]
    emulator: Option<PathBuf>,
    /// Run the pipeline (`backdrive launch`, real time) over the veth instead of this binary's
    /// own cycle loop.
    #[arg(long)]
    pipeline: bool,
    /// `--pipeline`: the launcher binary (default: `backdrive` next to this binary).
    #[arg(long)]
    backdrive: Option<PathBuf>,
    /// `--pipeline`: the launch.toml to run (its `[hardware.ethercat]` interface and the clock
    /// are replaced).
    #[arg(long, default_value = "configs/joint-a-ethercat.toml")]
    config: PathBuf,
}

/// `text` with `key = …` lines of the config set to `key = value` (the first such line).
fn set_key(text: &str, key: &str, value: &str) -> String {
    let mut done = false;
    text.lines()
        .map(|l| {
            let t = l.trim_start();
            if !done && t.starts_with(key) && t[key.len()..].trim_start().starts_with('=') {
                done = true;
                format!("{key} = {value}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn summary_row(name: &str, s: &backdrive_report::Summary) {
    let us = |v: u64| v as f64 / 1e3;
    println!(
        "{name:<34} p50 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>8.1}  µs  (n = {})",
        us(s.p50),
        us(s.p99),
        us(s.p999),
        us(s.max),
        s.count
    );
}

/// `--pipeline`: `backdrive launch` in real time over the veth pair, cyclictest beside it.
fn pipeline(a: &Args, pair: &VethPair, emulator_path: &std::path::Path) {
    let bin_dir = std::env::current_exe().ok().and_then(|e| e.parent().map(|d| d.to_path_buf())).unwrap_or_default();
    let backdrive = a.backdrive.clone().unwrap_or_else(|| bin_dir.join("backdrive"));
    if !backdrive.exists() {
        eprintln!(
            "ethercat: {} not found: `cargo build --release -p launcher` or pass --backdrive",
            backdrive.display()
        );
        std::process::exit(2);
    }
    let text = std::fs::read_to_string(&a.config).unwrap_or_else(|e| {
        eprintln!("ethercat: {}: {e}", a.config.display());
        std::process::exit(2)
    });
    let text = set_key(&text, "clock", "\"realtime\"");
    let text = set_key(&text, "interface", &format!("\"{}\"", pair.master));
    let text = set_key(&text, "period_us", &a.period_us.to_string());
    let dir = std::env::temp_dir().join(format!("backdrive-bench-ethercat-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let cfg = dir.join("launch.toml");
    std::fs::write(&cfg, text).expect("write the config");
    let mut emulator = ChildGuard(Some(
        pair.command(emulator_path)
            .args(["--interface", &pair.subdevice, "--watchdog-ms", "1000", "--config"])
            .arg(&cfg)
            .arg("--fifo-priority")
            .arg(a.fifo_priority.to_string())
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn ethercat-sim"),
    ));
    let mut emu_out = BufReader::new(emulator.0.as_mut().unwrap().stdout.take().unwrap());
    let mut ready = String::new();
    emu_out.read_line(&mut ready).expect("the emulator's ready line");
    if !ready.starts_with("ethercat-sim: ready") {
        eprintln!("ethercat: the emulator did not start: {ready:?}");
        std::process::exit(1);
    }
    let ct_json = dir.join("cyclictest.json");
    let ct = Command::new("cyclictest")
        .args(["-m", "-p", "80", "-i"])
        .arg(a.period_us.to_string())
        .args(["-q", "-h", "20000", "-a"])
        .arg(a.ct_cpu.to_string())
        .arg("-D")
        .arg(format!("{}", a.duration_s.ceil() as u64 + 1))
        .arg(format!("--json={}", ct_json.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok();
    println!(
        "== the pipeline over veth ({} ↔ {} in {}): backdrive launch in real time, {} µs period, {:.1} s, config {}; cyclictest {}",
        pair.master,
        pair.subdevice,
        pair.netns,
        a.period_us,
        a.duration_s,
        a.config.display(),
        if ct.is_some() { format!("beside it on CPU {}", a.ct_cpu) } else { "not installed".into() }
    );
    let out = dir.join("out");
    let o = Command::new(&backdrive)
        .arg("launch")
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .arg("--duration")
        .arg(a.duration_s.to_string())
        .output()
        .expect("run backdrive");
    let ct_thread = ct.and_then(|mut c| {
        let _ = c.wait();
        let text = std::fs::read_to_string(&ct_json).ok()?;
        backdrive_bench::parse_cyclictest_json(&text, 20000).ok()?.into_iter().next()
    });
    let _ = emulator.stop();
    let run = std::fs::read_dir(&out).ok().and_then(|d| d.flatten().map(|e| e.path()).find(|p| p.is_dir()));
    let Some(rep) = run.as_ref().and_then(|r| backdrive_report::Report::load(r).ok()) else {
        eprintln!("ethercat: the run wrote no report ({}):\n{}", o.status, String::from_utf8_lossy(&o.stderr));
        std::process::exit(1);
    };
    println!("verdict: {}", rep.verdict);
    match &rep.end_to_end_ns {
        Some(e) => summary_row("pipeline e2e (sensor → actuator)", e),
        None => println!("pipeline e2e: not in the report"),
    }
    let bus = rep.stages.plant.as_ref().and_then(|p| p.extra.ethercat.clone());
    match &bus {
        Some(b) => {
            match &b.reply_ns {
                Some(r) => summary_row("frame round trip (inside RtBus)", r),
                None => println!("frame round trip: not in the plant's stats"),
            }
            println!(
                "exchanges {}, lost {}, wrong working counters {}, late replies (after the reply budget) {}, TX/RX thread ended {} \
                 / restarted {}, drive enabled in {} exchanges, master fault {:?}",
                b.exchanges,
                b.lost,
                b.wrong_wkc,
                b.late_replies,
                b.io_ended,
                b.io_restarts,
                b.enabled_exchanges,
                b.master_fault
            );
        }
        None => println!("the plant's stats have no extra.ethercat"),
    }
    match ct_thread {
        Some(t) => {
            let q = |ppm: u32| t.hist.percentile(ppm).map_or("n/a".into(), |v| v.to_string());
            println!(
                "{:<34} p50 {:>8}  p99 {:>8}  p99.9 {:>8}  max {:>8}  µs  (n = {}, 1 µs bins)",
                format!("cyclictest (CPU {}, prio 80)", a.ct_cpu),
                q(500_000),
                q(990_000),
                q(999_000),
                t.max_us,
                t.cycles
            );
        }
        None => println!("cyclictest: not run (install rt-tests for the host's noise reference)"),
    }
    if let Some(l) = emu_out.lines().map_while(Result::ok).last() {
        println!("{l}");
    }
    println!("run folder: {}", run.map(|r| r.display().to_string()).unwrap_or_default());
}

const MAX_FRAMES: usize = 16;

/// The wake-up frame after a lost frame: the back-end's own.
use backdrive_ethercat::backend::WAKE_UP_FRAME as KICK;
const MAX_PDU_DATA: usize = PduStorage::element_size(1100);

fn set_fifo(prio: i32) -> bool {
    if prio <= 0 {
        return false;
    }
    // SAFETY: sched_setscheduler on the calling thread with a valid sched_param.
    unsafe {
        let p = libc::sched_param { sched_priority: prio };
        libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0
    }
}

fn row(name: &str, h: &Histogram<u64>) {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    println!(
        "{name:<34} p50 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>8.1}  µs  (n = {})",
        us(0.5),
        us(0.99),
        us(0.999),
        h.max() as f64 / 1e3,
        h.len()
    );
}

fn main() {
    let a = Args::parse();
    if let Err(why) = netns::available() {
        eprintln!("ethercat: cannot make the veth pair: {why}");
        std::process::exit(2);
    }
    let emulator_path = a.emulator.clone().unwrap_or_else(|| {
        std::env::current_exe().ok().and_then(|e| e.parent().map(|d| d.join("ethercat-sim"))).unwrap_or_default()
    });
    if !emulator_path.exists() {
        eprintln!(
            "ethercat: emulator binary {} not found: `cargo build --release -p ethercat-sim` or pass --emulator",
            emulator_path.display()
        );
        std::process::exit(2);
    }
    let pair = VethPair::create().unwrap_or_else(|e| {
        eprintln!("ethercat: {e}");
        std::process::exit(2)
    });
    if a.pipeline {
        pipeline(&a, &pair, &emulator_path);
        return;
    }
    let mut emulator = ChildGuard(Some(
        pair.command(&emulator_path)
            .args(["--interface", &pair.subdevice, "--watchdog-ms", "1000", "--physics", "joint-a"])
            .arg("--fifo-priority")
            .arg(a.fifo_priority.to_string())
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn ethercat-sim"),
    ));
    let mut emu_out = BufReader::new(emulator.0.as_mut().unwrap().stdout.take().unwrap());
    let mut ready = String::new();
    emu_out.read_line(&mut ready).expect("the emulator's ready line");
    if !ready.starts_with("ethercat-sim: ready") {
        eprintln!("ethercat: the emulator did not start: {ready:?}");
        std::process::exit(1);
    }

    static STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();
    let (tx, rx, pdu_loop) = STORAGE.try_split().expect("split once");
    let iface = pair.master.clone();
    let prio = a.fifo_priority;
    let bus = std::thread::Builder::new()
        .name("ecat-io-uring".into())
        .spawn(move || {
            set_fifo(prio);
            tx_rx_task_io_uring(&iface, tx, rx).map(|_| ())
        })
        .unwrap();
    let timeouts = Timeouts { pdu: Duration::from_millis(50), ..Default::default() };
    let md = MainDevice::new(pdu_loop, timeouts, MainDeviceConfig::default());
    let c = EthercatConfig { interface: pair.master.clone(), ..Default::default() };
    let group = block_on(md.init_single_group::<2, 32>(ethercat_now)).expect("init");
    block_on(configure(&md, &group, &c)).expect("configure");
    let group = block_on(group.into_op(&md)).expect("OP");
    let sd = group.subdevice(&md, 0).unwrap();
    check_image(sd.io_raw().inputs().len(), sd.io_raw().outputs().len(), &c).expect("process image");

    let period_ns = a.period_us * 1000;
    let cycles = (a.duration_s * 1e9 / period_ns as f64) as u64;
    let ct_json = std::env::temp_dir().join(format!("backdrive-bench-ethercat-{}.json", std::process::id()));
    let ct = Command::new("cyclictest")
        .args(["-m", "-p", "80", "-i"])
        .arg(a.period_us.to_string())
        .args(["-q", "-h", "20000", "-a"])
        .arg(a.ct_cpu.to_string())
        .arg("-D")
        .arg(format!("{}", a.duration_s.ceil() as u64))
        .arg(format!("--json={}", ct_json.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok();
    let fifo = set_fifo(a.fifo_priority);
    println!(
        "== ethercat over veth ({} ↔ {} in {}): {cycles} cycles at {} µs ({:.1} s), cycle + io_uring threads + emulator {}, cyclictest {}",
        pair.master,
        pair.subdevice,
        pair.netns,
        a.period_us,
        a.duration_s,
        if fifo { format!("SCHED_FIFO {}", a.fifo_priority) } else { "SCHED_OTHER".into() },
        if ct.is_some() { format!("beside it on CPU {}", a.ct_cpu) } else { "not installed".into() }
    );

    let mut rtt = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
    let mut wake = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
    let (mut lost, mut bad_wkc, mut overruns) = (0u64, 0u64, 0u64);
    let mut master = Master::new(Scaling::new(c.encoder_counts_per_rev, c.gear_ratio, c.rated_torque_nm));
    let mut out = master.output(0.0);
    let kick = ethercat_sim::wire::RawSocket::open(&pair.master).expect("raw socket for the wake-up frame");
    let t0 = now_ns() + 1_000_000;
    for k in 0..cycles {
        let release = t0 + k * period_ns;
        if now_ns() > release {
            overruns += 1;
        } else {
            sleep_until_ns(release);
        }
        let woke = now_ns();
        let _ = wake.record(woke.saturating_sub(release).max(1));
        pack_outputs(&out, &mut sd.outputs_raw_mut());
        let sent = now_ns();
        let r = block_on(group.tx_rx(&md));
        let back = now_ns();
        let input = match r {
            Ok(r) if r.working_counter == EXPECTED_WKC => {
                let _ = rtt.record((back - sent).max(1));
                CycleInput::Ok(unpack_inputs(&sd.inputs_raw()))
            }
            Ok(r) => {
                bad_wkc += 1;
                CycleInput::BadWkc { got: r.working_counter, expected: EXPECTED_WKC }
            }
            Err(_) => {
                lost += 1;
                // ethercrab 0.7.1's io_uring task stays blocked on a lost frame's reply: an
                // empty frame, echoed by the SubDevice and ignored by ethercrab, frees it.
                let _ = kick.send(&KICK);
                CycleInput::Lost
            }
        };
        if bus.is_finished() {
            println!("ethercat: the io_uring task ended at cycle {k} (a reply after its PDU timeout?): stopping");
            break;
        }
        master.receive(k, release, input);
        out = master.output(0.0);
    }
    let ct_thread = ct.and_then(|mut c| {
        let _ = c.wait();
        let text = std::fs::read_to_string(&ct_json).ok()?;
        let _ = std::fs::remove_file(&ct_json);
        backdrive_bench::parse_cyclictest_json(&text, 20000).ok()?.into_iter().next()
    });

    row("frame round trip (group.tx_rx)", &rtt);
    row("cycle thread wake-up latency", &wake);
    match ct_thread {
        Some(t) => {
            let q = |ppm: u32| t.hist.percentile(ppm).map_or("n/a".into(), |v| v.to_string());
            println!(
                "{:<34} p50 {:>8}  p99 {:>8}  p99.9 {:>8}  max {:>8}  µs  (n = {}, 1 µs bins)",
                format!("cyclictest (CPU {}, prio 80)", a.ct_cpu),
                q(500_000),
                q(990_000),
                q(999_000),
                t.max_us,
                t.cycles
            );
        }
        None => println!("cyclictest: not run (install rt-tests for the host's noise reference)"),
    }
    println!(
        "lost frames {lost}, wrong working counters {bad_wkc}, releases already past at wake-up {overruns}; \
         master state {:?}",
        master.state()
    );

    drop(sd);
    drop(group);
    // SAFETY: the group is not used again; every frame has returned or timed out.
    let _ = unsafe { md.release_all() };
    let t = std::time::Instant::now();
    while !bus.is_finished() && t.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = emulator.stop();
    if let Some(l) = emu_out.lines().map_while(Result::ok).last() {
        println!("{l}");
    }
    if !bus.is_finished() {
        println!("ethercat: the io_uring thread did not exit (blocked on a lost frame's reply)");
        std::process::exit(0);
    }
}
