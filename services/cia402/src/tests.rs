//! The state machine's transitions, faults and their reset, the mode check, the scaling round
//! trip and the bus-fault reaction.

use super::*;
use backdrive_types::flags;

fn drive_in(state: State) -> DriveStateMachine {
    let mut d = DriveStateMachine::new();
    d.set_mode(mode::CST);
    let path: &[ControlCommand] = match state {
        State::SwitchOnDisabled => &[],
        State::ReadyToSwitchOn => &[ControlCommand::Shutdown],
        State::SwitchedOn => &[ControlCommand::Shutdown, ControlCommand::SwitchOn],
        State::OperationEnabled => {
            &[ControlCommand::Shutdown, ControlCommand::SwitchOn, ControlCommand::EnableOperation]
        }
        State::QuickStopActive => &[
            ControlCommand::Shutdown,
            ControlCommand::SwitchOn,
            ControlCommand::EnableOperation,
            ControlCommand::QuickStop,
        ],
        s => panic!("{s:?} is not reached by controlwords"),
    };
    for c in path {
        d.controlword(c.controlword());
    }
    assert_eq!(d.state(), state);
    d
}

#[test]
fn statusword_decoding_round_trips_every_state_and_ignores_other_bits() {
    use State::*;
    for s in [
        NotReadyToSwitchOn,
        SwitchOnDisabled,
        ReadyToSwitchOn,
        SwitchedOn,
        OperationEnabled,
        QuickStopActive,
        FaultReactionActive,
        Fault,
    ] {
        assert_eq!(State::from_statusword(s.statusword_bits()), s);
        // Voltage enabled, warning, remote, target reached, internal limit do not change it.
        let extra = sw::VOLTAGE_ENABLED | sw::WARNING | sw::REMOTE | sw::TARGET_REACHED | sw::INTERNAL_LIMIT;
        assert_eq!(State::from_statusword(s.statusword_bits() | extra), s, "{s:?}");
    }
    // Real drives' words: 0x0250 switch on disabled, 0x0231 ready, 0x0233 switched on,
    // 0x0237 enabled, 0x0217 quick stop active, 0x0218 fault.
    assert_eq!(State::from_statusword(0x0250), SwitchOnDisabled);
    assert_eq!(State::from_statusword(0x0231), ReadyToSwitchOn);
    assert_eq!(State::from_statusword(0x0233), SwitchedOn);
    assert_eq!(State::from_statusword(0x1637), OperationEnabled);
    assert_eq!(State::from_statusword(0x0217), QuickStopActive);
    assert_eq!(State::from_statusword(0x0218), Fault);
}

/// Every transition of the standard's Fig. 42 that a controlword triggers (2–12, 15), and the
/// automatic ones (12 after the quick stop's ramp, 13, 14).
#[test]
fn every_controlword_transition() {
    use ControlCommand::*;
    use State::*;
    let cases: &[(State, ControlCommand, State)] = &[
        (SwitchOnDisabled, Shutdown, ReadyToSwitchOn),        // 2
        (ReadyToSwitchOn, SwitchOn, SwitchedOn),              // 3
        (SwitchedOn, EnableOperation, OperationEnabled),      // 4
        (OperationEnabled, DisableOperation, SwitchedOn),     // 5
        (SwitchedOn, Shutdown, ReadyToSwitchOn),              // 6
        (ReadyToSwitchOn, DisableVoltage, SwitchOnDisabled),  // 7
        (ReadyToSwitchOn, QuickStop, SwitchOnDisabled),       // 7
        (OperationEnabled, Shutdown, ReadyToSwitchOn),        // 8
        (OperationEnabled, DisableVoltage, SwitchOnDisabled), // 9
        (SwitchedOn, DisableVoltage, SwitchOnDisabled),       // 10
        (SwitchedOn, QuickStop, SwitchOnDisabled),            // 10
        (OperationEnabled, QuickStop, QuickStopActive),       // 11
        (QuickStopActive, DisableVoltage, SwitchOnDisabled),  // 12
        (ReadyToSwitchOn, EnableOperation, OperationEnabled), // 3 + 4
        // No transition: a command that does not apply in the state.
        (SwitchOnDisabled, SwitchOn, SwitchOnDisabled),
        (SwitchOnDisabled, EnableOperation, SwitchOnDisabled),
        (QuickStopActive, EnableOperation, QuickStopActive),
    ];
    for &(from, cmd, to) in cases {
        let mut d = drive_in(from);
        d.controlword(cmd.controlword());
        assert_eq!(d.state(), to, "{from:?} --{cmd:?} ({:#06x})--> {to:?}", cmd.controlword());
        assert_eq!(d.torque_enabled(), to == OperationEnabled);
        assert_eq!(State::from_statusword(d.statusword()), to);
    }
    // 12: the quick stop's ramp ends in switch on disabled (option code 2).
    let mut d = drive_in(QuickStopActive);
    assert_eq!(d.statusword() & sw::QUICK_STOP, 0, "quick stop bit is active low");
    d.tick();
    assert_eq!(d.state(), SwitchOnDisabled);
}

#[test]
fn a_fault_and_its_reset_on_the_rising_edge_of_bit_7() {
    use State::*;
    let mut d = drive_in(OperationEnabled);
    d.fault(0x7305); // incremental encoder 1 broken
    assert_eq!(d.state(), FaultReactionActive);
    assert!(!d.torque_enabled());
    d.controlword(ControlCommand::EnableOperation.controlword());
    assert_eq!(d.state(), FaultReactionActive, "no controlword leaves fault reaction");
    d.tick();
    assert_eq!(d.state(), Fault);
    assert_eq!(d.statusword() & sw::FAULT, sw::FAULT);
    assert_eq!(d.error_code(), 0x7305);
    // Bit 7 held high from before does not reset; only its rising edge does.
    d.controlword(0x0080);
    assert_eq!(d.state(), SwitchOnDisabled, "the edge 0 → 1 resets");
    assert_eq!(d.error_code(), 0);
    let mut d = drive_in(OperationEnabled);
    d.controlword(0x0080 | 0x000F); // bit 7 already high while enabled
    d.fault(0x2310);
    d.tick();
    d.controlword(0x0080);
    assert_eq!(d.state(), Fault, "bit 7 still high: no edge");
    d.controlword(0x0000);
    d.controlword(0x0080);
    assert_eq!(d.state(), SwitchOnDisabled);
}

#[test]
fn the_drive_refuses_enable_in_a_mode_it_does_not_support() {
    let mut d = DriveStateMachine::new();
    d.set_mode(mode::CSP);
    assert_eq!(d.mode_display(), 0);
    d.controlword(ControlCommand::Shutdown.controlword());
    d.controlword(ControlCommand::SwitchOn.controlword());
    d.controlword(ControlCommand::EnableOperation.controlword());
    assert_eq!(d.state(), State::SwitchedOn);
    assert_eq!(d.refused_enables(), 1);
    d.set_mode(mode::CST);
    d.controlword(ControlCommand::EnableOperation.controlword());
    assert_eq!(d.state(), State::OperationEnabled);
}

#[test]
fn scaling_round_trips_within_one_quantum() {
    let s = Scaling::new(4096, 1.0, 0.5);
    assert_eq!(s.rated_torque_mnm(), 500);
    assert!((s.torque_quantum_nm() - 5e-4).abs() < 1e-15);
    for tau in [-1.3, -0.25, -1e-4, 0.0, 2.4e-4, 0.2501, 0.49999, 1.0] {
        let p = s.torque_to_permille(tau);
        let back = s.permille_to_torque_nm(p);
        assert!((back - tau).abs() <= 0.5 * s.torque_quantum_nm() + 1e-12, "{tau} → {p} → {back}");
    }
    assert_eq!(s.torque_to_permille(0.5), 1000, "rated torque is 1000 ‰");
    assert_eq!(s.torque_to_permille(1e9), i16::MAX, "saturates");
    assert_eq!(s.torque_to_permille(-1e9), -i16::MAX);
    assert_eq!(s.torque_to_permille(f64::NAN), 0, "NaN never drives");
    for theta in [-100.0, -1e-3, 0.0, 0.7, 1234.5] {
        let c = s.rad_to_counts(theta);
        let back = s.counts_to_rad(c);
        assert!(back <= theta + 1e-12 && theta - back < s.motor_rad_per_count, "{theta} → {c} → {back}");
    }
    assert_eq!(s.rad_to_counts(std::f64::consts::TAU), 4096);
    for w in [-600.0, 0.0, 3.3] {
        let v = s.rad_s_to_velocity(w);
        assert!((s.velocity_to_rad_s(v) - w).abs() <= 0.5 * s.motor_rad_per_count + 1e-12);
    }
    // A link-side encoder of a 1:100 joint: one count is 100× the motor angle of a motor-side one.
    let link = Scaling::new(4096, 100.0, 0.5);
    assert!((link.motor_rad_per_count / s.motor_rad_per_count - 100.0).abs() < 1e-9);
}

#[test]
fn the_position_unwraps_across_the_32_bit_boundary() {
    let mut u = PositionUnwrap::default();
    assert_eq!(u.unwrap(i32::MAX - 1), i32::MAX as i64 - 1);
    assert_eq!(u.unwrap(i32::MIN + 1), i32::MAX as i64 + 2);
    assert_eq!(u.unwrap(i32::MAX), i32::MAX as i64);
    let mut u = PositionUnwrap::default();
    assert_eq!(u.unwrap(-5), -5);
    assert_eq!(u.unwrap(10), 10);
}

/// Master and drive in a loop, without a bus: the drive's inputs come back each cycle.
struct Loop {
    m: Master,
    d: DriveStateMachine,
    position: i32,
    /// The target torque the drive applies this cycle (0 unless enabled).
    applied: i16,
    k: u64,
}

impl Loop {
    fn new() -> Self {
        Loop {
            m: Master::new(Scaling::new(1000, 1.0, 1.0)),
            d: DriveStateMachine::new(),
            position: 0,
            applied: 0,
            k: 0,
        }
    }

    fn tx(&self) -> TxPdo {
        TxPdo {
            statusword: self.d.statusword(),
            mode_display: self.d.mode_display(),
            position: self.position,
            torque_actual: self.applied,
            ..Default::default()
        }
    }

    /// One cycle: the master reads `input` (or the drive's inputs), writes `tau_nm`, the drive
    /// takes the outputs. Returns the registers' flags.
    fn cycle(&mut self, input: Option<CycleInput>, tau_nm: f64) -> u32 {
        let input = input.unwrap_or(CycleInput::Ok(self.tx()));
        let r = self.m.receive(self.k, 0, input);
        let out = self.m.output(tau_nm);
        self.d.tick();
        self.d.set_mode(out.mode);
        self.d.controlword(out.controlword);
        self.applied = if self.d.torque_enabled() { out.target_torque } else { 0 };
        self.position = self.position.wrapping_add(self.applied as i32);
        self.k += 1;
        r.header.flags
    }

    fn enable(&mut self) {
        for _ in 0..10 {
            self.cycle(None, 0.0);
        }
        assert!(self.m.operational(), "{:?}", self.m.state());
    }
}

#[test]
fn the_master_enables_the_drive_in_cst_and_passes_torque() {
    let mut l = Loop::new();
    assert_eq!(l.cycle(None, 0.3), 0, "not valid while enabling, and not a fault");
    assert_eq!(l.applied, 0);
    l.enable();
    let f = l.cycle(None, 0.3);
    assert_eq!(f, flags::VALID);
    assert_eq!(l.applied, 300, "0.3 Nm of 1 Nm rated = 300 ‰");
    assert_eq!(l.d.state(), State::OperationEnabled);
}

#[test]
fn the_master_refuses_to_enable_a_drive_not_in_cst() {
    let mut l = Loop::new();
    for _ in 0..20 {
        let input = CycleInput::Ok(TxPdo { mode_display: mode::CSP, ..l.tx() });
        assert_eq!(l.cycle(Some(input), 0.5) & flags::VALID, 0);
        assert_eq!(l.applied, 0);
    }
    assert_eq!(l.d.state(), State::SwitchedOn, "held at switched on");
    assert!(l.m.mode_refusals() > 0);
    assert!(!l.m.operational());
}

/// A lost frame or a wrong working counter: the registers are flagged at once, and the motor
/// is at zero torque from the next frame on (within 2 periods), with the drive in quick stop.
#[test]
fn a_bad_working_counter_or_a_lost_frame_zeroes_the_motor_within_two_periods() {
    for bad in [CycleInput::Lost, CycleInput::BadWkc { got: 1, expected: 3 }] {
        let mut l = Loop::new();
        l.enable();
        l.cycle(None, 0.4);
        assert_eq!(l.applied, 400);
        let f = l.cycle(Some(bad), 0.4);
        assert_ne!(f & flags::FAULT_BUS, 0, "{bad:?}");
        assert_eq!(f & flags::VALID, 0);
        // Period k: the fault was seen; the frame sent after it (applied in k+1) is zero.
        assert_eq!(l.applied, 0, "{bad:?}: zero torque from the frame after the fault");
        assert_eq!(l.d.state(), State::QuickStopActive);
        // Good frames again: the fault stays latched, the motor stays at zero.
        for _ in 0..10 {
            let f = l.cycle(None, 0.4);
            assert_ne!(f & flags::ANY_FAULT, 0);
            assert_eq!(l.applied, 0);
        }
        assert_eq!(l.d.state(), State::SwitchOnDisabled, "quick stop completed");
        assert!(matches!(l.m.fault(), Some(MasterFault::Bus { .. })));
        // The operator's reset re-enables.
        l.m.reset();
        l.enable();
        l.cycle(None, 0.1);
        assert_eq!(l.applied, 100);
    }
}

/// A cycle whose frame is still out (no reply within the cycle's budget, not yet given up):
/// its registers are not valid and repeat the last good position, but nothing latches, and the
/// next answered cycle is valid again with the torque passed.
#[test]
fn a_late_cycle_is_not_valid_and_not_a_fault() {
    let mut l = Loop::new();
    l.enable();
    l.cycle(None, 0.4);
    let before = l.m.receive(100, 0, CycleInput::Ok(l.tx()));
    let r = l.m.receive(101, 0, CycleInput::Late);
    assert_eq!(r.header.flags & (flags::VALID | flags::ANY_FAULT), 0, "neither valid nor a fault");
    assert_eq!(r.motor_encoder_counts, before.motor_encoder_counts, "the last good position");
    assert_eq!((l.m.fault(), l.m.late_cycles, l.m.bus_faults), (None, 1, 0));
    assert!(l.m.operational());
    let f = l.cycle(None, 0.3);
    assert_ne!(f & flags::VALID, 0);
    assert_eq!(l.applied, 300, "the torque is passed again");
}

#[test]
fn a_drive_fault_is_flagged_zeroes_the_torque_and_a_reset_recovers() {
    let mut l = Loop::new();
    l.enable();
    l.cycle(None, 0.2);
    l.d.fault(0x2310);
    let f = l.cycle(None, 0.2);
    assert_ne!(f & flags::FAULT_DRIVE, 0);
    assert_eq!(l.applied, 0);
    for _ in 0..5 {
        assert_ne!(l.cycle(None, 0.2) & flags::FAULT_DRIVE, 0);
    }
    assert_eq!(l.d.state(), State::Fault);
    l.m.reset();
    l.cycle(None, 0.0); // sends the reset edge
    assert_eq!(l.d.state(), State::SwitchOnDisabled);
    l.enable();
    assert_eq!(l.cycle(None, 0.2), flags::VALID);
    assert_eq!(l.applied, 200);
}

#[test]
fn a_drive_that_leaves_operation_is_a_fault() {
    let mut l = Loop::new();
    l.enable();
    // Someone else's controlword (or the drive's own logic) disables it.
    l.d.controlword(ControlCommand::Shutdown.controlword());
    let f = l.cycle(None, 0.2);
    assert_ne!(f & flags::FAULT_DRIVE, 0);
    assert!(matches!(l.m.fault(), Some(MasterFault::LeftOperation { .. })));
    assert_eq!(l.applied, 0);
}

#[test]
fn registers_carry_the_unwrapped_position_and_the_joint_torque_channel() {
    let mut m = Master::new(Scaling::new(1000, 1.0, 1.0)).with_joint_torque(0.01, 0.063, 0.32);
    let tx = TxPdo {
        statusword: 0x0237,
        mode_display: mode::CST,
        position: i32::MAX,
        joint_torque: 630,
        ..Default::default()
    };
    let r = m.receive(0, 0, CycleInput::Ok(tx));
    assert_eq!(r.motor_encoder_counts, i32::MAX as i64);
    assert_eq!(r.te_incremental_counts, 100, "6.3 Nm in 0.063 Nm counts");
    assert_eq!(r.te_absolute_counts, 20, "6.3 Nm in 0.32 Nm counts, rounded");
    let r = m.receive(1, 0, CycleInput::Ok(TxPdo { position: i32::MIN, ..tx }));
    assert_eq!(r.motor_encoder_counts, i32::MAX as i64 + 1);
    assert!(r.header.is_valid());
    // A lost frame repeats the last good position, flagged.
    let r = m.receive(2, 0, CycleInput::Lost);
    assert_eq!(r.motor_encoder_counts, i32::MAX as i64 + 1);
    assert!(!r.header.is_valid());
}
