//! Float (de)serialisation helpers shared by the report and the trace.

use serde::{Deserialize, Deserializer, Serializer};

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
pub const DISPLAY_MAX: usize = 352;

/// Writes `x` into `out` exactly as Rust's `{}` Display writes it (the shortest digits that
/// round-trip, never in exponent notation: `0`, `-0`, `0.5`, `-1.25`, `0.000001`,
/// `100000000000000000000`, `NaN`, `inf`), and returns the length; None if `out` is too
/// short ([`DISPLAY_MAX`] bytes hold every `f64`).
///
/// About three times faster than `write!(…, "{x}")`: the shortest digits come from `ryu`
/// (the shortest round-trip digits, as Display's Grisu/Dragon find them), and only the
/// notation is rewritten, on the stack. The two differ only where two shortest candidates are
/// equally close (Display rounds such a tie up, ryu to even: 2127524128142182.25 is `…182.3`
/// against `…182.2`), or where a rounding boundary is itself a short decimal. Both need an
/// exact binary value of at most ~18 significant decimal digits, which [`may_tie`] detects
/// from the bits; those values go through Display itself. The trace and the
/// inputs of every run go through it, so a faster trace is a faster in-process runner.
pub fn write_display(x: f64, out: &mut [u8]) -> Option<usize> {
    if !x.is_finite() {
        let s: &[u8] = if x.is_nan() {
            b"NaN"
        } else if x > 0.0 {
            b"inf"
        } else {
            b"-inf"
        };
        out.get_mut(..s.len())?.copy_from_slice(s);
        return Some(s.len());
    }
    if may_tie(x) {
        return write_std(x, out);
    }
    let mut rb = ryu::Buffer::new();
    let r = rb.format_finite(x).as_bytes();
    // Between 1e-5 and 1e16 ryu writes plain decimals, Display's notation except for the ".0"
    // of an integer.
    if !r.contains(&b'e') {
        let r = r.strip_suffix(b".0").unwrap_or(r);
        out.get_mut(..r.len())?.copy_from_slice(r);
        return Some(r.len());
    }
    // ryu: [-]I[.F][e[-]E]; the digits I F with the point after |I| + E of them.
    let (neg, r) = match r.split_first() {
        Some((b'-', rest)) => (true, rest),
        _ => (false, r),
    };
    let (mant, exp) = match r.iter().position(|&c| c == b'e') {
        Some(i) => (&r[..i], parse_exp(&r[i + 1..])),
        None => (r, 0),
    };
    let mut digits = [0u8; 24];
    let (mut n, mut point) = (0usize, 0i32);
    for &c in mant {
        if c == b'.' {
            point = n as i32;
        } else {
            digits[n] = c;
            n += 1;
        }
    }
    if !mant.contains(&b'.') {
        point = n as i32;
    }
    point += exp;
    // Leading zeros move the point, trailing zeros are dropped.
    let lead = digits[..n].iter().take_while(|&&c| c == b'0').count();
    let (digits, point) = (&digits[lead..n], point - lead as i32);
    let trail = digits.iter().rev().take_while(|&&c| c == b'0').count();
    let digits = &digits[..digits.len() - trail];
    let n = digits.len();
    let need = neg as usize
        + match point {
            _ if n == 0 => 1,
            p if p <= 0 => 2 + (-p) as usize + n,
            p if p as usize >= n => p as usize,
            _ => n + 1,
        };
    if need > out.len() {
        return None;
    }
    let mut len = 0;
    let mut put = |out: &mut [u8], b: &[u8]| {
        out[len..len + b.len()].copy_from_slice(b);
        len += b.len();
    };
    if neg {
        put(out, b"-");
    }
    if digits.is_empty() {
        put(out, b"0");
    } else if point <= 0 {
        put(out, b"0.");
        for _ in 0..-point {
            put(out, b"0");
        }
        put(out, digits);
    } else if point as usize >= digits.len() {
        put(out, digits);
        for _ in digits.len()..point as usize {
            put(out, b"0");
        }
    } else {
        put(out, &digits[..point as usize]);
        put(out, b".");
        put(out, &digits[point as usize..]);
    }
    Some(len)
}

/// Whether `x` (finite) could be a tie or sit on a short-decimal rounding boundary: its exact
/// decimal expansion (or that of the midpoints to its neighbours) has at most ~21 significant
/// digits. x = m·2^e with m odd: for e < 0 the expansion has digits(m·5^-e) ≈
/// log10 m + 0.699·(−e) digits; for e ≥ 0 it is an integer, and integers below 10^15 print
/// exactly in both.
fn may_tie(x: f64) -> bool {
    let bits = x.to_bits();
    let biased = ((bits >> 52) & 0x7FF) as i32;
    let frac = bits & ((1u64 << 52) - 1);
    let (mut m, mut e) = if biased == 0 { (frac, -1074) } else { (frac | (1u64 << 52), biased - 1075) };
    if m == 0 {
        return true; // ±0: the slow path is exact and short
    }
    let tz = m.trailing_zeros();
    m >>= tz;
    e += tz as i32;
    if e >= 0 {
        return x.abs() >= 1e15;
    }
    // the neighbours' midpoints have one more binary digit: m' = 2m ± 1, e' = e − 1
    let k = (1 - e) as f64;
    let log10_m = (64 - m.leading_zeros()) as f64 * std::f64::consts::LOG10_2;
    log10_m + k * 0.698_970_004_336_018_8 < 23.0
}

/// Display through `core::fmt`, into the buffer.
fn write_std(x: f64, out: &mut [u8]) -> Option<usize> {
    struct Buf<'a> {
        out: &'a mut [u8],
        len: usize,
    }
    impl std::fmt::Write for Buf<'_> {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            let end = self.len + s.len();
            if end > self.out.len() {
                return Err(std::fmt::Error);
            }
            self.out[self.len..end].copy_from_slice(s.as_bytes());
            self.len = end;
            Ok(())
        }
    }
    let mut b = Buf { out, len: 0 };
    std::fmt::Write::write_fmt(&mut b, format_args!("{x}")).ok()?;
    Some(b.len)
}

fn parse_exp(e: &[u8]) -> i32 {
    let (neg, e) = match e.split_first() {
        Some((b'-', rest)) => (true, rest),
        _ => (false, e),
    };
    let v = e.iter().fold(0i32, |v, &c| v * 10 + (c - b'0') as i32);
    if neg {
        -v
    } else {
        v
    }
}

/// Writes an `f64` as Rust's `{}` Display (see [`write_display`]), as `trace.csv` always had
/// it. (The csv crate's own float format is `ryu`'s: `0.0`, `1e-6`.) Formatted on the stack:
/// a row costs no allocation.
pub fn display<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    // Nearly every value fits 40 bytes; the rest (|x| < 1e-20 or so) take the long buffer.
    let mut short = [0u8; 40];
    if let Some(n) = write_display(*x, &mut short) {
        // Only ASCII digits, signs, points and the NaN/inf words were written.
        return s.serialize_str(std::str::from_utf8(&short[..n]).unwrap_or_default());
    }
    let mut b = [0u8; DISPLAY_MAX];
    let n = write_display(*x, &mut b).unwrap_or(0); // DISPLAY_MAX holds every f64
    s.serialize_str(std::str::from_utf8(&b[..n]).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shown(x: f64) -> String {
        let mut short = [0u8; 40];
        let mut b = [0u8; DISPLAY_MAX];
        let n = write_display(x, &mut b).expect("DISPLAY_MAX holds every f64");
        if let Some(m) = write_display(x, &mut short) {
            assert_eq!(&short[..m], &b[..n], "the short buffer wrote the same");
        }
        String::from_utf8(b[..n].to_vec()).unwrap()
    }

    /// The fast writer is Display, byte for byte: the edge cases, every power of ten, and a
    /// million random bit patterns (all magnitudes, subnormals included) plus a million values
    /// in the trace's ranges.
    #[test]
    fn write_display_is_rusts_display_byte_for_byte() {
        const N_RANDOM: usize = 1_000_000;
        let mut cases = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            0.1,
            0.2,
            0.3,
            1e-7,
            1.5e-7,
            123456.0,
            1e15,
            1e16,
            1e17,
            1e21,
            1e22,
            1e23,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            5e-324,
            -5e-324,
            f64::EPSILON,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            2.0f64.powi(53),
            2.0f64.powi(53) + 2.0,
            9007199254740993.0,
            0.000123,
            100.0,
            1000.5,
        ];
        for e in -324..=308 {
            cases.push(10f64.powi(e));
            cases.push(-3.0 * 10f64.powi(e));
        }
        // xorshift64*: deterministic
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            s.wrapping_mul(0x2545_F491_4F6C_DD1D)
        };
        for _ in 0..N_RANDOM {
            cases.push(f64::from_bits(next()));
            let u = (next() >> 11) as f64 / (1u64 << 53) as f64;
            cases.push((u - 0.5) * 10f64.powi((next() % 12) as i32 - 6));
            // few-bit mantissas at every scale: the values near may_tie's threshold
            let bits = 1 + next() % 53;
            let m = (next() >> (64 - bits)) | 1;
            cases.push(m as f64 * 2f64.powi((next() % 200) as i32 - 120));
        }
        for x in cases {
            assert_eq!(shown(x), format!("{x}"), "bits {:#018x}", x.to_bits());
        }
    }

    #[test]
    fn every_f64_fits_the_display_buffer() {
        for x in [f64::MIN_POSITIVE, -f64::MIN_POSITIVE, 5e-324, -5e-324, f64::MAX, f64::MIN, -1.2345678901234567e-300]
        {
            let s = format!("{x}");
            assert!(s.len() <= DISPLAY_MAX, "{} chars", s.len());
        }
    }
}
