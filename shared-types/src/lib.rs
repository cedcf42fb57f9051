//! Fixed-size samples exchanged by backdrive's processes over iceoryx2 shared memory.
//!
//! Topics (pub/sub service + event service of the same name):
//!
//! | topic | type | producer → consumer |
//! |---|---|---|
//! | [`topic::REGISTERS`] | [`SensorRegisters`] | plant (or hardware) → sensor-reader |
//! | [`topic::SENSOR`] | [`SensorRegisters`] | sensor-reader → estimator (validated, SI units) |
//! | [`topic::ESTIMATE`] | [`Estimate`] | estimator → controller |
//! | [`topic::COMMAND`] | [`Command`] | controller → actuator-writer |
//! | [`topic::ACTUATOR`] | [`Command`] | actuator-writer → plant (or hardware) |
//! | [`topic::TRUTH`] | [`PlantTruth`] | plant → recorder (non-RT) |
//!
//! Every sample starts with a [`CycleHeader`]: cycle number k, the cycle's scheduled release
//! `T0 + k·P` (CLOCK_MONOTONIC ns), the producer's generation (estimator hot-swap), validity
//! and fault [`flags`], and per-stage timestamps.
//!
//! [`kinetic_friction`] holds paper 001 eq. (4), shared by the plant, the estimator and the
//! launcher, and [`torque_sensor`] paper 001 eq. (11), shared by the plant and the estimator
//! (each may depend on this crate, none on another); [`link_gravity`] and [`observer_gain`] do the
//! same for paper 000 eq. (1)'s τ_g and the step gain of eq. (6)–(7) (plant, estimator, controller).

pub mod kinetic_friction;
pub mod layout;
pub mod link_gravity;
pub mod observer_gain;
pub mod torque_sensor;

/// Service names.
pub mod topic {
    pub const REGISTERS: &str = "backdrive/plant/registers";
    pub const SENSOR: &str = "backdrive/joint/sensor";
    pub const ESTIMATE: &str = "backdrive/joint/estimate";
    pub const COMMAND: &str = "backdrive/joint/command";
    pub const ACTUATOR: &str = "backdrive/plant/actuator";
    pub const TRUTH: &str = "backdrive/plant/truth";
    /// Estimator hot-swap: a new estimator asks the active one for its state.
    pub const SNAPSHOT_REQUEST: &str = "backdrive/estimator/snapshot-request";
    /// Estimator hot-swap: the active estimator's state, answering a request.
    pub const SNAPSHOT: &str = "backdrive/estimator/snapshot";
    /// Launcher → controller: which estimator generation is on trial or to adopt.
    pub const SWAP_CONTROL: &str = "backdrive/swap/control";
    /// Controller → launcher: the generation arbitration's state (a blackboard, key 0).
    pub const SWAP_STATUS: &str = "backdrive/swap/status";
}

/// Index of each stage in [`CycleHeader::stamps_ns`] and in reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(usize)]
pub enum StageId {
    Plant = 0,
    SensorReader = 1,
    Estimator = 2,
    Controller = 3,
    ActuatorWriter = 4,
    Recorder = 5,
}

pub const STAGE_COUNT: usize = 6;

impl StageId {
    pub const ALL: [StageId; STAGE_COUNT] = [
        StageId::Plant,
        StageId::SensorReader,
        StageId::Estimator,
        StageId::Controller,
        StageId::ActuatorWriter,
        StageId::Recorder,
    ];
    /// The five real-time stages, in pipeline (start-up) order.
    pub const RT: [StageId; 5] =
        [StageId::Plant, StageId::SensorReader, StageId::Estimator, StageId::Controller, StageId::ActuatorWriter];
    pub const fn name(self) -> &'static str {
        match self {
            StageId::Plant => "plant",
            StageId::SensorReader => "sensor-reader",
            StageId::Estimator => "estimator",
            StageId::Controller => "controller",
            StageId::ActuatorWriter => "actuator-writer",
            StageId::Recorder => "recorder",
        }
    }
    pub fn from_name(s: &str) -> Option<StageId> {
        StageId::ALL.into_iter().find(|id| id.name() == s)
    }

    /// The topic this stage publishes its cycle's sample on (the chain's topology, defined
    /// here once: plant → sensor-reader → estimator → controller → actuator-writer → plant;
    /// the recorder publishes nothing and reads the plant's truth).
    pub const fn output_topic(self) -> &'static str {
        match self {
            StageId::Plant => topic::REGISTERS,
            StageId::SensorReader => topic::SENSOR,
            StageId::Estimator => topic::ESTIMATE,
            StageId::Controller => topic::COMMAND,
            StageId::ActuatorWriter => topic::ACTUATOR,
            StageId::Recorder => "",
        }
    }

    /// The stage whose samples this stage's cycle takes as input.
    pub const fn upstream(self) -> StageId {
        match self {
            StageId::Plant => StageId::ActuatorWriter,
            StageId::SensorReader => StageId::Plant,
            StageId::Estimator => StageId::SensorReader,
            StageId::Controller => StageId::Estimator,
            StageId::ActuatorWriter => StageId::Controller,
            StageId::Recorder => StageId::Plant,
        }
    }

    /// The topic this stage's cycle reads: its upstream's output (the recorder's is the truth).
    pub const fn input_topic(self) -> &'static str {
        match self {
            StageId::Recorder => topic::TRUTH,
            s => s.upstream().output_topic(),
        }
    }
}

/// Bits of [`CycleHeader::flags`].
pub mod flags {
    /// The payload is valid and may be used.
    pub const VALID: u32 = 1 << 0;
    /// A value was NaN or infinite.
    pub const FAULT_NAN: u32 = 1 << 1;
    /// A value was outside its configured range.
    pub const FAULT_RANGE: u32 = 1 << 2;
    /// The producer's input was not from this cycle (it used an older sample).
    pub const STALE_INPUT: u32 = 1 << 3;
    /// The command is a safe zero output (fault, lost input or shutdown).
    pub const SAFE_OUTPUT: u32 = 1 << 4;
    /// The command was clipped at the motor torque limit.
    pub const SATURATED: u32 = 1 << 5;
    /// The plant did not receive the command of this cycle in time.
    pub const MISSED: u32 = 1 << 6;
    /// The pipeline is shutting down: the final zero command.
    pub const STOPPING: u32 = 1 << 7;
    /// The consumer is holding a fallback (extrapolated) value.
    pub const FALLBACK: u32 = 1 << 8;
    /// The plant's actuator watchdog zeroed the motor.
    pub const WATCHDOG: u32 = 1 << 9;
    /// The Torque Encoder fusion has not found the incremental zero yet (start-up).
    pub const TORQUE_NOT_READY: u32 = 1 << 10;
    /// The Torque Encoder's channels disagree beyond the absolute channel's accuracy.
    pub const TORQUE_DISAGREE: u32 = 1 << 11;
    /// The fusion is correcting a drift or miscount of the incremental channel.
    pub const TORQUE_CORRECTING: u32 = 1 << 12;
    /// Estimator output of a generation on trial that has not received the active one's
    /// state yet (never valid).
    pub const AWAITING_SNAPSHOT: u32 = 1 << 13;
    /// Command computed from a freshly adopted estimator generation (switch cycle).
    pub const SWITCHED: u32 = 1 << 14;
    /// A sensor value changed faster than physically plausible since the last accepted sample
    /// (`sensor.max_motor_speed_rad_per_s`, `sensor.max_torque_rate_nm_per_s`), or such a
    /// fault has latched (sensor-reader).
    pub const FAULT_RATE: u32 = 1 << 15;
    /// The joint torque cannot be trusted and the estimate is invalid (latched until restart):
    /// the Torque Encoder's channels disagreed (`TORQUE_DISAGREE`) for longer than
    /// `estimator.disagree_cycles`, or the motor side contradicted it (`TORQUE_INCONSISTENT`)
    /// for `estimator.motor_check_persist_s`.
    pub const TORQUE_UNTRUSTED: u32 = 1 << 16;
    /// Estimator output of a generation on trial that refused the active one's snapshot (of
    /// another estimator kind or content version: an incompatible build). It can never take
    /// over; the launcher rolls the swap back at once. Set with `AWAITING_SNAPSHOT`.
    pub const SNAPSHOT_REFUSED: u32 = 1 << 17;
    /// Estimator output whose last update spanned more than one period: an input cycle before
    /// it was never processed (the sensor skipped it, or it was lost from this estimator's
    /// queue). Two estimators' states are the same only where both processed the same inputs,
    /// so a hot-swap trial judges neither agreement nor disagreement on such a cycle.
    pub const INPUT_GAP: u32 = 1 << 18;
    /// The hardware bus lost the cycle's data: a lost or late frame, or a wrong working counter
    /// (EtherCAT back-end). The registers are not this cycle's; the drive is sent zero torque
    /// and quick stop.
    pub const FAULT_BUS: u32 = 1 << 19;
    /// The drive reports a fault (CiA 402 statusword: fault or fault reaction active), is not
    /// in operation enabled, or shows another mode of operation than the one commanded.
    pub const FAULT_DRIVE: u32 = 1 << 20;
    /// The measured joint torque is not the one the motor side implies (paper 000 eq. 2: the
    /// drive's torque, the motor's acceleration and the friction envelope) beyond the
    /// estimator's derived bound this cycle: a fault common to both Torque Encoder channels,
    /// which their comparison cannot see. Not a fault bit by itself; persisting, it makes the
    /// torque `TORQUE_UNTRUSTED`.
    pub const TORQUE_INCONSISTENT: u32 = 1 << 21;
    /// Any fault bit: a sample carrying one is never valid, whatever its `VALID` bit says.
    pub const ANY_FAULT: u32 = FAULT_NAN | FAULT_RANGE | FAULT_RATE | TORQUE_UNTRUSTED | FAULT_BUS | FAULT_DRIVE;
}

sample_type! {
    /// Common header of every sample.
    pub struct CycleHeader (abi 1) {
        /// Cycle number k (0 = first cycle after the start).
        pub cycle: u64,
        /// Scheduled release of the cycle, `T0 + k·P` on CLOCK_MONOTONIC (ns); `k·P` in sim.
        pub release_ns: u64,
        /// Generation of the producer (incremented by an estimator hot-swap).
        pub generation: u32,
        /// Validity and fault bits, see [`flags`].
        pub flags: u32,
        /// CLOCK_MONOTONIC time (ns) at which each stage handled this cycle, indexed by
        /// [`StageId`]; 0 where not (yet) handled. The sensor-reader stamps its register read,
        /// the actuator-writer its actuator write, the others their publish.
        pub stamps_ns: [u64; 6],
    }
}

impl CycleHeader {
    pub fn new(cycle: u64, release_ns: u64) -> Self {
        CycleHeader { cycle, release_ns, ..Default::default() }
    }
    pub fn is_valid(&self) -> bool {
        self.flags & flags::VALID != 0 && self.flags & flags::ANY_FAULT == 0
    }
    pub fn stamp(&mut self, stage: StageId, t_ns: u64) {
        self.stamps_ns[stage as usize] = t_ns;
    }
}

sample_type! {
    /// Sensor registers: raw counts as the interface card exposes them (filled by the plant or
    /// driver) plus their SI conversion and validation (filled by the sensor-reader).
    pub struct SensorRegisters (abi 1) {
        pub header: CycleHeader,
        /// Time the physical state was sampled (ns, CLOCK_MONOTONIC; sim: k·P).
        pub sampled_ns: u64,
        /// Motor encoder, counts (paper 000: 1000 counts/rev).
        pub motor_encoder_counts: i64,
        /// Torque Encoder, incremental channel (RGH24), counts of its torque resolution.
        pub te_incremental_counts: i64,
        /// Torque Encoder, absolute channel (SAL-40A), counts of its torque resolution.
        pub te_absolute_counts: i64,
        /// Further channels (e.g. ADC counts of an optical torque sensor), device specific.
        pub aux_counts: [i64; 4],
        /// Motor angle (rad, motor side), from the encoder.
        pub theta_m_rad: f64,
        /// Joint torque from the incremental channel (Nm, link side).
        pub tau_t_inc_nm: f64,
        /// Joint torque from the absolute channel (Nm, link side).
        pub tau_t_abs_nm: f64,
        /// SI values of `aux_counts` (e.g. the optical torque sensor's voltage, V).
        pub aux_si: [f64; 4],
    }
}

sample_type! {
    /// State estimate of the joint (paper 000: velocity by encoder difference, joint torque,
    /// friction estimate of paper 000 eq. 6–7).
    pub struct Estimate (abi 1) {
        pub header: CycleHeader,
        pub theta_m_rad: f64,
        pub omega_m_rad_s: f64,
        /// Joint torque τ_t (Nm, link side).
        pub tau_t_nm: f64,
        /// Friction estimate τ̂_f (Nm, motor side), 0 without a friction observer.
        pub tau_f_hat_nm: f64,
        /// Link angle estimate θ_m/N (rad).
        pub theta_l_rad: f64,
        /// Observer-specific diagnostics (e.g. θ̂̇_m), for the trace.
        pub diag: [f64; 4],
        /// What this estimate consumed, for an exact replay (`backdrive replay`): the cycle of
        /// the input the cycle ran with ([`NO_CYCLE`]: none), the inputs taken from the queue
        /// in this cycle (the newest one's cycle, and bit i of the mask: the input of cycle
        /// `taken_cycle − i` was taken), and the applied commands drained before it (the
        /// same, by command cycle).
        pub input_cycle: u64,
        pub taken_cycle: u64,
        pub taken_mask: u64,
        pub applied_cycle: u64,
        pub applied_mask: u64,
    }
}

/// "No cycle" in the replay fields of [`Estimate`] and [`Command`].
pub const NO_CYCLE: u64 = u64::MAX;

/// Records cycle `c` in a (newest cycle, mask) pair of [`Estimate`]'s replay fields: bit i of
/// the mask is cycle `newest − i`; a cycle more than 63 before the newest is not representable
/// (false).
#[inline]
pub fn mark_cycle(newest: &mut u64, mask: &mut u64, c: u64) -> bool {
    if *newest == NO_CYCLE || *mask == 0 {
        (*newest, *mask) = (c, 1);
        return true;
    }
    if c > *newest {
        let shift = c - *newest;
        *mask = if shift >= 64 { 0 } else { *mask << shift };
        *newest = c;
    }
    let back = *newest - c;
    if back >= 64 {
        return false;
    }
    *mask |= 1 << back;
    true
}

/// The cycles of a (newest cycle, mask) pair, oldest first.
pub fn marked_cycles(newest: u64, mask: u64) -> impl Iterator<Item = u64> {
    (0..64u64)
        .rev()
        .filter(move |i| newest != NO_CYCLE && mask & (1 << i) != 0 && *i <= newest)
        .map(move |i| newest - i)
}

sample_type! {
    /// Motor command (controller → actuator-writer, and actuator-writer → plant).
    pub struct Command (abi 1) {
        pub header: CycleHeader,
        /// Motor torque command τ_m (Nm, motor side), saturated.
        pub tau_m_nm: f64,
        /// Motor angle reference θ_m^ref (rad).
        pub ref_rad: f64,
        /// The controller's output u_m before friction compensation (Nm).
        pub u_m_nm: f64,
        /// Friction compensation used, τ̂_f (Nm).
        pub tau_f_hat_nm: f64,
        /// The measured joint torque the controller used (Nm, link side).
        pub tau_t_meas_nm: f64,
        /// Motor voltage command (V) of a voltage-driven joint (paper 001); 0 otherwise.
        pub e_v: f64,
        /// Controller diagnostics for the trace (paper 001: filtered motor reference, e_u,
        /// ê_f, Δê_f).
        pub diag: [f64; 4],
        /// Controller mode (see the controller crate).
        pub mode: u32,
        /// Flags of the estimate this command was computed from, or of the estimate the
        /// controller refused for a held or safe output (0 without one): diagnostics for the
        /// trace (`est_flags`), never used for validity.
        pub est_flags: u32,
        /// The cycle of the estimate the controller ran this cycle with ([`NO_CYCLE`]: none),
        /// for an exact replay.
        pub input_cycle: u64,
    }
}

sample_type! {
    /// Ground truth of the loopback plant for cycle k (for the recorder and tests).
    pub struct PlantTruth (abi 1) {
        pub header: CycleHeader,
        /// Simulated time of the start of cycle k (s).
        pub t_s: f64,
        pub theta_m_rad: f64,
        pub omega_m_rad_s: f64,
        pub theta_l_rad: f64,
        pub omega_l_rad_s: f64,
        /// Motor torque applied during the cycle (after saturation and watchdog) (Nm).
        pub tau_m_nm: f64,
        /// True joint torque (Nm).
        pub tau_t_nm: f64,
        /// True friction torque (Nm, motor side).
        pub tau_f_nm: f64,
        /// External torque on the link (Nm).
        pub tau_ext_nm: f64,
        /// Gravity torque on the link (Nm).
        pub tau_g_nm: f64,
        /// Fields copied from the command applied in this cycle.
        pub ref_rad: f64,
        pub tau_f_hat_nm: f64,
        pub tau_t_meas_nm: f64,
        /// Motor voltage applied during the cycle (V), voltage-driven joints.
        pub e_v: f64,
        pub cmd_diag: [f64; 4],
        pub cmd_cycle: u64,
        pub cmd_flags: u32,
        /// Estimator generation the applied command was computed from.
        pub cmd_generation: u32,
        /// `est_flags` of the applied command: the flags of the estimate behind it (with the
        /// sensor-reader's fault bits of a refused sample).
        pub est_flags: u32,
        pub _pad: u32,
        /// The estimator's inputs of this cycle, for replay (`inputs.csv`): the raw registers
        /// of cycle k the plant published (motor encoder, Torque Encoder incremental and
        /// absolute, the first auxiliary ADC channel), and the applied command as the
        /// actuator-writer wrote it (τ_m in Nm, e in V; before the plant's watchdog).
        pub reg_motor_encoder_counts: i64,
        pub reg_te_incremental_counts: i64,
        pub reg_te_absolute_counts: i64,
        pub reg_aux0_counts: i64,
        pub cmd_tau_m_nm: f64,
        pub cmd_e_v: f64,
    }
}

impl PlantTruth {
    /// The part of cycle k's truth that does not depend on the joint or its back-end: the
    /// header (`VALID` plus the plant's own `flags`, e.g. `MISSED`), the time and the command
    /// the plant applied. The loopback plant and the EtherCAT back-end fill in the rest.
    pub fn of_command(k: u64, release_ns: u64, t_s: f64, cmd: &Command, flags: u32) -> PlantTruth {
        PlantTruth {
            header: CycleHeader { cycle: k, release_ns, flags: flags::VALID | flags, ..Default::default() },
            t_s,
            ref_rad: cmd.ref_rad,
            tau_f_hat_nm: cmd.tau_f_hat_nm,
            tau_t_meas_nm: cmd.tau_t_meas_nm,
            cmd_diag: cmd.diag,
            cmd_cycle: cmd.header.cycle,
            cmd_flags: cmd.header.flags,
            cmd_generation: cmd.header.generation,
            est_flags: cmd.est_flags,
            cmd_tau_m_nm: cmd.tau_m_nm,
            cmd_e_v: cmd.e_v,
            ..Default::default()
        }
    }
}

/// Number of state slots in an [`EstimatorSnapshot`].
pub const SNAPSHOT_SLOTS: usize = 32;

sample_type! {
    /// A new estimator's request for the active one's state (estimator hot-swap).
    pub struct SnapshotRequest (abi 1) {
        /// `cycle`: the requester's newest sensor cycle; `generation`: the requester's.
        pub header: CycleHeader,
    }
}

sample_type! {
    /// The complete state of an estimator after cycle `header.cycle`: observer states,
    /// Torque Encoder zero and drift correction, filter memories, the last estimate. Versioned
    /// by the layout fingerprint of the type name and by `kind`/`version` of the content.
    pub struct EstimatorSnapshot (abi 1) {
        /// `cycle`: the last sensor cycle folded into the state; `generation`: the producer's.
        pub header: CycleHeader,
        /// The generation whose request this answers.
        pub for_generation: u32,
        /// Which estimator's state (1 = paper 000 joint A, 2 = paper 001 joint B).
        pub kind: u32,
        /// Content version of `state` for that kind.
        pub version: u32,
        /// Used slots of `state`.
        pub len: u32,
        /// The last input cycle the stage processed.
        pub last_input_cycle: u64,
        /// The estimate published for `header.cycle`.
        pub last: Estimate,
        pub state: [f64; SNAPSHOT_SLOTS],
    }
}

sample_type! {
    /// Launcher → controller: the estimator generations the controller may take. Each
    /// message carries the whole desired state (latest wins), so a lost one is harmless.
    pub struct SwapControl (abi 1) {
        /// `cycle`: the message's sequence number.
        pub header: CycleHeader,
        /// Generation on trial (shadow), 0 = none (a trial in progress is aborted).
        pub candidate_generation: u32,
        /// 1 if the candidate runs with changed parameters (switch once settled).
        pub params_changed: u32,
        /// Generation restarted after an unplanned loss: adopt its first valid estimate.
        pub adopt_generation: u32,
        pub _pad: u32,
    }
}

sample_type! {
    /// Controller → launcher: the state of generation arbitration, updated every cycle.
    pub struct SwapStatus (abi 1) {
        /// `cycle`: the controller's cycle; `generation`: the active estimator generation.
        pub header: CycleHeader,
        /// The generation on trial (0 = none) and its consecutive agreeing cycles.
        pub candidate_generation: u32,
        pub agree_cycles: u32,
        /// Paired cycles (active and candidate estimate of the same cycle) seen in this trial.
        pub shadow_cycles: u64,
        /// Paired cycles of this trial beyond the tolerance, invalid or non-finite.
        pub disagreeing_cycles: u64,
        pub invalid_candidate_cycles: u64,
        /// Largest |Δτ_m| between the command of the candidate and of the active estimate.
        pub max_abs_diff_nm: f64,
        /// Switches done, and the last one: cycle, generations, shadow cycles, |Δτ_m| step.
        pub switches: u64,
        pub switch_cycle: u64,
        pub switch_from: u32,
        pub switch_to: u32,
        pub switch_shadow_cycles: u64,
        pub switch_abs_dtau_nm: f64,
        /// p99.9 of |Δτ_m| between consecutive commands in normal running (refreshed
        /// periodically).
        pub p999_abs_dtau_nm: f64,
        /// Cycles whose command had no fresh estimate of the active generation (total).
        pub cycles_without_fresh_estimate: u64,
        /// Current run of such cycles, and the gap of the last unplanned loss (the run that
        /// ended with the restarted generation's adoption; later short gaps leave it).
        pub current_gap_cycles: u64,
        pub last_gap_cycles: u64,
        /// Adoptions of a restarted generation after an unplanned loss.
        pub adoptions: u64,
        /// Highest `SwapControl` sequence number applied.
        pub control_seq: u64,
        /// Samples of the generation on trial that said it refused the snapshot
        /// (`flags::SNAPSHOT_REFUSED`).
        pub refused_snapshot_samples: u64,
        /// Cycles of this trial not judged because the two estimates did not come from the
        /// same inputs (either carried `flags::INPUT_GAP`): neither agreement nor disagreement.
        pub unmatched_input_cycles: u64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chain closes: following `upstream` from any real-time stage visits all five and
    /// returns, every stage reads what its upstream publishes, and no two stages publish on
    /// the same topic.
    #[test]
    fn the_chain_topology_is_one_closed_loop() {
        let mut s = StageId::SensorReader;
        let mut seen = Vec::new();
        for _ in 0..StageId::RT.len() {
            assert_eq!(s.input_topic(), s.upstream().output_topic(), "{s:?}");
            seen.push(s);
            s = s.upstream();
        }
        assert_eq!(s, StageId::SensorReader, "back at the start after five hops");
        seen.sort();
        assert_eq!(seen, StageId::RT.to_vec());
        let mut outs: Vec<&str> = StageId::RT.iter().map(|s| s.output_topic()).collect();
        outs.sort();
        outs.dedup();
        assert_eq!(outs.len(), 5);
        assert_eq!(
            (StageId::Controller.input_topic(), StageId::Controller.output_topic()),
            (topic::ESTIMATE, topic::COMMAND)
        );
    }

    #[test]
    fn type_names_carry_layout_hashes() {
        for name in [
            CycleHeader::TYPE_NAME,
            SensorRegisters::TYPE_NAME,
            Estimate::TYPE_NAME,
            Command::TYPE_NAME,
            PlantTruth::TYPE_NAME,
        ] {
            assert!(name.starts_with("backdrive::"), "{name}");
            let hash = name.rsplit('_').next().unwrap();
            assert_eq!(hash.len(), 16, "{name}");
            assert!(hash.chars().all(|c| c.is_ascii_hexdigit()), "{name}");
        }
    }

    #[test]
    fn samples_are_small_and_fixed_size() {
        assert_eq!(core::mem::size_of::<CycleHeader>(), 8 + 8 + 4 + 4 + 6 * 8);
        assert!(core::mem::size_of::<SensorRegisters>() <= 256);
        // the truth also carries cycle k's raw registers and the written command (replay's
        // inputs, issue 13): a trace sample, off the control path, still one cache-friendly page
        assert!(core::mem::size_of::<PlantTruth>() <= 512, "{}", core::mem::size_of::<PlantTruth>());
    }

    #[test]
    fn stage_names_round_trip() {
        for id in StageId::ALL {
            assert_eq!(StageId::from_name(id.name()), Some(id));
        }
    }

    #[test]
    fn marked_cycles_round_trip() {
        let (mut n, mut m) = (NO_CYCLE, 0);
        for c in [10, 12, 11, 20, 5] {
            assert!(mark_cycle(&mut n, &mut m, c));
        }
        assert_eq!(marked_cycles(n, m).collect::<Vec<_>>(), vec![5, 10, 11, 12, 20]);
        assert!(mark_cycle(&mut n, &mut m, 100));
        assert_eq!(marked_cycles(n, m).collect::<Vec<_>>(), vec![100], "the older ones shifted out");
        assert!(mark_cycle(&mut n, &mut m, 37), "63 back");
        assert!(!mark_cycle(&mut n, &mut m, 36), "64 back is not representable");
        assert_eq!(marked_cycles(n, m).collect::<Vec<_>>(), vec![37, 100]);
        assert_eq!(marked_cycles(NO_CYCLE, 0).count(), 0);
    }

    #[test]
    fn validity() {
        let mut h = CycleHeader::new(3, 0);
        assert!(!h.is_valid());
        h.flags = flags::VALID;
        assert!(h.is_valid());
        h.flags |= flags::FAULT_NAN;
        assert!(!h.is_valid());
    }
}
