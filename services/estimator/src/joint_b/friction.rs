//! Paper 001 eq. (4) in joint B's estimator: the feed-forward kinetic friction compensator
//! (Fig. 2) and the identified kinetic friction model it uses (IV.A, Fig. 7). The relation
//! itself is [`backdrive_types::kinetic_friction`], shared with the plant and the launcher; the
//! model's fit and its TOML file are `backdrive-ident`'s ([`backdrive_ident::fit_friction`],
//! [`FrictionModelFile`]).

use super::*;
use backdrive_ident::FrictionModelFile;
use backdrive_types::kinetic_friction::kinetic_friction_voltage;

// ---------------------------------------------------------------------------------------------
// Feed-forward kinetic friction compensation (paper 001 Fig. 2, eq. 4)
// ---------------------------------------------------------------------------------------------

/// Feed-forward kinetic friction compensator, paper 001 eq. (4) used as a static no-load relation
/// (notes item 9): `ê_f = E_c·sgn(ω) + E_v·ω`, `sgn(0) = 0`, with `ω` the encoder-difference
/// velocity `(θ_M[k] − θ_M[k−1])/Ts` (rad/s, motor side). The output is clamped to `±e_max`.
#[derive(Debug, Clone, PartialEq)]
pub struct FrictionFeedForward {
    e_c_v: f64,
    e_v_vs_per_rad: f64,
    ts_s: f64,
    e_max_v: f64,
    theta_prev: f64,
    primed: bool,
    omega: f64,
}

impl FrictionFeedForward {
    /// `e_c_v ≥ 0`, `e_v_vs_per_rad ≥ 0` (finite), `ts_s > 0`, `e_max_v > 0`.
    pub fn new(e_c_v: f64, e_v_vs_per_rad: f64, ts_s: f64, e_max_v: f64) -> Result<Self, JointBError> {
        if !(e_c_v.is_finite() && e_c_v >= 0.0) {
            return Err(JointBError::Negative { name: "E_c", value: e_c_v });
        }
        if !(e_v_vs_per_rad.is_finite() && e_v_vs_per_rad >= 0.0) {
            return Err(JointBError::Negative { name: "E_v", value: e_v_vs_per_rad });
        }
        check_pos("Ts", ts_s)?;
        check_pos("e_max", e_max_v)?;
        Ok(Self { e_c_v, e_v_vs_per_rad, ts_s, e_max_v, theta_prev: 0.0, primed: false, omega: 0.0 })
    }

    /// From a fitted/parsed [`FrictionModel`].
    pub fn from_model(model: &FrictionModel, ts_s: f64, e_max_v: f64) -> Result<Self, JointBError> {
        Self::new(model.e_c_v, model.e_v_vs_per_rad, ts_s, e_max_v)
    }

    /// Joint B with the notes' FF model (E_c = 1.8295 V, E_v = 0.030374 V·s/rad, Ts = 500 µs, 12 V).
    pub fn joint_b() -> Self {
        Self {
            e_c_v: E_C_V,
            e_v_vs_per_rad: E_V_VS_PER_RAD,
            ts_s: TS_S,
            e_max_v: E_MAX_V,
            theta_prev: 0.0,
            primed: false,
            omega: 0.0,
        }
    }

    /// The static relation of paper 001 eq. (4), `clamp(E_c·sgn(ω) + E_v·ω, ±e_max)`
    /// ([`kinetic_friction_voltage`]); non-finite `ω` gives 0.
    #[inline]
    pub fn voltage(&self, omega_rad_s: f64) -> f64 {
        if !omega_rad_s.is_finite() {
            return 0.0;
        }
        clamp_sym(kinetic_friction_voltage(self.e_c_v, self.e_v_vs_per_rad, omega_rad_s), self.e_max_v)
    }

    /// One cycle: `ω = (θ_M[k] − θ_M[k−1])/Ts`, returns `ê_f[k]`. The first call after
    /// construction/[`reset`](Self::reset) only seeds the angle (`ω = 0`, output 0). A non-finite
    /// angle gives `ω = 0`, output 0 and keeps the previous angle.
    #[inline]
    pub fn update(&mut self, theta_m_rad: f64) -> f64 {
        if !theta_m_rad.is_finite() {
            self.omega = 0.0;
            return 0.0;
        }
        if !self.primed {
            self.primed = true;
            self.theta_prev = theta_m_rad;
            self.omega = 0.0;
            return 0.0;
        }
        let w = (theta_m_rad - self.theta_prev) / self.ts_s;
        self.theta_prev = theta_m_rad;
        self.omega = if w.is_finite() { w } else { 0.0 };
        self.voltage(self.omega)
    }

    /// The last encoder-difference velocity (rad/s).
    pub fn omega(&self) -> f64 {
        self.omega
    }

    /// Forget the angle history (the next `update` only seeds).
    pub fn reset(&mut self) {
        self.primed = false;
        self.omega = 0.0;
    }

    /// State `[θ_{k−1} (rad), primed (1/0), ω (rad/s)]` (estimator hot-swap).
    pub fn snapshot(&self) -> [f64; 3] {
        [self.theta_prev, if self.primed { 1.0 } else { 0.0 }, self.omega]
    }

    /// Restores a [`Self::snapshot`]; a non-finite entry unprimes (the next update seeds).
    pub fn restore(&mut self, s: &[f64; 3]) {
        if s.iter().all(|x| x.is_finite()) {
            (self.theta_prev, self.primed, self.omega) = (s[0], s[1] != 0.0, s[2]);
        } else {
            self.reset();
        }
    }

    /// `(E_c, E_v)`.
    pub fn model(&self) -> (f64, f64) {
        (self.e_c_v, self.e_v_vs_per_rad)
    }
}

// ---------------------------------------------------------------------------------------------
// Friction model (paper 001 eq. 4)
// ---------------------------------------------------------------------------------------------

/// Kinetic friction model `e_M = E_c·sgn(ω) + E_v·ω` (paper 001 eq. 4; `E_v` includes the back EMF).
#[derive(Debug, Clone, PartialEq)]
pub struct FrictionModel {
    /// Coulomb part (V).
    pub e_c_v: f64,
    /// Viscous + back-EMF part (V·s/rad).
    pub e_v_vs_per_rad: f64,
    /// Joint id (no whitespace).
    pub joint: String,
}

impl FrictionModel {
    /// Builds a model, checking the values (finite, valid id).
    pub fn new(joint: &str, e_c_v: f64, e_v_vs_per_rad: f64) -> Result<Self, JointBError> {
        check_joint_id(joint)?;
        if !(e_c_v.is_finite() && e_v_vs_per_rad.is_finite()) {
            return Err(JointBError::FrictionNotFinite { e_c_v, e_v_vs_per_rad });
        }
        Ok(Self { e_c_v, e_v_vs_per_rad, joint: joint.to_string() })
    }

    /// Joint B model of the notes (E_c = 1.8295 V, E_v = 0.030374 V·s/rad).
    pub fn joint_b(joint: &str) -> Result<Self, JointBError> {
        Self::new(joint, E_C_V, E_V_VS_PER_RAD)
    }

    /// Paper 001 eq. (4), `E_c·sgn(ω) + E_v·ω` (V), unclamped ([`kinetic_friction_voltage`]).
    #[inline]
    pub fn voltage(&self, omega_rad_s: f64) -> f64 {
        kinetic_friction_voltage(self.e_c_v, self.e_v_vs_per_rad, omega_rad_s)
    }

    /// The model of a file (checked as [`new`](Self::new) does, not for plausibility).
    pub fn from_file(file: &FrictionModelFile) -> Result<Self, JointBError> {
        Self::new(&file.joint, file.e_c_v, file.e_v_vs_per_rad)
    }

    /// The file of this model.
    pub fn to_file(&self) -> FrictionModelFile {
        FrictionModelFile::new(&self.joint, self.e_c_v, self.e_v_vs_per_rad)
    }

    /// The TOML file ([`FrictionModelFile::to_toml`]).
    pub fn to_toml(&self) -> String {
        self.to_file().to_toml()
    }

    /// Parses the TOML file for `cfg`'s joint ([`FrictionModelFile::from_toml_plausible`]:
    /// unknown, missing or mistyped keys, another version or joint, non-finite values and a part
    /// outside its plausible range of `backdrive_config::plausible` are refused naming the key,
    /// its line, the value and the bound). Paper 001 eq. (4)'s feed-forward opposes friction,
    /// which dissipates, so both parts are ≥ 0; E_c is at most half the supply
    /// (`joint_b.e_max_v`: a feed-forward that alone saturates the amplifier is no friction),
    /// and E_v at one encoder count per period likewise.
    pub fn parse(text: &str, cfg: &backdrive_config::LaunchConfig) -> Result<Self, JointBError> {
        let file = FrictionModelFile::from_toml_plausible(text, cfg).map_err(|e| JointBError::File(Box::new(e)))?;
        Self::from_file(&file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ff_sign_standstill_and_encoder_difference() {
        let mut ff = FrictionFeedForward::joint_b();
        assert_eq!(ff.voltage(0.0), 0.0);
        assert_eq!(ff.voltage(100.0), E_C_V + E_V_VS_PER_RAD * 100.0);
        assert_eq!(ff.voltage(-100.0), -(E_C_V + E_V_VS_PER_RAD * 100.0));
        assert!(ff.voltage(1e-6) > E_C_V && ff.voltage(-1e-6) < -E_C_V);
        assert_eq!(ff.voltage(1e6), E_MAX_V);
        assert_eq!(ff.voltage(-1e6), -E_MAX_V);
        assert_eq!(ff.voltage(f64::NAN), 0.0);
        // First call seeds; standstill gives 0 V (no compensation of static friction, why (b) stalls).
        assert_eq!(ff.update(5.0), 0.0);
        assert_eq!(ff.update(5.0), 0.0);
        assert_eq!(ff.omega(), 0.0);
        // One encoder count (2048/rev) per period: 6.136 rad/s forward.
        let q = 2.0 * std::f64::consts::PI / 2048.0;
        let e = ff.update(5.0 + q);
        assert!((ff.omega() - q / TS_S).abs() < 1e-9);
        assert!((e - (E_C_V + E_V_VS_PER_RAD * q / TS_S)).abs() < 1e-12);
        let e = ff.update(5.0);
        assert!((e + (E_C_V + E_V_VS_PER_RAD * q / TS_S)).abs() < 1e-12);
        assert_eq!(ff.update(f64::NAN), 0.0);
        assert!(ff.update(5.0 + q) > 0.0, "NaN must not corrupt the previous angle");
        ff.reset();
        assert_eq!(ff.update(100.0), 0.0);
        assert!(FrictionFeedForward::new(-1.0, 0.03, TS_S, E_MAX_V).is_err());
        assert!(FrictionFeedForward::new(1.0, 0.03, 0.0, E_MAX_V).is_err());
        let m = FrictionModel::joint_b("B").unwrap();
        assert_eq!(FrictionFeedForward::from_model(&m, TS_S, E_MAX_V).unwrap().model(), (E_C_V, E_V_VS_PER_RAD));
    }

    #[test]
    fn friction_file_round_trip_and_joint_refusal() {
        let m = FrictionModel::new("B", 1.8295, 0.030374).unwrap();
        let text = m.to_toml();
        assert!(text.ends_with("\nversion = 1\njoint = \"B\"\ne_c_v = 1.8295\ne_v_vs_per_rad = 0.030374\n"), "{text}");
        assert_eq!(FrictionModel::parse(&text, &cfg("B")).unwrap(), m);
        let odd = FrictionModel::new("B", 1.0 / 3.0, 1e-300).unwrap();
        assert_eq!(FrictionModel::parse(&odd.to_toml(), &cfg("B")).unwrap(), odd);
        let e = FrictionModel::parse(&text, &cfg("A")).unwrap_err().to_string();
        assert!(e.contains("'B'") && e.contains("'A'") && e.contains("`joint`"), "{e}");
        let e =
            FrictionModel::parse(&TorqueSensorCalibration::paper_001("B").unwrap().to_toml(), &cfg("B")).unwrap_err();
        assert!(e.to_string().contains("unknown field `a_nm_per_v`"), "{e}");
        assert!(FrictionModel::parse("version = 1\njoint = \"B\"\ne_c_v = 1\n", &cfg("B")).is_err());
        assert!(
            FrictionModel::parse("version = 1\njoint = \"\"\ne_c_v = 1\ne_v_vs_per_rad = 0.03\n", &cfg("")).is_err()
        );
    }

    /// The configuration of joint B (the notes: 2048 counts/rev, 500 µs, 12 V).
    fn cfg(joint: &str) -> backdrive_config::LaunchConfig {
        let mut c = backdrive_config::LaunchConfig::default();
        c.joint.id = joint.into();
        c.sensor.encoder_counts_per_rev = 2048;
        c
    }

    /// Both parts dissipate (≥ 0); issue #25 item 4: E_c = 11.5 V (near the 12 V supply),
    /// E_c = 1e300 V and E_v = 1e6 V·s/rad were accepted and are refused, naming the key, the
    /// value and the bound (E_c ≤ 6 V, E_v ≤ 6 V / 6.136 rad/s).
    #[test]
    fn a_friction_model_with_a_negative_or_implausible_part_is_refused() {
        let b = cfg("B");
        let text = |c: f64, v: f64| FrictionModel { e_c_v: c, e_v_vs_per_rad: v, joint: "B".into() }.to_toml();
        assert!(FrictionModel::parse(&text(E_C_V, E_V_VS_PER_RAD), &b).is_ok());
        assert!(FrictionModel::parse(&text(0.0, 0.0), &b).is_ok(), "no model: no feed-forward");
        let e = FrictionModel::parse(&text(-1.83, E_V_VS_PER_RAD), &b).unwrap_err().to_string();
        assert!(e.contains("e_c_v = -1.83"), "{e}");
        let e = FrictionModel::parse(&text(E_C_V, -0.03), &b).unwrap_err().to_string();
        assert!(e.contains("e_v_vs_per_rad = -0.03"), "{e}");
        let bad = text(E_C_V, E_V_VS_PER_RAD).replace("e_c_v = 1.8295", "e_c_v = inf");
        assert!(FrictionModel::parse(&bad, &b).is_err());
        for (c, v, want) in [
            (11.5, E_V_VS_PER_RAD, "e_c_v = 11.5 V is implausible: allowed 0 ..= 6 V"),
            (1e300, E_V_VS_PER_RAD, "e_c_v = 1e300 V is implausible"),
            (E_C_V, 1e6, "e_v_vs_per_rad = 1000000 V·s/rad is implausible: allowed 0 ..= 0.977"),
        ] {
            let e = FrictionModel::parse(&text(c, v), &b).unwrap_err();
            assert!(matches!(&e, JointBError::File(f) if f.line.is_some()), "{e:?}");
            assert!(e.to_string().contains(want), "{e}");
        }
    }
}
