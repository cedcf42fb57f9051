//! One table of the coefficients of every model and calibration file a configuration names
//! (`estimator.offset_map`, `joint_b.torque_calibration`, `joint_b.friction_model`), in the
//! spirit of [`crate::ranges`]: each coefficient gets a closed plausible range, checked by
//! every loader of the file (`backdrive-ident`'s `from_toml_plausible`, which the estimator
//! calls at start-up and the launcher before a launch). A finite value can still be no joint's;
//! such a file is refused (exit 2), the error naming the file, the key, the value and the bound.
//!
//! A bound is a number or a multiple of the configuration's own values (the supply voltage,
//! the sensor's range), so that it follows the joint the configuration describes. Each bound is
//! derived from the papers and the joint's physics, stated in [`FileRule::why`]:
//!
//! * **Torque-sensor calibration** (paper 001 eq. (11), `τ = a·e_meas + b`): the slope is
//!   positive and within a factor of 2 of the paper's 6.53 Nm/V, the offset within 10× the
//!   paper's 0.20 Nm.
//! * **Friction model** (paper 001 eq. (4), `e_M = E_c·sgn(ω) + E_v·ω`): both parts dissipate
//!   (≥ 0); the Coulomb voltage `E_c` at most half the supply `joint_b.e_max_v` (a feed-forward
//!   that alone takes the whole supply saturates the amplifier and leaves the servo nothing;
//!   the notes' motor needs 1.83 V of 12 V), and the viscous + back-EMF part `E_v` times the
//!   smallest speed the feed-forward sees, one encoder count per period
//!   (`ω_q = 2π/(sensor.encoder_counts_per_rev·Ts)`, 6.14 rad/s for joint B), at most half the
//!   supply too: one count of quantisation must not switch half the supply onto the motor.
//! * **Torque-offset map** (paper 000 II.E, Exp. 2): each offset within 10 % of the Torque
//!   Encoder's range `sensor.max_abs_tau_t_nm`, each joint angle within the link angle the
//!   sensor-reader accepts (`sensor.max_abs_theta_m_rad / joint.gear_ratio`).

use crate::LaunchConfig;

/// One end of a plausible range: a number, or `factor ×` a value of the configuration.
#[derive(Debug, Clone, Copy)]
pub enum Limit {
    Value(f64),
    /// `factor × value(cfg)`; `of` names the value (`joint_b.e_max_v`) for messages and the
    /// README.
    Of {
        factor: f64,
        of: &'static str,
        value: fn(&LaunchConfig) -> f64,
    },
}

impl Limit {
    /// The limit for the configuration `cfg`.
    pub fn resolve(&self, cfg: &LaunchConfig) -> f64 {
        match *self {
            Limit::Value(x) => x,
            Limit::Of { factor, value, .. } => factor * value(cfg),
        }
    }

    fn text(&self) -> String {
        match *self {
            Limit::Value(x) => fmt(x),
            Limit::Of { factor, of, .. } if factor == 1.0 => of.to_string(),
            Limit::Of { factor, of, .. } if factor == -1.0 => format!("-{of}"),
            Limit::Of { factor, of, .. } => format!("{} × {of}", fmt(factor)),
        }
    }
}

/// The plausible range of one coefficient of one file kind.
#[derive(Debug, Clone, Copy)]
pub struct FileRule {
    /// The `launch.toml` key that names the file (`joint_b.friction_model`).
    pub file_key: &'static str,
    /// The coefficient's key in the file; `points[].offset_nm` for an element of an array.
    pub key: &'static str,
    pub min: Limit,
    pub max: Limit,
    pub unit: &'static str,
    /// Why this range, from the papers and the joint's physics.
    pub why: &'static str,
}

fn e_max_v(c: &LaunchConfig) -> f64 {
    c.joint_b.e_max_v
}

/// `e_max / ω_q` (V·s/rad), `ω_q = 2π/(counts·Ts)`: one encoder count per period.
fn e_max_per_count_speed(c: &LaunchConfig) -> f64 {
    let omega_q = std::f64::consts::TAU / (c.sensor.encoder_counts_per_rev.max(1) as f64 * c.period_ns() as f64 * 1e-9);
    c.joint_b.e_max_v / omega_q
}

fn max_abs_tau_t_nm(c: &LaunchConfig) -> f64 {
    c.sensor.max_abs_tau_t_nm
}

fn max_abs_theta_l_rad(c: &LaunchConfig) -> f64 {
    c.sensor.max_abs_theta_m_rad / c.joint.gear_ratio
}

const fn rule(
    file_key: &'static str,
    key: &'static str,
    min: Limit,
    max: Limit,
    unit: &'static str,
    why: &'static str,
) -> FileRule {
    FileRule { file_key, key, min, max, unit, why }
}

/// Paper 001 eq. (11)'s slope (Nm/V) and offset (Nm).
const EQ11_A_NM_PER_V: f64 = 6.53;
const EQ11_B_NM: f64 = 0.20;

/// Every coefficient of every model and calibration file, its plausible range and why.
pub const FILE_RULES: &[FileRule] = &[
    rule(
        "joint_b.torque_calibration",
        "a_nm_per_v",
        Limit::Value(EQ11_A_NM_PER_V / 2.0),
        Limit::Value(EQ11_A_NM_PER_V * 2.0),
        "Nm/V",
        "positive, as paper 001 eq. (11)'s 6.53 Nm/V (the sensor reports the load torque as a positive \
         voltage: a flipped sign turns the disturbance observer's compensation into positive feedback), \
         and within 2× of it (the paper's sensor and amplifier; the ±5 V ADC then spans ±16…65 Nm around \
         joint B's 10.5 Nm peak)",
    ),
    rule(
        "joint_b.torque_calibration",
        "b_nm",
        Limit::Value(-10.0 * EQ11_B_NM),
        Limit::Value(10.0 * EQ11_B_NM),
        "Nm",
        "10× paper 001 eq. (11)'s 0.20 Nm offset, about the arm's 2.08 Nm backdrive torque",
    ),
    rule(
        "joint_b.friction_model",
        "e_c_v",
        Limit::Value(0.0),
        Limit::Of { factor: 0.5, of: "joint_b.e_max_v", value: e_max_v },
        "V",
        "paper 001 eq. (4)'s Coulomb part dissipates (≥ 0); the feed-forward of it alone must leave the \
         servo at least half the supply (at E_c = e_max the amplifier saturates on friction alone and the \
         motor cannot be moved): the notes' motor needs 1.83 V of 12 V",
    ),
    rule(
        "joint_b.friction_model",
        "e_v_vs_per_rad",
        Limit::Value(0.0),
        Limit::Of { factor: 0.5, of: "joint_b.e_max_v / ω_q", value: e_max_per_count_speed },
        "V·s/rad",
        "paper 001 eq. (4)'s viscous + back-EMF part dissipates (≥ 0); times the smallest speed the \
         feed-forward sees, one encoder count per period (ω_q = 2π/(sensor.encoder_counts_per_rev·Ts), \
         6.14 rad/s for joint B), at most half the supply: one count of quantisation must not switch half \
         the supply onto the motor (the notes' 0.0304 V·s/rad gives 0.19 V)",
    ),
    rule(
        "estimator.offset_map",
        "points[].theta_l_rad",
        Limit::Of { factor: -1.0, of: "sensor.max_abs_theta_m_rad / joint.gear_ratio", value: max_abs_theta_l_rad },
        Limit::Of { factor: 1.0, of: "sensor.max_abs_theta_m_rad / joint.gear_ratio", value: max_abs_theta_l_rad },
        "rad",
        "a calibration point is a link angle the joint reached: within the motor angle the sensor-reader \
         accepts, over the gear ratio",
    ),
    rule(
        "estimator.offset_map",
        "points[].offset_nm",
        Limit::Of { factor: -0.1, of: "sensor.max_abs_tau_t_nm", value: max_abs_tau_t_nm },
        Limit::Of { factor: 0.1, of: "sensor.max_abs_tau_t_nm", value: max_abs_tau_t_nm },
        "Nm",
        "10 % of the Torque Encoder's range (20 Nm of 200 Nm), ten times the ±2 Nm joint-angle offset paper \
         000 II.E (Exp. 2) measured: a larger entry is a broken calibration, and subtracting it would \
         saturate the motor through the torque loop",
    ),
];

/// The rule of coefficient `key` of the file named by `file_key`.
pub fn rule_of(file_key: &str, key: &str) -> Option<&'static FileRule> {
    FILE_RULES.iter().find(|r| r.file_key == file_key && r.key == key)
}

/// A [`FileRule`] resolved for one configuration.
#[derive(Debug, Clone, Copy)]
pub struct Bound {
    pub min: f64,
    pub max: f64,
    pub rule: &'static FileRule,
}

/// The bound of coefficient `key` of the file named by `file_key` for `cfg`; `None` if the
/// table has no rule (a test keeps every coefficient of every file covered).
pub fn bound(cfg: &LaunchConfig, file_key: &str, key: &str) -> Option<Bound> {
    rule_of(file_key, key).map(|rule| Bound { min: rule.min.resolve(cfg), max: rule.max.resolve(cfg), rule })
}

impl Bound {
    /// `Ok` if `value` is finite and within `min ..= max`.
    pub fn check(&self, value: f64) -> Result<(), Implausible> {
        if value.is_finite() && (self.min..=self.max).contains(&value) {
            return Ok(());
        }
        let r = self.rule;
        let name = r.key.rsplit('.').next().unwrap_or(r.key);
        let range = if self.min == -self.max && self.max > 0.0 {
            format!("±{} {}", fmt(self.max), r.unit)
        } else {
            format!("{} ..= {} {}", fmt(self.min), fmt(self.max), r.unit)
        };
        let exact = !(matches!(r.min, Limit::Value(_)) && matches!(r.max, Limit::Value(_)));
        let bound = if exact { format!("{range} = {} ..= {}", r.min.text(), r.max.text()) } else { range };
        Err(Implausible { name, value, unit: r.unit, bound, why: r.why })
    }
}

/// A coefficient outside its plausible range ([`Bound::check`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Implausible {
    /// The coefficient (`e_c_v`, `offset_nm`).
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
    /// The range, with the configuration values it comes from.
    pub bound: String,
    pub why: &'static str,
}

impl std::fmt::Display for Implausible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.value;
        // 1e300, not 300 digits
        let value = if v.is_finite() && v != 0.0 && (v.abs() >= 1e7 || v.abs() < 1e-4) {
            format!("{v:e}")
        } else {
            format!("{v}")
        };
        write!(f, "{} = {value} {} is implausible: allowed {} ({})", self.name, self.unit, self.bound, self.why)
    }
}

impl std::error::Error for Implausible {}

fn fmt(x: f64) -> String {
    if x != 0.0 && (x.abs() >= 1e5 || x.abs() < 1e-3) {
        format!("{x:e}")
    } else {
        format!("{}", (x * 1e6).round() / 1e6)
    }
}

/// The README's table of the files' plausible ranges.
pub fn markdown() -> String {
    let mut s = String::from("| file (key) | coefficient | plausible range | unit | why |\n|---|---|---|---|---|\n");
    for r in FILE_RULES {
        s.push_str(&format!(
            "| `{}` | `{}` | {} ..= {} | {} | {} |\n",
            r.file_key,
            r.key,
            r.min.text(),
            r.max.text(),
            r.unit,
            r.why
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joint_b() -> LaunchConfig {
        let mut c = LaunchConfig::default();
        c.sensor.encoder_counts_per_rev = 2048;
        c.joint_b.e_max_v = 12.0;
        c
    }

    /// The notes' joint B values pass; issue #25 item 4's E_c = 11.5 V (near the 12 V supply),
    /// E_c = 1e300 V and E_v = 1e6 V·s/rad do not, each naming the value and the bound.
    #[test]
    fn the_notes_values_pass_and_the_issue_values_do_not() {
        let c = joint_b();
        let b = |key| bound(&c, "joint_b.friction_model", key).unwrap();
        assert!(b("e_c_v").check(1.8295).is_ok() && b("e_v_vs_per_rad").check(0.030374).is_ok());
        assert!(b("e_c_v").check(0.0).is_ok() && b("e_v_vs_per_rad").check(0.0).is_ok(), "a zero model is none");
        // E_c ≤ 12/2 = 6 V; E_v ≤ 6 V / (2π/(2048·500 µs) = 6.136 rad/s) = 0.9778 V·s/rad.
        assert_eq!(b("e_c_v").max, 6.0);
        assert!((b("e_v_vs_per_rad").max - 6.0 / (std::f64::consts::TAU / (2048.0 * 500e-6))).abs() < 1e-12);
        for (key, v) in
            [("e_c_v", 11.5), ("e_c_v", 1e300), ("e_v_vs_per_rad", 1e6), ("e_c_v", -0.1), ("e_c_v", f64::NAN)]
        {
            let e = b(key).check(v).unwrap_err();
            assert_eq!((e.name, e.value.to_bits()), (key, v.to_bits()), "{e}");
        }
        let e = b("e_c_v").check(11.5).unwrap_err().to_string();
        assert!(e.starts_with("e_c_v = 11.5 V is implausible: allowed 0 ..= 6 V = 0 ..= 0.5 × joint_b.e_max_v"), "{e}");
        let cal = |key| bound(&c, "joint_b.torque_calibration", key).unwrap();
        assert!(cal("a_nm_per_v").check(6.53).is_ok() && cal("b_nm").check(0.2).is_ok());
        let e = cal("a_nm_per_v").check(-6.53).unwrap_err().to_string();
        assert!(
            e.contains("a_nm_per_v = -6.53") && e.contains("3.265 ..= 13.06 Nm/V") && e.contains("positive"),
            "{e}"
        );
        // the map: 10 % of 200 Nm, and 1e4 rad / 100 = 100 rad
        let d = LaunchConfig::default();
        let off = bound(&d, "estimator.offset_map", "points[].offset_nm").unwrap();
        assert_eq!((off.min, off.max), (-20.0, 20.0));
        assert!(off.check(1e6).unwrap_err().to_string().contains("±20 Nm"));
        let th = bound(&d, "estimator.offset_map", "points[].theta_l_rad").unwrap();
        assert_eq!((th.min, th.max), (-100.0, 100.0));
    }

    #[test]
    fn the_readme_table_is_this_table() {
        let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md")).unwrap();
        let (begin, end) = ("<!-- plausible:begin -->\n", "<!-- plausible:end -->");
        let a = readme.find(begin).expect("README has the plausible markers") + begin.len();
        let b = readme[a..].find(end).expect("README has the end marker") + a;
        if readme[a..b] != markdown() {
            let out = std::env::temp_dir().join("backdrive-plausible.md");
            let _ = std::fs::write(&out, markdown());
            panic!("README.md's plausible table differs from FILE_RULES: paste {} between the markers", out.display());
        }
    }
}
