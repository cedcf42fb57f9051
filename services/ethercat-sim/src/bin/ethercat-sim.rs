//! `ethercat-sim`: the CiA 402 drive emulator on a network interface. It opens an `AF_PACKET`
//! raw socket (EtherType 0x88A4) on `--interface` and answers every EtherCAT frame through
//! [`Emulator::process`] (source MAC: the master's with the locally-administered bit), whatever
//! the frame's source MAC (only frames this host sent itself, `PACKET_OUTGOING`, are not
//! input). At each cyclic frame (one with a logical datagram) the drive and the joint-A physics
//! behind it (the loopback plant's model, from `--config`'s `[plant]`) advance by the time since
//! the previous cyclic frame on the ESC's clock, in whole periods of `--config`'s
//! `pipeline` period ([`Emulator::step_to`]); between frames the ESC's clock still runs, so the
//! SM watchdog drops the drive to SAFE-OP when the frames stop.
//!
//! Fault injection, counted in cyclic frames from the command line (`--drop-every`,
//! `--wrong-wkc-every`, `--late-every`, `--drive-fault-at`), or at run time by signal for the
//! next cyclic frame: SIGUSR1 drops it, SIGUSR2 gives it a wrong working counter, SIGRTMIN
//! answers it late (after the next frame's reply), SIGRTMIN+1 raises a drive fault
//! (`--drive-fault-code`). Two more turn the drive into a faulty one for good, from the next
//! cyclic frame to the end: SIGRTMIN+2 answers every frame with **plausible garbage** (the
//! reply's Ethernet and EtherCAT headers and each datagram's header kept, its data and working
//! counter replaced by pseudo-random bytes), SIGRTMIN+3 with **random bytes** (the Ethernet
//! header kept, so that the master's socket takes the frame; the rest, of a random length,
//! pseudo-random). The master's side of these is `tests/ethercat_faults.rs`.
//!
//! Prints `ethercat-sim: ready on IF` when the socket is open, and one stats line on exit.
//! SIGTERM/SIGINT stop it cleanly (exit 0). The loop allocates nothing: three fixed frame
//! buffers; every wait is a `poll` with a 5 ms timeout.

use backdrive_cia402::Scaling;
use backdrive_config::{EthercatConfig, LaunchConfig};
use clap::{Parser, ValueEnum};
use ethercat_sim::wire::{self, RawSocket};
use ethercat_sim::{esc, sii::Identity, DrivePhysics, Emulator, NoPhysics, MAX_FRAME};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Physics {
    /// The loopback plant's joint A (the same code as the loopback back-end).
    JointA,
    /// A still joint (protocol tests).
    None,
}

#[derive(Parser, Debug)]
#[command(name = "ethercat-sim", about = "CiA 402 drive emulator on a raw socket")]
struct Args {
    /// Network interface to answer on (e.g. one end of a veth pair).
    #[arg(long)]
    interface: String,
    /// launch.toml: `[plant]` for the joint-A physics and `[hardware.ethercat]` for the
    /// identity and scaling (default: the built-in defaults, the emulator's own identity).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The joint behind the drive.
    #[arg(long, value_enum, default_value = "joint-a")]
    physics: Physics,
    /// SM watchdog time (ms, 0.1 ms resolution, at most 6553; 0 disables it).
    #[arg(long, default_value_t = 100.0)]
    watchdog_ms: f64,
    /// Drop (do not answer) every N-th cyclic frame (0: never).
    #[arg(long, default_value_t = 0)]
    drop_every: u64,
    /// Every N-th cyclic frame's logical working counter is off by one (0: never).
    #[arg(long, default_value_t = 0)]
    wrong_wkc_every: u64,
    /// Every N-th cyclic frame is answered late, after the next frame's reply (0: never).
    #[arg(long, default_value_t = 0)]
    late_every: u64,
    /// Raise a drive fault at this cyclic frame (counted from 1).
    #[arg(long)]
    drive_fault_at: Option<u64>,
    /// SCHED_FIFO priority of the emulator (0: SCHED_OTHER), with its memory locked; for the
    /// bench, so that the round trip measures the path, not the emulator's scheduling.
    #[arg(long, default_value_t = 0)]
    fifo_priority: i32,
    /// The drive fault's error code (0x603F), e.g. 0x2310 (continuous over-current).
    #[arg(long, default_value = "0x2310", value_parser = parse_u16)]
    drive_fault_code: u16,
}

fn parse_u16(s: &str) -> Result<u16, String> {
    let r = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u16::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.map_err(|e| format!("`{s}`: {e}"))
}

/// Injections requested by signal for the next cyclic frame: [drop, wrong wkc, late, fault,
/// plausible garbage from then on, random bytes from then on].
static REQUESTS: [AtomicU32; 6] =
    [AtomicU32::new(0), AtomicU32::new(0), AtomicU32::new(0), AtomicU32::new(0), AtomicU32::new(0), AtomicU32::new(0)];

/// How the emulator answers once told to be a faulty drive (SIGRTMIN+2, SIGRTMIN+3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Garbage {
    /// Headers kept, every datagram's data and working counter pseudo-random.
    Plausible,
    /// Only the Ethernet header kept; the rest pseudo-random, of a pseudo-random length.
    Random,
}

/// xorshift64*: the garbage's bytes (a fixed seed: the same garbage every run).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn fill(&mut self, b: &mut [u8]) {
        b.iter_mut().for_each(|x| *x = self.next() as u8);
    }
}

/// Turns the `m`-byte reply in `reply` into garbage of kind `g`; the new length.
fn garble(g: Garbage, reply: &mut [u8], m: usize, rng: &mut Rng) -> usize {
    const ETH: usize = 14; // destination, source, EtherType
    const ECAT: usize = 2; // EtherCAT header (length, type)
    const PDU_HEADER: usize = 10; // cmd, idx, address (4), length (2), IRQ (2)
    match g {
        Garbage::Plausible => {
            let mut at = ETH + ECAT;
            while at + PDU_HEADER + 2 <= m {
                let len_field = u16::from_le_bytes([reply[at + 6], reply[at + 7]]);
                let len = (len_field & 0x07FF) as usize;
                let end = (at + PDU_HEADER + len + 2).min(m);
                rng.fill(&mut reply[at + PDU_HEADER..end]);
                if len_field & 0x8000 == 0 {
                    break; // the last datagram
                }
                at = end;
            }
            m
        }
        Garbage::Random => {
            let n = ETH + (rng.next() as usize % (reply.len() - ETH));
            rng.fill(&mut reply[ETH..n]);
            n.max(ETH + 1)
        }
    }
}

extern "C" fn on_inject(sig: libc::c_int) {
    let i = if sig == libc::SIGUSR1 {
        0
    } else if sig == libc::SIGUSR2 {
        1
    } else if sig == libc::SIGRTMIN() {
        2
    } else if sig == libc::SIGRTMIN() + 1 {
        3
    } else if sig == libc::SIGRTMIN() + 2 {
        4
    } else {
        5
    };
    REQUESTS[i].fetch_add(1, Ordering::Relaxed);
}

fn install_inject_handlers() {
    for sig in [
        libc::SIGUSR1,
        libc::SIGUSR2,
        libc::SIGRTMIN(),
        libc::SIGRTMIN() + 1,
        libc::SIGRTMIN() + 2,
        libc::SIGRTMIN() + 3,
    ] {
        // SAFETY: a zeroed sigaction with a handler that only touches atomics.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_inject as *const () as usize;
            sa.sa_flags = 0;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut());
        }
    }
}

fn main() {
    let a = Args::parse();
    let cfg = match &a.config {
        Some(p) => LaunchConfig::load(p).unwrap_or_else(|e| {
            eprintln!("ethercat-sim: {e}");
            std::process::exit(2)
        }),
        None => LaunchConfig::default(),
    };
    if !(0.0..=6553.5).contains(&a.watchdog_ms) {
        eprintln!("ethercat-sim: --watchdog-ms {} is outside 0..=6553.5", a.watchdog_ms);
        std::process::exit(2);
    }
    let ec = cfg.hardware.ethercat.clone().unwrap_or_default();
    let code = match a.physics {
        Physics::JointA => run(&a, &ec, cfg.period_ns(), plant::process::LoopbackPlant::from_config(&cfg)),
        Physics::None => run(&a, &ec, cfg.period_ns(), NoPhysics),
    };
    std::process::exit(code);
}

fn run<P: DrivePhysics>(a: &Args, ec: &EthercatConfig, period_ns: u64, physics: P) -> i32 {
    let id = Identity { vendor_id: ec.vendor_id, product_code: ec.product_code, revision: 1, serial: 1 };
    let scaling = Scaling::new(ec.encoder_counts_per_rev, ec.gear_ratio, ec.rated_torque_nm);
    let mut emu = Emulator::new(id, scaling, physics);
    emu.period_ns = period_ns;
    let wd_units = (a.watchdog_ms * 10.0).round() as u16; // 100 µs units (divider 2498)
    emu.esc.mem[esc::reg::WATCHDOG_SM_TIME as usize..esc::reg::WATCHDOG_SM_TIME as usize + 2]
        .copy_from_slice(&wd_units.to_le_bytes());
    let sock = match RawSocket::open(&a.interface) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ethercat-sim: {e}");
            return 2;
        }
    };
    backdrive_rt::signals::install();
    install_inject_handlers();
    if a.fifo_priority > 0 {
        // SAFETY: plain sched_setscheduler/mlockall on this process.
        let ok = unsafe {
            let p = libc::sched_param { sched_priority: a.fifo_priority };
            libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0
                && libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0
        };
        if !ok {
            eprintln!(
                "ethercat-sim: SCHED_FIFO {} / mlockall refused ({}); running SCHED_OTHER",
                a.fifo_priority,
                std::io::Error::last_os_error()
            );
        }
    }
    println!("ethercat-sim: ready on {}", a.interface);
    use std::io::Write;
    let _ = std::io::stdout().flush();

    let (mut frame, mut reply, mut held) = ([0u8; MAX_FRAME], [0u8; MAX_FRAME], [0u8; MAX_FRAME]);
    let mut cyclic: u64 = 0;
    let mut err = 0;
    let (mut garbage, mut rng) = (None, Rng(0x9E37_79B9_7F4A_7C15));
    let every = |n: u64, k: u64| n > 0 && k % n == 0;
    while !backdrive_rt::signals::stop_requested() {
        let n = match sock.recv(&mut frame, 5) {
            Ok(Some(n)) => n,
            Ok(None) => {
                // No frame: the ESC's clock runs on (the SM watchdog).
                emu.esc.set_time_ns(backdrive_rt::clock::now_ns());
                continue;
            }
            Err(e) => {
                eprintln!("ethercat-sim: receive: {e}");
                err = 1;
                break;
            }
        };
        let f = &frame[..n.min(MAX_FRAME)];
        let now = backdrive_rt::clock::now_ns();
        emu.esc.set_time_ns(now);
        let is_cyclic = wire::is_cyclic(f);
        if is_cyclic {
            cyclic += 1;
            let take = |i: usize| REQUESTS[i].swap(0, Ordering::Relaxed);
            emu.inject.drop_frames += take(0) + every(a.drop_every, cyclic) as u32;
            emu.inject.wrong_wkc_frames += take(1) + every(a.wrong_wkc_every, cyclic) as u32;
            emu.inject.late_frames += take(2) + every(a.late_every, cyclic) as u32;
            if take(3) > 0 || a.drive_fault_at == Some(cyclic) {
                emu.inject.drive_fault = Some(a.drive_fault_code);
            }
            if take(4) > 0 {
                garbage = Some(Garbage::Plausible);
            }
            if take(5) > 0 {
                garbage = Some(Garbage::Random);
            }
        }
        // A reply held back from the previous frame goes out after this frame's reply.
        let late = emu.take_late(&mut held);
        let mut m = emu.process(f, &mut reply);
        if let (Some(g), true) = (garbage, m > 0) {
            m = garble(g, &mut reply, m, &mut rng);
        }
        let mut sent = if m > 0 { sock.send(&reply[..m]) } else { Ok(()) };
        if late > 0 && sent.is_ok() {
            sent = sock.send(&held[..late]);
        }
        if let Err(e) = sent {
            eprintln!("ethercat-sim: send: {e}");
            err = 1;
            break;
        }
        if is_cyclic {
            // The joint moves by the time since the previous cyclic frame (ESC clock).
            emu.step_to(now);
        }
    }
    let s = emu.stats;
    println!(
        "ethercat-sim: frames {} cyclic {} datagrams {} dropped {} late {} wrong_wkc {} sdo_requests {} \
         watchdog_trips {} al_state {:#04x} al_code {:#06x}",
        s.frames,
        cyclic,
        s.datagrams,
        s.dropped,
        s.late,
        s.wrong_wkc,
        s.sdo_requests,
        emu.esc.watchdog_trips,
        emu.esc.al_state(),
        emu.esc.al_code()
    );
    err
}
