//! The drive side of the power state machine (what the emulator's drive does with a
//! controlword), after IEC 61800-7-201 Fig. 42 (CiA 402 transitions 0–16).

use crate::{cw, mode, sw, ControlCommand, State};

/// Quick stop option code 0x605A = 2: slow down on the quick-stop ramp, then switch on
/// disabled (in CST the ramp is zero torque for one cycle).
pub const QUICK_STOP_OPTION_DISABLE: i16 = 2;

/// A CiA 402 drive's power state machine, mode of operation and fault.
#[derive(Debug, Clone)]
pub struct DriveStateMachine {
    state: State,
    /// The last controlword seen (for the fault reset's rising edge of bit 7).
    last_controlword: u16,
    /// 0x6060 as written; 0x6061 follows it when the drive supports the mode.
    mode_request: i8,
    mode_display: i8,
    /// 0x603F of the active fault (0 = none).
    error_code: u16,
    /// Enable operation was refused because the mode displayed is not a supported one.
    refused_enable: u32,
}

impl Default for DriveStateMachine {
    fn default() -> Self {
        Self::new()
    }
}

impl DriveStateMachine {
    /// A drive after power-on and its self-test (transitions 0 and 1: switch on disabled).
    pub fn new() -> Self {
        DriveStateMachine {
            state: State::SwitchOnDisabled,
            last_controlword: 0,
            mode_request: 0,
            mode_display: 0,
            error_code: 0,
            refused_enable: 0,
        }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// 0x6041: the state's bits, voltage enabled where the power stage is on, remote.
    pub fn statusword(&self) -> u16 {
        let mut s = self.state.statusword_bits() | sw::REMOTE;
        if matches!(self.state, State::SwitchedOn | State::OperationEnabled | State::QuickStopActive) {
            s |= sw::VOLTAGE_ENABLED;
        }
        s
    }

    /// 0x6061.
    pub fn mode_display(&self) -> i8 {
        self.mode_display
    }

    /// 0x605A: this drive's quick stop option code ([`QUICK_STOP_OPTION_DISABLE`]).
    pub fn quick_stop_option(&self) -> i16 {
        QUICK_STOP_OPTION_DISABLE
    }

    /// 0x603F.
    pub fn error_code(&self) -> u16 {
        self.error_code
    }

    /// Times enable operation was refused in an unsupported mode.
    pub fn refused_enables(&self) -> u32 {
        self.refused_enable
    }

    /// Writes 0x6060. The drive supports CST only; another mode is displayed as 0 (no mode), so
    /// enable operation is refused.
    pub fn set_mode(&mut self, m: i8) {
        self.mode_request = m;
        self.mode_display = if m == mode::CST { m } else { 0 };
    }

    /// 0x6060 as written.
    pub fn mode_request(&self) -> i8 {
        self.mode_request
    }

    /// Whether the power stage applies the target torque (operation enabled only).
    pub fn torque_enabled(&self) -> bool {
        self.state == State::OperationEnabled
    }

    /// A drive fault (over-current, encoder, …): transition 13 to fault reaction active.
    pub fn fault(&mut self, error_code: u16) {
        if !self.state.is_fault() {
            self.state = State::FaultReactionActive;
            self.error_code = error_code;
        }
    }

    /// One drive cycle's automatic transitions: 14 (fault reaction done → fault) and 12 (the
    /// quick stop's ramp done → switch on disabled, option code 2).
    pub fn tick(&mut self) {
        self.state = match self.state {
            State::FaultReactionActive => State::Fault,
            State::QuickStopActive => State::SwitchOnDisabled,
            s => s,
        };
    }

    /// Applies a controlword (transitions 2–12, 15, 16).
    pub fn controlword(&mut self, c: u16) {
        let rising_reset = c & cw::FAULT_RESET != 0 && self.last_controlword & cw::FAULT_RESET == 0;
        self.last_controlword = c;
        use ControlCommand::*;
        use State::*;
        if self.state == Fault {
            if rising_reset {
                self.state = SwitchOnDisabled; // 15
                self.error_code = 0;
            }
            return;
        }
        if self.state == FaultReactionActive || c & cw::FAULT_RESET != 0 {
            return; // a reset outside Fault does nothing; bits 0–3 are ignored while it is set
        }
        let enable_ok = self.mode_display == mode::CST;
        let cmd = ControlCommand::decode(c);
        self.state = match (self.state, cmd) {
            (SwitchOnDisabled, Shutdown) => ReadyToSwitchOn,                     // 2
            (ReadyToSwitchOn, SwitchOn) => SwitchedOn,                           // 3
            (ReadyToSwitchOn, EnableOperation) if enable_ok => OperationEnabled, // 3 + 4
            (ReadyToSwitchOn, EnableOperation) => {
                self.refused_enable += 1;
                SwitchedOn
            }
            (SwitchedOn, EnableOperation) if enable_ok => OperationEnabled, // 4
            (SwitchedOn, EnableOperation) => {
                self.refused_enable += 1;
                SwitchedOn
            }
            (OperationEnabled, SwitchOn) => SwitchedOn, // 5
            (SwitchedOn, Shutdown) => ReadyToSwitchOn,  // 6
            (ReadyToSwitchOn, QuickStop | DisableVoltage) => SwitchOnDisabled, // 7
            (OperationEnabled, Shutdown) => ReadyToSwitchOn, // 8
            (OperationEnabled, DisableVoltage) => SwitchOnDisabled, // 9
            (SwitchedOn, QuickStop | DisableVoltage) => SwitchOnDisabled, // 10
            (OperationEnabled, QuickStop) => QuickStopActive, // 11
            (QuickStopActive, DisableVoltage) => SwitchOnDisabled, // 12
            (s, _) => s,
        };
        if self.state == OperationEnabled && !enable_ok {
            // The mode changed under an enabled drive: it leaves operation (5).
            self.state = SwitchedOn;
        }
    }
}
