//! The hardware-interface seam: what the sensor-reader's registers come from and the
//! actuator-writer's commands go to.
//!
//! The pipeline's stages never see the hardware. They read [`SensorRegisters`] on
//! `topic::REGISTERS` and write [`Command`]s on `topic::ACTUATOR`; on the other side of those
//! two topics one *hardware process* runs a [`JointBackend`] on the pipeline's clock (the loop in
//! `plant::process`: its absolute deadlines in real time, lock-step on the simulated clock, the
//! command supervision and amplifier watchdog, the truth for the recorder). The back-end is
//! chosen by `[hardware] backend` in `launch.toml`:
//!
//! * `"loopback"`: `plant::process::LoopbackPlant`, the simulated joint A (or B).
//! * `"ethercat"`: a CiA 402 drive in CST over EtherCAT (`services/ethercat`), or on the
//!   simulated clock its emulator (`services/ethercat-sim`) with the same joint-A physics.
//!
//! The stages' real-time contract therefore does not change with the back-end: fixed-size
//! samples, no allocation, no unbounded wait. A back-end's [`JointBackend`] methods run in the
//! hardware process's cycle and must keep the same contract (allocation-free, bounded).

use backdrive_types::{Command, PlantTruth, SensorRegisters};

/// One joint's hardware as the hardware process drives it, once per period.
///
/// Per cycle k the loop calls [`JointBackend::truth`] (the state at t_k with the command that
/// takes effect), then [`JointBackend::apply`] (cycle k's command acts during
/// `[t_k, t_k+1)`), then [`JointBackend::registers`] for cycle k+1.
pub trait JointBackend {
    /// The sensor registers of cycle `k` (the state sampled at its release `release_ns`), in
    /// the counts the sensor-reader converts with (`LaunchConfig::motor_rad_per_count` for the
    /// motor encoder). A back-end that lost the cycle's data (a lost frame, a wrong working
    /// counter, a drive fault) sets a fault flag and clears `VALID`.
    fn registers(&mut self, k: u64, release_ns: u64) -> SensorRegisters;

    /// Applies the motor torque (Nm; joint B: the voltage, V) `u` for cycle `k`.
    /// `apply_substep`: real time, the substep of the period from which a simulated drive acts
    /// on it (its write time plus its latency); None on the simulated clock, where the modelled
    /// actuation delay applies.
    fn apply(&mut self, k: u64, u: f64, apply_substep: Option<u32>);

    /// Cycle `k` was skipped (the loop overran its release; real time only): a simulated joint
    /// integrates it with the held command `u` (time does not stop for the physics), a real
    /// drive is sent nothing (waiting for a frame per skipped cycle would only fall further
    /// behind). Bounded and allocation-free, as `apply`.
    fn skip(&mut self, k: u64, u: f64) {
        self.apply(k, u, None);
    }

    /// The truth row of cycle `k` for the recorder: the simulated state, or what a real drive
    /// measured; `u` the command applied, `cmd` the command it came from, `cmd_flags` the
    /// supervision's flags (MISSED, WATCHDOG).
    fn truth(&self, k: u64, release_ns: u64, u: f64, cmd: &Command, cmd_flags: u32) -> PlantTruth;

    /// Substeps per period a simulated drive integrates with (1 for real hardware).
    fn substeps(&self) -> u32 {
        1
    }

    /// Whether the command's voltage `e_v` (joint B) is applied instead of its torque.
    fn uses_voltage(&self) -> bool {
        false
    }

    /// Link angle (rad) at the end, for the report.
    fn link_angle_rad(&self) -> f64;

    /// Motor angle (rad) at the end, for the report.
    fn motor_angle_rad(&self) -> f64;

    /// Called once right before the first cycle (after the pipeline's start): a real drive is
    /// taken to OP and enabled here, so that no gap without frames follows. An error stops the
    /// hardware process before any cycle.
    fn start(&mut self) -> Result<(), String> {
        Ok(())
    }

    /// The bus figures of a fieldbus back-end for the hardware process's stats (after the loop,
    /// off the real-time path); None for the loopback plant.
    fn bus_report(&self) -> Option<BusReport> {
        None
    }

    /// Called once after the loop (off the real-time path): the drive is brought to a safe
    /// state (a real one: quick stop, then disabled, the bus to PRE-OP).
    fn shutdown(&mut self) {}
}

/// A fieldbus back-end's figures at the end of a run ([`JointBackend::bus_report`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BusReport {
    /// Process-data exchanges, those without a reply in time, those with a wrong working counter.
    pub exchanges: u64,
    pub lost: u64,
    pub wrong_wkc: u64,
    /// The master's latched fault at the end, if any.
    pub master_fault: Option<String>,
    /// Exchanges in which the drive was operation enabled (its statusword, after the exchange).
    pub enabled_exchanges: u64,
    /// Real time: the frame's round trip as the cycle saw it (queued → reply processed, ns) of
    /// every exchange answered in time; None on the simulated clock.
    pub reply_ns: Option<backdrive_rt::histo::Summary>,
    /// Real time: replies that came after their cycle's reply budget, in a later cycle (counted,
    /// not used: an earlier cycle's sample).
    pub late_replies: u64,
    /// Real time: cycles without fresh inputs because their frame was not back by the reply
    /// budget but not yet given up (the registers not valid, no fault).
    pub late_cycles: u64,
    /// Real time: cycles the loop skipped after an overrun, with no frame sent.
    pub skipped_cycles: u64,
    /// Real time: how often the TX/RX thread ended (e.g. a late reply ended ethercrab's
    /// io_uring task) and how often a spare one took over.
    pub io_ended: u32,
    pub io_restarts: u32,
}
