//! Float (de)serialisation helpers shared by the report and the trace.

use serde::{Deserialize, Deserializer, Serializer};
use std::fmt::Write as _;

/// JSON has no NaN or infinity: `serde_json` writes a non-finite `f64` as `null` (as the
/// report always did). Read back, `null` is NaN, so a report with a non-finite figure (an
/// estimator producing NaN on trial) still parses.
pub fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A key that must be present but may be `null`.
pub fn nullable<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    Option::<T>::deserialize(d)
}

/// Room for any `f64` in `{}` Display: at most 17 significant digits around up to 324
/// leading zeros (5e-324 is "0.000…005"), a sign and a point.
const DISPLAY_MAX: usize = 352;

/// A fixed buffer on the stack that `write!` fills (no heap).
struct StackStr {
    buf: [u8; DISPLAY_MAX],
    len: usize,
}

impl std::fmt::Write for StackStr {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        let end = self.len + s.len();
        if end > self.buf.len() {
            return Err(std::fmt::Error);
        }
        self.buf[self.len..end].copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

/// Writes an `f64` as Rust's `{}` Display: the shortest string that round-trips, never in
/// exponent notation (`0`, `0.5`, `-1.25`, `0.000001`, `NaN`, `inf`), as `trace.csv` always
/// had it. (The csv crate's own float format is `ryu`'s: `0.0`, `1e-6`.) Formatted on the
/// stack: a row costs no allocation.
pub fn display<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    let mut b = StackStr { buf: [0; DISPLAY_MAX], len: 0 };
    if write!(b, "{x}").is_err() {
        return s.collect_str(x); // cannot happen (DISPLAY_MAX bounds every f64)
    }
    // SAFETY-free: only whole `&str`s were copied in.
    s.serialize_str(std::str::from_utf8(&b.buf[..b.len]).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_f64_fits_the_display_buffer() {
        for x in [f64::MIN_POSITIVE, -f64::MIN_POSITIVE, 5e-324, -5e-324, f64::MAX, f64::MIN, -1.2345678901234567e-300]
        {
            let s = format!("{x}");
            assert!(s.len() <= DISPLAY_MAX, "{} chars", s.len());
        }
    }
}
