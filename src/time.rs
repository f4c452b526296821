//! The one timestamp type of the crate: integer nanoseconds.
//!
//! Seconds appear only in file formats (TUM, KITTI `times.txt`); everything inside the crate
//! carries [`Timestamp`].

/// A point in time in integer nanoseconds (on the sensor's or dataset's clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(pub i64);

impl Timestamp {
    /// From nanoseconds.
    pub const fn from_nanos(ns: i64) -> Self {
        Self(ns)
    }

    /// Nanoseconds.
    pub const fn nanos(self) -> i64 {
        self.0
    }

    /// From seconds (file formats), rounded to the nearest nanosecond. `None` if not finite or
    /// out of the i64 range.
    pub fn from_secs_f64(s: f64) -> Option<Self> {
        let ns = (s * 1e9).round();
        if ns.is_finite() && ns.abs() < 9.2e18 {
            Some(Self(ns as i64))
        } else {
            None
        }
    }

    /// Seconds (for file formats and display).
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }
}

impl std::fmt::Display for Timestamp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.9} s", self.as_secs_f64())
    }
}

/// Parses a decimal number of seconds (`12`, `-0.5`, `1305031102.175304`, `1.044989e-01`) into
/// integer nanoseconds, exactly (rounded half away from zero below 1 ns).
///
/// Parsing the decimal text directly instead of going through `f64` matters for Unix-epoch
/// timestamps such as TUM's: an `f64` near 1.3e9 s resolves only ~0.24 us, so a round trip through
/// it would move timestamps by up to ~120 ns.
pub fn parse_seconds_ns(s: &str) -> Option<i64> {
    // Significant digits kept in the mantissa; beyond them the value is far below 1 ns for any
    // timestamp that fits in an i64 of nanoseconds.
    const MAX_DIGITS: usize = 30;
    let bytes = s.as_bytes();
    let mut pos = 0;
    let negative = match bytes.first() {
        Some(b'-') => {
            pos = 1;
            true
        }
        Some(b'+') => {
            pos = 1;
            false
        }
        _ => false,
    };
    let mut mantissa: i128 = 0;
    let mut kept_digits = 0usize;
    let mut exponent: i64 = 0; // value = mantissa * 10^exponent
    let mut any_digit = false;
    let mut seen_point = false;
    while pos < bytes.len() {
        let b = bytes[pos];
        match b {
            b'0'..=b'9' => {
                any_digit = true;
                let d = i128::from(b - b'0');
                if kept_digits < MAX_DIGITS {
                    if mantissa != 0 || d != 0 {
                        kept_digits += 1;
                    }
                    mantissa = mantissa * 10 + d;
                    if seen_point {
                        exponent -= 1;
                    }
                } else if !seen_point {
                    // Dropped integer digit: the value keeps its magnitude.
                    exponent += 1;
                }
            }
            b'.' if !seen_point => seen_point = true,
            b'e' | b'E' => break,
            _ => return None,
        }
        pos += 1;
    }
    if !any_digit {
        return None;
    }
    if pos < bytes.len() {
        // Exponent part: `e` followed by an optionally signed integer.
        let exp_text = &s[pos + 1..];
        let e: i64 = exp_text.parse().ok()?;
        exponent = exponent.checked_add(e)?;
    }
    // nanoseconds = mantissa * 10^(exponent + 9)
    let shift = exponent.checked_add(9)?;
    let ns: i128 = if mantissa == 0 {
        0
    } else if shift >= 0 {
        let factor = 10i128.checked_pow(u32::try_from(shift).ok()?)?;
        mantissa.checked_mul(factor)?
    } else {
        let down = u32::try_from(-shift).ok()?;
        if down > 38 {
            0
        } else {
            let divisor = 10i128.pow(down);
            (mantissa + divisor / 2) / divisor
        }
    };
    let ns = if negative { -ns } else { ns };
    i64::try_from(ns).ok()
}

impl Timestamp {
    /// Parses decimal seconds exactly (see `parse_seconds_ns`).
    pub fn parse_decimal_seconds(s: &str) -> Option<Self> {
        parse_seconds_ns(s).map(Self)
    }

    /// Seconds with exactly 9 decimals: exact, since the decimal value is `ns / 1e9`.
    pub fn to_decimal_seconds(self) -> String {
        let sign = if self.0 < 0 { "-" } else { "" };
        let abs = self.0.unsigned_abs();
        format!("{sign}{}.{:09}", abs / 1_000_000_000, abs % 1_000_000_000)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_parse_exactly() {
        assert_eq!(
            parse_seconds_ns("1305031102.175304"),
            Some(1_305_031_102_175_304_000)
        );
        assert_eq!(parse_seconds_ns("1.044989e-01"), Some(104_498_900));
        assert_eq!(parse_seconds_ns("5.195994e+00"), Some(5_195_994_000));
        assert_eq!(parse_seconds_ns("0.000000e+00"), Some(0));
        assert_eq!(parse_seconds_ns("12"), Some(12_000_000_000));
        assert_eq!(parse_seconds_ns("-0.5"), Some(-500_000_000));
        assert_eq!(parse_seconds_ns("+.25"), Some(250_000_000));
        assert_eq!(parse_seconds_ns("3."), Some(3_000_000_000));
        assert_eq!(parse_seconds_ns("1E3"), Some(1_000_000_000_000));
        // Rounding below 1 ns, half away from zero.
        assert_eq!(parse_seconds_ns("0.0000000015"), Some(2));
        assert_eq!(parse_seconds_ns("0.0000000014"), Some(1));
        assert_eq!(parse_seconds_ns("-0.0000000015"), Some(-2));
        assert_eq!(parse_seconds_ns("1e-30"), Some(0));
        // Many digits: the kept 30 significant ones are plenty.
        assert_eq!(
            parse_seconds_ns("1.00000000000000000000000000000000000001"),
            Some(1_000_000_000)
        );
        assert_eq!(
            parse_seconds_ns("000000000000000000000000000000000000000001.5"),
            Some(1_500_000_000)
        );
    }

    #[test]
    fn seconds_reject_garbage_and_overflow() {
        for bad in [
            "",
            "-",
            "+",
            ".",
            "e5",
            "1e",
            "1e+",
            "1.2.3",
            "nan",
            "inf",
            "1,5",
            "12s",
            "1e99",
            "9300000000",
            "1 2",
        ] {
            assert_eq!(parse_seconds_ns(bad), None, "{bad:?}");
        }
        // The largest representable time (i64 ns, ~292 years) still parses.
        assert_eq!(parse_seconds_ns("9223372036.854775807"), Some(i64::MAX));
    }

    #[test]
    fn seconds_format_exactly() {
        assert_eq!(
            Timestamp::from_nanos(-1_250_000_000).to_decimal_seconds(),
            "-1.250000000"
        );
        assert_eq!(Timestamp::from_nanos(7).to_decimal_seconds(), "0.000000007");
        let t = Timestamp::from_nanos(1_305_031_098_665_900_001);
        assert_eq!(
            Timestamp::parse_decimal_seconds(&t.to_decimal_seconds()),
            Some(t)
        );
    }
}
