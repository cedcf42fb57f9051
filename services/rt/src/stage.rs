//! The generic real-time loop of a pipeline stage (sensor-reader, estimator, controller,
//! actuator-writer): set-up, readiness handshake, the time- or event-triggered cycle with its
//! timing and miss accounting, and the stats written on exit.
//!
//! A stage implements [`Stage::cycle`] as plain computation on its input sample; the loop
//! does the IPC and bookkeeping around it. The cycle must not allocate, lock, print or do I/O.

use crate::child::RunContext;
use crate::clock::{now_ns, sleep_until_ns, Schedule};
use crate::histo::{Counters, Histo, StageTiming};
use crate::inbox::{Inbox, LocalInbox};
use crate::ipc::{Ipc, Pub, Qos, Sample, Sub};
use crate::rtsetup::{self, RtGuard, RtOutcome, RtRequest};
use crate::stats::{LoopAllocations, StageStats};
use crate::waker::DeadlineWaker;
use crate::{alloc, signals};
use backdrive_config::{ClockMode, EventTransport, JoinConnect, JoinStartup, RtPolicy, Trigger};
use backdrive_types::StageId;
use std::time::Duration;

/// Supervision timeout of event waits: how often a blocked stage re-checks for a stop
/// request. Not a clock.
pub const SUPERVISION_TIMEOUT: Duration = Duration::from_millis(10);

/// The longest an event- or spin-triggered stage waits for a second producer's sample of the
/// cycle (see [`Stage::awaits_second_producer`]): a candidate estimator's compute time and
/// one same-core hop, with margin.
pub const SECOND_PRODUCER_WAIT_NS: u64 = 100_000;

/// One pipeline stage's real-time cycle: pure computation from input sample to output sample
/// (with the hooks the loop calls around it in the same cycle). Set-up and teardown are
/// [`StageLifecycle`].
pub trait Stage {
    type In: Sample;
    type Out: Sample;
    const ID: StageId;
    /// The chain's topology, from [`StageId`]: the upstream stage and the two topics.
    const UPSTREAM: StageId = Self::ID.upstream();
    const IN_TOPIC: &'static str = Self::ID.input_topic();
    const OUT_TOPIC: &'static str = Self::ID.output_topic();

    /// Computes cycle `k`. `input` is the newest input sample (None before the first one);
    /// `fresh` is false when it is not from cycle k. The loop fills in the header's cycle,
    /// release and stamps; the stage sets the flags.
    fn cycle(&mut self, k: u64, input: Option<&Self::In>, fresh: bool, counters: &mut Counters) -> Self::Out;

    /// Whether the stage also reads the command applied to the motor (`topic::ACTUATOR`): the
    /// estimator's friction observer needs τ_m of the last period.
    const READS_APPLIED_COMMAND: bool = false;

    /// Called before [`Stage::cycle`] with the newest applied command, when
    /// [`Stage::READS_APPLIED_COMMAND`] is set.
    fn on_applied_command(&mut self, _cmd: &backdrive_types::Command) {}

    /// The input for cycle `k` (time trigger) or the next input to process (event trigger,
    /// `k = None`): by default the newest queued sample. A stage that arbitrates between
    /// producers (the controller, between estimator generations) drains the queue itself.
    /// `sub` is the stage's subscriber in a process, or the in-process runner's
    /// [`crate::inbox::LocalInbox`]: the same code reads either.
    fn take_input<Q: Inbox<Self::In>>(&mut self, sub: &Q, _k: Option<u64>) -> Option<Self::In> {
        sub.latest()
    }

    /// Real time, event and spin triggers: called with the input the stage woke for; true asks
    /// the loop to wait (at most [`SECOND_PRODUCER_WAIT_NS`], never past the deadline) for a
    /// second producer's sample of the same cycle, e.g. the controller for the estimator
    /// generation on trial, which computes the cycle right after the active one. The stage
    /// drains `sub` itself.
    fn awaits_second_producer(&mut self, _sub: &Sub<Self::In>, _input: &Self::In) -> bool {
        false
    }

    /// Whether this cycle's output is published (false: a deliberately silent stage).
    fn publish_output(&self) -> bool {
        true
    }

    /// After cycle `k`'s output is published: work that belongs to the cycle but not to its
    /// input-to-output path (the estimator answers a hot-swap candidate's snapshot request
    /// here, so the snapshot and the connection to the candidate's ports never delay the
    /// estimate). Real-time code like [`Stage::cycle`]: allocation-free, bounded.
    fn after_output(&mut self, _k: u64) {}

    /// Whether an output is sound: valid, fault-free and finite where it matters. The loop
    /// reports a cycle as unsound on the heartbeat only when the input was fresh and valid (a
    /// stage is not blamed for its upstream), and the launcher restarts an active estimator
    /// that stays unsound for `supervision.hang_cycles`.
    fn output_sound(&self, out: &Self::Out) -> bool {
        out.header().is_valid()
    }
}

/// The parts of a stage that run off the real-time path, as in copper-rs's task lifecycle:
/// before the loop (`attach`, `update_connections`: ports and their connections, which map
/// memory and allocate) and after it (`final_output`, `failed_publishes`, `extra_stats`).
/// Only [`Stage`]'s methods run in the cycle.
pub trait StageLifecycle: Stage {
    /// Published once when the stage stops (the actuator-writer's safe zero).
    fn final_output(&mut self, _k: u64) -> Option<Self::Out> {
        None
    }

    /// Publishes that failed on the stage's own extra ports (hot-swap channels).
    fn failed_publishes(&self) -> u64 {
        0
    }

    /// Stage-specific figures for the report.
    fn extra_stats(&self) -> serde_json::Value {
        serde_json::Value::Null
    }

    /// Creates the stage's own extra ports (hot-swap channels) before the readiness handshake.
    fn attach(&mut self, _ipc: &Ipc, _ctx: &RunContext) -> Result<(), crate::ipc::IpcError> {
        Ok(())
    }

    /// Connects the extra ports to peers that appeared (start-up only).
    fn update_connections(&self) {}
}

/// Where in a period (a fraction of it from the cycle's start) the running stages connect to
/// ports that appeared, while a joining process creates them: after the chain (tens of µs)
/// and in the middle of the period, so a connection step (50 µs to a few hundred on the
/// development VM) ends before the next release. Off the cycle's input-to-output path; at
/// most one connection step per stage and cycle. (At 0.8 P a slow step ran into the next
/// cycle.)
pub const CONNECT_SLOT_FRACTION: f64 = 0.5;
/// Where a process joining the running pipeline creates each of its ports: early in a cycle,
/// after the chain (tens of µs), so that the port exists when the peers' connection slot of
/// the same cycle comes and their next send or receive finds it connected.
pub const CREATE_SLOT_FRACTION: f64 = 0.1;

/// The pacing of a process joining the running real-time pipeline
/// ([`crate::child::StageArgs::join_epoch_ns`]): one port (or one stage's group of extra
/// ports) per cycle, each created at the cycle's create slot, so the peers pay the connection
/// set-up in their connection slot ([`CONNECT_SLOT_FRACTION`]) instead of inside a cycle.
pub struct JoinPace {
    sched: Schedule,
    /// The cycle of the last slot waited for, and the ports created after that cycle's
    /// connection slot had passed (the peers then connected to them inside a cycle).
    slot_cycle: std::cell::Cell<u64>,
    late: std::cell::Cell<u64>,
}

impl JoinPace {
    /// Some for a process joining a real-time pipeline whose epoch it was given, with
    /// `pipeline.join_connect = "slot"` (paced creation has no use when peers connect in-cycle).
    pub fn of(ctx: &RunContext) -> Option<JoinPace> {
        let t0_ns = ctx.join_epoch_ns?;
        (ctx.config.pipeline.clock == ClockMode::Realtime && ctx.config.pipeline.join_connect == JoinConnect::Slot)
            .then(|| JoinPace {
                sched: Schedule { t0_ns, period_ns: ctx.config.period_ns(), phase_ns: 0 },
                slot_cycle: std::cell::Cell::new(0),
                late: std::cell::Cell::new(0),
            })
    }

    /// Waits for the next cycle's create slot.
    pub fn next_slot(&self) {
        let at = (self.sched.period_ns as f64 * CREATE_SLOT_FRACTION) as u64;
        let now = now_ns();
        let k = now.saturating_sub(self.sched.t0_ns + at) / self.sched.period_ns + 1;
        sleep_until_ns(self.sched.cycle_start_ns(k) + at);
        self.slot_cycle.set(k);
    }

    /// After a port was created: counts it late if the cycle's connection slot had passed.
    pub fn created(&self) {
        let slot = self.sched.cycle_start_ns(self.slot_cycle.get())
            + (self.sched.period_ns as f64 * CONNECT_SLOT_FRACTION) as u64;
        if now_ns() > slot {
            self.late.set(self.late.get() + 1);
        }
    }

    /// Ports created after their cycle's connection slot.
    pub fn late_ports(&self) -> u64 {
        self.late.get()
    }
}

/// Allocation and heap accounting around the loop.
pub struct LoopMeter {
    before: alloc::AllocStats,
    brk_before: usize,
    total: u64,
    max_per_cycle: u64,
    max_at_cycle: u64,
    over_budget_cycles: u64,
    over_budget_allocations: u64,
    cycles: u64,
    peak_at_warmup: u64,
    warmup: u64,
    cycle_start_allocs: u64,
}

/// Cycles at the start of the loop whose allocations are counted as warm-up (the first
/// samples through newly mapped connections), not steady state.
pub const WARMUP_CYCLES: u64 = 100;

fn brk_now() -> usize {
    // SAFETY: sbrk(0) only reads the current break.
    unsafe { libc::sbrk(0) as usize }
}

impl LoopMeter {
    pub fn start() -> Self {
        alloc::reset_peak();
        let before = alloc::stats();
        LoopMeter {
            before,
            brk_before: brk_now(),
            total: 0,
            max_per_cycle: 0,
            max_at_cycle: 0,
            over_budget_cycles: 0,
            over_budget_allocations: 0,
            cycles: 0,
            peak_at_warmup: 0,
            warmup: 0,
            cycle_start_allocs: before.allocations,
        }
    }
    #[inline]
    pub fn cycle_begin(&mut self) {
        self.cycle_start_allocs = alloc::stats().allocations;
    }
    /// Ends a cycle that published `publishes` samples (iceoryx2 allocates once per
    /// `loan_uninit`: the cycle's budget).
    #[inline]
    pub fn cycle_end(&mut self, publishes: u64) {
        let s = alloc::stats();
        let d = s.allocations - self.cycle_start_allocs;
        self.total += d;
        self.cycles += 1;
        if self.cycles > WARMUP_CYCLES && d > publishes {
            self.over_budget_cycles += 1;
            self.over_budget_allocations += d - publishes;
        }
        if self.cycles > WARMUP_CYCLES {
            if d > self.max_per_cycle {
                (self.max_per_cycle, self.max_at_cycle) = (d, self.cycles - 1);
            }
        } else {
            self.warmup += d;
        }
        if self.cycles == WARMUP_CYCLES {
            self.peak_at_warmup = s.peak_bytes;
        }
    }
    pub fn finish(&self) -> LoopAllocations {
        let after = alloc::stats();
        LoopAllocations {
            before_loop: self.before,
            after_loop: after,
            total: self.total,
            max_per_cycle: self.max_per_cycle,
            max_at_loop_cycle: self.max_at_cycle,
            over_budget_cycles: self.over_budget_cycles,
            over_budget_allocations: self.over_budget_allocations,
            warmup_allocations: self.warmup,
            cycles: self.cycles,
            peak_growth_after_warmup_bytes: if self.cycles >= WARMUP_CYCLES {
                after.peak_bytes.saturating_sub(self.peak_at_warmup)
            } else {
                0
            },
            brk_growth_bytes: brk_now().saturating_sub(self.brk_before) as u64,
        }
    }
}

/// RT set-up of a stage process per its `[stages.<name>]` entry; refuses to continue under
/// `rt_policy = "strict"` when a required step failed.
pub fn setup_rt(ctx: &RunContext) -> (RtGuard, RtOutcome) {
    let cfg = &ctx.config;
    let sc = cfg.stages.get(ctx.stage);
    if cfg.pipeline.clock == ClockMode::Sim {
        // Lock-step simulation: no real-time scheduling needed (and none wanted: a FIFO
        // stage waiting on a SCHED_OTHER recorder could starve it).
        return (
            rtsetup::apply(&RtRequest {
                core: None,
                priority: None,
                lock_memory: false,
                dma_latency_zero: false,
                prefault_stack_bytes: 0,
                lock_on_fault: false,
            })
            .0,
            RtOutcome::default(),
        );
    }
    let joining = ctx.generation != crate::child::FIRST_GENERATION;
    // Off the real-time path: a joining process stays on the housekeeping CPU at SCHED_OTHER
    // until `promote_at_boundary`.
    let housekeeping = joining && cfg.pipeline.join_startup == JoinStartup::Housekeeping;
    let req = RtRequest {
        core: if housekeeping { cfg.stages.recorder.core } else { sc.core },
        priority: if housekeeping { None } else { sc.priority },
        lock_memory: true,
        dma_latency_zero: sc.priority.is_some(),
        prefault_stack_bytes: 256 * 1024,
        lock_on_fault: joining && cfg.pipeline.join_lock == backdrive_config::JoinLock::OnFault,
    };
    let (guard, mut out) = rtsetup::apply(&req);
    if housekeeping {
        // the outcomes recorded are those of its own core and priority, set when it moves
        // there (`promote_at_boundary`), not of the housekeeping pin
        (out.affinity, out.sched_fifo) = (None, None);
    }
    refuse_or_warn(ctx, &out);
    (guard, out)
}

/// A set-up step the host refused: under `rt_policy = "strict"` the process fails (the run is
/// refused); otherwise a warning, and the run is untuned.
fn refuse_or_warn(ctx: &RunContext, out: &RtOutcome) {
    let fails = out.strict_failures();
    if fails.is_empty() {
        return;
    }
    if ctx.config.pipeline.rt_policy == RtPolicy::Strict {
        ctx.fail(&format!("rt_policy = \"strict\" and real-time set-up failed: {}", fails.join("; ")));
    }
    crate::elogln!("{}: warning: real-time set-up incomplete (run is untuned): {}", ctx.stage.name(), fails.join("; "));
}

/// A process that did its start-up on the housekeeping CPU (`pipeline.join_startup =
/// "housekeeping"`) moves to its configured core and priority at a cycle boundary: a tenth of
/// a period before the release of the first cycle it will own (the chain of the cycle before
/// is done by then), after its ports are connected. Refused steps are recorded in `rt` (and
/// refuse the run under `rt_policy = "strict"`, as at start-up).
fn promote_at_boundary(ctx: &RunContext, sched: &Schedule, rt: &mut RtOutcome) {
    let cfg = &ctx.config;
    let joining = ctx.generation != crate::child::FIRST_GENERATION;
    if !joining || cfg.pipeline.clock == ClockMode::Sim || cfg.pipeline.join_startup != JoinStartup::Housekeeping {
        return;
    }
    let sc = cfg.stages.get(ctx.stage);
    let lead_ns = sched.period_ns / 10;
    // the first cycle whose start is more than the lead away
    let k = (now_ns() + lead_ns).saturating_sub(sched.t0_ns) / sched.period_ns + 1;
    sleep_until_ns(sched.cycle_start_ns(k) - lead_ns);
    rtsetup::promote(sc.core, sc.priority, rt);
    refuse_or_warn(ctx, rt);
}

/// Missed cycles of an event- or spin-triggered stage when it runs cycle `k` and the next
/// cycle it owned was `expected` (the one after its last, or its first release): every cycle
/// it skipped, plus this one if its timer woke it (the upstream sample never came). `None`:
/// the lock-step's first cycle, which is where the stage starts.
#[inline]
fn event_misses(expected: Option<u64>, k: u64, deadline_wake: bool) -> u64 {
    expected.map_or(0, |e| k.saturating_sub(e)) + deadline_wake as u64
}

/// What an event- or spin-triggered stage woke for.
enum Awaited<T> {
    /// An upstream sample of the expected cycle or a later one.
    Input(T),
    /// The stage's deadline passed first.
    Deadline,
    /// A stop was requested.
    Stop,
}

/// Waits for the upstream sample of cycle `k` (or a later one), at the latest until
/// `deadline_ns`: blocked on the topic's event with the deadline as an absolute bound
/// (`ppoll` on the listener's descriptor), or busy-polling the queue (`spin`) from the cycle's
/// start `cycle_start_ns` (no sample of cycle k can exist before it: the sensor reads at
/// T0 + k·P), so a spinning stage leaves its core idle for the rest of the period. Never
/// waits past the deadline; allocation-free.
#[inline]
fn await_input<S: Stage>(
    stage: &mut S,
    sub: &mut Sub<S::In>,
    k: u64,
    cycle_start_ns: u64,
    deadline_ns: u64,
    spin: bool,
) -> Awaited<S::In> {
    if spin && now_ns() < cycle_start_ns && sleep_until_ns(cycle_start_ns) == crate::clock::Sleep::Interrupted {
        return Awaited::Stop;
    }
    loop {
        if signals::stop_requested() {
            return Awaited::Stop;
        }
        if let Some(s) = stage.take_input(sub, None) {
            if s.header().cycle >= k {
                let until = deadline_ns.min(now_ns() + SECOND_PRODUCER_WAIT_NS);
                while stage.awaits_second_producer(sub, &s) && now_ns() < until && !signals::stop_requested() {
                    if spin {
                        core::hint::spin_loop();
                    } else {
                        sub.wait_until(until);
                    }
                }
                return Awaited::Input(s);
            }
            continue; // an older sample (late, or history on reconnect)
        }
        if now_ns() >= deadline_ns {
            return Awaited::Deadline;
        }
        if spin {
            core::hint::spin_loop();
        } else {
            sub.wait_until(deadline_ns);
        }
    }
}

/// Connects every port of a stage to the peers that appeared: its input, its output, the
/// applied-command topic (when it reads it) and its own extra ports. Maps memory and
/// allocates: before the loop, when the lock-step is idle, or in a connection slot.
fn connect_ports<S: StageLifecycle>(
    publ: &Pub<S::Out>,
    sub: &Sub<S::In>,
    applied: Option<&Sub<backdrive_types::Command>>,
    stage: &S,
) {
    publ.update_connections();
    sub.update_connections();
    if let Some(a) = applied {
        a.update_connections();
    }
    stage.update_connections();
}

/// The loop's part of an output's header: the cycle, its release (an event-triggered stage
/// passes on its input's, the time trigger its own cycle start; on the simulated clock the
/// plant's k·P), the upstream stamps and the stage's own (`done_ns`).
#[inline]
pub fn stamp_output<S: Stage>(
    out: &mut S::Out,
    k: u64,
    input: Option<&S::In>,
    trigger: Trigger,
    cycle_start_ns: u64,
    done_ns: u64,
) {
    let h = out.header_mut();
    h.cycle = k;
    h.release_ns = match (input, trigger) {
        (Some(s), Trigger::Event | Trigger::Spin) => s.header().release_ns,
        _ => cycle_start_ns,
    };
    if let Some(s) = input {
        h.stamps_ns = s.header().stamps_ns;
    }
    h.stamps_ns[S::ID as usize] = done_ns;
}

/// One stage of the simulated clock's lock-step without a process around it (the in-process
/// runner): the stage with its input and applied-command inboxes, and what [`run`]'s loop
/// does on the simulated clock for each upstream sample, in the same order: take the input
/// (the stage's own `take_input`), skip an older cycle, count misses and gaps, hand over the
/// applied commands, run the cycle, stamp the header. No IPC, no waits.
pub struct LockStep<S: Stage> {
    pub stage: S,
    /// The upstream stage's outputs, as its publish would queue them.
    pub input: LocalInbox<S::In>,
    /// The actuator-writer's commands ([`Stage::READS_APPLIED_COMMAND`] stages).
    pub applied: LocalInbox<backdrive_types::Command>,
    pub counters: Counters,
    /// Cycles run, the first and the last.
    pub cycles: u64,
    pub first_cycle: Option<u64>,
    pub last_cycle: Option<u64>,
    last_in: Option<u64>,
    expected_k: Option<u64>,
}

impl<S: Stage> LockStep<S> {
    pub fn new(stage: S) -> Self {
        LockStep {
            stage,
            input: LocalInbox::default(),
            applied: LocalInbox::default(),
            counters: Counters::default(),
            cycles: 0,
            first_cycle: None,
            last_cycle: None,
            last_in: None,
            expected_k: None,
        }
    }

    /// Runs the stage on its queued input, if it has one for a new cycle: its output, when
    /// it publishes one. `done_ns` stamps the header (the loop's clock reading).
    pub fn step(&mut self, done_ns: u64) -> Option<S::Out> {
        let s = self.stage.take_input(&self.input, None)?;
        let k = s.header().cycle;
        if self.last_cycle.is_some_and(|p| k <= p) {
            return None; // an older sample
        }
        self.counters.miss(event_misses(self.expected_k, k, false));
        let fresh = s.header().cycle == k;
        let c = s.header().cycle;
        if self.last_in.is_some_and(|p| c > p + 1) {
            self.counters.sequence_gaps += 1;
        }
        self.last_in = Some(c);
        if !fresh {
            self.counters.stale_inputs += 1;
        }
        if S::READS_APPLIED_COMMAND {
            let stage = &mut self.stage;
            self.applied.drain_each(|c| stage.on_applied_command(c));
        }
        let mut out = self.stage.cycle(k, Some(&s), fresh, &mut self.counters);
        stamp_output::<S>(&mut out, k, Some(&s), Trigger::Event, 0, done_ns);
        self.stage.after_output(k);
        self.counters.cycles += 1;
        self.cycles += 1;
        self.first_cycle = self.first_cycle.or(Some(k));
        self.last_cycle = Some(k);
        self.expected_k = Some(k + 1);
        self.stage.publish_output().then_some(out)
    }
}

impl<S: StageLifecycle> LockStep<S> {
    /// The output the stage publishes when it stops (the actuator-writer's safe zero), as
    /// [`run`] stamps it after its loop: the cycle after the last one run.
    pub fn final_output(&mut self, done_ns: u64) -> Option<S::Out> {
        let k = self.last_cycle.unwrap_or(0);
        let mut out = self.stage.final_output(k + 1)?;
        let h = out.header_mut();
        h.cycle = k + 1;
        h.stamps_ns[S::ID as usize] = done_ns;
        Some(out)
    }
}

/// Runs a stage process to completion and exits.
pub fn run<S: StageLifecycle>(ctx: RunContext, mut stage: S) -> std::convert::Infallible {
    let name = ctx.stage.name();
    let transport = ctx.config.event_transport();
    let ipc = Ipc::with_transport(name, &ctx.iceoryx2_toml, transport).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    // Joining a running pipeline: each port at a cycle's create slot (see `JoinPace`).
    let pace = JoinPace::of(&ctx);
    let slot = || {
        if let Some(p) = &pace {
            p.next_slot();
        }
    };
    let created = || {
        if let Some(p) = &pace {
            p.created();
        }
    };
    slot();
    let mut sub: Sub<S::In> = ipc.subscriber(S::IN_TOPIC, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    created();
    slot();
    let mut publ: Pub<S::Out> = ipc.publisher(S::OUT_TOPIC, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    created();
    let applied: Option<Sub<backdrive_types::Command>> = S::READS_APPLIED_COMMAND.then(|| {
        slot();
        let a =
            ipc.subscriber(backdrive_types::topic::ACTUATOR, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
        created();
        a
    });
    let cfg = &ctx.config;
    let period_ns = cfg.period_ns();
    let trigger = cfg.trigger_of(S::ID);
    let sim = cfg.pipeline.clock == ClockMode::Sim;
    let mut timing = StageTiming::new(period_ns);
    let mut e2e = Histo::new();
    // compute time of the cycles in and outside hot-swap windows (the heartbeat's mark)
    let (mut compute_in_swaps, mut compute_outside_swaps) = (Histo::new(), Histo::new());
    slot();
    stage.attach(&ipc, &ctx).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    created();
    timing.counters.join_ports_late = pace.as_ref().map_or(0, |p| p.late_ports());
    // Mapped before mlockall, so the heartbeat page is locked with the rest.
    let heartbeat = crate::heartbeat::Heartbeat::from_env();
    let (_guard, mut rt) = setup_rt(&ctx);
    let startup_cpu = crate::stats::current_cpu();
    ctx.ready(&rt);
    let Some(t0_ns) = ctx.await_start() else { std::process::exit(0) };
    // Every process is up now: connect to all peers before the first release, so the
    // loop sees no topology change (connection set-up maps memory and allocates).
    connect_ports(&publ, &sub, applied.as_ref(), &stage);
    if trigger == Trigger::Time {
        // Once more shortly before T0, after every peer has done the same.
        sleep_until_ns(t0_ns.saturating_sub(10_000_000));
        connect_ports(&publ, &sub, applied.as_ref(), &stage);
    }
    let sched = Schedule { t0_ns, period_ns, phase_ns: cfg.phase_us_of(S::ID) * 1000 };
    // A semaphore wait has no timeout: the stage's own deadline thread bounds it. Created
    // before a joining process moves to its real-time place, so the thread starts where the
    // process did its start-up (the housekeeping CPU, SCHED_OTHER), not on the loop's core.
    let waker = (trigger == Trigger::Event && !sim && transport == EventTransport::Semaphore).then(|| {
        let sc = cfg.stages.get(S::ID);
        let housekeeping = cfg.stages.recorder.core;
        DeadlineWaker::spawn(
            &ctx.stats_name(),
            &ctx.iceoryx2_toml,
            S::IN_TOPIC,
            sched,
            (sc.core, sc.priority),
            housekeeping,
        )
        .unwrap_or_else(|e| ctx.fail(&e.to_string()))
    });
    promote_at_boundary(&ctx, &sched, &mut rt);

    let loop_cpu = crate::stats::current_cpu();
    if let Some(hb) = &heartbeat {
        hb.live().placed(loop_cpu.map(|c| c as usize), crate::stats::current_priority());
    }
    let connect_in_slot = !sim && cfg.pipeline.join_connect == JoinConnect::Slot;
    let mut meter = LoopMeter::start();
    let mut last_in: Option<u64> = None;
    // A process started into a running pipeline (hot-swap, restart) joins at the next release.
    // A stage started with the pipeline owns every release from cycle 0 (if it reaches its
    // loop late, as under heavy load, the releases it passed are counted missed).
    let joining = ctx.generation != crate::child::FIRST_GENERATION || ctx.shadow;
    let mut k: u64 = if joining && now_ns() > t0_ns { sched.next_cycle_after(now_ns()) } else { 0 };
    let mut last_k: Option<u64> = None;
    // The timed loops own every release from here on (skipped ones count as missed); the
    // lock-step starts at the first sample it is given.
    let mut first_k: Option<u64> = (!sim).then_some(k);
    let mut expected_k = first_k;
    while !signals::stop_requested() {
        // Wait for the release (time), the upstream sample (sim: lock-step), or the upstream
        // sample bounded by the stage's deadline (event, spin).
        let (release_ns, input) = match (trigger, sim) {
            (Trigger::Time, _) => {
                let rel = sched.release_ns(k);
                if sleep_until_ns(rel) == crate::clock::Sleep::Interrupted {
                    continue;
                }
                (rel, stage.take_input(&sub, Some(k)))
            }
            (_, true) => {
                let Some(s) = stage.take_input(&sub, None) else {
                    if sub.wait(SUPERVISION_TIMEOUT) == crate::ipc::Wake::Timeout {
                        // Idle: connect to peers that appeared (a process started into the
                        // running pipeline gets this topic's history sample now, not only at
                        // the next publish).
                        connect_ports(&publ, &sub, None, &stage);
                    }
                    continue;
                };
                k = s.header().cycle;
                if last_k.is_some_and(|p| k <= p) {
                    continue; // an older sample (e.g. history on reconnect)
                }
                (s.header().stamps_ns[S::UPSTREAM as usize], Some(s))
            }
            (Trigger::Event | Trigger::Spin, false) => {
                let deadline_ns = sched.release_ns(k);
                let spin = trigger == Trigger::Spin;
                match await_input(&mut stage, &mut sub, k, sched.cycle_start_ns(k), deadline_ns, spin) {
                    Awaited::Input(s) => {
                        k = s.header().cycle;
                        (s.header().stamps_ns[S::UPSTREAM as usize], Some(s))
                    }
                    Awaited::Stop => continue,
                    Awaited::Deadline => {
                        // No upstream sample by the deadline: run this cycle on the timer
                        // (safe output). After a stall, the latest cycle whose deadline has
                        // passed; the ones in between are counted below, as a gap.
                        k = sched.next_cycle_after(now_ns()).saturating_sub(1).max(k);
                        timing.counters.deadline_wakes += 1;
                        (sched.release_ns(k), None)
                    }
                }
            }
        };
        let wake_ns = now_ns();
        meter.cycle_begin();
        let own = alloc::OwnAllocations::begin();
        timing.on_wake(k, release_ns, wake_ns);
        if trigger != Trigger::Time {
            timing.counters.miss(event_misses(expected_k, k, input.is_none()));
        }
        let fresh = input.is_some_and(|s| s.header().cycle == k);
        if let Some(s) = &input {
            let c = s.header().cycle;
            if last_in.is_some_and(|p| c > p + 1) {
                timing.counters.sequence_gaps += 1;
            }
            last_in = Some(c);
        }
        if !fresh {
            timing.counters.stale_inputs += 1;
        }
        if let Some(a) = &applied {
            a.drain_each(|c| stage.on_applied_command(c));
        }
        let mut out = stage.cycle(k, input.as_ref(), fresh, &mut timing.counters);
        let done_ns = now_ns();
        stamp_output::<S>(&mut out, k, input.as_ref(), trigger, sched.cycle_start_ns(k), done_ns);
        let h = out.header();
        // End-to-end of the same cycle: only when the sample really went through the
        // sensor-reader (a stage that had no input yet publishes without stamps).
        let sensor_stamp = h.stamps_ns[StageId::SensorReader as usize];
        if S::ID == StageId::ActuatorWriter && fresh && sensor_stamp != 0 {
            e2e.record(done_ns.saturating_sub(h.stamps_ns[StageId::SensorReader as usize]));
        }
        let published = stage.publish_output();
        if published {
            publ.publish(&out);
        }
        if let Some(hb) = &heartbeat {
            let input_ok = fresh && input.as_ref().is_some_and(|s| s.header().is_valid());
            hb.cycle_done(k, !input_ok || (published && stage.output_sound(&out)));
        }
        if let Some(w) = &waker {
            w.cycle_done(k);
        }
        timing.on_done(release_ns, wake_ns, done_ns);
        stage.after_output(k);
        if let Some(hb) = &heartbeat {
            let h = if hb.in_swap_window() { &mut compute_in_swaps } else { &mut compute_outside_swaps };
            h.record(done_ns.saturating_sub(wake_ns));
            // the monitor's live view: a bucket increment and three stores
            let c = &timing.counters;
            hb.live().cycle(wake_ns.saturating_sub(release_ns), c.missed_releases, c.stale_inputs);
        }
        // The real-time contract, checked in every cycle of a debug build (every end-to-end
        // test): only iceoryx2's calls allocate on the loop's path, never the stage's code.
        debug_assert_eq!(own.since(), 0, "{name}: cycle {k} allocated outside iceoryx2");
        meter.cycle_end(published as u64);
        // While a joining process creates its ports: connect to the ones that appeared in this
        // cycle's connection slot, after the cycle's output and before the next release
        // (bounded: one step; skipped when the cycle ran late).
        if connect_in_slot && heartbeat.as_ref().is_some_and(|h| h.ports_joining()) {
            let at = sched.cycle_start_ns(k) + (period_ns as f64 * CONNECT_SLOT_FRACTION) as u64;
            if now_ns() < at && sleep_until_ns(at) == crate::clock::Sleep::Reached {
                connect_ports(&publ, &sub, applied.as_ref(), &stage);
                let c = &mut timing.counters;
                c.connect_slots += 1;
                c.connect_slot_max_ns = c.connect_slot_max_ns.max(now_ns().saturating_sub(at));
            }
        }
        first_k = first_k.or(Some(k));
        last_k = Some(k);
        expected_k = Some(k + 1);
        if trigger != Trigger::Time && !sim {
            k += 1; // the next cycle's sample, or its deadline
        }
        // Overrun policy: skip to the next release, counting every skipped one.
        if trigger == Trigger::Time {
            let (next, skipped) = sched.after_overrun(k, now_ns());
            timing.counters.miss(skipped);
            k = next;
        }
    }
    // The first cycle not reached: the lock-step leaves k at the last cycle run; the timed
    // loops have advanced it past the last cycle and every counted skip.
    let next_cycle = if sim { last_k.map(|l| l + 1) } else { last_k.map(|_| k) };
    if let Some(mut out) = stage.final_output(k + 1) {
        let h = out.header_mut();
        h.cycle = k + 1;
        h.stamps_ns[S::ID as usize] = now_ns();
        publ.publish(&out);
    }
    // The loop's allocation figures end here: the deadline thread's tear-down (removing its
    // iceoryx2 node) allocates, off the real-time path.
    let loop_alloc = meter.finish();
    rtsetup::retire_to(if sim { None } else { cfg.stages.recorder.core });
    let deadline_thread_setup_cpu = waker.as_ref().and_then(|w| w.setup_cpu);
    drop(waker); // stops the deadline thread (within a period); it tears down as SCHED_OTHER
    timing.counters.failed_publishes += publ.failed + stage.failed_publishes();
    let sc = cfg.stages.get(S::ID);
    let stats = StageStats {
        stage: ctx.stats_name(),
        pid: std::process::id(),
        exe: crate::stats::own_exe(),
        core: sc.core,
        priority: sc.priority,
        startup_cpu,
        loop_cpu,
        deadline_thread_setup_cpu,
        trigger: Some(trigger),
        clock: Some(cfg.pipeline.clock),
        rt,
        timing: timing.summaries(),
        counters: timing.counters,
        first_cycle: first_k,
        next_cycle,
        alloc: loop_alloc,
        end_to_end_ns: (S::ID == StageId::ActuatorWriter).then(|| e2e.summary()),
        compute_in_swaps_ns: heartbeat.as_ref().map(|_| compute_in_swaps.summary()),
        compute_outside_swaps_ns: heartbeat.as_ref().map(|_| compute_outside_swaps.summary()),
        extra: stage.extra_stats(),
    };
    let mut hgrm: Vec<(&str, &Histo)> = timing.histograms().to_vec();
    if S::ID == StageId::ActuatorWriter {
        hgrm.push(("end_to_end", &e2e));
    }
    ctx.write_stats(&stats, &hgrm);
    drop(publ);
    drop(sub);
    drop(ipc);
    std::process::exit(0);
}

#[cfg(test)]
mod tests {
    use super::event_misses;
    use crate::clock::Schedule;

    /// P = 500 µs, phase 100 µs: cycle k is released at T0 + k·500 + 100 µs.
    #[test]
    fn an_overrun_skips_to_the_next_release_and_counts_each_skipped_one() {
        let s = Schedule { t0_ns: 1_000_000, period_ns: 500_000, phase_ns: 100_000 };
        let us = |x: u64| 1_000_000 + x * 1000;
        assert_eq!(s.after_overrun(3, us(3 * 500 + 300)), (4, 0), "done within its period");
        assert_eq!(s.after_overrun(3, us(4 * 500 + 99)), (4, 0), "1 µs before the next release");
        assert_eq!(s.after_overrun(3, us(4 * 500 + 100)), (5, 1), "exactly at the next release: it is past");
        // A 10 ms stall after cycle 3: releases 4..=23 passed (20), the next is 24.
        assert_eq!(s.after_overrun(3, us(3 * 500 + 100 + 10_000)), (24, 20));
    }

    /// A stall of 20 cycles ended by a deadline wake counts the 20 skipped cycles and the one
    /// run on the timer: 21, once (not the skip twice).
    #[test]
    fn a_deadline_wake_after_a_stall_counts_each_cycle_once() {
        assert_eq!(event_misses(Some(10), 10, false), 0, "the next cycle, on time");
        assert_eq!(event_misses(Some(10), 10, true), 1, "the next cycle, on the timer");
        assert_eq!(event_misses(Some(10), 30, true), 21);
        assert_eq!(event_misses(Some(10), 13, false), 3, "an input three cycles ahead");
        assert_eq!(event_misses(Some(0), 2, false), 2, "the first input is of cycle 2: 0 and 1 missed");
        assert_eq!(event_misses(Some(500), 500, true), 1, "a process joining at cycle 500");
        assert_eq!(event_misses(None, 7, false), 0, "the lock-step starts where it is given");
    }
}
