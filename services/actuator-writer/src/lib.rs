//! actuator-writer: the last line of defence before the motor. Writes the controller's
//! command to the amplifier (the plant's actuator register), held until the next one (ZOH).
//!
//! It accepts only fresh, valid, finite commands and clamps them to τ_m max; after
//! `max_stale_cycles` consecutive bad or missing commands it writes zero, and on shutdown it
//! writes a final zero flagged `STOPPING`, so a dead upstream process or a stop never leaves
//! the motor driven.

use backdrive_config::ActuatorConfig;
use backdrive_rt::histo::Counters;
use backdrive_rt::stage::{Stage, StageLifecycle};
use backdrive_types::{flags, Command, StageId};

pub struct ActuatorWriter {
    cfg: ActuatorConfig,
    bad_cycles: u32,
    last: Command,
}

impl ActuatorWriter {
    pub fn new(cfg: ActuatorConfig) -> Self {
        ActuatorWriter { cfg, bad_cycles: 0, last: Command::default() }
    }

    /// The command to write this cycle.
    pub fn step(&mut self, input: Option<&Command>, fresh: bool, c: &mut Counters) -> Command {
        match input {
            Some(cmd) if fresh && cmd.header.is_valid() && cmd.tau_m_nm.is_finite() && cmd.e_v.is_finite() => {
                self.bad_cycles = 0;
                let mut out = *cmd;
                if out.tau_m_nm.abs() > self.cfg.tau_m_max_nm || out.e_v.abs() > self.cfg.e_max_v {
                    out.tau_m_nm = out.tau_m_nm.clamp(-self.cfg.tau_m_max_nm, self.cfg.tau_m_max_nm);
                    out.e_v = out.e_v.clamp(-self.cfg.e_max_v, self.cfg.e_max_v);
                    out.header.flags |= flags::SATURATED;
                    c.saturations += 1;
                }
                if out.header.flags & flags::SAFE_OUTPUT != 0 {
                    c.safe_outputs += 1;
                }
                self.last = out;
                out
            }
            _ => {
                self.bad_cycles = self.bad_cycles.saturating_add(1);
                if input.is_some_and(|c| !c.header.is_valid() || !c.tau_m_nm.is_finite() || !c.e_v.is_finite()) {
                    c.faults += 1;
                }
                let mut out = self.last;
                if self.bad_cycles > self.cfg.max_stale_cycles || !self.last.header.is_valid() {
                    out.tau_m_nm = 0.0;
                    out.e_v = 0.0;
                    out.header.flags = flags::SAFE_OUTPUT | flags::VALID;
                    c.safe_outputs += 1;
                } else {
                    out.header.flags |= flags::FALLBACK;
                }
                out
            }
        }
    }
}

impl Stage for ActuatorWriter {
    type In = Command;
    type Out = Command;
    const ID: StageId = StageId::ActuatorWriter;

    fn cycle(&mut self, _k: u64, input: Option<&Command>, fresh: bool, c: &mut Counters) -> Command {
        self.step(input, fresh, c)
    }
}

impl StageLifecycle for ActuatorWriter {
    fn final_output(&mut self, _k: u64) -> Option<Command> {
        let mut out = self.last;
        out.tau_m_nm = 0.0;
        out.e_v = 0.0;
        out.header.flags = flags::VALID | flags::SAFE_OUTPUT | flags::STOPPING;
        Some(out)
    }

    fn extra_stats(&self) -> serde_json::Value {
        backdrive_report::extra_json(&backdrive_report::ActuatorWriterExtra { last_tau_m_nm: self.last.tau_m_nm })
    }
}

/// The actuator-writer process.
pub fn run(ctx: backdrive_rt::child::RunContext) -> std::convert::Infallible {
    let stage = ActuatorWriter::new(ctx.config.actuator.clone());
    backdrive_rt::stage::run(ctx, stage)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(tau: f64) -> Command {
        let mut c = Command { tau_m_nm: tau, ..Default::default() };
        c.header.flags = flags::VALID;
        c
    }

    #[test]
    fn clamps_and_passes_valid_commands() {
        let mut a = ActuatorWriter::new(ActuatorConfig::default());
        let mut c = Counters::default();
        assert_eq!(a.step(Some(&cmd(0.5)), true, &mut c).tau_m_nm, 0.5);
        assert_eq!(a.step(Some(&cmd(-3.0)), true, &mut c).tau_m_nm, -1.0);
        assert_eq!(c.saturations, 1);
    }

    #[test]
    fn nan_never_reaches_the_motor() {
        let mut a = ActuatorWriter::new(ActuatorConfig::default());
        let mut c = Counters::default();
        a.step(Some(&cmd(0.5)), true, &mut c);
        for _ in 0..10 {
            let out = a.step(Some(&cmd(f64::NAN)), true, &mut c);
            assert!(out.tau_m_nm.is_finite());
        }
        assert_eq!(a.step(Some(&cmd(f64::NAN)), true, &mut c).tau_m_nm, 0.0);
    }

    /// Joint B (paper 001) is voltage-driven: an invalid voltage command (NaN, infinite, or
    /// a sample flagged invalid or faulted) never reaches the motor. The last good voltage is
    /// held for `max_stale_cycles`, then 0 V is written; the next good command is taken again,
    /// clamped to e_max = 12 V.
    #[test]
    fn joint_b_invalid_voltage_commands_never_reach_the_motor() {
        let cfg = ActuatorConfig { max_stale_cycles: 3, e_max_v: 12.0, ..Default::default() };
        let volts = |e_v: f64, f: u32| {
            let mut c = Command { e_v, ..Default::default() };
            c.header.flags = f;
            c
        };
        let bad = [
            volts(f64::NAN, flags::VALID),
            volts(f64::INFINITY, flags::VALID),
            volts(5.0, 0),                                 // not VALID
            volts(5.0, flags::VALID | flags::FAULT_RANGE), // a fault bit
        ];
        for b in bad {
            let mut a = ActuatorWriter::new(cfg.clone());
            let mut c = Counters::default();
            assert_eq!(a.step(Some(&volts(2.0, flags::VALID)), true, &mut c).e_v, 2.0);
            for i in 1..=3 {
                let out = a.step(Some(&b), true, &mut c);
                assert_eq!(out.e_v, 2.0, "{b:?}: held for max_stale_cycles (cycle {i})");
                assert_ne!(out.header.flags & flags::FALLBACK, 0);
            }
            let out = a.step(Some(&b), true, &mut c);
            assert_eq!((out.e_v, out.tau_m_nm), (0.0, 0.0), "{b:?}: 0 V after max_stale_cycles");
            assert_ne!(out.header.flags & flags::SAFE_OUTPUT, 0);
            assert_eq!(c.faults, 4, "{b:?}: each invalid command counted");
            let out = a.step(Some(&volts(40.0, flags::VALID)), true, &mut c);
            assert_eq!(out.e_v, 12.0, "a good command again, clamped to e_max");
        }
    }

    #[test]
    fn lost_commands_hold_then_zero_and_stop_is_zero() {
        let mut a = ActuatorWriter::new(ActuatorConfig { max_stale_cycles: 2, ..Default::default() });
        let mut c = Counters::default();
        a.step(Some(&cmd(0.4)), true, &mut c);
        assert_eq!(a.step(Some(&cmd(0.4)), false, &mut c).tau_m_nm, 0.4);
        assert_eq!(a.step(None, false, &mut c).tau_m_nm, 0.4);
        let out = a.step(None, false, &mut c);
        assert_eq!(out.tau_m_nm, 0.0);
        assert_ne!(out.header.flags & flags::SAFE_OUTPUT, 0);
        let f = a.final_output(9).unwrap();
        assert_eq!(f.tau_m_nm, 0.0);
        assert_ne!(f.header.flags & flags::STOPPING, 0);
    }
}
