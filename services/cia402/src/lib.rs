//! CiA 402 (IEC 61800-7-201) drive logic as plain code, for a drive in cyclic synchronous
//! torque mode (CST): no bus, no I/O, no allocation. Both sides of the bus use it:
//!
//! * the master (the EtherCAT back-end): [`Master`] walks the drive through the power state
//!   machine to *operation enabled* with the controlword (0x6040), checks the statusword
//!   (0x6041) and the mode display (0x6061), writes the target torque (0x6071), and turns the
//!   cycle's inputs into the pipeline's `SensorRegisters` with the SI [`Scaling`];
//! * the drive (the emulator, `services/ethercat-sim`): [`DriveStateMachine`] answers the
//!   controlword as a drive does.
//!
//! The objects of the process data:
//!
//! | object | name | type | unit |
//! |---|---|---|---|
//! | 0x6040 | controlword | u16 | |
//! | 0x6041 | statusword | u16 | |
//! | 0x6060 | modes of operation | i8 | 10 = CST |
//! | 0x6061 | modes of operation display | i8 | |
//! | 0x6064 | position actual value | i32 | counts |
//! | 0x606C | velocity actual value | i32 | counts/s |
//! | 0x6071 | target torque | i16 | ‰ of 0x6076 |
//! | 0x6076 | motor rated torque | u32 | mNm |
//! | 0x6077 | torque actual value | i16 | ‰ of 0x6076 |

mod drive;
mod master;
mod scaling;

pub use drive::DriveStateMachine;
pub use master::{CycleInput, Master, MasterFault, RxPdo, TxPdo};
pub use scaling::{PositionUnwrap, Scaling};

/// Object indices (CiA 402 and the EtherCAT communication area).
pub mod obj {
    pub const DEVICE_TYPE: u16 = 0x1000;
    pub const IDENTITY: u16 = 0x1018;
    pub const RXPDO_MAP: u16 = 0x1600;
    pub const TXPDO_MAP: u16 = 0x1A00;
    pub const SM2_ASSIGN: u16 = 0x1C12;
    pub const SM3_ASSIGN: u16 = 0x1C13;
    pub const SM2_SYNC: u16 = 0x1C32;
    pub const SM3_SYNC: u16 = 0x1C33;
    pub const ERROR_CODE: u16 = 0x603F;
    pub const CONTROLWORD: u16 = 0x6040;
    pub const STATUSWORD: u16 = 0x6041;
    pub const QUICK_STOP_OPTION: u16 = 0x605A;
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
    pub const POSITION_ACTUAL: u16 = 0x6064;
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    pub const TARGET_TORQUE: u16 = 0x6071;
    pub const MOTOR_RATED_TORQUE: u16 = 0x6076;
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    pub const SUPPORTED_MODES: u16 = 0x6502;
}

/// Modes of operation (0x6060/0x6061) used here.
pub mod mode {
    /// Cyclic synchronous torque.
    pub const CST: i8 = 10;
    /// Cyclic synchronous position (a mode a drive may be left in: refused here).
    pub const CSP: i8 = 8;
    /// Bit of CST in 0x6502 (supported drive modes): bit 9.
    pub const CST_SUPPORTED_BIT: u32 = 1 << 9;
}

/// The device type 0x1000 of a CiA 402 servo drive (profile 402, servo).
pub const DEVICE_TYPE_SERVO: u32 = 0x0002_0192;

/// The power state machine's states, decoded from the statusword (0x6041) bits 0–3, 5, 6.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

/// Statusword bits.
pub mod sw {
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    pub const SWITCHED_ON: u16 = 1 << 1;
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    pub const FAULT: u16 = 1 << 3;
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Active low: 0 = a quick stop is active.
    pub const QUICK_STOP: u16 = 1 << 5;
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
}

/// Controlword bits.
pub mod cw {
    pub const SWITCH_ON: u16 = 1 << 0;
    pub const ENABLE_VOLTAGE: u16 = 1 << 1;
    /// Active low: 0 = quick stop.
    pub const QUICK_STOP: u16 = 1 << 2;
    pub const ENABLE_OPERATION: u16 = 1 << 3;
    /// Fault reset on its rising edge.
    pub const FAULT_RESET: u16 = 1 << 7;
    pub const HALT: u16 = 1 << 8;
}

impl State {
    /// Decodes a statusword (the standard's masks 0x4F and 0x6F).
    pub fn from_statusword(s: u16) -> State {
        match s & 0x4F {
            0x00 => return State::NotReadyToSwitchOn,
            0x40 => return State::SwitchOnDisabled,
            0x0F => return State::FaultReactionActive,
            0x08 => return State::Fault,
            _ => {}
        }
        match s & 0x6F {
            0x21 => State::ReadyToSwitchOn,
            0x23 => State::SwitchedOn,
            0x27 => State::OperationEnabled,
            0x07 => State::QuickStopActive,
            // Not a defined state: treat as the least capable one.
            _ => State::NotReadyToSwitchOn,
        }
    }

    /// The statusword bits 0–3, 5, 6 of the state (what a drive reports).
    pub fn statusword_bits(self) -> u16 {
        match self {
            State::NotReadyToSwitchOn => 0x00,
            State::SwitchOnDisabled => 0x40,
            State::ReadyToSwitchOn => 0x21,
            State::SwitchedOn => 0x23,
            State::OperationEnabled => 0x27,
            State::QuickStopActive => 0x07,
            State::FaultReactionActive => 0x0F,
            State::Fault => 0x08,
        }
    }

    /// A fault state (fault, fault reaction active).
    pub fn is_fault(self) -> bool {
        matches!(self, State::Fault | State::FaultReactionActive)
    }
}

/// The device-control commands of the controlword (bits 0–3 and 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlCommand {
    /// → ready to switch on (0bxxxx_x110).
    Shutdown,
    /// → switched on (0bxxxx_0111).
    SwitchOn,
    /// → operation enabled (0bxxxx_1111); from ready to switch on it implies switch on.
    EnableOperation,
    /// Operation enabled → switched on (0bxxxx_0111, as switch on).
    DisableOperation,
    /// → switch on disabled (0bxxxx_xx0x).
    DisableVoltage,
    /// → quick stop active (from operation enabled) or switch on disabled (0bxxxx_x01x).
    QuickStop,
    /// Fault → switch on disabled, on the rising edge of bit 7.
    FaultReset,
}

impl ControlCommand {
    /// The controlword of the command (bit 7 set only for the fault reset: the master holds it
    /// for a cycle, then clears it, so the edge repeats on a retry).
    pub fn controlword(self) -> u16 {
        match self {
            ControlCommand::Shutdown => 0x0006,
            ControlCommand::SwitchOn | ControlCommand::DisableOperation => 0x0007,
            ControlCommand::EnableOperation => 0x000F,
            ControlCommand::DisableVoltage => 0x0000,
            ControlCommand::QuickStop => 0x0002,
            ControlCommand::FaultReset => 0x0080,
        }
    }

    /// Decodes bits 0–3 of a controlword (the drive's view; the fault reset is an edge, handled
    /// by [`DriveStateMachine`]). `SwitchOn` stands for disable operation too.
    pub fn decode(c: u16) -> ControlCommand {
        if c & cw::ENABLE_VOLTAGE == 0 {
            ControlCommand::DisableVoltage
        } else if c & cw::QUICK_STOP == 0 {
            ControlCommand::QuickStop
        } else if c & cw::SWITCH_ON == 0 {
            ControlCommand::Shutdown
        } else if c & cw::ENABLE_OPERATION == 0 {
            ControlCommand::SwitchOn
        } else {
            ControlCommand::EnableOperation
        }
    }
}

#[cfg(test)]
mod tests;
