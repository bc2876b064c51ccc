//! Numbers as CSV text, fast: `f64` written with exactly the bytes of Rust's
//! `{}` (`Display`: shortest round-trip digits, never an exponent, `-0`,
//! `NaN`, `inf`), but through the `zmij` shortest-digits algorithm (about
//! 4x faster than `core::fmt`), straight into a byte buffer.
//!
//! Parsing ([`parse_f64`], [`FieldCursor`]) reads the plain decimals CSV
//! files mostly hold (`-?d+(.d+)?`, at most 19 digits) exactly, eight digits
//! at a time, and hands everything else to the standard library's
//! `str::parse::<f64>`: same grammar, same values, bit for bit (tested
//! against it).

/// Append `v` as `format!("{v}")` would write it.
#[inline]
pub fn push_f64(out: &mut Vec<u8>, v: f64) {
    // The common case, decided from the bits before looking at any text:
    // in [1e-5, 1e15) zmij writes `-?d+.d+` (no exponent: its decimal
    // exponent is in -5..=15), and its last digit sits at 10^k with
    // k >= -21 (a first digit at 10^-5 or above, at most 17 digits). A tie
    // needs `e + 1 + tz(m) = k` (`tie_possible`), so below -21 there is
    // none; then only a whole number's `.0` differs from `{}`.
    let a = v.abs();
    if (1e-5..1e15).contains(&a) {
        let mut buf = zmij::Buffer::new();
        let s = buf.format_finite(v).as_bytes();
        let bits = a.to_bits();
        let m = (bits & ((1u64 << 52) - 1)) | (1u64 << 52);
        let lowest_bit = ((bits >> 52) as i64) - 1075 + 1 + i64::from(m.trailing_zeros());
        if lowest_bit < -21 && !s.ends_with(b".0") {
            push_short(out, s);
            return;
        }
    }
    push_f64_general(out, v);
}

/// Append at most 32 bytes with fixed-size copies (two overlapping halves)
/// rather than a call to `memcpy` sized at run time: a quarter of the time
/// of writing a number went to that call.
#[inline]
fn push_short(out: &mut Vec<u8>, s: &[u8]) {
    let n = s.len();
    if n > 32 {
        out.extend_from_slice(s);
        return;
    }
    let old = out.len();
    out.extend_from_slice(&[0u8; 32]);
    let dst = &mut out[old..old + 32];
    if n >= 16 {
        dst[..16].copy_from_slice(&s[..16]);
        dst[n - 16..n].copy_from_slice(&s[n - 16..]);
    } else if n >= 8 {
        dst[..8].copy_from_slice(&s[..8]);
        dst[n - 8..n].copy_from_slice(&s[n - 8..]);
    } else {
        dst[..n].copy_from_slice(s);
    }
    out.truncate(old + n);
}

/// [`push_f64`] for every value: zmij's text decoded into digits and point,
/// ties and special values settled.
fn push_f64_general(out: &mut Vec<u8>, v: f64) {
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
    if v == 0.0 {
        out.extend_from_slice(if v.is_sign_negative() { b"-0" } else { b"0" });
        return;
    }
    let mut buf = zmij::Buffer::new();
    let s = buf.format_finite(v).as_bytes();
    // Fast path, the common case: zmij's `-?d+.d+` (no exponent, which
    // would sit in the last five bytes), where only a `.0` is to be dropped
    // and no tie is possible.
    let n = s.len();
    if !s[n.saturating_sub(5)..].contains(&b'e') {
        let fast = if s.ends_with(b".0") {
            let int = &s[..n - 2];
            let zeros = int.iter().rev().take_while(|&&b| b == b'0').count();
            Some((int, zeros as i64))
        } else {
            // (the point is near the front for the numbers of these files)
            s.iter()
                .position(|&b| b == b'.')
                .map(|dot| (s, -((n - dot - 1) as i64)))
        };
        if let Some((body, k)) = fast
            && !tie_possible(v, k)
        {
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

/// Powers of ten exactly representable as `f64`.
static POW10: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18,
    1e19, 1e20, 1e21, 1e22,
];

/// The top bit of every byte of `v` that is not an ASCII digit, at least
/// up to the first such byte (carries and borrows run towards later bytes
/// only, so the lowest flagged byte, the first non-digit, is exact).
#[inline]
fn non_digits(v: u64) -> u64 {
    // a digit b keeps the top bit clear in both b - '0' and b + (0x80 - 0x3a)
    let below = v.wrapping_sub(0x3030_3030_3030_3030);
    let above = v.wrapping_add(0x4646_4646_4646_4646);
    (below | above) & 0x8080_8080_8080_8080
}

/// The value of eight ASCII digits read little-endian (first digit in the
/// lowest byte): pairs, then quadruples, then the whole, one multiply each.
#[inline]
fn eight_digits_value(v: u64) -> u64 {
    let d = v - 0x3030_3030_3030_3030;
    // byte 2k: 10 d_2k + d_2k+1 (at most 99: no carry between bytes)
    let pairs = (d * 10 + (d >> 8)) & 0x00ff_00ff_00ff_00ff;
    // 16-bit lane 2m: 100 p_2m + p_2m+1 (at most 9999)
    let quads = (pairs * 100 + (pairs >> 16)) & 0x0000_ffff_0000_ffff;
    (quads & 0xffff_ffff) * 10_000 + (quads >> 32)
}

/// `10^j` for `j < 8`.
static POW10_U64: [u64; 8] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000];

/// Accumulate the digits at the start of `s` into `w` (wrapping; the
/// caller bounds their count); returns how many. Eight bytes at a time
/// where the slice has them, the run's end found in the same step.
#[inline]
fn digits(s: &[u8], w: &mut u64) -> usize {
    let mut i = 0;
    while let Some(chunk) = s.get(i..i + 8) {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        let v = u64::from_le_bytes(b);
        let stop = non_digits(v);
        if stop == 0 {
            *w = w.wrapping_mul(100_000_000).wrapping_add(eight_digits_value(v));
            i += 8;
            continue;
        }
        let j = (stop.trailing_zeros() / 8) as usize;
        if j > 0 {
            // the j digits moved to the top, '0's below them: their value
            let shifted = (v << (8 * (8 - j))) | (0x3030_3030_3030_3030 >> (8 * j));
            *w = w
                .wrapping_mul(POW10_U64[j])
                .wrapping_add(eight_digits_value(shifted));
        }
        return i + j;
    }
    while let Some(&c) = s.get(i) {
        let d = c.wrapping_sub(b'0');
        if d > 9 {
            break;
        }
        *w = w.wrapping_mul(10).wrapping_add(u64::from(d));
        i += 1;
    }
    i
}

/// `5^k` for the significands of plain decimals (`k <= 19`).
static POW5: [u64; 20] = {
    let mut t = [1u64; 20];
    let mut k = 1;
    while k < 20 {
        t[k] = t[k - 1] * 5;
        k += 1;
    }
    t
};

/// `floor(2^(127 + s) / 5^k)` and `s`, with `s` the smallest shift that
/// puts it in `[2^127, 2^128)`: `5^-k` as a normalised 128-bit fraction,
/// truncated (computed bit by bit at compile time).
static RECIPROCAL_POW5: [(u128, u32); 20] = {
    let mut t = [(0u128, 0u32); 20];
    let mut k = 0;
    while k < 20 {
        let d = 5u128.pow(k as u32);
        // bit length of 5^k (k >= 1: not a power of two, so 2^s / 5^k is in (1, 2))
        let s = if k == 0 { 0 } else { 128 - d.leading_zeros() };
        let n = 127 + s;
        let mut rem = 0u128;
        let mut q = 0u128;
        let mut i = n as i64;
        while i >= 0 {
            rem = (rem << 1) | (i == n as i64) as u128;
            let bit = rem >= d;
            if bit {
                rem -= d;
            }
            q = (q << 1) | bit as u128;
            i -= 1;
        }
        t[k] = (q, s);
        k += 1;
    }
    t
};

/// `w / 10^k` correctly rounded, for `0 < w < 2^64` and `k <= 19`, by one
/// 64 x 128-bit multiplication with the truncated reciprocal of `5^k` (the
/// idea of Eisel and Lemire's algorithm): the product is below the exact
/// quotient by less than one unit of `w`, so its rounding is the exact one
/// unless it lies that close to a rounding boundary; then None (about one
/// significand in 2^60, but also every quotient that is exactly a double,
/// such as `1.5`) and the caller divides another way.
#[inline]
fn div_pow10_fast(w: u64, k: usize) -> Option<f64> {
    let (r, s) = RECIPROCAL_POW5[k];
    // w normalised to [2^63, 2^64): exact, and the product's top word then
    // has at most one leading zero
    let lzw = w.leading_zeros();
    let w = w << lzw;
    let lo = u128::from(w) * (r as u64 as u128);
    let hi = u128::from(w) * (r >> 64);
    // the 192-bit product as three words, most significant first
    let upper = hi + (lo >> 64);
    let (p2, p1, p0) = ((upper >> 64) as u64, upper as u64, lo as u64);
    // normalise its top 64 bits (64-bit shifts only: 128-bit ones are slow
    // on some cores; no branches on data: these bits are coin tosses)
    let lz = p2.leading_zeros();
    let spill = 0u64.wrapping_sub(u64::from(lz != 0)); // the bits moved up, if any
    let top = (p2 << lz) | (p1.wrapping_shr(64 - lz) & spill);
    let next = (p1 << lz) | (p0.wrapping_shr(64 - lz) & spill);
    let last = p0 << lz;
    // 53 bits, the rounding bit, then 10 + 64 + 64 bits below it; the exact
    // value is above the product by less than 2^lz + 1 units of `next`
    let low10 = top & 0x3ff;
    if low10 == 0x3ff && next >= u64::MAX - (1u64 << lz) - 1 {
        return None; // could carry into the rounding bit
    }
    // round half up, but exactly half (or just above it) is undecided
    let round = (top >> 10) & 1;
    if (low10 | next | last | (round ^ 1)) == 0 {
        return None;
    }
    let mut mantissa = (top >> 11) + round;
    let mut exp2 = 12 - i64::from(lz) - i64::from(lzw) - i64::from(s) - k as i64;
    if mantissa == 1 << 53 {
        mantissa >>= 1;
        exp2 += 1;
    }
    Some(f64::from_bits(
        (((exp2 + 52 + 1023) as u64) << 52) | (mantissa & ((1u64 << 52) - 1)),
    ))
}

/// `w / 10^k` correctly rounded (round half to even), for `2^53 < w < 10^19`
/// and `k <= 19`, where `w` itself is not a double: with `10^k = 5^k 2^k`,
/// the quotient `q = w 2^64 / 5^k` is found in integers (at least 66
/// significant bits, and its remainder), rounded to 53 bits, and scaled by
/// `2^-(64 + k)`, which is exact (the result is a normal number).
#[inline]
fn div_pow10_exact(w: u64, k: usize) -> f64 {
    let d = u128::from(POW5[k]);
    let n = u128::from(w) << 64;
    let q = n / d;
    let inexact = q * d != n;
    let shift = 128 - q.leading_zeros() - 53; // (q > 2^72: shift >= 20)
    let mut mantissa = (q >> shift) as u64;
    let rest = q & ((1u128 << shift) - 1);
    let half = 1u128 << (shift - 1);
    if rest > half || (rest == half && (inexact || mantissa & 1 == 1)) {
        mantissa += 1;
    }
    let mut exp2 = shift as i64 - 64 - k as i64;
    if mantissa == 1 << 53 {
        mantissa >>= 1;
        exp2 += 1;
    }
    // mantissa in [2^52, 2^53): the value is 1.f 2^(exp2 + 52)
    f64::from_bits((((exp2 + 52 + 1023) as u64) << 52) | (mantissa & ((1u64 << 52) - 1)))
}

/// A plain decimal `[+-]?d+(.d+)?` of at most 19 digits at the start of
/// `b`: its value, exactly as `str::parse::<f64>` reads that text, and its
/// length; None for anything else (exponents, more digits, `.5`, `1.`,
/// `NaN`, ...). The significand `w` with `k` decimals is `w / 10^k`
/// (`div_pow10_fast`; where that cannot decide, for `w <= 2^53` one
/// correctly rounded division of two exact doubles, Clinger's fast path,
/// else `div_pow10_exact`).
#[inline]
pub fn plain_decimal_prefix(b: &[u8]) -> Option<(f64, usize)> {
    let (negative, sign) = match b.first() {
        Some(b'-') => (true, 1),
        Some(b'+') => (false, 1),
        _ => (false, 0),
    };
    let body = &b[sign..];
    let mut w = 0u64;
    let int_digits = digits(body, &mut w);
    if int_digits == 0 {
        return None;
    }
    let mut frac_digits = 0;
    if body.get(int_digits) == Some(&b'.') {
        frac_digits = digits(&body[int_digits + 1..], &mut w);
        if frac_digits == 0 {
            return None;
        }
    }
    // (19 digits cannot overflow a u64)
    if int_digits + frac_digits > 19 {
        return None;
    }
    // (one path for all: which significands are below 2^53 is a coin toss)
    let v = match (w != 0).then(|| div_pow10_fast(w, frac_digits)).flatten() {
        Some(v) => v,
        None if w == 0 => 0.0,
        // 2^53 and 10^19 are exact doubles: one correctly rounded division
        None if w <= 1 << 53 => w as f64 / POW10[frac_digits],
        None => div_pow10_exact(w, frac_digits),
    };
    let len = sign + int_digits + usize::from(frac_digits > 0) + frac_digits;
    Some((if negative { -v } else { v }, len))
}

/// Parse a number exactly as `s.parse::<f64>()` does (same grammar, same
/// value to the bit), faster on plain decimals ([`plain_decimal_prefix`]);
/// anything else goes to the standard library.
#[inline]
pub fn parse_f64(s: &str) -> Result<f64, std::num::ParseFloatError> {
    match plain_decimal_prefix(s.as_bytes()) {
        Some((v, len)) if len == s.len() => Ok(v),
        _ => s.parse::<f64>(),
    }
}

/// `s.trim()`, without looking at characters when both ends are visible
/// ASCII (the common case: no whitespace to remove).
#[inline]
pub fn trim(s: &str) -> &str {
    match (s.as_bytes().first(), s.as_bytes().last()) {
        (Some(&a), Some(&z)) if (0x21..0x7f).contains(&a) && (0x21..0x7f).contains(&z) => s,
        _ => s.trim(),
    }
}

/// A line (without its final `\r`) that `str::trim` leaves as it is and
/// that is not a comment: visible ASCII at both ends. The CSV readers'
/// fast paths start from such lines.
#[inline]
pub fn plain_line(raw: &[u8]) -> Option<&[u8]> {
    let l = raw.strip_suffix(b"\r").unwrap_or(raw);
    match (l.first(), l.last()) {
        (Some(&a), Some(&z)) if a != b'#' && (0x21..0x7f).contains(&a) && (0x21..0x7f).contains(&z) => {
            Some(l)
        }
        _ => None,
    }
}

/// Cursor over the comma-separated fields of one CSV line (bytes), for the
/// fast paths of the row parsers: each read takes one field and its comma;
/// any surprise gives None (the caller then parses the line the careful
/// way, which words the error).
pub struct FieldCursor<'a> {
    line: &'a [u8],
    pos: usize,
    /// The last field read ended the line.
    done: bool,
}

impl<'a> FieldCursor<'a> {
    #[inline]
    pub fn new(line: &'a [u8]) -> Self {
        Self {
            line,
            pos: 0,
            done: false,
        }
    }

    /// Step over the field of `len` bytes at the cursor and its terminator.
    #[inline]
    fn advance(&mut self, len: usize) -> Option<()> {
        let end = self.pos + len;
        match self.line.get(end) {
            None => self.done = true,
            Some(b',') => {}
            Some(_) => return None,
        }
        self.pos = end + 1;
        Some(())
    }

    /// The next field's text (trimmed as `str::trim` does).
    #[inline]
    pub fn text(&mut self) -> Option<&'a str> {
        if self.done {
            return None;
        }
        let rest = self.line.get(self.pos..)?;
        let len = memchr::memchr(b',', rest).unwrap_or(rest.len());
        let field = std::str::from_utf8(&rest[..len]).ok()?;
        self.advance(len)?;
        Some(trim(field))
    }

    /// The next field as a number (as [`parse_f64`] reads it).
    #[inline]
    pub fn number(&mut self) -> Option<f64> {
        if self.done {
            return None;
        }
        let rest = self.line.get(self.pos..)?;
        if let Some((v, len)) = plain_decimal_prefix(rest)
            && matches!(rest.get(len), None | Some(b','))
        {
            self.advance(len)?;
            return Some(v);
        }
        parse_f64(self.text()?).ok()
    }

    /// The next field's length if it is a number in the form of
    /// [`is_display_form`] (its text is then all there is to keep of it);
    /// else None and the cursor stays.
    #[inline]
    pub fn display_form(&mut self) -> Option<usize> {
        if self.done {
            return None;
        }
        let rest = self.line.get(self.pos..)?;
        let len = display_form_prefix(rest)?;
        if !matches!(rest.get(len), None | Some(b',')) {
            return None;
        }
        self.advance(len)?;
        Some(len)
    }

    /// The next field if it is exactly `1` or `0`.
    #[inline]
    pub fn flag(&mut self) -> Option<bool> {
        let v = match self.line.get(self.pos..self.pos + 1)? {
            b"1" => true,
            b"0" => false,
            _ => return None,
        };
        if self.done {
            return None;
        }
        self.advance(1)?;
        Some(v)
    }

    /// Where the next field starts.
    #[inline]
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Whether every field was read.
    #[inline]
    pub fn finished(&self) -> bool {
        self.done
    }
}

/// A CSV header line with the spaces around its commas taken out, for
/// comparing against a format's header constant.
pub fn compact_header(line: &str) -> String {
    line.split(',').map(str::trim).collect::<Vec<_>>().join(",")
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

/// Append `n / 1000` as `format!("{}", n as f64 / 1000.0)` would write it
/// (`n < 10^12`): a decimal of at most 15 digits is its own shortest
/// round-trip form, so this is the integer part, and the thousandths
/// without trailing zeros.
#[inline]
pub fn push_thousandths(out: &mut Vec<u8>, n: u64) {
    debug_assert!(n < 1_000_000_000_000);
    push_u64(out, n / 1000);
    let frac = n % 1000;
    if frac != 0 {
        let d = [
            b'0' + (frac / 100) as u8,
            b'0' + (frac / 10 % 10) as u8,
            b'0' + (frac % 10) as u8,
        ];
        let keep = if frac.is_multiple_of(100) {
            1
        } else if frac.is_multiple_of(10) {
            2
        } else {
            3
        };
        out.push(b'.');
        out.extend_from_slice(&d[..keep]);
    }
}

/// Whether `s` is exactly what `{}` writes for the number it reads as: a
/// plain decimal without `+`, leading or trailing zeros, of at most 15
/// significant digits and not zero. (Any two such decimals are further
/// apart than a double's spacing, so the number's shortest round-trip
/// digits are these.) Lets an unchanged column be copied, not reformatted.
#[inline]
pub fn is_display_form(s: &[u8]) -> bool {
    display_form_prefix(s) == Some(s.len())
}

/// The length of the longest decimal at the start of `b` (digits, then
/// `.` and digits if they follow), if that decimal is in the form of
/// [`is_display_form`]. Read eight bytes at a time; no value is computed.
#[inline]
pub fn display_form_prefix(b: &[u8]) -> Option<usize> {
    let sign = usize::from(b.first() == Some(&b'-'));
    let body = &b[sign..];
    let mut ignored = 0u64;
    let int = digits(body, &mut ignored);
    // (no digits, or a leading zero before more digits)
    if int == 0 || (int > 1 && body[0] == b'0') {
        return None;
    }
    let zero_int = body[0] == b'0';
    let (frac, significant) = match body.get(int) {
        Some(b'.') => {
            let frac = &body[int + 1..];
            let n = digits(frac, &mut ignored);
            if n == 0 || frac[n - 1] == b'0' {
                return None;
            }
            let significant = if zero_int {
                n - frac[..n].iter().take_while(|&&c| c == b'0').count()
            } else {
                int + n
            };
            (n, significant)
        }
        _ => (0, if zero_int { 0 } else { int }),
    };
    (1..=15)
        .contains(&significant)
        .then_some(sign + int + if frac > 0 { 1 + frac } else { 0 })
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
            // short binary fractions: ties at every digit position, also
            // near the fast path's bound (lowest bit 2^-21 and below)
            let short = rng.random_range(1..100_000u64) as f64;
            check(short * 2f64.powi(-rng.random_range(0..70)));
            // the fast path's range ends, 1e-5 and 1e15, crossed by an ulp or two
            let edge: f64 = if rng.random_bool(0.5) { 1e-5 } else { 1e15 };
            let step = rng.random_range(-3i64..=3);
            check(f64::from_bits(edge.to_bits().wrapping_add_signed(step)));
        }
    }

    #[test]
    fn parses_as_the_standard_library_does() {
        let check = |s: &str| {
            let want = s.parse::<f64>();
            let got = parse_f64(s);
            // the same number inside a line (bytes after it: the eight-digit steps see them)
            if let Some((v, len)) = plain_decimal_prefix(s.as_bytes())
                && len == s.len()
            {
                for tail in [",", ",1", ",12345678,9", "x", "e5", " 7"] {
                    let line = format!("{s}{tail}");
                    let got = plain_decimal_prefix(line.as_bytes()).map(|(w, n)| (w.to_bits(), n));
                    assert_eq!(got, Some((v.to_bits(), len)), "{line}");
                }
            }
            match (want, got) {
                (Ok(a), Ok(b)) => assert_eq!(a.to_bits(), b.to_bits(), "{s}"),
                (Err(_), Err(_)) => {}
                (a, b) => panic!("{s}: std {a:?}, fast {b:?}"),
            }
        };
        for s in [
            "0",
            "-0",
            "+0",
            "0.0",
            "-0.0",
            "1",
            "1.5",
            "-1.5",
            "+2.25",
            "007.50",
            "1.",
            ".5",
            "-.5",
            "1e3",
            "1E-3",
            "inf",
            "-inf",
            "NaN",
            "nan",
            "infinity",
            "",
            "-",
            "+",
            ".",
            "1.2.3",
            "1,5",
            " 1",
            "1 ",
            "0x10",
            "9007199254740992",
            "9007199254740993",
            "0.9007199254740993",
            "12345678901234567890",
            "1234567890123456789",
            "0.0000000000000000000001",
            "0.00000000000000000000001",
            "99999999.99999999",
            "12345678",
            "1234567.8",
            "0.12345678",
            "123456789.123456789",
            "1.7976931348623157e308",
            "5e-324",
            "1e400",
            "--1",
            "1-",
            "1e",
            "e1",
        ] {
            check(s);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        for _ in 0..300_000 {
            let v = f64::from_bits(rng.random::<u64>());
            check(&format!("{v}"));
            check(&format!("{v:e}"));
            let v: f64 = rng.random_range(-1000.0..1000.0);
            check(&format!("{v}"));
            check(&format!("{v:.3}"));
            check(&format!(
                "{:.*}",
                rng.random_range(0..22usize),
                rng.random_range(-1.0..1.0f64)
            ));
            // every digit count and position of the point, with leading zeros
            let digits: String = (0..rng.random_range(1..24))
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect();
            let cut = rng.random_range(0..=digits.len());
            check(&format!("{}.{}", &digits[..cut], &digits[cut..]));
            check(&format!("-{digits}"));
        }
    }

    #[test]
    fn the_multiplying_quotient_is_the_exact_one_or_declines() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(32);
        let mut declined = 0;
        let n = 400_000;
        for i in 0..n {
            let k = rng.random_range(0..20usize);
            // every magnitude of significand, and ties: odd multiples of 5^k / 2
            let w = match i % 4 {
                0 => rng.random_range(1..u64::MAX),
                1 => rng.random::<u64>() >> rng.random_range(0..63),
                2 => rng.random_range((1u64 << 53)..10_000_000_000_000_000_000),
                _ => POW5[k].saturating_mul(rng.random_range(1..1u64 << 20) | 1) | 1,
            }
            .max(1);
            let want = if w <= 1 << 53 {
                w as f64 / POW10[k]
            } else {
                div_pow10_exact(w, k)
            };
            match div_pow10_fast(w, k) {
                Some(v) => assert_eq!(v.to_bits(), want.to_bits(), "{w} / 10^{k}"),
                // (a multiple of 5^k is a binary fraction: exact, may decline)
                None => declined += usize::from(w % POW5[k] != 0),
            }
        }
        // exact quotients (ties, doubles such as 0.5) may decline; others almost never
        assert!(declined < n / 1000, "declined {declined} of {n}");
    }

    #[test]
    fn thousandths_and_copied_columns_are_the_bytes_of_display() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(33);
        for i in 0..300_000u64 {
            let n = match i % 3 {
                0 => i,
                1 => rng.random_range(0..1_000_000_000_000),
                _ => rng.random_range(0..100) * 10u64.pow(rng.random_range(0..10)),
            };
            let mut out = Vec::new();
            push_thousandths(&mut out, n);
            assert_eq!(
                std::str::from_utf8(&out).unwrap(),
                format!("{}", n as f64 / 1000.0)
            );
        }
        for s in [
            "1",
            "-1",
            "0.5",
            "1700000000.025",
            "123456789012345",
            "0.000123",
            "-0.1",
            "10",
            "100.25",
        ] {
            assert!(is_display_form(s.as_bytes()), "{s}");
            assert_eq!(format!("{}", s.parse::<f64>().unwrap()), s);
        }
        for s in [
            "0",
            "-0",
            "0.0",
            "1.0",
            "1.50",
            "01",
            "+1",
            "1.",
            ".5",
            "1e5",
            "1234567890123456",
            "0.1234567890123456",
            "",
            "-",
            "1.2.3",
            " 1",
        ] {
            assert!(!is_display_form(s.as_bytes()), "{s}");
        }
        for _ in 0..300_000 {
            // random decimals of every length: when the test says yes, `{}` agrees
            let digits: String = (0..rng.random_range(1..18))
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect();
            let cut = rng.random_range(1..=digits.len());
            let s = if cut == digits.len() {
                digits.clone()
            } else {
                format!("{}.{}", &digits[..cut], &digits[cut..])
            };
            let s = if rng.random_bool(0.3) { format!("-{s}") } else { s };
            if is_display_form(s.as_bytes()) {
                assert_eq!(format!("{}", s.parse::<f64>().unwrap()), s);
            }
            let v: f64 = rng.random_range(-1e6..1e6);
            let short = format!("{v:.3}");
            let shown = format!("{}", short.parse::<f64>().unwrap());
            // (at most 10 digits here: the test says yes exactly when `{}` writes it back)
            assert_eq!(is_display_form(short.as_bytes()), shown == short, "{short}");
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
