//! The loopback plant process: joint A or B behaving as hardware would, and the pipeline's
//! independent miss oracle.
//!
//! Timing model: cycle k's sensor registers describe the state at `t_k = T0 + k·P`. A command
//! takes effect when it is applied, as on a drive, and is held (ZOH) until the next one:
//!
//! * Real time: the command of cycle k is applied at its write time (the actuator-writer's
//!   stamp on the common clock) plus `plant.drive_latency_us`, i.e. from the first substep of
//!   the period that starts at or after that instant. The plant wakes at its deadline
//!   `T0 + k·P + plant.deadline_us`, integrates `[t_k, t_k+1)` with the previous command up
//!   to that substep and the new one after it, and publishes the registers of cycle k+1. If
//!   the command of cycle k has not arrived by the deadline it counts a miss (the oracle) and
//!   holds the previous one; after `watchdog_cycles` without a fresh command its amplifier
//!   watchdog zeroes the motor. The delay sensor sample → command applied is recorded in an
//!   HDR histogram (`actuation_delay`), the figure `pipeline.actuation_delay_us` assumes.
//! * Sim: every command is applied exactly `pipeline.actuation_delay_us` after its sample
//!   (the same loop the stability check models). The plant publishes cycle k's registers,
//!   waits for the command of cycle k, integrates, and goes on: lock-step, deterministic.

use crate::joint_a::{JointA, JointAParams};
use crate::joint_b::{JointB, JointBParams};
use crate::optical_sensor::{OpticalSensor, OpticalSensorParams};
use crate::torque_encoder::{TorqueEncoder, TorqueEncoderParams};
use backdrive_config::{ClockMode, ExternalShape, LaunchConfig, PlantModel};
use backdrive_hardware::JointBackend;
use backdrive_rt::child::RunContext;
use backdrive_rt::clock::{now_ns, sleep_until_ns, Schedule, Sleep};
use backdrive_rt::histo::{Counters, Histo, StageTiming};
use backdrive_rt::ipc::{Ipc, Pub, Qos, Sub, SIM_TRACE_DEPTH, TRACE_DEPTH};
use backdrive_rt::signals;
use backdrive_rt::stage::{setup_rt, LoopMeter, SUPERVISION_TIMEOUT};
use backdrive_rt::stats::StageStats;
use backdrive_types::{flags, topic, Command, CycleHeader, PlantTruth, SensorRegisters, StageId};

/// The simulated joint plus the command timing of the module docs (no IPC).
pub struct LoopbackPlant {
    pub joint: JointA,
    /// Paper 001's joint and its optical torque sensor, when `plant.model = "joint-b"`
    /// (then `joint` is unused).
    pub joint_b: Option<(JointB, OpticalSensor)>,
    profile: Vec<backdrive_config::TorqueSegment>,
    /// The Torque Encoder (both channels with their imperfections).
    pub torque_encoder: TorqueEncoder,
    miscount: Option<(f64, i64)>,
    /// Test hook `plant.encoder_jump_rad` at `plant.encoder_jump_at_s`: (time, counts).
    encoder_jump: Option<(f64, i64)>,
    /// Counts added to the motor encoder from the jump on.
    encoder_offset_counts: i64,
    period_s: f64,
    substeps: u32,
    /// Simulated clock: substeps of each period before the new command takes effect
    /// (`pipeline.actuation_delay_us` / substep).
    delay_substeps: u32,
    u_prev_nm: f64,
    ext_nm: f64,
    ext_from_s: f64,
    ext_until_s: f64,
    ext_shape: ExternalShape,
    /// The registers last published (cycle k's, when the truth of cycle k is taken).
    last_registers: SensorRegisters,
}

impl LoopbackPlant {
    pub fn from_config(cfg: &LaunchConfig) -> Self {
        let p = &cfg.plant;
        // The sensors' resolutions are the hardware's: the same values the sensor-reader
        // converts with.
        let mut params = JointAParams {
            friction: p.friction,
            gravity: p.gravity,
            substeps: 1,
            encoder_counts_per_rev: cfg.sensor.encoder_counts_per_rev,
            te_inc_resolution_nm: cfg.sensor.te_incremental_resolution_nm,
            te_abs_resolution_nm: cfg.sensor.te_absolute_resolution_nm,
            ..Default::default()
        };
        if let Some(k) = p.stiffness_nm_per_rad {
            params.k_nm_per_rad = k;
            params.d_nms_per_rad = JointAParams::damping_from_zeta(
                k,
                params.j_m_kgm2,
                params.n,
                params.j_l_kgm2,
                crate::joint_a::ZETA_JOINT,
            );
        }
        let period_s = cfg.period_ns() as f64 * 1e-9;
        let substeps = p.substeps;
        let delay_substeps = ((cfg.actuation_delay_s() / period_s) * substeps as f64).round() as u32;
        let joint = JointA::new_at_rest(params, p.initial_link_rad);
        let te = &p.torque_encoder;
        let torque_encoder = TorqueEncoder::new(TorqueEncoderParams {
            inc_resolution_nm: cfg.sensor.te_incremental_resolution_nm,
            abs_resolution_nm: cfg.sensor.te_absolute_resolution_nm,
            seed: te.seed,
            random_incremental_zero: te.random_incremental_zero,
            hysteresis: te.hysteresis,
            wave: te.wave,
            angle_offset: te.angle_offset,
            noise: te.noise,
            inc_drift_nm_per_s: te.inc_drift_nm_per_s,
            abs_bias_nm: te.abs_bias_nm,
            ..Default::default()
        });
        let miscount = (te.miscount_counts != 0).then_some((te.miscount_at_s, te.miscount_counts));
        let counts_per_rad = cfg.sensor.encoder_counts_per_rev as f64 / std::f64::consts::TAU;
        let jump_counts = (p.encoder_jump_rad * counts_per_rad).round() as i64;
        let encoder_jump = (jump_counts != 0).then_some((p.encoder_jump_at_s, jump_counts));
        let ext_until_s = if p.external_for_s > 0.0 { p.external_from_s + p.external_for_s } else { f64::INFINITY };
        let joint_b = (p.model == PlantModel::JointB).then(|| {
            let jb = JointB::new(JointBParams {
                friction: p.friction,
                substeps: 1,
                encoder_counts_per_rev: cfg.sensor.encoder_counts_per_rev,
                e_max_v: cfg.joint_b.e_max_v,
                ..Default::default()
            });
            let mut sp = if p.optical_sensor_imperfections {
                OpticalSensorParams::default()
            } else {
                OpticalSensorParams::ideal()
            };
            if p.optical_sensor_noise {
                let n = OpticalSensorParams::noisy();
                sp.noise = true;
                sp.noise_std_nm = n.noise_std_nm;
                sp.mains_nm = n.mains_nm;
            }
            sp.seed = te.seed;
            (jb, OpticalSensor::new(sp))
        });
        LoopbackPlant {
            joint,
            joint_b,
            profile: p.external_profile.clone(),
            torque_encoder,
            miscount,
            encoder_jump,
            encoder_offset_counts: 0,
            period_s,
            substeps,
            delay_substeps: delay_substeps.min(substeps),
            u_prev_nm: 0.0,
            ext_nm: p.external_torque_nm,
            ext_from_s: p.external_from_s,
            ext_until_s,
            ext_shape: p.external_shape,
            last_registers: SensorRegisters::default(),
        }
    }

    fn tau_ext_at(&self, t_s: f64) -> f64 {
        let profile: f64 = self.profile.iter().filter_map(|s| s.at(t_s)).sum();
        profile + self.tau_ext_window(t_s)
    }

    fn tau_ext_window(&self, t_s: f64) -> f64 {
        if t_s >= self.ext_from_s && t_s < self.ext_until_s {
            match self.ext_shape {
                ExternalShape::Constant => self.ext_nm,
                ExternalShape::HalfSine => {
                    let w = self.ext_until_s - self.ext_from_s;
                    self.ext_nm * (std::f64::consts::PI * (t_s - self.ext_from_s) / w).sin()
                }
            }
        } else {
            0.0
        }
    }

    /// Registers of cycle `k` (the current state, sampled at t_k): the motor encoder and both
    /// Torque Encoder channels.
    pub fn registers(&mut self, k: u64, release_ns: u64) -> SensorRegisters {
        let t_s = k as f64 * self.period_s;
        if let Some((at, counts)) = self.miscount {
            if t_s >= at {
                self.torque_encoder.inject_miscount(counts);
                self.miscount = None;
            }
        }
        if let Some((at, counts)) = self.encoder_jump {
            if t_s >= at {
                self.encoder_offset_counts = counts;
                self.encoder_jump = None;
            }
        }
        let r = self.sample_registers(k, release_ns, t_s);
        self.last_registers = r;
        r
    }

    fn sample_registers(&mut self, k: u64, release_ns: u64, t_s: f64) -> SensorRegisters {
        if let Some((jb, sensor)) = &mut self.joint_b {
            let adc = sensor.sample(jb.tau_sensor_nm(), t_s, self.period_s);
            return SensorRegisters {
                header: CycleHeader { cycle: k, release_ns, flags: flags::VALID, ..Default::default() },
                sampled_ns: release_ns,
                motor_encoder_counts: jb.encoder_counts().saturating_add(self.encoder_offset_counts),
                aux_counts: [adc, 0, 0, 0],
                ..Default::default()
            };
        }
        let r = self.joint.registers();
        let (inc, abs) = self.torque_encoder.sample(self.joint.tau_t_nm(), self.joint.state().theta_l_rad, t_s);
        SensorRegisters {
            header: CycleHeader { cycle: k, release_ns, flags: flags::VALID, ..Default::default() },
            sampled_ns: release_ns,
            motor_encoder_counts: r.motor_encoder_counts.saturating_add(self.encoder_offset_counts),
            te_incremental_counts: inc,
            te_absolute_counts: abs,
            ..Default::default()
        }
    }

    /// Truth of cycle k at t_k, with the command `u` that takes effect in this cycle (motor
    /// torque, Nm, for joint A; motor voltage, V, for joint B).
    pub fn truth(&self, k: u64, release_ns: u64, u_nm: f64, cmd: &Command, cmd_flags: u32) -> PlantTruth {
        let t_s = k as f64 * self.period_s;
        // What does not depend on the joint: the cycle, its time and load, the applied command.
        let common = PlantTruth {
            tau_ext_nm: self.tau_ext_at(t_s),
            reg_motor_encoder_counts: self.last_registers.motor_encoder_counts,
            reg_te_incremental_counts: self.last_registers.te_incremental_counts,
            reg_te_absolute_counts: self.last_registers.te_absolute_counts,
            reg_aux0_counts: self.last_registers.aux_counts[0],
            ..PlantTruth::of_command(k, release_ns, t_s, cmd, cmd_flags)
        };
        if let Some((jb, _)) = &self.joint_b {
            let s = jb.state();
            let e_max = jb.params().e_max_v;
            return PlantTruth {
                theta_m_rad: s.theta_m_rad,
                omega_m_rad_s: s.omega_m_rad_s,
                theta_l_rad: s.theta_a_rad,
                omega_l_rad_s: s.omega_a_rad_s,
                tau_m_nm: jb.tau_m_nm(),
                tau_t_nm: jb.tau_sensor_nm(),
                tau_f_nm: jb.tau_f_nm(),
                e_v: u_nm.clamp(-e_max, e_max),
                ..common
            };
        }
        let s = self.joint.state();
        let max = self.joint.params().tau_m_max_nm;
        PlantTruth {
            theta_m_rad: s.theta_m_rad,
            omega_m_rad_s: s.omega_m_rad_s,
            theta_l_rad: s.theta_l_rad,
            omega_l_rad_s: s.omega_l_rad_s,
            tau_m_nm: u_nm.clamp(-max, max),
            tau_t_nm: self.joint.tau_t_nm(),
            tau_f_nm: self.joint.tau_f_nm(),
            tau_g_nm: self.joint.tau_g_nm(),
            ..common
        }
    }

    /// Link (joint A) or arm (joint B) angle (rad).
    pub fn link_angle_rad(&self) -> f64 {
        self.joint_b.as_ref().map_or(self.joint.state().theta_l_rad, |(j, _)| j.state().theta_a_rad)
    }

    /// Motor angle (rad).
    pub fn motor_angle_rad(&self) -> f64 {
        self.joint_b.as_ref().map_or(self.joint.state().theta_m_rad, |(j, _)| j.state().theta_m_rad)
    }

    /// Integrates cycle k with the modelled actuation delay (simulated clock): the first
    /// `pipeline.actuation_delay_us` with the previous command, the rest with `u_nm`.
    pub fn advance(&mut self, k: u64, u_nm: f64) {
        self.advance_applied_from(k, u_nm, self.delay_substeps);
    }

    /// Substeps per period.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// Integrates cycle k: substeps `[0, apply_substep)` with the previous command, the rest
    /// with `u_nm` (see [`application_substep`]).
    pub fn advance_applied_from(&mut self, k: u64, u_nm: f64, apply_substep: u32) {
        let h = self.period_s / self.substeps as f64;
        let t0 = k as f64 * self.period_s;
        let apply_substep = apply_substep.min(self.substeps);
        for i in 0..self.substeps {
            let u = if i < apply_substep { self.u_prev_nm } else { u_nm };
            let t = t0 + i as f64 * h;
            let ext = self.tau_ext_at(t);
            match &mut self.joint_b {
                Some((jb, _)) => jb.step(h, u, ext),
                None => self.joint.step(h, u, ext),
            }
        }
        self.u_prev_nm = u_nm;
    }
}

/// The first substep of the period starting at `cycle_start_ns` in which a command applied at
/// `applied_ns` (its write time plus the drive's latency) acts: `⌈(applied − start) / h⌉` with
/// `h = period / substeps`, 0 for a command applied before the period, `substeps` (not in this
/// period) for one applied after it.
pub fn application_substep(cycle_start_ns: u64, applied_ns: u64, period_ns: u64, substeps: u32) -> u32 {
    if applied_ns <= cycle_start_ns {
        return 0;
    }
    let dt = (applied_ns - cycle_start_ns) as u128 * substeps as u128;
    dt.div_ceil(period_ns as u128).min(substeps as u128) as u32
}

/// The commands the real-time plant received, sorted by the cycle they are for. A plant process
/// that wakes late (its CPU stalled) can find the next cycle's command already written beside
/// this cycle's one; it must still act on (and judge) the command of its own cycle, and keep
/// the later one for its cycle. Allocation-free.
#[derive(Debug, Default)]
pub struct CommandInbox {
    pending: Option<Command>,
    current: Option<Command>,
}

impl CommandInbox {
    fn keep_newest(slot: &mut Option<Command>, c: Command) {
        if slot.is_none_or(|p| c.header.cycle >= p.header.cycle) {
            *slot = Some(c);
        }
    }

    /// Starts cycle `k`: a kept command whose cycle has come becomes current.
    pub fn begin(&mut self, k: u64) {
        if let Some(p) = self.pending.filter(|p| p.header.cycle <= k) {
            self.pending = None;
            Self::keep_newest(&mut self.current, p);
        }
    }

    /// A command received in cycle `k`. The final (STOPPING) command is acted on at once.
    pub fn offer(&mut self, k: u64, c: Command) {
        if c.header.cycle > k && c.header.flags & flags::STOPPING == 0 {
            Self::keep_newest(&mut self.pending, c);
        } else {
            Self::keep_newest(&mut self.current, c);
        }
    }

    /// The newest command for cycle `k` or earlier (None: nothing new).
    pub fn take(&mut self) -> Option<Command> {
        self.current.take()
    }

    /// Any command still kept (at stop).
    pub fn take_any(&mut self) -> Option<Command> {
        self.current.take().or(self.pending.take())
    }
}

/// The plant's view of the command stream: the miss oracle and the amplifier watchdog.
#[derive(Debug, Default)]
pub struct CommandSupervisor {
    pub watchdog_cycles: u32,
    /// Apply the command's motor voltage `e_v` (joint B) instead of its torque.
    pub use_voltage: bool,
    held: Command,
    since_fresh: u32,
    /// Counters: `missed_releases` = cycles whose command had not arrived in time.
    pub observed: Counters,
    burst: u64,
    pub watchdog_trips: u64,
    pub watchdog_cycles_total: u64,
    pub stop_seen: bool,
    /// The torque applied in the last cycle.
    pub last_applied_nm: f64,
    tripped: bool,
}

impl CommandSupervisor {
    pub fn new(watchdog_cycles: u32) -> Self {
        CommandSupervisor { watchdog_cycles, ..Default::default() }
    }

    /// The torque to apply in cycle k, given the newest command received (if any).
    /// Returns (torque, flags for the truth row).
    pub fn apply(&mut self, k: u64, newest: Option<Command>) -> (f64, u32) {
        self.apply_timed(k, newest, true)
    }

    /// As [`CommandSupervisor::apply`]; `in_time` = false: the command of cycle k came, but
    /// after the plant's deadline (a miss).
    pub fn apply_timed(&mut self, k: u64, newest: Option<Command>, in_time: bool) -> (f64, u32) {
        if let Some(c) = newest {
            if c.header.cycle >= self.held.header.cycle {
                self.held = c;
            }
        }
        if self.held.header.flags & flags::STOPPING != 0 {
            self.stop_seen = true;
        }
        let on_time =
            in_time && self.held.header.cycle == k && self.held.header.is_valid() && self.held.tau_m_nm.is_finite();
        let mut f = 0;
        if on_time {
            self.since_fresh = 0;
            self.end_burst();
        } else {
            self.since_fresh = self.since_fresh.saturating_add(1);
            if !self.stop_seen {
                self.observed.missed_releases += 1;
                self.burst += 1;
                f |= flags::MISSED;
            }
        }
        let u = if self.stop_seen {
            0.0
        } else if self.since_fresh > self.watchdog_cycles {
            if !self.tripped {
                self.watchdog_trips += 1;
                self.tripped = true;
            }
            self.watchdog_cycles_total += 1;
            f |= flags::WATCHDOG;
            0.0
        } else {
            self.tripped = false;
            let u = if self.use_voltage { self.held.e_v } else { self.held.tau_m_nm };
            if u.is_finite() && self.held.header.is_valid() {
                u
            } else {
                0.0
            }
        };
        self.observed.cycles += 1;
        self.last_applied_nm = u;
        (u, f)
    }

    fn end_burst(&mut self) {
        if self.burst > 0 {
            self.observed.miss_events += 1;
            self.observed.longest_burst = self.observed.longest_burst.max(self.burst);
            self.burst = 0;
        }
    }

    pub fn held(&self) -> &Command {
        &self.held
    }

    pub fn finish(&mut self) {
        self.end_burst();
    }
}

/// The simulated clock's plant: the joint and the miss oracle of `cfg`, as the plant process
/// and the in-process runner both build them.
pub fn sim_plant(cfg: &LaunchConfig) -> (LoopbackPlant, CommandSupervisor) {
    let plant = LoopbackPlant::from_config(cfg);
    let mut sup = CommandSupervisor::new(cfg.plant.watchdog_cycles);
    sup.use_voltage = plant.joint_b.is_some();
    (plant, sup)
}

/// Cycles a simulated-clock run has: `pipeline.duration_s` / P, rounded.
pub fn sim_cycles(cfg: &LaunchConfig) -> u64 {
    cfg.sim_cycles()
}

/// The release of cycle `k` on the simulated clock: k·P (simulated time from 0).
pub fn sim_release_ns(k: u64, period_ns: u64) -> u64 {
    k * period_ns
}

/// One cycle of the simulated clock's plant, given the newest command of cycle k or later:
/// the truth row of cycle k (the recorder's), then the joint integrated over the period with
/// the modelled actuation delay, and the registers of cycle k + 1 (unstamped). The plant
/// process and the in-process runner both run exactly this.
pub fn sim_cycle<B: JointBackend>(
    plant: &mut B,
    sup: &mut CommandSupervisor,
    k: u64,
    period_ns: u64,
    newest: Option<Command>,
) -> (PlantTruth, SensorRegisters) {
    let (u, f) = sup.apply_timed(k, newest, true);
    let truth = plant.truth(k, sim_release_ns(k, period_ns), u, sup.held(), f);
    plant.apply(k, u, None);
    (truth, plant.registers(k + 1, sim_release_ns(k + 1, period_ns)))
}

/// Simulated clock: sends the truth to the recorder losslessly. The queue waits when it is
/// full (`block_when_full`); a sample that reached no queue at all (the recorder's connection
/// not yet established, or being re-established) is sent again until it does, or the run is
/// stopped (counted as dropped then). The launcher's progress check bounds the wait.
fn send_lossless(truth_pub: &mut Pub<PlantTruth>, truth: &PlantTruth) {
    loop {
        match truth_pub.send_to_queues(truth) {
            Some(0) if !signals::stop_requested() => {
                truth_pub.update_connections();
                std::thread::sleep(std::time::Duration::from_micros(50));
            }
            Some(0) => {
                truth_pub.dropped += 1;
                return;
            }
            Some(_) => return,
            None => {
                truth_pub.failed += 1;
                return;
            }
        }
    }
}

/// The loopback plant is the default hardware back-end (`[hardware] backend = "loopback"`).
impl backdrive_hardware::JointBackend for LoopbackPlant {
    fn registers(&mut self, k: u64, release_ns: u64) -> SensorRegisters {
        LoopbackPlant::registers(self, k, release_ns)
    }

    fn apply(&mut self, k: u64, u: f64, apply_substep: Option<u32>) {
        match apply_substep {
            None => self.advance(k, u),
            Some(i) => self.advance_applied_from(k, u, i),
        }
    }

    fn truth(&self, k: u64, release_ns: u64, u: f64, cmd: &Command, cmd_flags: u32) -> PlantTruth {
        LoopbackPlant::truth(self, k, release_ns, u, cmd, cmd_flags)
    }

    fn substeps(&self) -> u32 {
        self.substeps
    }

    fn uses_voltage(&self) -> bool {
        self.joint_b.is_some()
    }

    fn link_angle_rad(&self) -> f64 {
        LoopbackPlant::link_angle_rad(self)
    }

    fn motor_angle_rad(&self) -> f64 {
        LoopbackPlant::motor_angle_rad(self)
    }
}

/// The plant process: the hardware process with the loopback back-end. A configuration with
/// another back-end is refused here (the launcher's `backdrive stage plant` runs
/// `backdrive_ethercat::process::run`, which chooses).
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    if ctx.config.hardware.backend != backdrive_config::Backend::Loopback {
        ctx.fail(
            "hardware.backend is not \"loopback\": this plant binary runs only the loopback plant; \
             the launcher's hardware process (`backdrive stage plant`) runs the EtherCAT back-end",
        );
    }
    let plant = LoopbackPlant::from_config(&ctx.config);
    run_backend(ctx, plant)
}

/// The hardware process of the pipeline with any [`JointBackend`] behind the register and
/// actuator topics (the module docs' timing model, the miss oracle and the amplifier watchdog).
pub fn run_backend<B: JointBackend>(ctx: RunContext, mut plant: B) -> std::convert::Infallible {
    let cfg = ctx.config.clone();
    let sim = cfg.pipeline.clock == ClockMode::Sim;
    let ipc = Ipc::with_transport("plant", &ctx.iceoryx2_toml, cfg.event_transport())
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut regs_pub: Pub<SensorRegisters> =
        ipc.publisher(topic::REGISTERS, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut act_sub: Sub<Command> =
        ipc.subscriber(topic::ACTUATOR, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut truth_pub: Pub<PlantTruth> = ipc
        .publisher(
            topic::TRUTH,
            Qos::Trace { depth: if sim { SIM_TRACE_DEPTH } else { TRACE_DEPTH }, block_when_full: sim },
        )
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut sup = CommandSupervisor::new(cfg.plant.watchdog_cycles);
    sup.use_voltage = plant.uses_voltage();
    let period_ns = cfg.period_ns();
    let mut timing = StageTiming::new(period_ns);
    let heartbeat = backdrive_rt::heartbeat::Heartbeat::from_env();
    let (_guard, rt) = setup_rt(&ctx);
    ctx.ready(&rt);
    let Some(t0_ns) = ctx.await_start() else { std::process::exit(0) };
    if let Err(e) = plant.start() {
        ctx.fail(&e);
    }
    regs_pub.update_connections();
    truth_pub.update_connections();
    act_sub.update_connections();
    let sched = Schedule { t0_ns, period_ns, phase_ns: cfg.phase_us_of(StageId::Plant) * 1000 };
    let n_cycles = sim_cycles(&cfg);
    let release_of = |k: u64| {
        if sim {
            sim_release_ns(k, period_ns)
        } else {
            sched.cycle_start_ns(k)
        }
    };

    let drive_latency_ns = cfg.plant.drive_latency_us * 1000;
    let deadline_ns = cfg.plant.deadline_us * 1000;
    let mut inbox = CommandInbox::default();
    let mut actuation_delay = Histo::new();
    if let Some(hb) = &heartbeat {
        let cpu = backdrive_rt::stats::current_cpu().map(|c| c as usize);
        hb.live().placed(cpu, backdrive_rt::stats::current_priority());
    }
    let mut meter = LoopMeter::start();
    let mut k: u64 = 0;
    let mut r = plant.registers(0, release_of(0));
    r.header.stamp(StageId::Plant, now_ns());
    regs_pub.publish(&r);
    while !signals::stop_requested() && !(sim && k >= n_cycles) {
        // Wait for the application time of cycle k (real time) or its command (sim).
        let wake_ns;
        let newest = if sim {
            let mut got = None;
            while got.is_none() && !signals::stop_requested() {
                match act_sub.latest() {
                    Some(c) if c.header.cycle >= k => got = Some(c),
                    _ => {
                        act_sub.wait(SUPERVISION_TIMEOUT);
                    }
                }
            }
            wake_ns = now_ns();
            got
        } else {
            if sleep_until_ns(sched.release_ns(k)) == Sleep::Interrupted {
                continue;
            }
            wake_ns = now_ns();
            inbox.begin(k);
            act_sub.drain_each(|c| inbox.offer(k, *c));
            inbox.take()
        };
        if signals::stop_requested() {
            break;
        }
        meter.cycle_begin();
        let own = backdrive_rt::alloc::OwnAllocations::begin();
        let release_of_wake = if sim { wake_ns } else { sched.release_ns(k) };
        timing.on_wake(k, release_of_wake, wake_ns);
        // Real time: the command of cycle k is in time if the drive applied it by the deadline.
        let in_time = sim
            || newest.is_none_or(|c| {
                c.header.cycle != k
                    || c.header.stamps_ns[StageId::ActuatorWriter as usize] + drive_latency_ns
                        <= sched.cycle_start_ns(k) + deadline_ns
            });
        let mut r = if sim {
            let (truth, r) = sim_cycle(&mut plant, &mut sup, k, period_ns, newest);
            send_lossless(&mut truth_pub, &truth);
            r
        } else {
            let (u, f) = sup.apply_timed(k, newest, in_time);
            truth_pub.send(&plant.truth(k, release_of(k), u, sup.held(), f));
            // The drive applies the command at its write time plus its own latency.
            let start_ns = sched.cycle_start_ns(k);
            let applied_ns = sup.held().header.stamps_ns[StageId::ActuatorWriter as usize] + drive_latency_ns;
            let held = sup.held().header;
            if f & flags::MISSED == 0 && held.cycle == k && held.flags & flags::STOPPING == 0 {
                actuation_delay.record(applied_ns.saturating_sub(start_ns));
            }
            plant.apply(k, u, Some(application_substep(start_ns, applied_ns, period_ns, plant.substeps())));
            plant.registers(k + 1, release_of(k + 1))
        };
        r.header.stamp(StageId::Plant, now_ns());
        regs_pub.publish(&r);
        let done_ns = now_ns();
        timing.on_done(if sim { wake_ns } else { sched.release_ns(k) }, wake_ns, done_ns);
        if let Some(hb) = &heartbeat {
            hb.cycle_done(k, true);
            // the monitor's live view: a bucket increment and seven stores
            let (c, live) = (&timing.counters, hb.live());
            live.cycle(wake_ns.saturating_sub(release_of_wake), c.missed_releases, c.stale_inputs);
            live.plant(sup.observed.missed_releases, sup.watchdog_trips, plant.link_angle_rad(), sup.last_applied_nm);
        }
        debug_assert_eq!(own.since(), 0, "plant: cycle {k} allocated outside iceoryx2");
        meter.cycle_end(2); // the truth row and the registers
                            // Overrun (the same rule as the stages', Schedule::after_overrun): time does not stop
                            // for the hardware. Integrate every skipped cycle with the held command (each one a
                            // miss) and resume at the next release.
        let (n, skipped) = if sim { (k + 1, 0) } else { sched.after_overrun(k, now_ns()) };
        k += 1;
        if skipped > 0 {
            timing.counters.miss(skipped);
            while k < n {
                let (u, f) = sup.apply(k, None);
                truth_pub.send(&plant.truth(k, release_of(k), u, sup.held(), f));
                plant.skip(k, u);
                k += 1;
            }
            let mut r = plant.registers(k, release_of(k));
            r.header.stamp(StageId::Plant, now_ns());
            regs_pub.publish(&r);
        }
    }
    // A stop: take the actuator-writer's final (STOPPING, zero) command even if the host
    // stalled between its stop and ours, so the motor ends undriven.
    act_sub.drain_each(|c| inbox.offer(k, *c));
    if let Some(c) = inbox.take_any() {
        sup.apply(k, Some(c));
    }
    // Real time, stopped without the actuator-writer's final zero (it died, hung, or the
    // launcher was killed): the drive goes on as hardware would, applying the held command
    // until its amplifier watchdog zeroes the motor (`watchdog_cycles`), or the final zero
    // arrives. The motor never stays driven because the plant process stopped.
    let mut driven_after_stop = 0u64;
    if !sim {
        let limit = k + cfg.plant.watchdog_cycles as u64 + 2;
        while !sup.stop_seen && sup.last_applied_nm != 0.0 && k < limit {
            let _ = sleep_until_ns(sched.release_ns(k));
            inbox.begin(k);
            act_sub.drain_each(|c| inbox.offer(k, *c));
            let (u, f) = sup.apply(k, inbox.take());
            truth_pub.send(&plant.truth(k, release_of(k), u, sup.held(), f));
            plant.apply(k, u, None);
            driven_after_stop += (u != 0.0) as u64;
            k += 1;
        }
    }
    sup.finish();
    backdrive_rt::rtsetup::leave_realtime();
    plant.shutdown();
    let loop_alloc = meter.finish();
    if sim {
        ctx.done();
        while !signals::stop_requested() {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }
    timing.counters.failed_publishes += regs_pub.failed + truth_pub.failed;
    let sc = cfg.stages.get(StageId::Plant);
    let stats = StageStats {
        stage: "plant".into(),
        pid: std::process::id(),
        exe: backdrive_rt::stats::own_exe(),
        core: sc.core,
        priority: sc.priority,
        startup_cpu: None,
        // the plant is the hardware: no hot-swap ports to connect to
        compute_in_swaps_ns: None,
        compute_outside_swaps_ns: None,
        loop_cpu: backdrive_rt::stats::current_cpu(),
        deadline_thread_setup_cpu: None, // the time master has no deadline thread
        trigger: Some(cfg.trigger_of(StageId::Plant)),
        clock: Some(cfg.pipeline.clock),
        rt,
        timing: timing.summaries(),
        counters: timing.counters,
        // the time master: cycles 0..k were each run or counted missed
        first_cycle: (k > 0).then_some(0),
        next_cycle: (k > 0).then_some(k),
        alloc: loop_alloc,
        end_to_end_ns: None,
        extra: plant_extra(
            &sup,
            &plant,
            &cfg,
            k,
            driven_after_stop,
            truth_pub.dropped,
            (!sim).then(|| actuation_delay.summary()),
        ),
    };
    let mut hgrm = timing.histograms().to_vec();
    if !sim {
        hgrm.push(("actuation_delay", &actuation_delay));
    }
    ctx.write_stats(&stats, &hgrm);
    std::process::exit(0);
}

/// The plant's `extra` stats after `k` cycles: the miss oracle's and the watchdog's counts, the
/// final command and joint angles (the plant process and the in-process runner both report it).
pub fn plant_extra<B: JointBackend>(
    sup: &CommandSupervisor,
    plant: &B,
    cfg: &LaunchConfig,
    k: u64,
    driven_cycles_after_stop: u64,
    truth_dropped: u64,
    actuation_delay_ns: Option<backdrive_report::Summary>,
) -> serde_json::Value {
    backdrive_report::extra_json(&backdrive_report::PlantExtra {
        cycles: k,
        plant_observed_misses: sup.observed.missed_releases,
        plant_observed_miss_events: sup.observed.miss_events,
        plant_observed_longest_burst: sup.observed.longest_burst,
        watchdog_trips: sup.watchdog_trips,
        watchdog_cycles: sup.watchdog_cycles_total,
        stop_seen: sup.stop_seen,
        final_command_nm: sup.held().tau_m_nm,
        final_command_flags: sup.held().header.flags,
        final_applied_nm: sup.last_applied_nm,
        driven_cycles_after_stop,
        truth_dropped,
        final_theta_l_rad: plant.link_angle_rad(),
        final_theta_m_rad: plant.motor_angle_rad(),
        actuation_delay_assumed_us: cfg.pipeline.actuation_delay_us,
        drive_latency_us: cfg.plant.drive_latency_us,
        actuation_delay_ns,
        ethercat: plant.bus_report().map(|b| backdrive_report::EthercatExtra {
            exchanges: b.exchanges,
            lost: b.lost,
            wrong_wkc: b.wrong_wkc,
            master_fault: b.master_fault,
            enabled_exchanges: b.enabled_exchanges,
            reply_ns: b.reply_ns,
            late_replies: b.late_replies,
            late_cycles: b.late_cycles,
            skipped_cycles: b.skipped_cycles,
            io_ended: b.io_ended,
            io_restarts: b.io_restarts,
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(k: u64, tau: f64) -> Command {
        let mut c = Command { tau_m_nm: tau, ..Default::default() };
        c.header.cycle = k;
        c.header.flags = flags::VALID;
        c
    }

    #[test]
    fn oracle_counts_late_commands_and_bursts() {
        let mut s = CommandSupervisor::new(4);
        assert_eq!(s.apply(0, Some(cmd(0, 0.1))).0, 0.1);
        let (u, f) = s.apply(1, None);
        assert_eq!(u, 0.1, "held (ZOH)");
        assert_ne!(f & flags::MISSED, 0);
        s.apply(2, Some(cmd(1, 0.2))); // late: cycle 1's command at cycle 2
        s.apply(3, Some(cmd(3, 0.3)));
        s.finish();
        assert_eq!(s.observed.missed_releases, 2);
        assert_eq!(s.observed.miss_events, 1);
        assert_eq!(s.observed.longest_burst, 2);
    }

    #[test]
    fn watchdog_zeroes_the_motor_when_commands_stop() {
        let mut s = CommandSupervisor::new(2);
        s.apply(0, Some(cmd(0, 0.5)));
        assert_eq!(s.apply(1, None).0, 0.5);
        assert_eq!(s.apply(2, None).0, 0.5);
        let (u, f) = s.apply(3, None);
        assert_eq!(u, 0.0);
        assert_ne!(f & flags::WATCHDOG, 0);
        assert_eq!(s.watchdog_trips, 1);
    }

    #[test]
    fn stop_command_zeroes_and_ends_miss_counting() {
        let mut s = CommandSupervisor::new(4);
        s.apply(0, Some(cmd(0, 0.5)));
        let mut stop = cmd(1, 0.0);
        stop.header.flags |= flags::STOPPING | flags::SAFE_OUTPUT;
        assert_eq!(s.apply(1, Some(stop)).0, 0.0);
        for k in 2..10 {
            assert_eq!(s.apply(k, None).0, 0.0);
        }
        assert_eq!(s.observed.missed_releases, 0);
        assert!(s.stop_seen);
    }

    #[test]
    fn nan_command_is_never_applied() {
        let mut s = CommandSupervisor::new(4);
        let (u, _) = s.apply(0, Some(cmd(0, f64::NAN)));
        assert_eq!(u, 0.0);
    }

    /// The application substep follows the write timestamp: ⌈(write + drive latency − t_k)/h⌉
    /// with h = 25 µs (500 µs, 20 substeps).
    #[test]
    fn a_command_acts_from_the_substep_of_its_write_timestamp() {
        let t_k = 1_000_000_000;
        let p = 500_000;
        assert_eq!(application_substep(t_k, t_k - 5_000, p, 20), 0, "written before the period");
        assert_eq!(application_substep(t_k, t_k, p, 20), 0);
        assert_eq!(application_substep(t_k, t_k + 1, p, 20), 1);
        assert_eq!(application_substep(t_k, t_k + 25_000, p, 20), 1);
        assert_eq!(application_substep(t_k, t_k + 25_001, p, 20), 2);
        assert_eq!(application_substep(t_k, t_k + 73_000, p, 20), 3);
        assert_eq!(application_substep(t_k, t_k + 499_999, p, 20), 20);
        assert_eq!(application_substep(t_k, t_k + 900_000, p, 20), 20, "not in this period");
    }

    /// With friction, gravity and external torque off, the motor torque is the only external
    /// torque on the two-mass joint, so its momentum J_m·ω_m + J_L·ω_L/N grows by exactly
    /// τ_m × (the time the command acted): (20 − s)·25 µs when applied from substep s.
    /// Real time: applied at write + drive latency (20 µs, `plant.drive_latency_us` default),
    /// s = ⌈(write + 20 µs)/25 µs⌉ by hand: 20 → 1, 53 → 3, 200 → 8, 420 → 17, 500 → 20.
    #[test]
    fn the_plant_applies_a_command_at_its_write_time() {
        let mut cfg = LaunchConfig::default();
        cfg.plant.friction = false;
        cfg.plant.gravity = false;
        assert_eq!(cfg.plant.drive_latency_us, 20);
        // J_m, J_L, N of joint A (reading notes; paper 000 IV.A, Table II).
        let (j_m, j_l, n) = (2.94e-5, 2.08e-2, 100.0);
        let tau = 0.5;
        let t_k = 7 * 500_000u64;
        for (written_us, expect_s) in [(0, 1), (33, 3), (180, 8), (400, 17), (480, 20)] {
            let mut p = LoopbackPlant::from_config(&cfg);
            assert_eq!(p.substeps(), 20, "h = 25 µs");
            let applied_ns = t_k + (written_us + cfg.plant.drive_latency_us) * 1000;
            let s = application_substep(t_k, applied_ns, 500_000, p.substeps());
            assert_eq!(s, expect_s, "written at +{written_us} µs");
            p.advance_applied_from(7, tau, s);
            let st = p.joint.state();
            let momentum = j_m * st.omega_m_rad_s + j_l * st.omega_l_rad_s / n;
            let expected = tau * (20 - expect_s) as f64 * 25e-6;
            // The spring and damper are internal and cancel in the momentum: only f64 round-off
            // of ≤ 20 substeps remains (~1e-16 relative); one substep off would be 1.25e-5.
            assert!((momentum - expected).abs() <= 1e-12 + 1e-9 * expected, "s={s}: {momentum} vs {expected}");
        }
    }

    /// The simulated clock applies every command `pipeline.actuation_delay_us` after its sample:
    /// the default 50 µs is 50/25 = 2 substeps; 400 µs is 400/25 = 16 substeps, so a command
    /// of 0.5 Nm acts for the last 500 − 400 = 100 µs of the period and the joint's momentum
    /// (J_m·ω_m + J_L·ω_L/N from rest) is 0.5 Nm × 100 µs = 5.0e-5 N·m·s.
    #[test]
    fn the_simulated_clock_applies_after_the_configured_delay() {
        let mut cfg = LaunchConfig::default();
        cfg.plant.friction = false;
        cfg.plant.gravity = false;
        assert_eq!(cfg.pipeline.actuation_delay_us, 50);
        let p = LoopbackPlant::from_config(&cfg);
        assert_eq!(p.substeps(), 20, "h = 25 µs");
        assert_eq!(p.delay_substeps, 2);
        cfg.pipeline.actuation_delay_us = 400;
        let mut p = LoopbackPlant::from_config(&cfg);
        assert_eq!(p.delay_substeps, 16);
        p.advance(0, 0.5);
        let st = p.joint.state();
        let momentum = 2.94e-5 * st.omega_m_rad_s + 2.08e-2 * st.omega_l_rad_s / 100.0;
        // Internal spring/damper forces cancel in the momentum; only round-off remains
        // (~1e-20 here), while one substep early or late changes it by 1.25e-5.
        assert!((momentum - 0.5 * 100e-6).abs() < 1e-12, "{momentum}");
    }

    /// The plant process woke late: cycle 7's command and cycle 8's are both there. Cycle 7 acts
    /// on (and is judged by) its own command; cycle 8's waits for cycle 8.
    #[test]
    fn a_late_plant_wake_still_acts_on_its_own_cycles_command() {
        let mut inbox = CommandInbox::default();
        let mut s = CommandSupervisor::new(4);
        inbox.begin(7);
        inbox.offer(7, cmd(7, 0.1));
        inbox.offer(7, cmd(8, 0.2));
        let c = inbox.take();
        assert_eq!(c.map(|c| c.header.cycle), Some(7));
        let (u, f) = s.apply(7, c);
        assert_eq!((u, f & flags::MISSED), (0.1, 0), "cycle 7's command was there: no miss");
        inbox.begin(8);
        let c = inbox.take();
        assert_eq!(c.map(|c| c.header.cycle), Some(8), "kept for its own cycle");
        assert_eq!(s.apply(8, c).0, 0.2);
        assert_eq!(s.observed.missed_releases, 0);
        // A command of cycle k that the drive applied after the deadline is a miss.
        inbox.begin(9);
        inbox.offer(9, cmd(9, 0.3));
        let (_, f) = s.apply_timed(9, inbox.take(), false);
        assert_ne!(f & flags::MISSED, 0);
        // The final zero is acted on at once, whatever its cycle number.
        let mut stop = cmd(12, 0.0);
        stop.header.flags |= flags::STOPPING;
        inbox.begin(10);
        inbox.offer(10, stop);
        assert_eq!(inbox.take().map(|c| c.header.cycle), Some(12));
    }
}
