//! [`EthercatBackend`]: the hardware process's [`JointBackend`] for one CiA 402 drive in CST
//! through ethercrab.
//!
//! Per cycle k the hardware loop calls `truth(k)`, `apply(k, u)`, `registers(k + 1)`:
//!
//! * `apply`: [`Master::output`] for the supervised torque, packed into the process image, one
//!   `group.tx_rx` (an LRW), its working counter checked.
//! * `registers`: [`Master::receive`] of the cycle's inputs into [`SensorRegisters`]: a lost
//!   frame or a wrong working counter flags `FAULT_BUS`, a drive fault `FAULT_DRIVE`, `VALID`
//!   cleared; either latches and the next frame carries zero torque and quick stop, so the motor
//!   is at zero within 2 periods.
//!
//! Two transports ([`Bus`]):
//!
//! * **Simulated clock** ([`SimBus`]): the drive emulator (`ethercat-sim`) in this process, with
//!   the loopback plant's joint A behind it (`plant::process::LoopbackPlant`, the same code as
//!   the loopback back-end). ethercrab's futures are polled with a no-op waker on the calling
//!   thread; each frame ethercrab queues is handed to the emulator and its reply to `PduRx`,
//!   then the future is polled again: no bus thread, no sleep, no wall-clock wait. A frame the
//!   emulator does not answer (an injected loss, a late reply) is a lost frame at once
//!   ([`CycleInput::Lost`]), not after ethercrab's PDU timeout, which therefore never fires.
//!   The emulator's drive is sampled *after* its physics has advanced the period: `apply(k)`'s
//!   frame carries u_k (acting from `pipeline.actuation_delay_us` into the period, as on the
//!   loopback plant), then `emulator.step` integrates [t_k, t_k+1), then `registers(k + 1)`
//!   exchanges a second frame (the held outputs again) whose inputs are the state at t_k+1.
//!   Two frames per period: an input frame at the release and an output frame at the
//!   actuation time, the usual split for a master that samples early and writes late.
//! * **Real time** ([`RtBus`]): ethercrab's blocking `tx_rx_task_io_uring` on its own thread
//!   (pinned to `stages.plant.core` with SCHED_FIFO `stages.plant.priority` + 1 where the host
//!   allows; a warning otherwise), on `hardware.ethercat.interface`. The cycle polls its frame
//!   with a waker that unparks it and parks with a deadline, **never longer than
//!   `hardware.ethercat.reply_budget_us`** (default 100 µs: the frame goes out at `plant.deadline_us`, 400 µs, and its wait ends by the next release):
//!   - a reply in the budget is the cycle's inputs;
//!   - a frame not back by then stays in flight ([`crate::in_flight`]): the cycle's input is
//!     [`CycleInput::Late`] (the registers not valid, nothing latched), and the next cycles
//!     poll it again, within their own budgets, without sending (its reply, when it comes, is
//!     counted in `late_replies` and not used: it is an earlier cycle's sample);
//!   - a frame not back by `reply_give_up_us` (default [`RT_REPLY_GIVE_UP_NS`], counted from
//!     its send, across cycles) is lost: [`CycleInput::Lost`], `FAULT_BUS` latched, zero
//!     torque and quick stop from the next frame, and the [`WAKE_UP_FRAME`] goes out (ethercrab
//!     0.7.1's task is blocked on the lost frame's read until some frame arrives);
//!   - a TX/RX thread that ended (a reply to a frame given up, or a frame it cannot parse, ends
//!     it) makes every cycle lost at once, and its first end starts the spare PDU loop
//!     (`Spare`) off the cycle.
//!
//!   So a drive that goes silent, stalls or answers garbage faults the bus within the give-up
//!   time, and the hardware process cycles on at its period to the end of the run. Cycles the
//!   loop skipped after an overrun send no frame ([`JointBackend::skip`]). One frame per period,
//!   at the hardware process's deadline (`plant.deadline_us`): its outputs are u_k and its
//!   inputs become the registers of cycle k + 1 (sampled then, not at t_k+1: no distributed
//!   clocks yet). Start-up to PRE-OP (identity, PDO mapping, CST) happens before the process
//!   reports ready; PRE-OP → OP and enabling the drive in [`JointBackend::start`], right before
//!   the first cycle, so the SyncManager watchdog does not see the gap between the two.
//!
//! The cycle allocates nothing: ethercrab's `tx_rx` takes a frame of the static PDU storage and
//! a spin lock on the process image (uncontended: one thread), and creates an `async_io` timer
//! for its PDU timeout. Every ethercrab timeout is `Duration::MAX` here ([`timeouts`]), i.e.
//! `Timer::never()`, which touches nothing (with a real timeout, each frame would queue an
//! insert and a removal to async-io's reactor thread, which allocates for them in this
//! process's pool: measured on the simulated clock, the hardware process's loop meter showed up
//! to 8 allocations in a cycle with real timeouts, and at most 2 (iceoryx2's loans, as with the
//! loopback plant) with these). `tests/alloc_free.rs` counts the whole cycle on the
//! simulated transport.

pub use crate::rt_bus::WAKE_UP_FRAME;
use crate::rt_bus::{spawn_io, RtBus, Waited};
pub use crate::sim_bus::SimBus;
use crate::{check_image, configure, pack_outputs, unpack_inputs, StartError, EXPECTED_WKC};
use backdrive_cia402::{CycleInput, Master, RxPdo, Scaling};
use backdrive_config::{ClockMode, EthercatConfig, LaunchConfig, SimFault, SimFaultKind};
use backdrive_hardware::JointBackend;
use backdrive_types::{Command, PlantTruth, SensorRegisters};
use ethercat_sim::{sii::Identity, Emulator, MAX_FRAME};
use ethercrab::subdevice_group::{Op, PreOp};
use ethercrab::{DefaultLock, MainDevice, MainDeviceConfig, PduRx, PduStorage, PduTx, SubDeviceGroup, Timeouts};
use plant::process::LoopbackPlant;
use std::time::Duration;

/// Frames in flight at most (ethercrab's PDU storage).
pub const MAX_FRAMES: usize = 16;
/// Bytes per frame of the PDU storage.
pub const MAX_PDU_DATA: usize = PduStorage::element_size(1100);
/// SubDevices the group holds: one drive (two, so that a second one is seen and refused).
pub const MAX_SUBDEVICES: usize = 2;
/// Process image bytes of the group.
pub const MAX_PDI: usize = 32;
/// Start-up's enabling exchanges: how long after queueing a frame its reply may take (ns). A
/// round trip on a short segment is some 10–50 µs. In the cycle, `hardware.ethercat.
/// reply_budget_us` (default 100 µs) and `reply_give_up_us` (default 10 ms, as
/// [`RT_REPLY_GIVE_UP_NS`]) apply.
pub const RT_REPLY_BUDGET_NS: u64 = 150_000;
/// Real time: how long after its send a frame's reply may still come before the frame is lost
/// (ns), counted across cycles: no cycle waits for it longer than its reply budget (the frame
/// stays in flight meanwhile, [`crate::in_flight`]). Longer than a period because giving a
/// frame up is what ethercrab 0.7.1's io_uring task does not survive when its reply does come:
/// dropping the `tx_rx` future releases the frame's slot, and a reply to a released slot ends
/// the task (`Pdu(InvalidIndex)`). A host that stalls the TX/RX thread or the segment for a few
/// ms (a VM) costs cycles without fresh inputs (not valid: the controller holds), not a bus
/// fault. A frame with no reply by then is lost: the wake-up frame, `FAULT_BUS`, zero torque.
pub const RT_REPLY_GIVE_UP_NS: u64 = 10_000_000;

impl EthercatBackend {
    /// The cycle's reply budget (ns, `hardware.ethercat.reply_budget_us`).
    fn reply_budget_ns(&self) -> u64 {
        self.cfg.reply_budget_us * 1000
    }
}
/// Exchanges start-up may take to bring the drive to operation enabled.
pub const ENABLE_EXCHANGES: u32 = 32;
/// Real time: the longest one start-up step (init, configure, PRE-OP → OP) may take (s).
pub const STARTUP_STEP_S: u64 = 10;

type Storage = PduStorage<MAX_FRAMES, MAX_PDU_DATA>;
type Group<S> = SubDeviceGroup<MAX_SUBDEVICES, MAX_PDI, DefaultLock, S>;

/// Why the back-end could not be started.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{0}")]
    Start(#[from] StartError),
    #[error("EtherCAT: hardware.backend is \"ethercat\" but there is no [hardware.ethercat] table")]
    NoTable,
    #[error("EtherCAT: start-up step `{0}` did not complete (no answer from the segment or the emulator)")]
    Stalled(&'static str),
    #[error("EtherCAT: the drive did not reach operation enabled in CST within {ENABLE_EXCHANGES} exchanges ({0})")]
    NotEnabled(String),
    #[error("EtherCAT: cannot run the io_uring task on `{interface}`: {source}")]
    Io { interface: String, source: std::io::Error },
    #[error("EtherCAT: no SubDevice group to start (start-up failed earlier)")]
    NoGroup,
}

/// The joint behind the simulated drive.
pub type SimEmulator = Emulator<LoopbackPlant>;

/// How the frames reach the drive.
pub enum Bus {
    Sim(Box<SimBus>),
    RealTime(RtBus),
}

enum GroupState {
    PreOp(Group<PreOp>),
    /// Leaked at OP (one per back-end): the frame in flight borrows it across cycles.
    Op(&'static Group<Op>),
    None,
}

/// `out` into the group's process image (its only SubDevice's outputs).
fn pack(group: &Group<Op>, md: &MainDevice<'_>, out: &RxPdo) {
    if let Ok(sd) = group.subdevice(md, 0) {
        pack_outputs(out, &mut sd.outputs_raw_mut());
    }
}

/// One LRW of the group on `md`: its working counter (the frame a [`crate::in_flight`] slot keeps).
async fn lrw(group: &'static Group<Op>, md: &'static MainDevice<'static>) -> crate::in_flight::Lrw {
    group.tx_rx(md).await.map(|r| r.working_counter)
}

/// What the back-end counted (reported by the hardware process at the end).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct BusCounters {
    pub exchanges: u64,
    pub lost: u64,
    pub bad_wkc: u64,
    /// Exchanges whose reply had the drive operation enabled (its statusword).
    pub enabled: u64,
    /// Real time: cycles the loop skipped after an overrun (no frame sent, [`JointBackend::skip`]).
    pub skipped: u64,
}

/// The EtherCAT back-end: one CiA 402 drive in CST (see the module docs).
pub struct EthercatBackend {
    md: &'static MainDevice<'static>,
    group: GroupState,
    pub bus: Bus,
    pub master: Master,
    cfg: EthercatConfig,
    period_ns: u64,
    /// The outputs of the last frame (re-sent by the simulated clock's input frame).
    last_out: RxPdo,
    /// Simulated clock: a bad result of `apply`'s frame, reported with the next registers.
    /// Real time: the inputs of `apply`'s frame, the next registers.
    pending: Option<CycleInput>,
    last_regs: SensorRegisters,
    /// The fault to inject (simulated clock) and the cycle it starts at.
    sim_fault: Option<(u64, SimFault)>,
    /// The joint's gear ratio N (`joint.gear_ratio`): real time, the link angle is the motor's
    /// through the gear (no link encoder on the drive).
    gear_ratio: f64,
    pub counters: BusCounters,
}

/// ethercrab's timeouts: none. `Duration::MAX` makes every one an `async_io::Timer::never()`,
/// which registers nothing with async-io's reactor (no reactor thread, no timer queue, no
/// allocation, no clock). The bounds are this back-end's own: on the simulated transport a frame
/// is answered within the poll or lost at once; in real time the cycle's reply has
/// [`RT_REPLY_BUDGET_NS`], each start-up step [`STARTUP_STEP_S`]. (ethercrab retries nothing by
/// default, so its PDU timeout would only have ended the wait.) The state-machine ticks are
/// zero-length, as ethercrab's default.
fn timeouts() -> Timeouts {
    Timeouts {
        pdu: Duration::MAX,
        state_transition: Duration::MAX,
        eeprom: Duration::MAX,
        wait_loop_delay: Duration::ZERO,
        mailbox_echo: Duration::MAX,
        mailbox_response: Duration::MAX,
    }
}

/// A PDU storage and MainDevice of their own (set-up, leaked: one per back-end, 18 KB).
pub(crate) fn split() -> (PduTx<'static>, PduRx<'static>, &'static MainDevice<'static>) {
    let storage: &'static Storage = Box::leak(Box::new(PduStorage::new()));
    let (tx, rx, pdu_loop) = storage.try_split().expect("a fresh PDU storage splits");
    let md = Box::leak(Box::new(MainDevice::new(pdu_loop, timeouts(), MainDeviceConfig::default())));
    (tx, rx, md)
}

impl EthercatBackend {
    /// The back-end of `cfg` (`[hardware.ethercat]`): on the simulated clock the emulator with
    /// joint A, brought through ethercrab's whole start-up to operation enabled; in real time
    /// the segment on `interface` to PRE-OP ([`JointBackend::start`] does the rest).
    pub fn from_config(cfg: &LaunchConfig) -> Result<Self, BackendError> {
        let e = cfg.hardware.ethercat.clone().ok_or(BackendError::NoTable)?;
        let scaling = Scaling::new(e.encoder_counts_per_rev, e.gear_ratio, e.rated_torque_nm);
        let mut master = Master::new(scaling);
        if let Some(j) = e.joint_torque {
            master = master.with_joint_torque(
                j.nm_per_count,
                cfg.sensor.te_incremental_resolution_nm,
                cfg.sensor.te_absolute_resolution_nm,
            );
        }
        let sim = cfg.pipeline.clock == ClockMode::Sim;
        let (tx, rx, md) = split();
        let period_ns = cfg.period_ns();
        let sim_fault = e.sim_fault.filter(|_| sim).map(|f| ((f.at_s * 1e9 / period_ns as f64).ceil() as u64, f));
        let bus = if sim {
            let id = Identity { vendor_id: e.vendor_id, product_code: e.product_code, revision: 1, serial: 1 };
            let mut emu = Emulator::new(id, scaling, LoopbackPlant::from_config(cfg));
            if let Some(j) = e.joint_torque {
                emu.joint_torque_nm_per_count = j.nm_per_count;
            }
            Bus::Sim(Box::new(SimBus { tx, rx, emu, frame: [0; MAX_FRAME], reply: [0; MAX_FRAME] }))
        } else {
            Bus::RealTime(spawn_io(cfg, &e.interface, tx, rx)?)
        };
        let mut b = EthercatBackend {
            md,
            group: GroupState::None,
            bus,
            master,
            cfg: e,
            period_ns,
            last_out: RxPdo::default(),
            pending: None,
            last_regs: SensorRegisters::default(),
            sim_fault,
            gear_ratio: cfg.joint.gear_ratio,
            counters: BusCounters::default(),
        };
        b.start_preop()?;
        if sim {
            b.start_op_enabled()?;
        }
        Ok(b)
    }

    /// init_single_group and [`configure`] (identity, PDO mapping, CST, rated torque).
    fn start_preop(&mut self) -> Result<(), BackendError> {
        let md = self.md;
        let init = md.init_single_group::<MAX_SUBDEVICES, MAX_PDI>(ethercrab::std::ethercat_now);
        let group = match &mut self.bus {
            Bus::Sim(b) => b.run(init, false).ok_or(BackendError::Stalled("init"))?,
            Bus::RealTime(b) => b.run_startup(init, "init")?,
        }
        .map_err(StartError::from)?;
        let conf = configure(md, &group, &self.cfg);
        match &mut self.bus {
            Bus::Sim(b) => b.run(conf, false).ok_or(BackendError::Stalled("configure"))?,
            Bus::RealTime(b) => b.run_startup(conf, "configure")?,
        }?;
        self.group = GroupState::PreOp(group);
        Ok(())
    }

    /// PRE-OP → OP, the image checked, then the CiA 402 sequence to operation enabled.
    fn start_op_enabled(&mut self) -> Result<(), BackendError> {
        let GroupState::PreOp(group) = std::mem::replace(&mut self.group, GroupState::None) else {
            return Err(BackendError::NoGroup);
        };
        let md = self.md;
        let op = group.into_op(md);
        let group = match &mut self.bus {
            Bus::Sim(b) => b.run(op, false).ok_or(BackendError::Stalled("into_op"))?,
            Bus::RealTime(b) => b.run_startup(op, "into_op")?,
        }
        .map_err(StartError::from)?;
        {
            let sd = group.subdevice(md, 0).map_err(StartError::from)?;
            let io = sd.io_raw();
            check_image(io.inputs().len(), io.outputs().len(), &self.cfg)?;
        }
        let group: &'static Group<Op> = Box::leak(Box::new(group));
        if let Bus::RealTime(b) = &mut self.bus {
            b.frame = Some(crate::in_flight::InFlight::boxed(move |md| lrw(group, md)));
        }
        self.group = GroupState::Op(group);
        let mut last = None;
        for _ in 0..ENABLE_EXCHANGES {
            let out = self.master.output(0.0);
            let input = self.exchange(out, RT_REPLY_BUDGET_NS);
            self.master.receive(0, 0, input);
            last = Some(input);
            if self.master.operational() {
                return Ok(());
            }
        }
        Err(BackendError::NotEnabled(format!(
            "state {:?}, latched {:?}, last inputs {last:?}",
            self.master.state(),
            self.master.fault()
        )))
    }

    /// One LRW with `out`: the cycle's inputs. Real time: the cycle waits at most `budget_ns`
    /// in all, for a frame of an earlier cycle still in flight and then for its own (see the
    /// module docs); a frame still out is [`CycleInput::Late`].
    fn exchange(&mut self, out: RxPdo, budget_ns: u64) -> CycleInput {
        self.last_out = out;
        let GroupState::Op(group) = self.group else {
            self.counters.exchanges += 1;
            self.counters.lost += 1;
            return CycleInput::Lost;
        };
        let r = match &mut self.bus {
            Bus::Sim(b) => {
                self.counters.exchanges += 1;
                pack(group, self.md, &out);
                b.deliver_late();
                b.run(group.tx_rx(self.md), true).map(|r| r.map(|r| r.working_counter))
            }
            Bus::RealTime(b) => {
                let give_up_ns = self.cfg.reply_give_up_us * 1000;
                // A TX/RX thread that ended answers nothing: the cycle is lost at once (the
                // spare, if one is left, serves the next cycle).
                if !b.alive(&mut self.md, give_up_ns) {
                    self.counters.lost += 1;
                    return CycleInput::Lost;
                }
                let until_ns = backdrive_rt::clock::now_ns() + budget_ns;
                if b.in_flight() {
                    // An earlier cycle's frame: it holds the image's lock, so it is waited for
                    // (within this cycle's budget) before a new frame can go out.
                    match b.wait(until_ns, give_up_ns) {
                        Waited::Pending => return CycleInput::Late,
                        Waited::GaveUp => {
                            b.wake_up();
                            self.counters.lost += 1;
                            return CycleInput::Lost;
                        }
                        Waited::Reply(Err(_)) => {
                            self.counters.lost += 1;
                            return CycleInput::Lost;
                        }
                        // An earlier cycle's sample: counted, not used.
                        Waited::Reply(Ok(_)) => b.late_replies += 1,
                    }
                }
                self.counters.exchanges += 1;
                pack(group, self.md, &out);
                let sent_ns = backdrive_rt::clock::now_ns();
                b.send(self.md, sent_ns);
                match b.wait(until_ns, give_up_ns) {
                    Waited::Reply(r) => {
                        b.reply_ns.record(backdrive_rt::clock::now_ns() - sent_ns);
                        Some(r)
                    }
                    Waited::Pending => return CycleInput::Late,
                    // No reply by the deadline (the frame's slot is released with the future):
                    // wake the io_uring task, which waits for the lost frame's read.
                    Waited::GaveUp => {
                        b.wake_up();
                        None
                    }
                }
            }
        };
        match r {
            Some(Ok(wkc)) if wkc == EXPECTED_WKC => {
                let Ok(sd) = group.subdevice(self.md, 0) else {
                    self.counters.lost += 1;
                    return CycleInput::Lost;
                };
                let inputs = unpack_inputs(&sd.inputs_raw());
                let enabled = backdrive_cia402::State::from_statusword(inputs.statusword);
                self.counters.enabled += (enabled == backdrive_cia402::State::OperationEnabled) as u64;
                CycleInput::Ok(inputs)
            }
            Some(Ok(wkc)) => {
                self.counters.bad_wkc += 1;
                CycleInput::BadWkc { got: wkc, expected: EXPECTED_WKC }
            }
            Some(Err(_)) | None => {
                self.counters.lost += 1;
                CycleInput::Lost
            }
        }
    }

    /// The simulated fault of cycle `k`, armed in the emulator before the frame that brings the
    /// registers of cycle `k`.
    fn arm_sim_fault(&mut self, k: u64) {
        let (Some((at, f)), Bus::Sim(b)) = (self.sim_fault, &mut self.bus) else {
            return;
        };
        if k != at {
            return;
        }
        let inj = &mut b.emu.inject;
        match f.kind {
            SimFaultKind::Drive => inj.drive_fault = Some(f.error_code as u16),
            SimFaultKind::LostFrame => inj.drop_frames = f.frames,
            SimFaultKind::WrongWkc => inj.wrong_wkc_frames = f.frames,
            SimFaultKind::LateFrame => inj.late_frames = f.frames,
        }
        self.sim_fault = None;
    }

    /// The torque the drive applies for the supervised command `u`: its per-mille quantum
    /// while the master passes torque, else zero.
    pub fn applied_torque_nm(&self, u: f64) -> f64 {
        if self.master.operational() {
            let s = self.master.scaling();
            s.permille_to_torque_nm(s.torque_to_permille(u))
        } else {
            0.0
        }
    }

    /// The emulator (simulated clock).
    pub fn emulator(&self) -> Option<&SimEmulator> {
        match &self.bus {
            Bus::Sim(b) => Some(&b.emu),
            Bus::RealTime(_) => None,
        }
    }

    /// The emulator, mutably (fault injection in tests).
    pub fn emulator_mut(&mut self) -> Option<&mut SimEmulator> {
        match &mut self.bus {
            Bus::Sim(b) => Some(&mut b.emu),
            Bus::RealTime(_) => None,
        }
    }
}

impl JointBackend for EthercatBackend {
    fn registers(&mut self, k: u64, release_ns: u64) -> SensorRegisters {
        let input = match self.bus {
            Bus::Sim(_) => {
                self.arm_sim_fault(k);
                let fresh = self.exchange(self.last_out, self.reply_budget_ns());
                // A bad output frame of this period counts as the period's bus fault.
                match self.pending.take() {
                    Some(bad) if matches!(fresh, CycleInput::Ok(_)) => bad,
                    _ => fresh,
                }
            }
            Bus::RealTime(_) => match self.pending.take() {
                Some(i) => i,
                None => self.exchange(self.last_out, self.reply_budget_ns()),
            },
        };
        let r = self.master.receive(k, release_ns, input);
        self.last_regs = r;
        r
    }

    fn apply(&mut self, k: u64, u: f64, _apply_substep: Option<u32>) {
        let out = self.master.output(u);
        let input = self.exchange(out, self.reply_budget_ns());
        match &mut self.bus {
            Bus::Sim(b) => {
                self.pending = (!matches!(input, CycleInput::Ok(_))).then_some(input);
                b.emu.step(k, (k + 1) * self.period_ns);
            }
            Bus::RealTime(_) => self.pending = Some(input),
        }
    }

    /// Real time: a cycle the loop skipped sends no frame (the drive holds its last outputs,
    /// under its SM watchdog); the next registers come from a fresh frame, not from the inputs
    /// of the frame before the overrun. Simulated clock: as `apply` (the emulator's joint runs on).
    fn skip(&mut self, k: u64, u: f64) {
        match self.bus {
            Bus::Sim(_) => self.apply(k, u, None),
            Bus::RealTime(_) => {
                self.counters.skipped += 1;
                self.pending = None;
            }
        }
    }

    fn truth(&self, k: u64, release_ns: u64, u: f64, cmd: &Command, cmd_flags: u32) -> PlantTruth {
        let applied = self.applied_torque_nm(u);
        let mut t = match &self.bus {
            Bus::Sim(b) => b.emu.physics.truth(k, release_ns, applied, cmd, cmd_flags),
            Bus::RealTime(_) => {
                // What the drive measured: no link encoder, no true friction or load.
                let s = self.master.scaling();
                let aux = self.last_regs.aux_counts;
                PlantTruth {
                    theta_m_rad: s.counts_to_rad(self.last_regs.motor_encoder_counts),
                    theta_l_rad: s.counts_to_rad(self.last_regs.motor_encoder_counts) / self.gear_ratio,
                    omega_m_rad_s: s.velocity_to_rad_s(aux[1] as i32),
                    tau_m_nm: applied,
                    ..PlantTruth::of_command(k, release_ns, k as f64 * self.period_ns as f64 * 1e-9, cmd, cmd_flags)
                }
            }
        };
        // The registers the pipeline got are the master's, not the emulator joint's own.
        t.reg_motor_encoder_counts = self.last_regs.motor_encoder_counts;
        t.reg_te_incremental_counts = self.last_regs.te_incremental_counts;
        t.reg_te_absolute_counts = self.last_regs.te_absolute_counts;
        t.reg_aux0_counts = self.last_regs.aux_counts[0];
        t
    }

    fn start(&mut self) -> Result<(), String> {
        if matches!(self.group, GroupState::PreOp(_)) {
            self.start_op_enabled().map_err(|e| e.to_string())?;
        }
        Ok(())
    }

    fn bus_report(&self) -> Option<backdrive_hardware::BusReport> {
        Some(backdrive_hardware::BusReport {
            exchanges: self.counters.exchanges,
            lost: self.counters.lost,
            wrong_wkc: self.counters.bad_wkc,
            master_fault: self.master.fault().map(|f| format!("{f:?}")),
            enabled_exchanges: self.counters.enabled,
            reply_ns: match &self.bus {
                Bus::RealTime(b) => Some(b.reply_summary()),
                Bus::Sim(_) => None,
            },
            late_replies: match &self.bus {
                Bus::RealTime(b) => b.late_replies,
                Bus::Sim(_) => 0,
            },
            io_ended: match &self.bus {
                Bus::RealTime(b) => b.io_ended,
                Bus::Sim(_) => 0,
            },
            io_restarts: match &self.bus {
                Bus::RealTime(b) => b.io_restarts,
                Bus::Sim(_) => 0,
            },
            late_cycles: self.master.late_cycles,
            skipped_cycles: self.counters.skipped,
        })
    }

    fn link_angle_rad(&self) -> f64 {
        match &self.bus {
            Bus::Sim(b) => b.emu.physics.link_angle_rad(),
            Bus::RealTime(_) => self.motor_angle_rad() / self.gear_ratio,
        }
    }

    fn motor_angle_rad(&self) -> f64 {
        match &self.bus {
            Bus::Sim(b) => b.emu.physics.motor_angle_rad(),
            Bus::RealTime(_) => self.master.scaling().counts_to_rad(self.last_regs.motor_encoder_counts),
        }
    }

    /// Quick stop, then disable voltage (a few exchanges), off the real-time path.
    fn shutdown(&mut self) {
        if !matches!(self.group, GroupState::Op(_)) {
            return;
        }
        let qs = RxPdo {
            controlword: backdrive_cia402::ControlCommand::QuickStop.controlword(),
            mode: backdrive_cia402::mode::CST,
            target_torque: 0,
        };
        let off = RxPdo { controlword: backdrive_cia402::ControlCommand::DisableVoltage.controlword(), ..qs };
        for out in [qs, qs, off, off] {
            let _ = self.exchange(out, 1_000_000);
        }
        backdrive_rt::elogln!(
            "ethercat: {} exchanges, {} lost, {} with a wrong working counter; master fault {:?}",
            self.counters.exchanges,
            self.counters.lost,
            self.counters.bad_wkc,
            self.master.fault()
        );
        if let Bus::RealTime(b) = &mut self.bus {
            // Why each TX/RX thread that ended did (off the real-time path: joined here).
            for (i, h) in b.ended.iter_mut().enumerate() {
                if let Some(h) = h.take() {
                    let why = match h.join() {
                        Ok(Ok(())) => "it was asked to exit".to_string(),
                        Ok(Err(e)) => format!("{e} ({e:?})"),
                        Err(_) => "it panicked".to_string(),
                    };
                    backdrive_rt::elogln!("ethercat: TX/RX thread {} ended: {why}", i + 1);
                }
            }
            backdrive_rt::elogln!(
                "ethercat: {} late replies, {} wake-up frames ({} not sent), TX/RX thread ended {} times, restarted {} times",
                b.late_replies,
                b.wake_ups,
                b.wake_errors,
                b.io_ended,
                b.io_restarts
            );
        }
    }
}
