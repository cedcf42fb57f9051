//! The step gain of paper 000's discretised friction observer, eq. (6)–(7) by forward Euler,
//! once for the estimator (the observer itself) and the controller (its stability check's
//! model of the observer).

/// Forward-Euler stability limit on `L·Ts` (exclusive).
pub const MAX_L_TIMES_PERIOD: f64 = 2.0;

/// The step gain `g = L·dt` of the discretised paper 000 eq. (6)–(7): the per-step filter gain
/// actually used for gain `l_per_s` and step `dt_s`, `L·dt` while it is forward-Euler stable
/// (`< 2`), 1 (deadbeat) beyond, 0 for a non-positive or non-finite product.
#[inline]
pub fn step_gain(l_per_s: f64, dt_s: f64) -> f64 {
    let g = l_per_s * dt_s;
    if g.is_nan() || g <= 0.0 {
        0.0
    } else if g < MAX_L_TIMES_PERIOD {
        g
    } else {
        1.0
    }
}
