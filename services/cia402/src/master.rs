//! The master side: the controlword sequence to operation enabled in CST, the checks of each
//! cycle's inputs, and their conversion to the pipeline's registers. Allocation-free; one call
//! pair per cycle ([`Master::receive`] on the cycle's inputs, [`Master::output`] for the next
//! frame).
//!
//! Safety rules:
//! * The target torque is non-zero only while the drive shows operation enabled, its mode
//!   display 0x6061 is CST, the cycle's inputs arrived with the right working counter, and no
//!   fault has latched.
//! * A lost frame or a wrong working counter ([`CycleInput::Lost`], [`CycleInput::BadWkc`])
//!   flags the registers `FAULT_BUS`; a drive fault, a drive that left operation enabled, or a
//!   mode display other than CST flags them `FAULT_DRIVE`. Either latches: from the next frame
//!   on the master writes zero torque and quick stop, so the motor is at zero within two
//!   periods of the event (the frame of the bad cycle itself may have been applied). The fault
//!   stays until [`Master::reset`] (off the real-time path, by the operator), like the
//!   sensor-reader's latched rate faults.

use crate::PositionUnwrap;
use crate::{cw, mode, ControlCommand, Scaling, State};
use backdrive_types::{flags, CycleHeader, SensorRegisters};

/// The drive's inputs of one cycle (the TxPDO, 0x1A00).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TxPdo {
    /// 0x6041.
    pub statusword: u16,
    /// 0x6061.
    pub mode_display: i8,
    /// 0x6064 (counts).
    pub position: i32,
    /// 0x606C (counts/s).
    pub velocity: i32,
    /// 0x6077 (‰ of rated torque).
    pub torque_actual: i16,
    /// The optional joint-torque channel (counts), 0 without one.
    pub joint_torque: i32,
}

/// The master's outputs of one cycle (the RxPDO, 0x1600).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxPdo {
    /// 0x6040.
    pub controlword: u16,
    /// 0x6060.
    pub mode: i8,
    /// 0x6071 (‰ of rated torque).
    pub target_torque: i16,
}

/// How the cycle's process data came back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleInput {
    /// The frame returned with the expected working counter.
    Ok(TxPdo),
    /// No reply within the cycle (lost or late frame).
    Lost,
    /// No reply yet within the cycle's reply budget, but the frame is still within its give-up
    /// time (a stalled segment or host): the cycle has no fresh inputs, which is not yet a bus
    /// fault. The registers repeat the last good data with `VALID` cleared (a consumer holds,
    /// as for any invalid sample); the frame's later fate, a reply or its loss, is a later
    /// cycle's input.
    Late,
    /// The reply's working counter was not the expected one: the data is not trusted.
    BadWkc { got: u16, expected: u16 },
}

/// Why the master stopped the drive (latched).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MasterFault {
    /// A lost frame, or this working counter instead of the expected one (`got`, `expected`).
    Bus { cycle: u64, wkc: Option<(u16, u16)> },
    /// The drive reported a fault (statusword).
    Drive { cycle: u64, statusword: u16 },
    /// The drive left operation enabled (statusword) after having been enabled.
    LeftOperation { cycle: u64, statusword: u16 },
    /// The mode display 0x6061 is not CST while enabled.
    Mode { cycle: u64, display: i8 },
}

impl MasterFault {
    /// The registers' fault flag of the cause.
    pub fn flag(self) -> u32 {
        match self {
            MasterFault::Bus { .. } => flags::FAULT_BUS,
            _ => flags::FAULT_DRIVE,
        }
    }
}

/// The CiA 402 master of one drive in CST.
#[derive(Debug, Clone)]
pub struct Master {
    scaling: Scaling,
    /// Joint torque per count of the joint-torque channel and the Torque Encoder resolutions
    /// it is expressed in (incremental, absolute), when there is one.
    joint_torque: Option<(f64, f64, f64)>,
    unwrap: PositionUnwrap,
    /// The last good inputs and the state they show.
    last: TxPdo,
    state: State,
    /// The drive has been in operation enabled since the start (or the last reset).
    was_enabled: bool,
    latched: Option<MasterFault>,
    /// A fault reset was asked for: the reset bit's edge is sent, then cleared.
    reset_phase: u8,
    /// Enable was held back this many cycles because 0x6061 was not CST.
    mode_refusals: u64,
    /// Cycles with a bus fault (each one counted, latched or not).
    pub bus_faults: u64,
    /// Cycles without fresh inputs whose frame was still within its give-up time
    /// ([`CycleInput::Late`]).
    pub late_cycles: u64,
}

impl Master {
    pub fn new(scaling: Scaling) -> Self {
        Master {
            scaling,
            joint_torque: None,
            unwrap: PositionUnwrap::default(),
            last: TxPdo::default(),
            state: State::NotReadyToSwitchOn,
            was_enabled: false,
            latched: None,
            reset_phase: 0,
            mode_refusals: 0,
            bus_faults: 0,
            late_cycles: 0,
        }
    }

    /// A joint-torque channel of `nm_per_count`, expressed in the pipeline's Torque Encoder
    /// registers of the given resolutions (Nm per count, incremental and absolute).
    pub fn with_joint_torque(mut self, nm_per_count: f64, te_inc_nm: f64, te_abs_nm: f64) -> Self {
        self.joint_torque = Some((nm_per_count, te_inc_nm, te_abs_nm));
        self
    }

    pub fn scaling(&self) -> &Scaling {
        &self.scaling
    }

    /// The drive's state in the last good inputs.
    pub fn state(&self) -> State {
        self.state
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<MasterFault> {
        self.latched
    }

    /// Cycles enable was held back because the mode display was not CST.
    pub fn mode_refusals(&self) -> u64 {
        self.mode_refusals
    }

    /// The drive is enabled in CST and the master will pass torque.
    pub fn operational(&self) -> bool {
        self.latched.is_none() && self.state == State::OperationEnabled && self.last.mode_display == mode::CST
    }

    /// Clears a latched fault and, if the drive is in fault, sends a fault reset (rising edge of
    /// bit 7). Off the real-time path: an operator's decision.
    pub fn reset(&mut self) {
        self.latched = None;
        self.was_enabled = false;
        self.reset_phase = 1;
    }

    /// The cycle's inputs: the registers of cycle `k` for the pipeline.
    pub fn receive(&mut self, k: u64, release_ns: u64, input: CycleInput) -> SensorRegisters {
        let mut r =
            SensorRegisters { header: CycleHeader::new(k, release_ns), sampled_ns: release_ns, ..Default::default() };
        let pdo = match input {
            CycleInput::Ok(p) => p,
            CycleInput::Late => {
                self.late_cycles += 1;
                self.fill(&mut r, self.last, false);
                r.header.flags = self.latched.map_or(0, |f| f.flag());
                return r;
            }
            CycleInput::Lost | CycleInput::BadWkc { .. } => {
                self.bus_faults += 1;
                let wkc = match input {
                    CycleInput::BadWkc { got, expected } => Some((got, expected)),
                    _ => None,
                };
                self.latch(MasterFault::Bus { cycle: k, wkc });
                // The last good position, so a consumer that ignores the flag sees no jump.
                self.fill(&mut r, self.last, false);
                r.header.flags = self.latched.map_or(flags::FAULT_BUS, |f| f.flag() | flags::FAULT_BUS);
                return r;
            }
        };
        self.state = State::from_statusword(pdo.statusword);
        let resetting = self.reset_phase != 0;
        if self.state.is_fault() && resetting {
            // The reset's edge is on its way (or was just sent): a fault that outlives it
            // latches again on the next cycle.
        } else if self.state.is_fault() {
            self.latch(MasterFault::Drive { cycle: k, statusword: pdo.statusword });
        } else if self.was_enabled && self.state != State::OperationEnabled {
            self.latch(MasterFault::LeftOperation { cycle: k, statusword: pdo.statusword });
        } else if self.state == State::OperationEnabled && pdo.mode_display != mode::CST {
            self.latch(MasterFault::Mode { cycle: k, display: pdo.mode_display });
        }
        if self.state == State::OperationEnabled && self.latched.is_none() {
            self.was_enabled = true;
        }
        self.fill(&mut r, pdo, true);
        self.last = pdo;
        r.header.flags = match self.latched {
            Some(f) => f.flag(),
            None if self.operational() => flags::VALID,
            None => 0, // still enabling: not valid, not a fault
        };
        r
    }

    fn fill(&mut self, r: &mut SensorRegisters, pdo: TxPdo, fresh: bool) {
        r.motor_encoder_counts = if fresh {
            self.unwrap.unwrap(pdo.position)
        } else {
            let mut u = self.unwrap;
            u.unwrap(pdo.position)
        };
        if let Some((per_count, inc, abs)) = self.joint_torque {
            let tau_nm = pdo.joint_torque as f64 * per_count;
            r.te_incremental_counts = (tau_nm / inc).round() as i64;
            r.te_absolute_counts = (tau_nm / abs).round() as i64;
        }
        r.aux_counts = [pdo.torque_actual as i64, pdo.velocity as i64, pdo.statusword as i64, pdo.mode_display as i64];
    }

    fn latch(&mut self, f: MasterFault) {
        if self.latched.is_none() {
            self.latched = Some(f);
        }
    }

    /// The next frame's outputs for the motor torque `tau_m_nm` (the supervised command).
    pub fn output(&mut self, tau_m_nm: f64) -> RxPdo {
        use ControlCommand::*;
        let mut out = RxPdo { controlword: 0, mode: mode::CST, target_torque: 0 };
        if self.reset_phase == 1 {
            self.reset_phase = 2;
            out.controlword = FaultReset.controlword();
            return out;
        }
        self.reset_phase = 0;
        if self.latched.is_some() {
            out.controlword = QuickStop.controlword();
            return out;
        }
        out.controlword = match self.state {
            State::NotReadyToSwitchOn | State::Fault | State::FaultReactionActive => DisableVoltage.controlword(),
            State::SwitchOnDisabled => Shutdown.controlword(),
            State::ReadyToSwitchOn => SwitchOn.controlword(),
            State::SwitchedOn if self.last.mode_display == mode::CST => EnableOperation.controlword(),
            State::SwitchedOn => {
                // Refuse to enable a drive that does not display CST: it would run the torque
                // as another mode's setpoint.
                self.mode_refusals += 1;
                SwitchOn.controlword()
            }
            State::OperationEnabled => EnableOperation.controlword(),
            State::QuickStopActive => QuickStop.controlword(),
        };
        debug_assert_eq!(out.controlword & cw::FAULT_RESET, 0);
        if self.operational() {
            out.target_torque = self.scaling.torque_to_permille(tau_m_nm);
        }
        out
    }
}
