//! [`EthercatBackend`] on the simulated transport: ethercrab's whole start-up against the drive
//! emulator, pumped on this thread, then the hardware loop's calls (`truth`, `apply`,
//! `registers`) cycle by cycle.

use backdrive_config::{Backend, ClockMode, EthercatConfig, JointTorqueChannel, LaunchConfig};
use backdrive_ethercat::EthercatBackend;
use backdrive_hardware::JointBackend;
use backdrive_types::{flags, Command};
use plant::process::LoopbackPlant;

fn cfg() -> LaunchConfig {
    let mut c = LaunchConfig::default();
    c.pipeline.clock = ClockMode::Sim;
    c.hardware.backend = Backend::Ethercat;
    c.hardware.ethercat = Some(EthercatConfig {
        encoder_counts_per_rev: c.sensor.encoder_counts_per_rev,
        rated_torque_nm: 0.5,
        joint_torque: Some(JointTorqueChannel {
            index: 0x2001,
            subindex: 0,
            nm_per_count: c.sensor.te_incremental_resolution_nm,
        }),
        ..Default::default()
    });
    c
}

/// An open-loop torque sequence through both back-ends: torques that are whole per-mille
/// steps of the rated torque (0.5 mNm) pass the CiA 402 scaling unchanged, so the joint behind
/// the emulator must follow the loopback plant exactly (the same code, the same actuation
/// delay), and the drive's position 0x6064 must be the loopback plant's encoder register.
#[test]
fn the_emulated_drive_follows_the_loopback_plant_exactly_for_representable_torques() {
    let c = cfg();
    let mut ec = EthercatBackend::from_config(&c).expect("start-up through ethercrab");
    let mut lb = LoopbackPlant::from_config(&c);
    let p = c.period_ns();
    let r0 = ec.registers(0, 0);
    assert_eq!(r0.header.flags, flags::VALID, "enabled at start-up");
    let l0 = JointBackend::registers(&mut lb, 0, 0);
    assert_eq!(r0.motor_encoder_counts, l0.motor_encoder_counts);
    let cmd = Command::default();
    for k in 0..4000u64 {
        // ±0.1 Nm in 0.5 mNm steps (a whole number of per-mille of 0.5 Nm)
        let u = 0.0005 * ((k as f64 * 0.01).sin() * 200.0).round();
        let te = ec.truth(k, k * p, u, &cmd, 0);
        let tl = lb.truth(k, k * p, u, &cmd, 0);
        assert_eq!(te.tau_m_nm, tl.tau_m_nm, "cycle {k}: applied torque");
        assert_eq!(te.theta_m_rad, tl.theta_m_rad, "cycle {k}: motor angle");
        assert_eq!(te.theta_l_rad, tl.theta_l_rad, "cycle {k}: link angle");
        ec.apply(k, u, None);
        JointBackend::apply(&mut lb, k, u, None);
        let re = ec.registers(k + 1, (k + 1) * p);
        let rl = JointBackend::registers(&mut lb, k + 1, (k + 1) * p);
        assert_eq!(re.header.flags, flags::VALID, "cycle {k}");
        assert_eq!(re.motor_encoder_counts, rl.motor_encoder_counts, "cycle {k}: 0x6064 vs the encoder");
    }
    assert!(lb.motor_angle_rad().abs() > 1.0, "the joint moved: {}", lb.motor_angle_rad());
    assert_eq!(ec.counters.lost + ec.counters.bad_wkc, 0);
}

/// A lost frame, a wrong working counter, a late reply and a drive fault, each injected into
/// the emulator mid-run: the registers of that cycle are flagged (VALID cleared) and the drive
/// applies zero torque from the next period on (within 2 periods of the event).
#[test]
fn bus_and_drive_faults_flag_the_registers_and_zero_the_motor_within_two_periods() {
    use ethercat_sim::Inject;
    let cases: [(&str, Inject, u32); 4] = [
        ("lost", Inject { drop_frames: 1, ..Default::default() }, flags::FAULT_BUS),
        ("wkc", Inject { wrong_wkc_frames: 1, ..Default::default() }, flags::FAULT_BUS),
        ("late", Inject { late_frames: 1, ..Default::default() }, flags::FAULT_BUS),
        ("drive", Inject { drive_fault: Some(0x2310), ..Default::default() }, flags::FAULT_DRIVE),
    ];
    for (name, inject, flag) in cases {
        let c = cfg();
        let mut ec = EthercatBackend::from_config(&c).unwrap();
        let p = c.period_ns();
        let cmd = Command::default();
        ec.registers(0, 0);
        let mut applied = Vec::new();
        let mut regs_flags = Vec::new();
        for k in 0..60u64 {
            let u = 0.2;
            let _ = ec.truth(k, k * p, u, &cmd, 0);
            ec.apply(k, u, None);
            applied.push(ec.emulator().unwrap().applied_torque_nm());
            if k == 29 {
                ec.emulator_mut().unwrap().inject = inject; // hits the frame of registers(30)
            }
            regs_flags.push(ec.registers(k + 1, (k + 1) * p).header.flags);
        }
        // regs_flags[k] are the registers of cycle k + 1; applied[k] the torque of cycle k.
        assert!(regs_flags[..29].iter().all(|f| *f == flags::VALID), "{name}: {regs_flags:x?}");
        assert_ne!(regs_flags[29] & flag, 0, "{name}: the registers of cycle 30 are flagged: {regs_flags:x?}");
        assert_eq!(regs_flags[29] & flags::VALID, 0, "{name}");
        assert!(regs_flags[29..].iter().all(|f| f & flags::VALID == 0), "{name}: latched");
        assert!((applied[29] - 0.2).abs() < 1e-12, "{name}: cycle 29 was driven: {applied:?}");
        assert!(applied[31..].iter().all(|t| *t == 0.0), "{name}: zero from cycle 31 on: {applied:?}");
        // The truth row of cycle 30 (taken after its registers) already shows zero.
        assert_eq!(ec.applied_torque_nm(0.2), 0.0, "{name}");
    }
}

/// The real-time transport on an interface that cannot be opened (no such device, or no
/// CAP_NET_RAW): start-up fails at once with the interface and the OS error, instead of waiting
/// for replies that cannot come.
#[test]
fn real_time_start_up_on_an_unusable_interface_is_a_clear_error() {
    let mut c = cfg();
    c.pipeline.clock = ClockMode::Realtime;
    c.hardware.ethercat.as_mut().unwrap().interface = "bd-absent0".into();
    let t = std::time::Instant::now();
    let e = EthercatBackend::from_config(&c).err().expect("no such interface");
    let msg = e.to_string();
    println!("{msg}");
    assert!(msg.contains("bd-absent0") && msg.contains("io_uring"), "{msg}");
    assert!(t.elapsed() < std::time::Duration::from_secs(5), "failed at once, not by a timeout");
}
