//! Estimator generation arbitration: the controller's side of the hot-swap.
//!
//! During a make-before-break hand-over two estimator processes publish on the estimate
//! topic and iceoryx2 delivers their samples interleaved. The controller sorts them by the
//! header's generation: it computes its command only from the **active** generation, and
//! runs the **candidate** (on trial, in shadow) beside it. Each cycle k it computes the command
//! the candidate's estimate of cycle k would give, on a copy of its own state, and compares:
//!
//! - same parameters: the candidate agrees when `|u_cand − u_active| ≤ tolerance`;
//! - changed parameters (e.g. the observer gain L): when it has *settled*, i.e. the difference
//!   varies by at most `tolerance` over the window and stays within `settled_bound`.
//!
//! After `shadow_cycles` consecutive agreeing cycles it switches **at the cycle boundary**:
//! cycle k's command is the candidate's, computed from one generation only, and the candidate
//! becomes active. One decision per cycle; generations are never mixed within a cycle.
//!
//! After an unplanned loss the launcher names a restarted generation to **adopt**: its first
//! valid estimate is taken as soon as the active one has none for the cycle.
//!
//! No IPC here: [`GenerationArbiter`] is fed samples and control messages and tested alone.

use backdrive_rt::histo::Histo;
use backdrive_types::{flags, Estimate, SwapControl, SwapStatus};

/// Trial parameters (`[swap]` in `launch.toml`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArbiterParams {
    pub shadow_cycles: u32,
    pub tolerance: f64,
    pub settled_bound: f64,
}

impl ArbiterParams {
    pub fn from_config(cfg: &backdrive_config::LaunchConfig) -> Self {
        ArbiterParams {
            shadow_cycles: cfg.swap.shadow_cycles,
            tolerance: cfg.swap.tolerance_nm,
            settled_bound: cfg.swap.settled_bound_nm,
        }
    }
}

const CANDIDATE_SLOTS: usize = 4;
/// Cycles between refreshes of the p99.9 of |Δu| in the status.
const P999_REFRESH_CYCLES: u64 = 1024;
/// |Δu| is recorded in units of 1e-9 (nNm, nV) in the histogram.
const DU_SCALE: f64 = 1e9;

/// The verdict of one shadow cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trial {
    /// Compared; not (yet) enough agreeing cycles.
    Continue,
    /// Switch to the candidate in this cycle.
    Switch,
}

pub struct GenerationArbiter {
    p: ArbiterParams,
    active_gen: u32,
    active: Option<Estimate>,
    last_selected: Option<u64>,
    candidate_gen: u32,
    params_changed: bool,
    candidate: [Option<Estimate>; CANDIDATE_SLOTS],
    adopt_gen: u32,
    adopt: Option<Estimate>,
    /// A restarted generation was adopted in this cycle: the gap it ends is the loss's
    /// (`SwapStatus::last_gap_cycles`).
    adopted_now: bool,
    streak: u32,
    streak_min: f64,
    streak_max: f64,
    last_u: Option<f64>,
    switch_pending_du: bool,
    du: Histo,
    status: SwapStatus,
}

impl GenerationArbiter {
    pub fn new(p: ArbiterParams, first_generation: u32) -> Self {
        let mut status = SwapStatus::default();
        status.header.generation = first_generation;
        GenerationArbiter {
            p,
            active_gen: first_generation,
            active: None,
            last_selected: None,
            candidate_gen: 0,
            params_changed: false,
            candidate: [None; CANDIDATE_SLOTS],
            adopt_gen: 0,
            adopt: None,
            adopted_now: false,
            streak: 0,
            streak_min: 0.0,
            streak_max: 0.0,
            last_u: None,
            switch_pending_du: false,
            // queried every P999_REFRESH_CYCLES inside the cycle: coarse, so the walk is short
            du: Histo::with_precision(2),
            status,
        }
    }

    pub fn active_generation(&self) -> u32 {
        self.active_gen
    }

    pub fn status(&self) -> &SwapStatus {
        &self.status
    }

    /// Applies the launcher's newest control message.
    pub fn apply_control(&mut self, c: &SwapControl) {
        if c.header.cycle <= self.status.control_seq && self.status.control_seq != 0 {
            return;
        }
        self.status.control_seq = c.header.cycle;
        let cand = if c.candidate_generation > self.active_gen { c.candidate_generation } else { 0 };
        if cand != self.candidate_gen {
            self.candidate_gen = cand;
            self.candidate = [None; CANDIDATE_SLOTS];
            self.reset_trial();
            self.status.shadow_cycles = 0;
            self.status.disagreeing_cycles = 0;
            self.status.invalid_candidate_cycles = 0;
            self.status.unmatched_input_cycles = 0;
            self.status.max_abs_diff_nm = 0.0;
        }
        self.params_changed = c.params_changed != 0;
        let adopt = if c.adopt_generation > self.active_gen { c.adopt_generation } else { 0 };
        if adopt != self.adopt_gen {
            self.adopt_gen = adopt;
            self.adopt = None;
        }
        self.status.candidate_generation = self.candidate_gen;
    }

    fn reset_trial(&mut self) {
        self.streak = 0;
        self.status.agree_cycles = 0;
    }

    /// Takes one received estimate (any generation, any order).
    pub fn offer(&mut self, e: &Estimate) {
        let g = e.header.generation;
        let newer = |slot: &Option<Estimate>| slot.is_none_or(|s| e.header.cycle >= s.header.cycle);
        if g == self.active_gen {
            if newer(&self.active) {
                self.active = Some(*e);
            }
        } else if g != 0 && g == self.candidate_gen {
            // keep the newest few, by cycle
            let i = (e.header.cycle % CANDIDATE_SLOTS as u64) as usize;
            self.status.refused_snapshot_samples += (e.header.flags & flags::SNAPSHOT_REFUSED != 0) as u64;
            if newer(&self.candidate[i]) {
                self.candidate[i] = Some(*e);
            }
        } else if g != 0 && g == self.adopt_gen && newer(&self.adopt) {
            self.adopt = Some(*e);
        }
        // Any other generation (an old one still stopping) is ignored.
    }

    /// The active generation's input: for cycle `k` (time trigger; the newest, fresh or not),
    /// or the next unprocessed one (event trigger, `None`). Adopts a restarted generation when
    /// the active one has nothing for the cycle.
    pub fn select(&mut self, k: Option<u64>) -> Option<Estimate> {
        let has_active = match k {
            Some(k) => self.active.is_some_and(|a| a.header.cycle == k),
            None => self.active.is_some_and(|a| self.last_selected.is_none_or(|l| a.header.cycle > l)),
        };
        if !has_active && self.adopt_gen != 0 {
            if let Some(a) = self.adopt.filter(|a| a.header.is_valid() && k.is_none_or(|k| a.header.cycle == k)) {
                self.active_gen = self.adopt_gen;
                self.active = Some(a);
                self.adopt_gen = 0;
                self.adopt = None;
                self.status.adoptions += 1;
                self.adopted_now = true;
                self.status.header.generation = self.active_gen;
            }
        }
        let out = match k {
            Some(_) => self.active,
            None => self.active.filter(|a| self.last_selected.is_none_or(|l| a.header.cycle > l)),
        };
        if let Some(a) = out {
            self.last_selected = Some(a.header.cycle);
        }
        out
    }

    /// Whether a trial waits for the candidate's sample of cycle `k` (any, even one still
    /// awaiting the snapshot): the simulated clock keeps a candidate in lock-step from the
    /// announcement on (its first input is the sensor topic's history sample).
    pub fn candidate_missing(&self, k: u64) -> bool {
        self.candidate_gen != 0
            && self.candidate[(k % CANDIDATE_SLOTS as u64) as usize].is_none_or(|c| c.header.cycle != k)
    }

    /// Real time, event chain: whether the controller should wait (briefly) for the candidate's
    /// sample of cycle `k`: a trial runs, the candidate delivered cycle k − 1 (it is alive and
    /// in step, so its sample of k is due within its compute time) and has not delivered k.
    pub fn candidate_due(&self, k: u64) -> bool {
        k > 0
            && self.candidate_missing(k)
            && self.candidate[((k - 1) % CANDIDATE_SLOTS as u64) as usize].is_some_and(|c| c.header.cycle == k - 1)
    }

    /// The candidate's valid-or-not estimate of cycle `k`, once it has the active one's state.
    pub fn candidate_for(&self, k: u64) -> Option<Estimate> {
        if self.candidate_gen == 0 {
            return None;
        }
        let c = self.candidate[(k % CANDIDATE_SLOTS as u64) as usize]?;
        (c.header.cycle == k && c.header.flags & flags::AWAITING_SNAPSHOT == 0).then_some(c)
    }

    /// Whether cycle k's pair of estimates may be judged: both came from the same inputs. When
    /// either update spanned an input its estimator never processed (`flags::INPUT_GAP`: the
    /// sensor skipped it, or a stall lost it from one queue), their difference says nothing
    /// about the candidate; the cycle is neither agreement nor disagreement (as a candidate's
    /// stale estimate), and is counted in `unmatched_input_cycles`.
    pub fn same_inputs(&mut self, active: &Estimate, candidate: &Estimate) -> bool {
        let unmatched = (active.header.flags | candidate.header.flags) & flags::INPUT_GAP != 0;
        self.status.unmatched_input_cycles += unmatched as u64;
        !unmatched
    }

    /// Judges cycle k's pair: the command output from the active estimate `u_active` and
    /// from the candidate's `u_candidate` (None: the candidate's estimate was invalid).
    pub fn judge(&mut self, u_active: f64, u_candidate: Option<f64>) -> Trial {
        self.status.shadow_cycles += 1;
        let Some(u_c) = u_candidate.filter(|u| u.is_finite()) else {
            self.status.invalid_candidate_cycles += 1;
            self.reset_trial();
            return Trial::Continue;
        };
        let d = u_c - u_active;
        self.status.max_abs_diff_nm = self.status.max_abs_diff_nm.max(d.abs());
        let agrees = if self.params_changed {
            if d.abs() > self.p.settled_bound {
                false
            } else {
                let (lo, hi) = if self.streak == 0 { (d, d) } else { (self.streak_min.min(d), self.streak_max.max(d)) };
                if hi - lo > self.p.tolerance {
                    // still moving: the window starts again at this cycle
                    (self.streak_min, self.streak_max, self.streak) = (d, d, 1);
                    self.status.agree_cycles = 1;
                    return Trial::Continue;
                }
                (self.streak_min, self.streak_max) = (lo, hi);
                true
            }
        } else {
            d.abs() <= self.p.tolerance
        };
        if !agrees {
            self.status.disagreeing_cycles += 1;
            self.reset_trial();
            return Trial::Continue;
        }
        self.streak += 1;
        self.status.agree_cycles = self.streak;
        if self.streak >= self.p.shadow_cycles {
            Trial::Switch
        } else {
            Trial::Continue
        }
    }

    /// Makes the candidate active from cycle `k` on (its estimate `e` gave cycle k's command).
    pub fn switch(&mut self, k: u64, e: &Estimate) {
        let s = &mut self.status;
        s.switches += 1;
        s.switch_cycle = k;
        s.switch_from = self.active_gen;
        s.switch_to = self.candidate_gen;
        s.switch_shadow_cycles = s.shadow_cycles;
        self.active_gen = self.candidate_gen;
        self.active = Some(*e);
        self.candidate_gen = 0;
        self.candidate = [None; CANDIDATE_SLOTS];
        s.candidate_generation = 0;
        s.header.generation = self.active_gen;
        self.reset_trial();
        self.switch_pending_du = true;
    }

    /// End of cycle k: `fresh` = its command came from a fresh active estimate; `u` = the
    /// command output sent (None when it was a fallback or safe output).
    pub fn end_cycle(&mut self, k: u64, fresh: bool, u: Option<f64>) {
        let s = &mut self.status;
        s.header.cycle = k;
        if fresh {
            // Only the gap an adoption ends is the loss's: a later short gap (a host stall)
            // must not overwrite it before the launcher reads it for the restart's record.
            if std::mem::take(&mut self.adopted_now) {
                s.last_gap_cycles = s.current_gap_cycles;
            }
            s.current_gap_cycles = 0;
        } else {
            s.cycles_without_fresh_estimate += 1;
            s.current_gap_cycles += 1;
        }
        if let (Some(u), Some(prev)) = (u, self.last_u) {
            let du = (u - prev).abs();
            if self.switch_pending_du {
                s.switch_abs_dtau_nm = du;
            } else if du.is_finite() {
                self.du.record((du * DU_SCALE) as u64);
            }
        }
        self.switch_pending_du = false;
        self.last_u = u;
        if k % P999_REFRESH_CYCLES == 0 && !self.du.is_empty() {
            s.p999_abs_dtau_nm = self.du.inner().value_at_quantile(0.999) as f64 / DU_SCALE;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Arbitrated, ControllerStage, PaperController};
    use backdrive_config::{LaunchConfig, Reference};
    use backdrive_rt::histo::Counters;

    const P: ArbiterParams = ArbiterParams { shadow_cycles: 5, tolerance: 1e-3, settled_bound: 1e-2 };

    fn est(gen: u32, k: u64, theta: f64) -> Estimate {
        let mut e = Estimate { theta_m_rad: theta, ..Default::default() };
        e.header.cycle = k;
        e.header.generation = gen;
        e.header.flags = flags::VALID;
        e
    }

    fn control(seq: u64, cand: u32, changed: bool, adopt: u32) -> SwapControl {
        let mut c = SwapControl {
            candidate_generation: cand,
            params_changed: changed as u32,
            adopt_generation: adopt,
            ..Default::default()
        };
        c.header.cycle = seq;
        c
    }

    fn controller() -> Arbitrated<ControllerStage<PaperController>> {
        let mut cfg = LaunchConfig::default();
        cfg.controller.reference = Reference::Constant { value_rad: 1.0 };
        let p = crate::params_from_config(&cfg).unwrap();
        Arbitrated::new(ControllerStage::new(PaperController::new(p), &cfg.controller, 5e-4), P)
    }

    /// Both publishers' samples arrive interleaved; only the active generation's are used.
    #[test]
    fn interleaved_generations_are_sorted_by_generation() {
        let mut a = GenerationArbiter::new(P, 1);
        a.offer(&est(1, 7, 0.1));
        a.offer(&est(2, 8, 9.0)); // a newer cycle, but not the active generation
        a.offer(&est(1, 8, 0.2));
        a.offer(&est(2, 9, 9.0));
        let s = a.select(Some(8)).unwrap();
        assert_eq!((s.header.generation, s.header.cycle, s.theta_m_rad), (1, 8, 0.2));
        // no trial announced: the other generation is not even a candidate
        assert!(a.candidate_for(8).is_none());
    }

    /// A candidate that refused the snapshot is counted (the launcher rolls back on it), is
    /// never offered for comparison and never becomes active.
    #[test]
    fn a_candidate_that_refused_the_snapshot_is_counted_and_never_compared() {
        let mut a = GenerationArbiter::new(P, 1);
        a.apply_control(&control(1, 2, false, 0));
        for k in 0..10 {
            a.offer(&est(1, k, 0.1));
            let mut c = est(2, k, 0.1);
            c.header.flags = flags::AWAITING_SNAPSHOT | flags::STALE_INPUT | flags::SNAPSHOT_REFUSED;
            a.offer(&c);
            assert!(a.candidate_for(k).is_none());
            assert_eq!(a.select(Some(k)).unwrap().header.generation, 1);
        }
        assert_eq!(a.status().refused_snapshot_samples, 10);
        // another generation's (or the active one's) flag is not the candidate's refusal
        let mut other = est(3, 10, 0.1);
        other.header.flags |= flags::SNAPSHOT_REFUSED;
        a.offer(&other);
        assert_eq!(a.status().refused_snapshot_samples, 10);
    }

    #[test]
    fn an_agreeing_candidate_takes_over_at_a_cycle_boundary_after_the_shadow_window() {
        let mut ctl = controller();
        ctl.arbiter.apply_control(&control(1, 2, false, 0));
        let mut c = Counters::default();
        let mut switched_at = None;
        for k in 0..20u64 {
            ctl.arbiter.offer(&est(1, k, 0.5));
            if k >= 3 {
                ctl.arbiter.offer(&est(2, k, 0.5)); // shadow from cycle 3
            }
            let input = ctl.arbiter.select(Some(k));
            let cmd = ctl.step(k, input.as_ref(), true, &mut c);
            assert_eq!(
                cmd.header.generation,
                if switched_at.is_some() || cmd.header.flags & flags::SWITCHED != 0 { 2 } else { 1 }
            );
            if cmd.header.flags & flags::SWITCHED != 0 {
                switched_at = Some(k);
            }
        }
        // shadow cycles 3, 4, 5, 6, 7 agree: the switch is cycle 7's command
        assert_eq!(switched_at, Some(7));
        let s = ctl.arbiter.status();
        assert_eq!((s.switches, s.switch_cycle, s.switch_from, s.switch_to, s.switch_shadow_cycles), (1, 7, 1, 2, 5));
        assert_eq!(s.switch_abs_dtau_nm, 0.0, "identical estimates: no step");
        assert_eq!(s.cycles_without_fresh_estimate, 0);
        assert_eq!(ctl.arbiter.active_generation(), 2);
        // generation 1 is now ignored even if it keeps publishing
        ctl.arbiter.offer(&est(1, 20, 5.0));
        assert!(ctl.arbiter.select(Some(20)).is_none_or(|e| e.header.generation == 2));
    }

    #[test]
    fn a_disagreeing_or_nan_candidate_never_takes_over() {
        for bad_theta in [0.6, f64::NAN] {
            let mut ctl = controller();
            ctl.arbiter.apply_control(&control(1, 2, false, 0));
            let mut c = Counters::default();
            for k in 0..50u64 {
                ctl.arbiter.offer(&est(1, k, 0.5));
                ctl.arbiter.offer(&est(2, k, bad_theta));
                let input = ctl.arbiter.select(Some(k));
                let cmd = ctl.step(k, input.as_ref(), true, &mut c);
                assert_eq!(cmd.header.generation, 1);
                assert!(cmd.tau_m_nm.is_finite());
            }
            let s = ctl.arbiter.status();
            assert_eq!(s.switches, 0);
            assert_eq!(s.shadow_cycles, 50);
            if bad_theta.is_nan() {
                assert_eq!(s.invalid_candidate_cycles, 50);
            } else {
                assert_eq!(s.disagreeing_cycles, 50);
                assert!(s.max_abs_diff_nm > 1e-3);
            }
        }
    }

    /// One shadow trial of 40 cycles in which, on every other cycle, one of the two estimators
    /// (alternately the active and the candidate) skipped an input: its estimate carries
    /// `INPUT_GAP` and a value off by 0.3 rad. `candidate_theta` is the candidate's value
    /// otherwise (the active's is 0.5). Returns the cycle of the switch, if any.
    fn trial_with_skips(candidate_theta: f64, params_changed: bool) -> (Option<u64>, SwapStatus) {
        let mut ctl = controller();
        ctl.arbiter.apply_control(&control(1, 2, params_changed, 0));
        let mut c = Counters::default();
        for k in 0..40u64 {
            let (mut a, mut b) = (est(1, k, 0.5), est(2, k, candidate_theta));
            let skipped = match k % 4 {
                1 => Some(&mut a),
                3 => Some(&mut b),
                _ => None,
            };
            if let Some(e) = skipped {
                e.theta_m_rad += 0.3;
                e.header.flags |= flags::INPUT_GAP;
            }
            ctl.arbiter.offer(&a);
            ctl.arbiter.offer(&b);
            let input = ctl.arbiter.select(Some(k));
            let cmd = ctl.step(k, input.as_ref(), true, &mut c);
            if cmd.header.flags & flags::SWITCHED != 0 {
                return (Some(k), *ctl.arbiter.status());
            }
        }
        (None, *ctl.arbiter.status())
    }

    /// Cycles where one estimator skipped inputs are neither agreement nor disagreement: an
    /// agreeing candidate switches after `shadow_cycles` judged cycles (here 0, 2, 4, 6, 8),
    /// with no disagreement counted; a candidate that truly disagrees is still counted on every
    /// judged cycle, past the launcher's rollback threshold (`disagreeing_cycles ≥
    /// shadow_cycles`), and never takes over.
    #[test]
    fn cycles_where_one_estimator_skipped_inputs_are_not_judged() {
        let (switch, s) = trial_with_skips(0.5, false);
        assert_eq!(switch, Some(8), "{s:?}");
        assert_eq!((s.disagreeing_cycles, s.unmatched_input_cycles), (0, 4), "cycles 1, 3, 5, 7: {s:?}");
        assert_eq!(s.switch_shadow_cycles, 5);

        let (switch, s) = trial_with_skips(0.6, false);
        assert_eq!(switch, None);
        assert_eq!(s.shadow_cycles, 20, "the 20 cycles both estimators processed the same inputs");
        assert_eq!(s.unmatched_input_cycles, 20);
        assert_eq!(s.disagreeing_cycles, 20);
        assert!(s.disagreeing_cycles >= P.shadow_cycles as u64, "the launcher rolls this one back");

        // changed parameters: a settled difference (here constant) switches despite the jumps
        let (switch, s) = trial_with_skips(0.5 + 2e-3, true);
        assert_eq!(switch, Some(8), "{s:?}");
    }

    #[test]
    fn changed_parameters_switch_once_the_difference_has_settled() {
        let mut a = GenerationArbiter::new(P, 1);
        a.apply_control(&control(1, 2, true, 0));
        // the difference moves by 2e-3 per cycle (not settled), then stays at 4e-3
        let mut verdicts = Vec::new();
        for d in [0.0, 2e-3, 4e-3, 4e-3, 4e-3, 4e-3, 4e-3, 4e-3] {
            verdicts.push(a.judge(0.1, Some(0.1 + d)));
        }
        assert_eq!(verdicts[6], Trial::Switch, "{verdicts:?}");
        assert!(verdicts[..6].iter().all(|v| *v == Trial::Continue));
        // beyond the settled bound it never switches
        let mut a = GenerationArbiter::new(P, 1);
        a.apply_control(&control(1, 2, true, 0));
        assert!((0..50).all(|_| a.judge(0.1, Some(0.2)) == Trial::Continue));
    }

    #[test]
    fn an_aborted_trial_forgets_the_candidate() {
        let mut a = GenerationArbiter::new(P, 1);
        a.apply_control(&control(1, 2, false, 0));
        a.offer(&est(2, 3, 0.0));
        assert!(a.candidate_for(3).is_some());
        a.apply_control(&control(2, 0, false, 0));
        assert!(a.candidate_for(3).is_none());
        assert_eq!(a.status().candidate_generation, 0);
        // a stale control message (older sequence) is ignored
        a.apply_control(&control(1, 2, false, 0));
        assert_eq!(a.status().candidate_generation, 0);
    }

    /// Unplanned loss: the active generation goes silent; the controller holds, then goes safe,
    /// counts the gap, and adopts the restarted generation at its first valid estimate.
    #[test]
    fn after_a_loss_it_falls_back_then_adopts_the_restarted_generation() {
        let mut ctl = controller();
        let mut c = Counters::default();
        let mut flags_seen = Vec::new();
        for k in 0..40u64 {
            if k < 10 {
                ctl.arbiter.offer(&est(1, k, 0.5));
            }
            if k == 20 {
                ctl.arbiter.apply_control(&control(1, 0, false, 3));
            }
            if k >= 25 {
                ctl.arbiter.offer(&est(3, k, 0.5));
            }
            let input = ctl.arbiter.select(Some(k));
            let fresh = input.is_some_and(|e| e.header.cycle == k);
            let cmd = ctl.step(k, input.as_ref(), fresh, &mut c);
            flags_seen.push((cmd.header.flags, cmd.header.generation, cmd.tau_m_nm));
        }
        // cycles 10–12: hold (FALLBACK, the last command), 13–24: safe zero
        for k in 10..13 {
            assert_ne!(flags_seen[k].0 & flags::FALLBACK, 0, "cycle {k}");
            assert_eq!(flags_seen[k].2, flags_seen[9].2);
        }
        for k in 13..25 {
            assert_ne!(flags_seen[k].0 & flags::SAFE_OUTPUT, 0, "cycle {k}");
            assert_eq!(flags_seen[k].2, 0.0);
        }
        for k in 25..40 {
            assert_eq!(flags_seen[k].1, 3, "cycle {k}: the restarted generation");
            assert_eq!(flags_seen[k].0 & (flags::SAFE_OUTPUT | flags::FALLBACK), 0);
        }
        let s = ctl.arbiter.status();
        assert_eq!(s.adoptions, 1);
        assert_eq!(s.last_gap_cycles, 15);
        assert_eq!(s.cycles_without_fresh_estimate, 15);
        // A later 2-cycle gap of the adopted generation (a host stall) is counted but does
        // not overwrite the loss's gap before the launcher reads it.
        for k in 40..50u64 {
            if !(44..46).contains(&k) {
                ctl.arbiter.offer(&est(3, k, 0.5));
            }
            let input = ctl.arbiter.select(Some(k));
            let fresh = input.is_some_and(|e| e.header.cycle == k);
            ctl.step(k, input.as_ref(), fresh, &mut c);
        }
        let s = ctl.arbiter.status();
        assert_eq!((s.last_gap_cycles, s.current_gap_cycles, s.cycles_without_fresh_estimate), (15, 0, 17));
    }
}
