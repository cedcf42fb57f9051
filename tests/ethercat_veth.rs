//! Layer 2 of the EtherCAT back-end, in the pipeline: the real I/O path in real time. The test
//! makes a network namespace and a veth pair (`ethercat_sim::netns`), runs the `ethercat-sim`
//! binary inside the namespace on one end, and runs `backdrive launch` **in real time** (no
//! `--sim`) on `configs/joint-a-ethercat.toml` with `interface` = the other end: the hardware
//! process's `RtBus` drives ethercrab's `tx_rx_task_io_uring` on its own thread, one LRW per
//! period, against the emulator's raw socket.
//!
//! Behaviour, never timing, is asserted:
//! 1. A clean 2 s run: a truthful verdict (OK or MISSES on a noisy host, never a bus fault),
//!    `extra.ethercat` with exchanges ≈ cycles, none lost, the drive enabled throughout, the
//!    frame round trip recorded; the trace's motor angle goes toward the a1-step's 20π rad.
//! 2. A lost frame (SIGUSR1 to the emulator: it drops the next cyclic frame) mid-run: the master
//!    latches `Bus { cycle: N }`, the trace's applied torque is zero from cycle N + 1 at the latest
//!    (within 2 periods) to the end, the verdict DEGRADED; the wake-up frame got ethercrab's
//!    io_uring task going again (the frames after the lost one came back).
//! 3. A late reply (SIGRTMIN: the next cyclic frame is answered after the next frame's reply),
//!    which ends ethercrab 0.7.1's io_uring task with `InvalidIndex`: a bus fault the same way,
//!    DEGRADED, and the spare TX/RX thread was started (`io_restarts` = 1; when it survives,
//!    `io_ended` = 1 and the frames after it came back; in some runs here it ends too, not
//!    understood yet, which the test prints).
//! 4. A drive fault (SIGRTMIN+1): `Drive { cycle: N }`, zero torque within 2 periods, DEGRADED.
//!
//! Needs root (or CAP_NET_ADMIN + CAP_NET_RAW + CAP_SYS_ADMIN) and `ip`; without them it prints
//! one `SKIP` line and passes.

use backdrive_e2e::*;
use ethercat_sim::netns::{self, ChildGuard, VethPair};
use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::Duration;

const ETHERCAT: &str = "configs/joint-a-ethercat.toml";

/// The emulator in the namespace and the pair (dropped in that order).
struct Segment {
    _emulator: ChildGuard,
    pid: i32,
    _pair: VethPair,
}

fn segment(pair: VethPair, cfg: &std::path::Path) -> Segment {
    let mut child = pair
        .command(ethercat_sim())
        .arg("--interface")
        .arg(&pair.subdevice)
        .arg("--config")
        .arg(cfg)
        // The emulator at SCHED_FIFO (memory locked) below the hardware process, so that its
        // replies come back within the back-end's reply budget on a busy host; the watchdog
        // is long enough for the gap between start-up and the first cycle.
        .args(["--fifo-priority", "80", "--watchdog-ms", "1000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn ethercat-sim");
    let pid = child.id() as i32;
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let line = lines.next().expect("the emulator's ready line").unwrap();
    assert!(line.starts_with("ethercat-sim: ready on"), "{line}");
    // Its stats line at the exit, printed (the pipe stays open).
    std::thread::spawn(move || lines.map_while(Result::ok).for_each(|l| println!("{l}")));
    Segment { _emulator: ChildGuard(Some(child)), pid, _pair: pair }
}

/// The shipped EtherCAT config in real time on `interface`, `duration_s` long.
fn realtime_config(dir: &std::path::Path, interface: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string(root().join(ETHERCAT)).unwrap();
    let text = edited_config(
        text,
        ETHERCAT,
        &[
            ("clock = \"sim\"", "clock = \"realtime\""),
            ("duration_s = 4.0", "duration_s = 2.0"),
            ("interface = \"\"", &format!("interface = \"{interface}\"")),
            // This VM delays a reply by up to some 40 ms now and then (the TX/RX path starved
            // by the other load); a frame given up whose reply still comes ends ethercrab's
            // io_uring task, so the test waits longer than the 10 ms default (and less than the
            // launcher's hang limit, 200 cycles = 100 ms).
            ("joint_torque = {", "reply_give_up_us = 50000\njoint_torque = {"),
        ],
        "",
    );
    let p = dir.join("launch.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The cycle in a latched fault's text (`Bus { cycle: 1234, .. }`).
fn fault_cycle(fault: &str) -> usize {
    let at = fault.find("cycle: ").unwrap_or_else(|| panic!("no cycle in {fault}")) + 7;
    fault[at..].split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
}

/// What the test does to the emulator 1 s into a run.
#[derive(Debug, Clone, Copy)]
enum Inject {
    /// Sends it this signal (its fault injections, SIGKILL, SIGSTOP).
    Signal(i32),
    /// Stops it (SIGSTOP) for this long, then lets it go on (SIGCONT): a stalled drive.
    Stall(Duration),
}

/// One real-time run's outcome.
struct Run {
    rep: Report,
    trace: Vec<TraceRow>,
    dir: std::path::PathBuf,
    /// The launcher's exit code.
    code: Option<i32>,
    /// The cycle in which the injection was made (its CLOCK_MONOTONIC instant against the run's
    /// T0): the fault it causes latches at or after it.
    injected_at: Option<usize>,
}

/// CLOCK_MONOTONIC (ns), the pipeline's clock.
fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One real-time run; `inject`: what is done to the emulator 1 s into it.
fn run(name: &str, inject: Option<Inject>) -> Run {
    let dir = tmpdir(name);
    let pair = VethPair::create().expect("veth pair and namespace");
    let cfg = realtime_config(&dir, &pair.master);
    let seg = segment(pair, &cfg);
    let out = dir.join("out");
    let (mut child, _pids) = launch_in_background_with(&cfg, &out, &[]);
    let mut injected_ns = None;
    if let Some(inject) = inject {
        std::thread::sleep(Duration::from_millis(1000));
        injected_ns = Some(monotonic_ns());
        match inject {
            Inject::Signal(sig) => send_signal(seg.pid, sig),
            Inject::Stall(d) => {
                send_signal(seg.pid, SIGSTOP);
                std::thread::sleep(d);
                send_signal(seg.pid, libc::SIGCONT);
            }
        }
    }
    let t0 = std::time::Instant::now();
    let st = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the run did not end");
        std::thread::sleep(Duration::from_millis(20));
    };
    let o = child.wait_with_output().unwrap();
    let log = format!("{st}\n{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    drop(seg);
    let run = run_dir(&out).unwrap_or_else(|| panic!("no run folder: {log}"));
    let rep = report(&run);
    println!("{name}: {}\n{log}", rep.verdict);
    let injected_at = injected_ns.map(|t| (t.saturating_sub(rep.t0_ns) / rep.period_ns.max(1)) as usize);
    Run { trace: trace(&run), rep, dir, code: st.code(), injected_at }
}

/// The latched fault of `what` came from the injection: at or after its cycle (the signal is
/// taken with the next cyclic frame), and within `within` cycles of it.
fn caused_by_the_injection(k: usize, r: &Run, within: usize, what: &str) {
    let at = r.injected_at.expect("an injection");
    assert!(k + 2 >= at && k <= at + within, "{what}: the fault at cycle {k}, the injection at cycle {at} (+{within})");
}

/// The run's give-up time in cycles (`reply_give_up_us` = 50 ms of [`realtime_config`] at 2 kHz):
/// a frame not back by then latches the bus fault.
const GIVE_UP_CYCLES: usize = 100;

/// The trace's applied torque is zero from at most one cycle after the fault's (cycle `k`) to
/// the end, and was not before it. `silent`: the cycles before `k` in which the drive may have
/// been silent already (a frame not back latches only at its give-up time; meanwhile the
/// samples are not valid and the pipeline holds, then zeroes its command): the motor was
/// driven in the 50 cycles before those.
fn zero_within_two_periods(t: &[TraceRow], k: usize, what: &str, silent: usize) {
    let i = t.iter().position(|r| r.cycle as usize == k).unwrap_or_else(|| panic!("{what}: cycle {k} in the trace"));
    assert!(i >= 50 + silent, "{what}: the fault came too early ({k})");
    let driven = t[i - 50 - silent..i - silent].iter().filter(|r| r.tau_m_nm != 0.0).count();
    assert!(driven >= 40, "{what}: the motor was driven before the fault ({driven} of 50 cycles)");
    let first_zero = t[i - 50..].iter().position(|r| r.tau_m_nm == 0.0 && r.cycle as usize >= k).unwrap() + i - 50;
    println!("{what}: fault at cycle {k}, applied torque zero from cycle {}", t[first_zero].cycle);
    assert!(
        t[first_zero].cycle as usize <= k + 1,
        "{what}: zero at cycle {}, more than 2 periods after {k}",
        t[first_zero].cycle
    );
    assert!(t[first_zero..].iter().all(|r| r.tau_m_nm == 0.0), "{what}: the fault latches (zero to the end)");
}

#[test]
fn the_pipeline_drives_the_emulated_drive_over_veth_in_real_time() {
    if let Err(why) = netns::available() {
        require(false, &format!("the pipeline over veth in real time (backdrive launch ↔ ethercat-sim): {why}"));
        return;
    }
    let _slot = real_time_slot();
    let mut dirs = Vec::new();

    // 1. Clean.
    let Run { rep, trace: t, dir, .. } = run("ecat-veth-clean", None);
    dirs.push(dir);
    assert!(matches!(rep.verdict_class, VerdictClass::Ok | VerdictClass::Misses), "{}", rep.verdict);
    let p = rep.plant();
    let bus = p.ethercat.clone().expect("the bus figures");
    println!("clean: {} cycles, {bus:?}", p.cycles);
    assert!(p.cycles >= 1000, "{}", p.cycles);
    // Start-up's enabling exchanges, one per cycle, the shutdown's four.
    // A cycle whose frame was still out (late) or that the loop skipped sent none.
    assert!(bus.exchanges + bus.late_cycles + bus.skipped_cycles >= p.cycles, "{bus:?}");
    assert!(bus.exchanges <= p.cycles + 40, "{bus:?}");
    assert_eq!((bus.lost, bus.wrong_wkc, bus.io_ended), (0, 0, 0), "{bus:?}");
    assert_eq!(bus.master_fault, None);
    // Every exchange after start-up's enabling ones and before the shutdown's quick stop.
    assert!(bus.enabled_exchanges + 40 >= bus.exchanges, "the drive was enabled throughout: {bus:?}");
    let reply = bus.reply_ns.expect("the frame round trip in real time");
    // Every frame answered in its cycle's budget has its round trip; the others came back in a
    // later cycle (late replies), but for one that may be out at the end.
    assert!(reply.count <= bus.exchanges && reply.count + bus.late_replies + 1 >= bus.exchanges, "{reply:?} {bus:?}");
    let target = 20.0 * std::f64::consts::PI;
    let after_step: Vec<_> = t.iter().filter(|r| r.ref_rad == target).collect();
    assert!(after_step.len() > 1000, "the step was commanded");
    let (a, b) = (after_step[0].theta_m_rad, t.last().unwrap().theta_m_rad);
    assert!((target - b).abs() < 0.5 * (target - a).abs(), "θ_m went toward 20π rad: {a} → {b}");

    // 2.–4. Faults by signal 1 s in.
    for (what, sig, cause) in [
        ("lost frame", libc::SIGUSR1, "Bus"),
        ("late reply", libc::SIGRTMIN(), "Bus"),
        ("drive fault", libc::SIGRTMIN() + 1, "Drive"),
    ] {
        let name = format!("ecat-veth-{}", what.replace(' ', "-"));
        let mut r = run(&name, Some(Inject::Signal(sig)));
        // A frame the host lost before the injection (a stall of the TX/RX thread or the
        // emulator longer than the back-end's give-up time) latches first: the injected fault
        // cannot be checked in that run; one more run, said so.
        let first = |r: &Run| r.rep.plant().ethercat.as_ref().and_then(|b| b.master_fault.as_deref().map(fault_cycle));
        if first(&r).is_some_and(|k| k + 2 < r.injected_at.unwrap()) {
            println!("{what}: the host lost a frame at cycle {:?}, before the injection: run again", first(&r));
            dirs.push(r.dir);
            r = run(&format!("{name}-again"), Some(Inject::Signal(sig)));
        }
        let (rep, t) = (&r.rep, &r.trace);
        dirs.push(r.dir.clone());
        assert_eq!(rep.verdict_class, VerdictClass::Degraded, "{what}: {}", rep.verdict);
        let p = rep.plant();
        let bus = p.ethercat.clone().expect("the bus figures");
        println!("{what}: {} cycles, {bus:?}", p.cycles);
        let fault = bus.master_fault.clone().unwrap_or_default();
        assert!(fault.starts_with(cause), "{what}: {fault}");
        // A lost or late frame latches at its give-up time; a drive fault at once.
        let silent = if cause == "Bus" { GIVE_UP_CYCLES } else { 0 };
        caused_by_the_injection(fault_cycle(&fault), &r, silent + 20, what);
        zero_within_two_periods(t, fault_cycle(&fault), what, silent);
        match what {
            // The wake-up frame: only the dropped frame was lost.
            "lost frame" => assert!(bus.lost >= 1 && bus.lost <= 3 && bus.io_ended == 0, "{what}: {bus:?}"),
            // The TX/RX thread ended once and the spare took over: frames came back after it.
            // The TX/RX thread ended and the spare was started. Known open: in some runs here
            // the spare's task ends too (io_ended 2; cause not found yet), after which every
            // cycle is lost; the motor is at zero either way. When the spare survives, frames
            // come back after it.
            // The TX/RX thread ended on the late reply and the spare took over once, after the
            // give-up time (so that no late reply of the first thread's frames reaches it), and
            // survived: the frames of the run's second half were answered.
            "late reply" => {
                assert_eq!((bus.io_ended, bus.io_restarts), (1, 1), "{what}: {bus:?}");
                let k = fault_cycle(&fault) as u64;
                let answered = bus.reply_ns.map_or(0, |h| h.count) + bus.late_replies;
                assert!(answered >= k + 1000, "{what}: frames came back after the spare started: {bus:?}");
            }
            _ => assert_eq!(bus.lost, 0, "{what}: {bus:?}"),
        }
    }
    for d in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// A drive that stops answering, or answers garbage, faults the bus; the hardware process does
/// not hang. For each of the emulator killed (SIGKILL), stopped for good (SIGSTOP), stalled for
/// 200 ms (SIGSTOP, then SIGCONT), answering plausible garbage (SIGRTMIN+2: headers kept, data
/// and working counters pseudo-random) and answering random bytes (SIGRTMIN+3), 1 s into a 2 s
/// real-time run:
/// - the master latches a bus fault (`Bus { cycle: N }`), the verdict is DEGRADED and the
///   launcher exits 4 (not FAILED by a hung plant, exit 1);
/// - the applied torque is zero from cycle N + 1 at the latest to the end;
/// - the plant's stats are written and its cycles went on to the run's end: the trace's last
///   cycle is within 10 % of the 4000 cycles of 2 s at 2 kHz (each cycle's wait for its frame
///   is bounded by the reply budget, 100 µs, not by the give-up time or the launcher's hang
///   limit).
#[test]
fn a_silent_or_garbling_drive_faults_the_bus_and_the_loop_goes_on() {
    if let Err(why) = netns::available() {
        require(false, &format!("the pipeline over veth (silent drive): {why}"));
        return;
    }
    let _slot = real_time_slot();
    let mut dirs = Vec::new();
    for (what, inject) in [
        ("killed", Inject::Signal(SIGKILL)),
        ("stopped", Inject::Signal(SIGSTOP)),
        ("stalled 200 ms", Inject::Stall(Duration::from_millis(200))),
        ("plausible garbage", Inject::Signal(libc::SIGRTMIN() + 2)),
        ("random bytes", Inject::Signal(libc::SIGRTMIN() + 3)),
    ] {
        let name = format!("ecat-veth-{}", what.replace(' ', "-"));
        let r = run(&name, Some(inject));
        let (rep, t, code) = (&r.rep, &r.trace, r.code);
        dirs.push(r.dir.clone());
        assert_eq!(rep.verdict_class, VerdictClass::Degraded, "{what}: {}", rep.verdict);
        assert_eq!(code, Some(4), "{what}: DEGRADED exits 4: {}", rep.verdict);
        let p = rep.plant();
        let bus = p.ethercat.clone().expect("the bus figures");
        println!("{what}: {} cycles, {bus:?}", p.cycles);
        let fault = bus.master_fault.clone().unwrap_or_default();
        assert!(fault.starts_with("Bus"), "{what}: a bus fault latched: {fault}");
        let k = fault_cycle(&fault);
        caused_by_the_injection(k, &r, GIVE_UP_CYCLES + 20, what);
        zero_within_two_periods(t, k, what, GIVE_UP_CYCLES);
        let after = t.iter().filter(|r| r.cycle as usize > k).count();
        assert!(after > 1000, "{what}: {after} traced cycles after the latch");
        let last = t.last().map_or(0, |r| r.cycle);
        assert!(last >= 3600, "{what}: the loop went on to the end: last traced cycle {last} of ~4000");
        assert!(p.cycles >= 3600, "{what}: the plant's cycles {}", p.cycles);
        // The real-time cycle's wait, its frame kept in flight, the give-up and the wake-up
        // frame allocate nothing on the cycle's thread: the hardware loop asserts it every cycle
        // (`OwnAllocations`, a debug assertion: this test's build has them), and a cycle that
        // allocated would have aborted the process (FAILED, not DEGRADED). The process-wide
        // meter does see the TX/RX thread's own allocations as it ends on a bad frame.
        assert!(cfg!(debug_assertions), "the per-cycle allocation assertion needs a debug build");
    }
    for d in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// A drive that stalls for less than the give-up time (20 ms of 50) is late, not faulted: the
/// cycles without its replies have no fresh inputs (`late_cycles`, at least the 40 periods of
/// the stall less the budget's share), the replies that came after their cycle are counted
/// (`late_replies`) and not used, no fault latches, the drive stays enabled, the verdict is not
/// DEGRADED, and the frames go on being answered in time after it.
#[test]
fn a_drive_stalled_shorter_than_the_give_up_time_is_late_not_faulted() {
    if !require(netns::available().is_ok(), "the pipeline over veth (short stall): no netns/veth here") {
        return;
    }
    let _slot = real_time_slot();
    let r = run("ecat-veth-short-stall", Some(Inject::Stall(Duration::from_millis(20))));
    let bus = r.rep.plant().ethercat.clone().expect("the bus figures");
    println!("short stall: {bus:?}");
    assert!(matches!(r.rep.verdict_class, VerdictClass::Ok | VerdictClass::Misses), "{}", r.rep.verdict);
    assert_eq!((bus.master_fault.as_deref(), bus.lost), (None, 0), "{bus:?}");
    assert!(bus.late_replies >= 1, "the reply after the stall came in a later cycle: {bus:?}");
    assert!(bus.late_cycles >= 30, "the stall's cycles had no fresh inputs: {bus:?}");
    // Every answered frame but start-up's (up to 40) had the drive enabled; a late one's reply
    // is not used, so it is not counted either way.
    assert!(bus.enabled_exchanges + bus.late_replies + 40 >= bus.exchanges, "the drive stayed enabled: {bus:?}");
    let late_rows = r
        .trace
        .iter()
        .filter(|row| r.injected_at.is_some_and(|a| (a..a + 200).contains(&(row.cycle as usize))))
        .count();
    assert!(late_rows >= 150, "the stall's cycles are in the trace: {late_rows}");
    let _ = std::fs::remove_dir_all(&r.dir);
}
