//! `transport`: one event hop, iceoryx2's default event (a Unix datagram socket) against a
//! semaphore in shared memory (`iceoryx2_cal::event::SemaphoreShmCountingBitSet`, through a
//! custom service type), measured in the same run, interleaved round by round.
//!
//! Two processes on one CPU, as the pipeline's chain runs: a leader at SCHED_FIFO `--prio`
//! releases every `--period-us` on an absolute `clock_nanosleep` schedule, stamps
//! CLOCK_MONOTONIC into a sample, sends it and notifies; a follower one priority higher waits
//! for the event, takes the sample and records wake − stamp (the hop: publish → downstream
//! wake) in an HDR histogram. The UDS follower waits as the pipeline does (`ppoll` on the
//! listener's socket with the deadline, then `try_wait`); the semaphore follower can only use
//! `blocking_wait` (its Listener has no descriptor and its `timed_wait` polls). The leader
//! also records the cost of its send + notify. It prints per-transport percentiles and the
//! ratio semaphore / socket per round and overall. A benchmark: it asserts nothing.

use clap::Parser;
use hdrhistogram::Histogram;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::process::{Command, Stdio};
use std::time::Duration;

use backdrive_rt::sem_service::SemService;

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("backdrive::bench::Hop_v1")]
struct Hop {
    seq: u64,
    stamp_ns: u64,
}

#[derive(Parser, Debug, Clone)]
#[command(name = "transport")]
struct Args {
    /// Rounds; each round measures both transports, one after the other (order alternates).
    #[arg(long, default_value_t = 6)]
    rounds: u32,
    /// Seconds per transport and round.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Release period of the leader (µs).
    #[arg(long, default_value_t = 500)]
    period_us: u64,
    /// CPU both processes run on.
    #[arg(long, default_value_t = 1)]
    cpu: usize,
    /// SCHED_FIFO priority of the leader; the follower runs one higher (same-core preemption).
    #[arg(long, default_value_t = 77)]
    prio: i32,
    /// Internal: run as the follower of this transport ("uds" or "sem") and service.
    #[arg(long, hide = true)]
    follow: Option<String>,
    #[arg(long, hide = true)]
    service: Option<String>,
    #[arg(long, hide = true)]
    cycles: Option<u64>,
}

fn now_ns() -> u64 {
    backdrive_rt::clock::now_ns()
}

fn rt_setup(cpu: usize, prio: i32) -> bool {
    // SAFETY: plain libc calls with valid arguments.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        let a = libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0;
        let p = libc::sched_param { sched_priority: prio };
        let s = libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0;
        let m = libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0;
        a && s && m
    }
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("histogram bounds")
}

fn node<S: iceoryx2::service::Service>(name: &str) -> Node<S> {
    NodeBuilder::new()
        .name(&NodeName::new(name).unwrap())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .expect("node")
}

fn ports<S: iceoryx2::service::Service>(
    node: &Node<S>,
    service: &str,
) -> (
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, Hop, ()>,
    iceoryx2::service::port_factory::event::PortFactory<S>,
) {
    let name: ServiceName = service.try_into().unwrap();
    let ps = node
        .service_builder(&name)
        .publish_subscribe::<Hop>()
        .history_size(0)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .expect("pubsub");
    let ev = node.service_builder(&name).event().open_or_create().expect("event");
    (ps, ev)
}

/// Leader side of one transport for `cycles` releases; returns the send+notify cost, the
/// follower's hop latencies and whether the follower got its real-time set-up.
fn lead<S: iceoryx2::service::Service>(
    args: &Args,
    transport: &str,
    service: &str,
    cycles: u64,
) -> (Histogram<u64>, Histogram<u64>, bool) {
    let node = node::<S>("hop-leader");
    let (ps, ev) = ports(&node, service);
    let publisher = ps.publisher_builder().create().expect("publisher");
    let notifier = ev.notifier_builder().create().expect("notifier");
    let me = std::env::current_exe().unwrap();
    let child = Command::new(me)
        .args(["--follow", transport, "--service", service, "--cycles", &cycles.to_string()])
        .args(["--cpu", &args.cpu.to_string(), "--prio", &(args.prio + 1).to_string()])
        .args(["--period-us", &args.period_us.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn follower");
    // Wait until the follower's subscriber exists.
    let t_end = std::time::Instant::now() + Duration::from_secs(10);
    while ps.dynamic_config().number_of_subscribers() == 0 && std::time::Instant::now() < t_end {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(50));
    let _ = publisher.update_connections();
    let mut cost = histogram();
    let p = args.period_us * 1000;
    let t0 = (now_ns() + 20_000_000).div_ceil(p) * p;
    for k in 0..cycles + 50 {
        backdrive_rt::clock::sleep_until_ns(t0 + k * p);
        let a = now_ns();
        let s = publisher.loan_uninit().unwrap().write_payload(Hop { seq: k, stamp_ns: a });
        let _ = s.send();
        let _ = notifier.notify();
        cost.saturating_record(now_ns() - a);
    }
    let out = child.wait_with_output().expect("follower");
    let text = String::from_utf8_lossy(&out.stdout);
    let (mode, data) = text.trim().split_once(' ').unwrap_or(("?", ""));
    let mut hop = histogram();
    for pair in data.split_whitespace() {
        if let Some((v, n)) = pair.split_once(':') {
            let _ = hop.record_n(v.parse().unwrap_or(1), n.parse().unwrap_or(0));
        }
    }
    (cost, hop, mode == "rt")
}

/// Follower: waits for each hop and writes its histogram (value:count pairs) to stdout.
fn follow<S: iceoryx2::service::Service>(args: &Args, service: &str, cycles: u64)
where
    iceoryx2::port::listener::Listener<S>: FdOrBlocking,
{
    let node = node::<S>("hop-follower");
    let (ps, ev) = ports(&node, service);
    let subscriber = ps.subscriber_builder().create().expect("subscriber");
    let listener = ev.listener_builder().create().expect("listener");
    let ok = rt_setup(args.cpu, args.prio);
    let mut h = histogram();
    let mut n = 0u64;
    let p = args.period_us * 1000;
    while n < cycles {
        let mut got = false;
        while let Ok(Some(s)) = subscriber.receive() {
            let w = now_ns();
            h.saturating_record(w.saturating_sub(s.payload().stamp_ns).max(1));
            n += 1;
            got = true;
        }
        if !got {
            listener.wait_for_event(now_ns() + 4 * p);
        }
    }
    let pairs: Vec<String> =
        h.iter_recorded().map(|v| format!("{}:{}", v.value_iterated_to(), v.count_at_value())).collect();
    println!("{} {}", if ok { "rt" } else { "untuned" }, pairs.join(" "));
}

/// How a follower waits: the socket listener as the pipeline does (ppoll with a deadline,
/// then try_wait); the semaphore one in `blocking_wait`.
trait FdOrBlocking {
    fn wait_for_event(&self, deadline_ns: u64);
}

impl FdOrBlocking for iceoryx2::port::listener::Listener<ipc::Service> {
    fn wait_for_event(&self, deadline_ns: u64) {
        let rem = deadline_ns.saturating_sub(now_ns());
        let ts = libc::timespec { tv_sec: (rem / 1_000_000_000) as _, tv_nsec: (rem % 1_000_000_000) as _ };
        // SAFETY: the descriptor is used only for this poll while the listener lives.
        let fd = unsafe { self.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd and timespec.
        if unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) } > 0 {
            let _ = self.try_wait(|_| {});
        }
    }
}

impl FdOrBlocking for iceoryx2::port::listener::Listener<SemService> {
    fn wait_for_event(&self, _deadline_ns: u64) {
        let _ = self.blocking_wait(|_| {});
    }
}

fn row(label: &str, h: &Histogram<u64>) -> String {
    let q = |p: f64| h.value_at_quantile(p) as f64 / 1000.0;
    format!(
        "{label:<28} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1}",
        h.len(),
        q(0.5),
        q(0.9),
        q(0.99),
        q(0.999),
        h.max() as f64 / 1000.0
    )
}

fn main() {
    let args = Args::parse();
    if let (Some(t), Some(svc), Some(c)) = (&args.follow, &args.service, args.cycles) {
        match t.as_str() {
            "uds" => follow::<ipc::Service>(&args, svc, c),
            _ => follow::<SemService>(&args, svc, c),
        }
        return;
    }
    let cycles = (args.seconds * 1e6 / args.period_us as f64) as u64;
    let leader_ok = rt_setup(args.cpu, args.prio);
    println!(
        "transport: one event hop on CPU {}, leader FIFO {} → follower FIFO {} (same-core preemption), {} × {} s per \
         transport, period {} µs{}",
        args.cpu,
        args.prio,
        args.prio + 1,
        args.rounds,
        args.seconds,
        args.period_us,
        if leader_ok { "" } else { " (untuned: SCHED_FIFO/affinity/mlockall refused)" }
    );
    let mut hop = [histogram(), histogram()];
    let mut cost = [histogram(), histogram()];
    let names = ["uds (iceoryx2 default)", "semaphore (shm)"];
    let mut ratios = Vec::new();
    let mut follower_rt = true;
    println!(
        "{:<28} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}   (µs)",
        "hop latency", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    for r in 0..args.rounds {
        let order = if r % 2 == 0 { [0, 1] } else { [1, 0] };
        let mut round = [histogram(), histogram()];
        for i in order {
            let svc = format!("backdrive/bench/hop/{}/{r}/{i}", std::process::id());
            let (c, h, ok) = if i == 0 {
                lead::<ipc::Service>(&args, "uds", &svc, cycles)
            } else {
                lead::<SemService>(&args, "sem", &svc, cycles)
            };
            follower_rt &= ok;
            cost[i].add(&c).unwrap();
            hop[i].add(&h).unwrap();
            round[i] = h;
        }
        let p50 = |h: &Histogram<u64>| h.value_at_quantile(0.5) as f64;
        let p99 = |h: &Histogram<u64>| h.value_at_quantile(0.99) as f64;
        let (r50, r99) = (p50(&round[1]) / p50(&round[0]), p99(&round[1]) / p99(&round[0]));
        ratios.push((r50, r99));
        println!("{}", row(&format!("round {} {}", r + 1, names[0]), &round[0]));
        println!("{}", row(&format!("round {} {}", r + 1, names[1]), &round[1]));
        println!("{:<28} p50 {r50:.2}, p99 {r99:.2}", format!("round {} sem / uds", r + 1));
    }
    println!("all rounds:");
    for i in 0..2 {
        println!("{}", row(names[i], &hop[i]));
    }
    for i in 0..2 {
        println!("{}", row(&format!("leader send+notify, {}", if i == 0 { "uds" } else { "sem" }), &cost[i]));
    }
    let mut r50: Vec<f64> = ratios.iter().map(|r| r.0).collect();
    let mut r99: Vec<f64> = ratios.iter().map(|r| r.1).collect();
    r50.sort_by(f64::total_cmp);
    r99.sort_by(f64::total_cmp);
    println!(
        "semaphore / socket hop latency, median over rounds: p50 {:.2} (range {:.2}–{:.2}), p99 {:.2} (range {:.2}–{:.2}){}",
        r50[r50.len() / 2],
        r50[0],
        r50[r50.len() - 1],
        r99[r99.len() / 2],
        r99[0],
        r99[r99.len() - 1],
        if follower_rt { "" } else { " (follower untuned)" }
    );
}
