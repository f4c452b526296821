//! Line-oriented text parsing shared by every reader in [`crate::dataset`].
//!
//! All the text formats the readers accept follow the same rules, written once here:
//! - lines are numbered from 1 in error messages;
//! - `#` starts a comment that runs to the end of the line (a whole-line comment or a trailing one);
//! - blank lines (after removing the comment) are ignored;
//! - fields are separated by any run of ASCII whitespace;
//! - numbers must be finite (`nan`, `inf` are rejected, although Rust's parser accepts them).

use std::path::Path;

use crate::error::{Error, Result};

/// One non-blank line of a text file, comment removed.
pub(crate) struct DataLine<'a> {
    /// 1-based line number in the file.
    pub number: usize,
    /// The fields of the line (at least one).
    pub fields: Vec<&'a str>,
}

/// Reads a whole text file, naming it in the error.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// The non-blank lines of `text`, comments removed, split into fields.
pub(crate) fn data_lines(text: &str) -> Vec<DataLine<'_>> {
    text.lines()
        .enumerate()
        .filter_map(|(i, line)| {
            let content = match line.find('#') {
                Some(p) => &line[..p],
                None => line,
            };
            let fields: Vec<&str> = content.split_ascii_whitespace().collect();
            (!fields.is_empty()).then_some(DataLine {
                number: i + 1,
                fields,
            })
        })
        .collect()
}

/// Checks that a line has exactly `n` fields; `layout` describes them for the message.
pub(crate) fn expect_fields(
    path: &Path,
    line: &DataLine<'_>,
    n: usize,
    layout: &str,
) -> Result<()> {
    if line.fields.len() != n {
        return Err(Error::parse(
            path,
            line.number,
            format!(
                "expected {n} fields ({layout}), found {}",
                line.fields.len()
            ),
        ));
    }
    Ok(())
}

/// Parses a finite `f64`; `what` names the field in the message.
pub(crate) fn parse_f64(path: &Path, line: usize, field: &str, what: &str) -> Result<f64> {
    match field.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(Error::parse(
            path,
            line,
            format!("{what} '{field}' is not a finite number"),
        )),
        Err(_) => Err(Error::parse(
            path,
            line,
            format!("{what} '{field}' is not a number"),
        )),
    }
}

/// Parses a positive image side length (a plain integer, no sign, no decimal point).
pub(crate) fn parse_side(path: &Path, line: usize, field: &str, what: &str) -> Result<u32> {
    match field.parse::<u32>() {
        Ok(v) if v > 0 => Ok(v),
        _ => Err(Error::parse(
            path,
            line,
            format!("{what} '{field}' is not a positive integer"),
        )),
    }
}

/// Parses a decimal number of seconds (`12`, `-0.5`, `1305031102.175304`, `1.044989e-01`) into
/// integer nanoseconds, exactly (rounded half away from zero below 1 ns).
///
/// Parsing the decimal text directly instead of going through `f64` matters for Unix-epoch
/// timestamps such as TUM's: an `f64` near 1.3e9 s resolves only ~0.24 us, so a round trip through
/// it would move timestamps by up to ~120 ns.
pub(crate) fn parse_seconds_ns(s: &str) -> Option<i64> {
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
    fn data_lines_skip_comments_and_blanks() {
        let text = "# header\n\n 1 2 # trailing\n   \n3\t4\n#\n";
        let lines = data_lines(text);
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].number, 3);
        assert_eq!(lines[0].fields, vec!["1", "2"]);
        assert_eq!(lines[1].number, 5);
        assert_eq!(lines[1].fields, vec!["3", "4"]);
    }

    #[test]
    fn numbers_must_be_finite() {
        let p = Path::new("x.txt");
        assert!(parse_f64(p, 1, "1.5e3", "fx").is_ok());
        for bad in ["nan", "NaN", "inf", "-infinity", "1e999", "abc"] {
            let e = parse_f64(p, 7, bad, "fx").unwrap_err();
            assert!(e.to_string().contains("x.txt:7"), "{e}");
        }
        assert_eq!(parse_side(p, 1, "640", "width").ok(), Some(640));
        for bad in ["0", "-1", "640.0", "1e3"] {
            assert!(parse_side(p, 1, bad, "width").is_err(), "{bad}");
        }
    }
}
