//! Numbers as CSV text, fast: `f64` written with exactly the bytes of Rust's
//! `{}` (`Display`: shortest round-trip digits, never an exponent, `-0`,
//! `NaN`, `inf`), but through the `zmij` shortest-digits algorithm (about
//! 4x faster than `core::fmt`), straight into a byte buffer.
//!
//! Parsing uses the standard library's `str::parse::<f64>`, which is an
//! Eisel-Lemire fast path already; measured on this project's numbers it is
//! within 15% of the `fast-float2` crate, with a grammar identical to what
//! the files have always been read with.

/// Append `v` as `format!("{v}")` would write it.
#[inline]
pub fn push_f64(out: &mut Vec<u8>, v: f64) {
    if !v.is_finite() {
        out.extend_from_slice(if v.is_nan() {
            b"NaN"
        } else if v > 0.0 {
            b"inf"
        } else {
            b"-inf"
        });
        return;
    }
    let mut buf = zmij::Buffer::new();
    let s = buf.format_finite(v).as_bytes();
    // Fast path, the common case: `-?d+.d+` without exponent, where only a
    // `.0` is to be dropped, and no tie is possible.
    // (a plain loop: the strings are too short for `memchr` to pay)
    let mut dot = None;
    let mut exponent = false;
    for (i, &b) in s.iter().enumerate() {
        exponent |= b == b'e';
        if b == b'.' {
            dot = Some(i);
        }
    }
    if v != 0.0
        && !exponent
        && let Some(dot) = dot
    {
        let frac = &s[dot + 1..];
        let (body, k) = if frac == b"0" {
            let int = &s[..dot];
            let zeros = int.iter().rev().take_while(|&&b| b == b'0').count();
            (int, zeros as i64)
        } else {
            (s, -(frac.len() as i64))
        };
        if !tie_possible(v, k) {
            out.extend_from_slice(body);
            return;
        }
    }
    // zmij writes `-?d+.d+` (`.0` for whole numbers) or `-?d.d*e[+-]x`;
    // decode it into significant digits and the position of the point.
    let (negative, s) = match s.strip_prefix(b"-") {
        Some(r) => (true, r),
        None => (false, s),
    };
    let (mantissa, exp10) = match s.iter().position(|&b| b == b'e') {
        Some(k) => (&s[..k], parse_exponent(&s[k + 1..])),
        None => (s, 0),
    };
    let mut digits = [0u8; 32];
    let mut n = 0usize;
    let mut point: i64 = exp10;
    let mut seen_point = false;
    for &b in mantissa {
        if b == b'.' {
            seen_point = true;
        } else if n == 0 && b == b'0' {
            // leading zero: moves the point, not a digit
            if seen_point {
                point -= 1;
            }
        } else if n < digits.len() {
            digits[n] = b;
            n += 1;
            if !seen_point {
                point += 1;
            }
        }
    }
    if n == 0 {
        // zero
        out.extend_from_slice(if negative { b"-0" } else { b"0" });
        return;
    }
    while n > 1 && digits[n - 1] == b'0' {
        n -= 1;
    }
    let digits = &digits[..n];
    if is_tie(digits, point, v) {
        use std::io::Write as _;
        let _ = write!(out, "{v}");
        return;
    }
    if negative {
        out.push(b'-');
    }
    let n = n as i64;
    if point >= n {
        out.extend_from_slice(digits);
        out.resize(out.len() + (point - n) as usize, b'0');
    } else if point <= 0 {
        out.extend_from_slice(b"0.");
        out.resize(out.len() + (-point) as usize, b'0');
        out.extend_from_slice(digits);
    } else {
        let p = point as usize;
        out.extend_from_slice(&digits[..p]);
        out.push(b'.');
        out.extend_from_slice(&digits[p..]);
    }
}

fn parse_exponent(s: &[u8]) -> i64 {
    let (neg, d) = match s.first() {
        Some(b'-') => (true, &s[1..]),
        Some(b'+') => (false, &s[1..]),
        _ => (false, s),
    };
    let e = d
        .iter()
        .fold(0i64, |e, &c| e * 10 + i64::from(c.wrapping_sub(b'0')));
    if neg { -e } else { e }
}

/// Whether `|v| = m 2^e` could lie halfway between two decimals whose last
/// digit is at 10^k: a necessary condition of [`is_tie`] (equal powers of two).
#[inline]
fn tie_possible(v: f64, k: i64) -> bool {
    let bits = v.abs().to_bits();
    let (exp_bits, frac) = ((bits >> 52) as i64, bits & ((1u64 << 52) - 1));
    let (m, e) = if exp_bits == 0 {
        (frac, -1074)
    } else {
        (frac | (1u64 << 52), exp_bits - 1075)
    };
    m != 0 && e + 1 + i64::from(m.trailing_zeros()) == k
}

/// The one place the two algorithms may differ: when `|v|` lies exactly
/// halfway between two shortest candidates, each breaks the tie its own way
/// (then the caller asks `core::fmt`). Exact test, in integers: with the
/// digits `D` (last digit at 10^k) and `|v| = m 2^e`, the ties are
/// `m 2^(e+1) = (2D -+ 1) 10^k`.
fn is_tie(digits: &[u8], point: i64, v: f64) -> bool {
    let n = digits.len();
    if n > 19 {
        return true; // cannot happen for f64; be safe
    }
    let bits = v.abs().to_bits();
    let (exp_bits, frac) = ((bits >> 52) as i64, bits & ((1u64 << 52) - 1));
    let (m, e) = if exp_bits == 0 {
        (frac, -1074)
    } else {
        (frac | (1u64 << 52), exp_bits - 1075)
    };
    if m == 0 {
        return false;
    }
    let k = point - n as i64;
    let tz = i64::from(m.trailing_zeros());
    // m 2^(e+1) = odd_m 2^(e+1+tz); (2D -+ 1) 10^k = odd 5^k 2^k: the powers of two must agree
    if e + 1 + tz != k {
        return false;
    }
    let odd_m = u128::from(m >> tz);
    let d = digits.iter().fold(0u128, |d, &c| d * 10 + u128::from(c - b'0'));
    [2 * d - 1, 2 * d + 1].into_iter().any(|odd| {
        if k >= 0 {
            k <= 23 && odd * 5u128.pow(k as u32) == odd_m
        } else {
            -k <= 26 && odd_m * 5u128.pow((-k) as u32) == odd
        }
    })
}

/// Split a CSV line at commas into `out` (each field trimmed); returns the
/// number of fields, which may exceed `out.len()` (the extra are not kept).
/// A byte loop: faster than `str::split` for short fields.
#[inline]
pub fn split_fields<'a>(line: &'a str, out: &mut [&'a str]) -> usize {
    let bytes = line.as_bytes();
    let mut count = 0;
    let mut start = 0;
    for (i, &b) in bytes.iter().enumerate() {
        if b == b',' {
            if count < out.len() {
                // commas are ASCII, so these are char boundaries
                out[count] = line[start..i].trim();
            }
            count += 1;
            start = i + 1;
        }
    }
    if count < out.len() {
        out[count] = line[start..].trim();
    }
    count + 1
}

/// Append an unsigned integer in decimal.
#[inline]
pub fn push_u64(out: &mut Vec<u8>, mut v: u64) {
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    out.extend_from_slice(&buf[i..]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn check(v: f64) {
        let mut out = Vec::new();
        push_f64(&mut out, v);
        assert_eq!(
            std::str::from_utf8(&out).unwrap(),
            format!("{v}"),
            "bits {:#x}",
            v.to_bits()
        );
    }

    #[test]
    fn writes_the_bytes_of_display_for_edge_cases() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.1,
            0.1 + 0.2,
            1e15,
            1e16,
            1e21,
            1e22,
            123_456_789_012_345_680_000.0,
            1e-5,
            1.5e-7,
            -3.25e-10,
            5e-324,
            f64::MIN_POSITIVE,
            f64::MAX,
            f64::MIN,
            f64::EPSILON,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            9007199254740993.0,
            0.000123,
            100.0,
            12345.678,
        ] {
            check(v);
        }
    }

    #[test]
    fn writes_the_bytes_of_display_for_random_values() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        for _ in 0..300_000 {
            // every exponent and mantissa
            check(f64::from_bits(rng.random::<u64>()));
            // values like the files hold: mm and unit-quaternion components
            check(rng.random_range(-1000.0..1000.0));
            check(rng.random_range(-1.0..1.0));
            // short decimals
            check(f64::from(rng.random_range(-100_000i32..100_000)) / 1000.0);
            // many exact halfway cases between two shortest candidates
            let m = rng.random_range((1u64 << 52)..(1u64 << 53));
            check(m as f64 * 2f64.powi(rng.random_range(-10..6)));
        }
    }

    #[test]
    fn writes_integers() {
        for v in [0u64, 7, 10, 1_234_567, u64::MAX] {
            let mut out = Vec::new();
            push_u64(&mut out, v);
            assert_eq!(out, v.to_string().into_bytes());
        }
    }
}
