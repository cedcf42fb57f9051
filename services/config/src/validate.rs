//! [`LaunchConfig::validate`]: the cross-key checks, then the [`crate::ranges`] table, then the
//! files the configuration names ([`FileCheck`]).

use crate::{check_set_key, ClockMode, LaunchConfig, Reference, Trigger, Violation, MAX_HOLD_US, MAX_IPC_ROOT_BYTES};

/// A check of the files a configuration names (the estimator's offset map, joint B's
/// calibration and friction model), run by [`LaunchConfig::validate`] once the configuration
/// itself is valid. Each violation names the key of the file; its message names the file, the
/// line and the bound. Registered by the launcher ([`set_file_check`]): the loaders live in the
/// stage crates, which depend on this one (through `backdrive-rt`).
pub type FileCheck = fn(&LaunchConfig) -> Vec<Violation>;

static FILE_CHECK: std::sync::OnceLock<FileCheck> = std::sync::OnceLock::new();

/// Registers the [`FileCheck`] (once per process; later calls are ignored).
pub fn set_file_check(check: FileCheck) {
    let _ = FILE_CHECK.set(check);
}

impl LaunchConfig {
    /// Range and consistency checks. Returns every violation, in document order of checks.
    pub fn validate(&self) -> Vec<Violation> {
        use backdrive_types::StageId;
        let mut v = Vec::new();
        let mut bad = |key: &str, message: String| v.push(Violation { key: key.into(), message });
        let p = &self.pipeline;
        if !(100..=100_000).contains(&p.period_us) {
            bad("pipeline.period_us", format!("{} is out of range (100..=100000 µs)", p.period_us));
        }
        if !(p.duration_s.is_finite() && p.duration_s > 0.0 && p.duration_s <= 86_400.0) {
            bad("pipeline.duration_s", format!("{} is out of range (0 < duration ≤ 86400 s)", p.duration_s));
        }
        if p.runner == crate::Runner::InProcess {
            if p.clock == ClockMode::Realtime {
                bad(
                    "pipeline.runner",
                    "\"in-process\" runs the simulated clock only (pipeline.clock = \"sim\", or --sim)".into(),
                );
            }
            if !self.swap.swap_at_s.is_empty() {
                bad(
                    "pipeline.runner",
                    "\"in-process\" has no processes to hot-swap: swap.swap_at_s needs \"processes\"".into(),
                );
            }
            if self.estimator.inject_fault != crate::InjectFault::None {
                bad(
                    "pipeline.runner",
                    "\"in-process\" does not run estimator.inject_fault (it would end the runner, not a \
                     stage): use \"processes\""
                        .into(),
                );
            }
        }
        let sv = &self.supervision;
        if !(10..=20_000).contains(&sv.hang_cycles) {
            bad("supervision.hang_cycles", format!("{} is out of range (10..=20000 periods)", sv.hang_cycles));
        }
        if !(sv.sim_progress_timeout_s.is_finite() && (0.5..=3600.0).contains(&sv.sim_progress_timeout_s)) {
            bad(
                "supervision.sim_progress_timeout_s",
                format!("{} is out of range (0.5..=3600 s)", sv.sim_progress_timeout_s),
            );
        }
        let ncpu = online_cpus();
        for id in StageId::ALL {
            let s = self.stages.get(id);
            let base = format!("stages.{}", id.name());
            if let Some(c) = s.core {
                if c >= ncpu {
                    bad(
                        &format!("{base}.core"),
                        format!("core {c} does not exist (this host has {ncpu} CPUs: 0..={})", ncpu - 1),
                    );
                }
            }
            if let Some(pr) = s.priority {
                if !(1..=99).contains(&pr) {
                    bad(&format!("{base}.priority"), format!("{pr} is out of range (SCHED_FIFO 1..=99)"));
                }
            }
            let phase = self.phase_us_of(id);
            if phase >= p.period_us {
                bad(&format!("{base}.phase_us"), format!("{phase} must be below the period ({} µs)", p.period_us));
            }
            if id == StageId::Plant && s.phase_us.is_some() {
                bad(
                    &format!("{base}.phase_us"),
                    "the plant has no phase: it applies each command when it is written (plus \
                     plant.drive_latency_us); its miss deadline is plant.deadline_us"
                        .into(),
                );
            }
            if s.trigger.is_some() && matches!(id, StageId::Plant | StageId::SensorReader | StageId::Recorder) {
                bad(
                    &format!("{base}.trigger"),
                    "only the estimator, controller and actuator-writer have a trigger".into(),
                );
            }
        }
        // Phases (time trigger) and deadlines (event, spin) follow the pipeline, before the
        // plant's deadline.
        let order = [StageId::SensorReader, StageId::Estimator, StageId::Controller, StageId::ActuatorWriter];
        let mut prev = self.phase_us_of(StageId::SensorReader);
        if self.pipeline.clock == ClockMode::Realtime {
            for id in order[1..].iter().copied().chain([StageId::Plant]) {
                let phase = self.phase_us_of(id);
                if phase <= prev {
                    let key = if id == StageId::Plant {
                        "plant.deadline_us".to_string()
                    } else {
                        format!("stages.{}.phase_us", id.name())
                    };
                    bad(&key, format!("{phase} must be after the upstream stage's phase or deadline ({prev} µs)"));
                }
                prev = phase;
            }
        }
        // A spinning stage owns its core: it must be pinned, and alone there.
        if self.pipeline.clock == ClockMode::Realtime {
            for id in [StageId::Estimator, StageId::Controller, StageId::ActuatorWriter] {
                if self.trigger_of(id) != Trigger::Spin {
                    continue;
                }
                let key = if self.stages.get(id).trigger.is_some() {
                    format!("stages.{}.trigger", id.name())
                } else {
                    "pipeline.trigger".to_string()
                };
                match self.stages.get(id).core {
                    None => bad(
                        &key,
                        format!("\"spin\" needs stages.{}.core: a busy-polling stage must own a core", id.name()),
                    ),
                    Some(c) => {
                        if let Some(other) =
                            StageId::ALL.into_iter().find(|&o| o != id && self.stages.get(o).core == Some(c))
                        {
                            bad(
                                &key,
                                format!(
                                    "\"spin\" busy-polls core {c}, which stages.{}.core shares: a spinning \
                                     stage must be alone on an isolated core",
                                    other.name()
                                ),
                            );
                        }
                    }
                }
            }
        }
        let pl = &self.plant;
        if p.actuation_delay_us >= p.period_us {
            bad(
                "pipeline.actuation_delay_us",
                format!("{} must be below the period ({} µs)", p.actuation_delay_us, p.period_us),
            );
        }
        if pl.deadline_us == 0 || pl.deadline_us + pl.drive_latency_us > p.period_us {
            bad(
                "plant.deadline_us",
                format!(
                    "{}: the deadline plus plant.drive_latency_us ({} µs) must be within the period ({} µs)",
                    pl.deadline_us, pl.drive_latency_us, p.period_us
                ),
            );
        }
        if !(1..=1000).contains(&pl.substeps) {
            bad("plant.substeps", format!("{} is out of range (1..=1000)", pl.substeps));
        }
        if let Some(k) = pl.stiffness_nm_per_rad {
            if !(k.is_finite() && k > 0.0) {
                bad("plant.stiffness_nm_per_rad", format!("{k} must be positive"));
            }
        }
        if pl.watchdog_cycles == 0 {
            bad("plant.watchdog_cycles", "must be at least 1".into());
        }
        let c = &self.controller;
        for (key, val) in
            [("controller.kp_nm_per_rad", c.kp_nm_per_rad), ("controller.kd_nms_per_rad", c.kd_nms_per_rad)]
        {
            if !(val.is_finite() && val >= 0.0) {
                bad(key, format!("{val} must be finite and non-negative"));
            }
        }
        if !(c.tau_m_max_nm.is_finite() && c.tau_m_max_nm > 0.0) {
            bad("controller.tau_m_max_nm", format!("{} must be positive", c.tau_m_max_nm));
        }
        let j = &self.joint;
        if !(j.gear_ratio.is_finite() && j.gear_ratio >= 1.0) {
            bad("joint.gear_ratio", format!("{} must be at least 1", j.gear_ratio));
        }
        for (key, val) in [("joint.j_m_kgm2", j.j_m_kgm2), ("joint.j_l_kgm2", j.j_l_kgm2)] {
            if !(val.is_finite() && val > 0.0) {
                bad(key, format!("{val} must be positive"));
            }
        }
        if c.torque_feedback_gain.is_some() && c.inertia_ratio.is_some() {
            bad("controller.inertia_ratio", "set either torque_feedback_gain or inertia_ratio, not both".into());
        }
        if let Some(r) = c.inertia_ratio {
            if !(r.is_finite() && r > 0.0 && r <= 1.0) {
                bad("controller.inertia_ratio", format!("{r} must be in (0, 1]"));
            }
        }
        if let Some(kt) = c.torque_feedback_gain {
            if !(kt.is_finite() && kt >= 0.0) {
                bad("controller.torque_feedback_gain", format!("{kt} must be finite and non-negative"));
            }
        }
        let e = &self.estimator;
        let ts = p.period_us as f64 * 1e-6;
        if !(e.observer_gain_per_s.is_finite() && e.observer_gain_per_s > 0.0 && e.observer_gain_per_s * ts < 2.0) {
            bad(
                "estimator.observer_gain_per_s",
                format!(
                    "{} must be positive and below 2/Ts = {:.0} 1/s (forward-Euler stability)",
                    e.observer_gain_per_s,
                    2.0 / ts
                ),
            );
        }
        if let Reference::Triangle { period_s, .. } = c.reference {
            if !(period_s.is_finite() && period_s > 0.0) {
                bad("controller.reference.period_s", format!("{period_s} must be positive"));
            }
        }
        if !(self.actuator.tau_m_max_nm.is_finite() && self.actuator.tau_m_max_nm > 0.0) {
            bad("actuator.tau_m_max_nm", format!("{} must be positive", self.actuator.tau_m_max_nm));
        }
        if p.ipc_root.len() > MAX_IPC_ROOT_BYTES {
            bad(
                "pipeline.ipc_root",
                format!(
                    "`{}` is {} bytes; iceoryx2's event sockets live under it and a Unix socket path must fit \
                     108 bytes: use at most {MAX_IPC_ROOT_BYTES}",
                    p.ipc_root,
                    p.ipc_root.len()
                ),
            );
        }
        // Values that would otherwise pass into the loop and break it there (a NaN limit
        // switches a range check off, a negative clamp bound panics, a huge hold count holds a
        // command forever).
        let finite_pos = [
            ("sensor.te_incremental_resolution_nm", self.sensor.te_incremental_resolution_nm),
            ("sensor.te_absolute_resolution_nm", self.sensor.te_absolute_resolution_nm),
            ("sensor.adc_volts_per_count", self.sensor.adc_volts_per_count),
            ("sensor.max_abs_tau_t_nm", self.sensor.max_abs_tau_t_nm),
            ("sensor.max_abs_theta_m_rad", self.sensor.max_abs_theta_m_rad),
            ("sensor.max_motor_speed_rad_per_s", self.sensor.max_motor_speed_rad_per_s),
            ("sensor.max_torque_rate_nm_per_s", self.sensor.max_torque_rate_nm_per_s),
            ("actuator.e_max_v", self.actuator.e_max_v),
            ("estimator.disagreement_nm", self.estimator.disagreement_nm),
            ("joint_b.r_ohm", self.joint_b.r_ohm),
            ("joint_b.kt_nm_per_a", self.joint_b.kt_nm_per_a),
            ("joint_b.jn_kgm2", self.joint_b.jn_kgm2),
            ("joint_b.gamma", self.joint_b.gamma),
            ("joint_b.omega_n_rad_s", self.joint_b.omega_n_rad_s),
            ("joint_b.omega_n_ref_rad_s", self.joint_b.omega_n_ref_rad_s),
            ("joint_b.zeta", self.joint_b.zeta),
            ("joint_b.alpha", self.joint_b.alpha),
            ("joint_b.e_max_v", self.joint_b.e_max_v),
            ("joint_b.omega_l_rad_s", self.joint_b.omega_l_rad_s),
        ];
        for (key, x) in finite_pos {
            if !(x.is_finite() && x > 0.0) {
                bad(key, format!("{x} must be finite and positive"));
            }
        }
        let finite_nonneg = [
            ("estimator.max_correction_nm_per_s", self.estimator.max_correction_nm_per_s),
            ("joint.mgl_nm", self.joint.mgl_nm),
            ("joint_b.step_at_s", self.joint_b.step_at_s),
            ("plant.external_from_s", pl.external_from_s),
            ("plant.external_for_s", pl.external_for_s),
            ("plant.encoder_jump_at_s", pl.encoder_jump_at_s),
        ];
        for (key, x) in finite_nonneg {
            if !(x.is_finite() && x >= 0.0) {
                bad(key, format!("{x} must be finite and non-negative"));
            }
        }
        let finite = [
            ("joint_b.step_deg", self.joint_b.step_deg),
            ("plant.external_torque_nm", pl.external_torque_nm),
            ("plant.initial_link_rad", pl.initial_link_rad),
            ("plant.encoder_jump_rad", pl.encoder_jump_rad),
        ];
        for (key, x) in finite {
            if !x.is_finite() {
                bad(key, format!("{x} must be finite"));
            }
        }
        if self.sensor.encoder_counts_per_rev == 0 {
            bad("sensor.encoder_counts_per_rev", "must be at least 1".into());
        }
        let reference_ok = match c.reference {
            Reference::Constant { value_rad } => value_rad.is_finite(),
            Reference::Step { initial_rad, final_rad, at_s } => {
                initial_rad.is_finite() && final_rad.is_finite() && at_s.is_finite()
            }
            Reference::Triangle { amplitude_rad, .. } => amplitude_rad.is_finite(),
        };
        if !reference_ok {
            bad("controller.reference", format!("{:?}: every value must be finite", c.reference));
        }
        if self.sensor.rate_latch_samples == 0 {
            bad("sensor.rate_latch_samples", "must be at least 1".into());
        }
        // A held or stale command may drive the motor at most this long without a fresh input;
        // an implausible sensor value or an untrusted torque may not be ridden out longer.
        for (key, n, what) in [
            ("controller.hold_cycles", c.hold_cycles, "hold the last command"),
            ("actuator.max_stale_cycles", self.actuator.max_stale_cycles, "hold the last command"),
            ("sensor.rate_latch_samples", self.sensor.rate_latch_samples, "ride out implausible samples"),
            ("estimator.disagree_cycles", self.estimator.disagree_cycles, "use a disagreeing joint torque"),
        ] {
            if n as u64 * p.period_us > MAX_HOLD_US {
                bad(
                    key,
                    format!(
                        "{n} cycles of {} µs {what} for {} ms without a fresh, valid input: at most {} ms",
                        p.period_us,
                        n as u64 * p.period_us / 1000,
                        MAX_HOLD_US / 1000
                    ),
                );
            }
        }
        let sw = &self.swap;
        if !(1..=1_000_000).contains(&sw.shadow_cycles) {
            bad("swap.shadow_cycles", format!("{} is out of range (1..=1000000)", sw.shadow_cycles));
        }
        for (key, x) in [("swap.tolerance_nm", sw.tolerance_nm), ("swap.settled_bound_nm", sw.settled_bound_nm)] {
            if !(x.is_finite() && x > 0.0) {
                bad(key, format!("{x} must be positive"));
            }
        }
        let shadow_s = sw.shadow_cycles as f64 * ts;
        if !(sw.timeout_s.is_finite() && sw.timeout_s > shadow_s && sw.timeout_s <= 600.0) {
            bad(
                "swap.timeout_s",
                format!("{} must exceed the shadow window ({shadow_s} s) and be ≤ 600 s", sw.timeout_s),
            );
        }
        let mut prev = 0.0;
        for t in &sw.swap_at_s {
            if !(t.is_finite() && *t > prev) {
                bad("swap.swap_at_s", format!("{t}: the times must be increasing and after 0"));
                break;
            }
            prev = *t;
        }
        for set in &sw.set {
            match set.split_once('=') {
                Some((k, _)) if check_set_key(k, crate::SetOrigin::LaunchToml).is_ok() => {}
                _ => bad("swap.set", format!("`{set}`: expected `estimator.<key> = <value>`")),
            }
        }
        self.validate_hardware(&mut bad);
        // Then the one table every numeric key is checked against (the specific messages
        // above come first).
        match toml::Value::try_from(self) {
            Ok(doc) => v.extend(crate::ranges::check(&doc)),
            Err(e) => v.push(Violation { key: "(document)".into(), message: format!("cannot be checked: {e}") }),
        }
        // The files the configuration names (calibrations, models), if the program checks them.
        if v.is_empty() {
            if let Some(check) = FILE_CHECK.get() {
                v.extend(check(self));
            }
        }
        v
    }
}

impl LaunchConfig {
    /// `[hardware]`: the back-end's table is there exactly when it is chosen, and an EtherCAT
    /// drive in CST drives joint A (a torque), with an interface name Linux accepts.
    fn validate_hardware(&self, bad: &mut impl FnMut(&str, String)) {
        use crate::{Backend, PlantModel};
        let h = &self.hardware;
        match (h.backend, &h.ethercat) {
            (Backend::Loopback, Some(_)) => bad(
                "hardware.ethercat",
                "is set but hardware.backend is \"loopback\": set backend = \"ethercat\" or remove the table".into(),
            ),
            (Backend::Ethercat, None) => bad(
                "hardware.backend",
                "\"ethercat\" needs a [hardware.ethercat] table (interface, vendor_id, product_code, scaling)".into(),
            ),
            (Backend::Ethercat, Some(e)) => {
                if self.plant.model == PlantModel::JointB {
                    bad(
                        "plant.model",
                        "joint-b is voltage-driven; the EtherCAT back-end drives a CiA 402 drive in cyclic \
                         synchronous torque mode (joint-a)"
                            .into(),
                    );
                }
                if self.pipeline.clock == ClockMode::Realtime && e.sim_fault.is_some() {
                    bad(
                        "hardware.ethercat.sim_fault",
                        "is a test hook of the drive emulator: simulated clock only (pipeline.clock = \"sim\")".into(),
                    );
                }
                if self.plant.deadline_us + e.reply_budget_us > self.pipeline.period_us {
                    bad(
                        "hardware.ethercat.reply_budget_us",
                        format!(
                            "{} µs: the frame goes out at plant.deadline_us ({} µs) into the period, and its \
                             wait must end by the next cycle's release ({} µs period)",
                            e.reply_budget_us, self.plant.deadline_us, self.pipeline.period_us
                        ),
                    );
                }
                if e.reply_give_up_us < e.reply_budget_us {
                    bad(
                        "hardware.ethercat.reply_give_up_us",
                        format!("{} µs is below reply_budget_us ({} µs)", e.reply_give_up_us, e.reply_budget_us),
                    );
                }
                let name = &e.interface;
                if self.pipeline.clock == ClockMode::Realtime && name.is_empty() {
                    bad(
                        "hardware.ethercat.interface",
                        "the network interface of the EtherCAT segment is required on the real-time clock".into(),
                    );
                }
                if name.len() > 15 || name.bytes().any(|b| b == b'/' || b.is_ascii_whitespace() || b == 0) {
                    bad(
                        "hardware.ethercat.interface",
                        format!("`{name}` is no Linux interface name (at most 15 bytes, no '/' or whitespace)"),
                    );
                }
            }
            (Backend::Loopback, None) => {}
        }
    }
}

/// The host's online CPUs (`sysconf(_SC_NPROCESSORS_ONLN)`), not the ones this process may
/// run on now: a process joining a running pipeline starts pinned to the housekeeping CPU and
/// still names its own core.
pub fn online_cpus() -> usize {
    // SAFETY: sysconf has no preconditions; it returns -1 on failure.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    usize::try_from(n).ok().filter(|&n| n > 0).unwrap_or(1)
}
