//! One table of the numeric keys of `launch.toml`: each gets a finiteness rule and a closed
//! range, checked on every load (after the cross-key checks of
//! [`crate::LaunchConfig::validate`]). A numeric key without a rule is itself a
//! violation, so a new key cannot slip past; the README's "Validated ranges" table is generated
//! from this one ([`markdown`]) and a test keeps the two equal.
//!
//! The ranges are what a robot owner could mean, not what a run needs: physical plausibility
//! (a motor torque limit above 100 Nm on the motor side is no servo joint; a negative voltage
//! limit is a typo), and bounds that keep the loop's arithmetic meaningful. Period-dependent
//! bounds (hold times, deadlines within the period, the observer's 2/Ts) stay in `validate`.

use crate::Violation;

/// The rule of one key. `key` is a dotted path; `*` matches one table name
/// (`stages.*.priority`), `[]` an array element.
#[derive(Debug, Clone, Copy)]
pub struct Rule {
    pub key: &'static str,
    pub min: f64,
    pub max: f64,
    pub unit: &'static str,
}

const fn r(key: &'static str, min: f64, max: f64, unit: &'static str) -> Rule {
    Rule { key, min, max, unit }
}

const DAY_S: f64 = 86_400.0;

/// Every numeric key, its range (inclusive) and unit.
pub const RULES: &[Rule] = &[
    r("pipeline.period_us", 100.0, 100_000.0, "µs"),
    r("pipeline.duration_s", 1e-3, DAY_S, "s"),
    r("pipeline.actuation_delay_us", 0.0, 100_000.0, "µs"),
    r("stages.*.core", 0.0, 1023.0, "CPU"),
    r("stages.*.priority", 1.0, 99.0, "SCHED_FIFO"),
    r("stages.*.phase_us", 0.0, 100_000.0, "µs"),
    r("plant.initial_link_rad", -100.0, 100.0, "rad"),
    r("plant.substeps", 1.0, 1000.0, ""),
    r("plant.stiffness_nm_per_rad", 1e-3, 1e7, "Nm/rad"),
    r("plant.watchdog_cycles", 1.0, 1000.0, "periods"),
    r("plant.drive_latency_us", 0.0, 100_000.0, "µs"),
    r("plant.deadline_us", 1.0, 100_000.0, "µs"),
    r("plant.external_torque_nm", -1000.0, 1000.0, "Nm"),
    r("plant.external_from_s", 0.0, DAY_S, "s"),
    r("plant.external_for_s", 0.0, DAY_S, "s"),
    r("plant.external_profile[].from_s", 0.0, DAY_S, "s"),
    r("plant.external_profile[].to_s", 0.0, DAY_S, "s"),
    r("plant.external_profile[].start_nm", -1000.0, 1000.0, "Nm"),
    r("plant.external_profile[].end_nm", -1000.0, 1000.0, "Nm"),
    r("plant.encoder_jump_rad", -1e6, 1e6, "rad"),
    r("plant.encoder_jump_at_s", 0.0, DAY_S, "s"),
    r("plant.torque_encoder.seed", 0.0, 9.007_199_254_740_992e15, ""),
    r("plant.torque_encoder.inc_drift_nm_per_s", -100.0, 100.0, "Nm/s"),
    r("plant.torque_encoder.abs_bias_nm", -100.0, 100.0, "Nm"),
    r("plant.torque_encoder.miscount_counts", -1e9, 1e9, "counts"),
    r("plant.torque_encoder.miscount_at_s", 0.0, DAY_S, "s"),
    r("sensor.encoder_counts_per_rev", 1.0, 4_294_967_295.0, "counts/rev"),
    r("sensor.te_incremental_resolution_nm", 1e-9, 1000.0, "Nm/count"),
    r("sensor.te_absolute_resolution_nm", 1e-9, 1000.0, "Nm/count"),
    r("sensor.max_abs_tau_t_nm", 1e-6, 1e5, "Nm"),
    r("sensor.max_abs_theta_m_rad", 1e-3, 1e9, "rad"),
    r("sensor.adc_volts_per_count", 1e-12, 1000.0, "V/count"),
    r("sensor.max_motor_speed_rad_per_s", 1e-3, 1e6, "rad/s"),
    r("sensor.max_torque_rate_nm_per_s", 1e-3, 1e9, "Nm/s"),
    r("sensor.rate_latch_samples", 1.0, 10_000.0, "samples"),
    r("joint.gear_ratio", 1.0, 10_000.0, ""),
    r("joint.j_m_kgm2", 1e-12, 1000.0, "kg·m²"),
    r("joint.j_l_kgm2", 1e-12, 1000.0, "kg·m²"),
    r("joint.mgl_nm", 0.0, 10_000.0, "Nm"),
    r("estimator.observer_gain_per_s", 1e-6, 1e6, "1/s"),
    r("estimator.max_correction_nm_per_s", 0.0, 10_000.0, "Nm/s"),
    r("estimator.disagreement_nm", 1e-9, 1e5, "Nm"),
    r("estimator.disagree_cycles", 1.0, 10_000.0, "cycles"),
    r("estimator.motor_check_static_friction_nm", 0.0, 100.0, "Nm"),
    r("estimator.motor_check_viscous_friction_nms_per_rad", 0.0, 100.0, "Nm·s/rad"),
    r("estimator.motor_check_inertia_uncertainty", 0.0, 1.0, ""),
    r("estimator.motor_check_drive_torque_accuracy_nm", 0.0, 100.0, "Nm"),
    r("estimator.motor_check_torque_accuracy_nm", 0.0, 1e5, "Nm"),
    r("estimator.motor_check_persist_s", 0.0, 0.1, "s"),
    r("estimator.inject_after_cycles", 0.0, 1e12, "cycles"),
    r("controller.kp_nm_per_rad", 0.0, 10_000.0, "Nm/rad"),
    r("controller.kd_nms_per_rad", 0.0, 1000.0, "Nm·s/rad"),
    r("controller.tau_m_max_nm", 1e-6, 100.0, "Nm"),
    r("controller.torque_feedback_gain", 0.0, 100.0, ""),
    r("controller.inertia_ratio", 1e-6, 1.0, ""),
    r("controller.hold_cycles", 0.0, 10_000.0, "periods"),
    r("controller.reference.value_rad", -10_000.0, 10_000.0, "rad"),
    r("controller.reference.initial_rad", -10_000.0, 10_000.0, "rad"),
    r("controller.reference.final_rad", -10_000.0, 10_000.0, "rad"),
    r("controller.reference.at_s", 0.0, DAY_S, "s"),
    r("controller.reference.amplitude_rad", -10_000.0, 10_000.0, "rad"),
    r("controller.reference.period_s", 1e-3, DAY_S, "s"),
    r("actuator.max_stale_cycles", 0.0, 10_000.0, "periods"),
    r("actuator.tau_m_max_nm", 1e-6, 100.0, "Nm"),
    r("actuator.e_max_v", 1e-6, 1000.0, "V"),
    r("joint_b.r_ohm", 1e-6, 10_000.0, "Ω"),
    r("joint_b.kt_nm_per_a", 1e-6, 100.0, "Nm/A"),
    r("joint_b.jn_kgm2", 1e-12, 1000.0, "kg·m²"),
    r("joint_b.gamma", 1.0, 10_000.0, ""),
    r("joint_b.omega_n_rad_s", 1e-3, 1e5, "rad/s"),
    r("joint_b.omega_n_ref_rad_s", 1e-3, 1e5, "rad/s"),
    r("joint_b.zeta", 1e-3, 100.0, ""),
    r("joint_b.alpha", 0.0, 10.0, ""),
    r("joint_b.e_max_v", 1e-6, 1000.0, "V"),
    r("joint_b.omega_l_rad_s", 1e-3, 1e6, "rad/s"),
    r("joint_b.step_deg", -360.0, 360.0, "°"),
    r("joint_b.step_at_s", 0.0, DAY_S, "s"),
    r("joint_b.identify.dwell_s", 1e-3, 3600.0, "s"),
    r("joint_b.identify.max_duty_pct", 0.0, 100.0, "%"),
    r("joint_b.identify.stall_step_pct", 0.0, 100.0, "%"),
    r("joint_b.identify.move_step_pct", 0.0, 100.0, "%"),
    r("joint_b.identify.moving_rad_s", 0.0, 10_000.0, "rad/s"),
    r("swap.shadow_cycles", 1.0, 1e6, "cycles"),
    r("swap.tolerance_nm", 0.0, 1000.0, "Nm"),
    r("swap.settled_bound_nm", 0.0, 1000.0, "Nm"),
    r("swap.timeout_s", 1e-3, 3600.0, "s"),
    r("swap.swap_at_s[]", 0.0, DAY_S, "s"),
    r("swap.max_restarts", 0.0, 1000.0, ""),
    r("supervision.hang_cycles", 10.0, 20_000.0, "periods"),
    r("supervision.sim_progress_timeout_s", 0.5, 3600.0, "s"),
    r("hardware.ethercat.vendor_id", 0.0, 4_294_967_295.0, ""),
    r("hardware.ethercat.product_code", 0.0, 4_294_967_295.0, ""),
    r("hardware.ethercat.encoder_counts_per_rev", 1.0, 4_294_967_295.0, "counts/rev"),
    r("hardware.ethercat.gear_ratio", 1e-3, 10_000.0, ""),
    r("hardware.ethercat.rated_torque_nm", 1e-3, 10_000.0, "Nm"),
    r("hardware.ethercat.joint_torque.index", 8192.0, 24_575.0, "object"),
    r("hardware.ethercat.joint_torque.subindex", 0.0, 255.0, ""),
    r("hardware.ethercat.joint_torque.nm_per_count", 1e-9, 1000.0, "Nm/count"),
    r("hardware.ethercat.sim_fault.at_s", 0.0, DAY_S, "s"),
    r("hardware.ethercat.sim_fault.frames", 1.0, 1_000_000.0, "frames"),
    r("hardware.ethercat.sim_fault.error_code", 0.0, 65_535.0, ""),
    r("hardware.ethercat.reply_budget_us", 1.0, 1_000_000.0, "µs"),
    r("hardware.ethercat.reply_give_up_us", 1.0, 1_000_000.0, "µs"),
];

fn matches(pattern: &str, key: &str) -> bool {
    let (mut p, mut k) = (pattern.split('.'), key.split('.'));
    loop {
        match (p.next(), k.next()) {
            (None, None) => return true,
            (Some("*"), Some(_)) => {}
            (Some(a), Some(b)) if a == b => {}
            _ => return false,
        }
    }
}

/// The rule of a (normalised) key path.
pub fn rule_of(key: &str) -> Option<&'static Rule> {
    RULES.iter().find(|r| matches(r.key, key))
}

/// Every numeric leaf of a TOML value as (dotted path with `[]` for array elements, value).
fn numeric_leaves(v: &toml::Value, path: &str, out: &mut Vec<(String, f64)>) {
    match v {
        toml::Value::Integer(i) => out.push((path.to_string(), *i as f64)),
        toml::Value::Float(f) => out.push((path.to_string(), *f)),
        toml::Value::Table(t) => {
            for (k, x) in t {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                numeric_leaves(x, &p, out);
            }
        }
        toml::Value::Array(a) => {
            for x in a {
                numeric_leaves(x, &format!("{path}[]"), out);
            }
        }
        _ => {}
    }
}

fn fmt(x: f64) -> String {
    if x != 0.0 && (x.abs() >= 1e5 || x.abs() < 1e-3) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// A value as the user wrote it, unless that would be dozens of digits (1e308 stays short).
fn fmt_value(x: f64) -> String {
    if x != 0.0 && (x.abs() >= 1e12 || x.abs() < 1e-9) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Checks every numeric value of a serialised config against [`RULES`]. The violation names
/// the key (the array for an element, so its line can be found).
pub fn check(doc: &toml::Value) -> Vec<Violation> {
    let mut leaves = Vec::new();
    numeric_leaves(doc, "", &mut leaves);
    let mut v = Vec::new();
    for (path, x) in leaves {
        let key = path.replace("[]", "");
        let key = key.split('.').collect::<Vec<_>>().join(".");
        let Some(rule) = rule_of(&path) else {
            v.push(Violation {
                key,
                message: "a numeric key without a validation rule (backdrive_config::ranges)".into(),
            });
            continue;
        };
        let unit = if rule.unit.is_empty() { String::new() } else { format!(" {}", rule.unit) };
        if !x.is_finite() {
            v.push(Violation {
                key,
                message: format!("{x} is not a finite number ({}..={}{unit})", fmt(rule.min), fmt(rule.max)),
            });
        } else if x < rule.min || x > rule.max {
            v.push(Violation {
                key,
                message: format!("{} is out of range ({}..={}{unit})", fmt_value(x), fmt(rule.min), fmt(rule.max)),
            });
        }
    }
    v
}

/// The README's table of validated ranges.
pub fn markdown() -> String {
    let mut s = String::from("| key | range | unit |\n|---|---|---|\n");
    for r in RULES {
        s.push_str(&format!("| `{}` | {} ..= {} | {} |\n", r.key, fmt(r.min), fmt(r.max), r.unit));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::LaunchConfig;

    /// A config with every optional numeric key set, so each one is serialised and checked.
    fn everything() -> LaunchConfig {
        let text = r#"
[pipeline]
clock = "sim"
[stages.plant]
core = 0
priority = 80
[stages.estimator]
phase_us = 250
[plant]
stiffness_nm_per_rad = 3000.0
external_profile = [{ from_s = 0.1, to_s = 0.2, start_nm = 1.0, end_nm = 2.0 }]
[controller]
torque_feedback_gain = 0.03
[swap]
swap_at_s = [0.3]
[joint_b.identify]
[hardware]
backend = "ethercat"
[hardware.ethercat]
interface = "eth0"
joint_torque = { index = 0x2001, nm_per_count = 0.01 }
sim_fault = { kind = "lost-frame", at_s = 1.0, frames = 2 }
"#;
        LaunchConfig::parse(text, "test").unwrap()
    }

    #[test]
    fn every_numeric_key_has_a_rule_and_the_defaults_pass() {
        for cfg in [LaunchConfig::default(), everything()] {
            let doc = toml::Value::try_from(&cfg).unwrap();
            assert_eq!(check(&doc), vec![]);
        }
        let mut leaves = Vec::new();
        numeric_leaves(&toml::Value::try_from(everything()).unwrap(), "", &mut leaves);
        for key in [
            "stages.plant.priority",
            "plant.external_profile[].end_nm",
            "swap.swap_at_s[]",
            "joint_b.identify.dwell_s",
            "hardware.ethercat.joint_torque.nm_per_count",
            "hardware.ethercat.sim_fault.frames",
        ] {
            assert!(leaves.iter().any(|(k, _)| k == key), "{key} is not reached: {leaves:?}");
        }
    }

    #[test]
    fn out_of_range_nan_and_unknown_numbers_are_violations() {
        let doc: toml::Value = toml::from_str(
            "[actuator]\ntau_m_max_nm = 1e6\ne_max_v = nan\n[swap]\nswap_at_s = [-1.0]\n[plant]\nnew_knob = 3\n",
        )
        .unwrap();
        let v = check(&doc);
        let find = |k: &str| v.iter().find(|x| x.key == k).unwrap_or_else(|| panic!("{k}: {v:?}")).message.clone();
        assert_eq!(find("actuator.tau_m_max_nm"), "1000000 is out of range (1e-6..=100 Nm)");
        assert!(find("actuator.e_max_v").starts_with("NaN is not a finite number"));
        assert!(find("swap.swap_at_s").contains("out of range"));
        assert!(find("plant.new_knob").contains("without a validation rule"));
        assert!(matches("stages.*.core", "stages.sensor-reader.core"));
        assert!(!matches("stages.*.core", "stages.core"));
    }

    #[test]
    fn the_readme_table_is_this_table() {
        let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md")).unwrap();
        let (begin, end) = ("<!-- ranges:begin -->\n", "<!-- ranges:end -->");
        let a = readme.find(begin).expect("README has the ranges markers") + begin.len();
        let b = readme[a..].find(end).expect("README has the end marker") + a;
        if readme[a..b] != markdown() {
            let out = std::env::temp_dir().join("backdrive-ranges.md");
            let _ = std::fs::write(&out, markdown());
            panic!("README.md's ranges table differs from RULES: paste {} between the markers", out.display());
        }
    }
}
