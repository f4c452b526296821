//! Frame timestamps: `times.txt` files (seconds, one per line) and uniform clocks.
//!
//! Seconds appear only in the files; everything returned is [`Timestamp`] (integer ns).

use std::path::Path;

use super::text::{data_lines, expect_fields, read_text};
use crate::error::{Error, Result};
use crate::time::Timestamp;
use crate::time::parse_seconds_ns;

/// Reads a `times.txt`: one timestamp in seconds per non-blank line (`#` comments allowed), strictly
/// increasing. Used by the KITTI, folder and Waymo layouts.
pub fn read_times_file(path: &Path) -> Result<Vec<Timestamp>> {
    let text = read_text(path)?;
    let mut out: Vec<Timestamp> = Vec::new();
    let mut previous_line = 0;
    for line in data_lines(&text) {
        expect_fields(path, &line, 1, "timestamp in seconds")?;
        let t = parse_timestamp(path, line.number, line.fields[0])?;
        if let Some(&prev) = out.last() {
            check_after(path, line.number, t, prev, previous_line)?;
        }
        out.push(t);
        previous_line = line.number;
    }
    if out.is_empty() {
        return Err(Error::parse(path, 0, "no timestamps in the file"));
    }
    Ok(out)
}

/// `n` timestamps at `rate_hz`: `t_i = round(i * 1e9 / rate_hz)` ns, starting at 0.
pub fn uniform_timestamps(n: usize, rate_hz: f64) -> Result<Vec<Timestamp>> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::invalid(
            "frame rate",
            format!("{rate_hz} Hz is not a positive finite rate"),
        ));
    }
    let period_ns = 1e9 / rate_hz;
    let last_ns = period_ns * n.saturating_sub(1) as f64;
    if !last_ns.is_finite() || last_ns >= 9.2e18 {
        return Err(Error::invalid(
            "frame rate",
            format!("{n} frames at {rate_hz} Hz overflow the nanosecond clock"),
        ));
    }
    if n > 1 && period_ns < 1.0 {
        return Err(Error::invalid(
            "frame rate",
            format!("{rate_hz} Hz gives frames less than 1 ns apart"),
        ));
    }
    Ok((0..n)
        .map(|i| Timestamp::from_nanos((i as f64 * period_ns).round() as i64))
        .collect())
}

/// Parses one timestamp field in seconds.
pub(crate) fn parse_timestamp(path: &Path, line: usize, field: &str) -> Result<Timestamp> {
    parse_seconds_ns(field)
        .map(Timestamp::from_nanos)
        .ok_or_else(|| {
            Error::parse(
                path,
                line,
                format!("timestamp '{field}' is not a number of seconds within the i64 ns range"),
            )
        })
}

/// Errors unless `t` is strictly after `prev` (read at `prev_line`).
pub(crate) fn check_after(
    path: &Path,
    line: usize,
    t: Timestamp,
    prev: Timestamp,
    prev_line: usize,
) -> Result<()> {
    if t <= prev {
        return Err(Error::parse(
            path,
            line,
            format!(
                "timestamp {t} is not after the previous one ({prev}, line {prev_line}); timestamps \
                 must increase strictly"
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn times_file_reads_seconds_to_nanoseconds() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "times.txt",
            "# t\n0.000000e+00\n\n1.044989e-01\n0.2\n",
        );
        let t = read_times_file(&p).unwrap();
        assert_eq!(
            t,
            vec![Timestamp(0), Timestamp(104_498_900), Timestamp(200_000_000)]
        );
    }

    #[test]
    fn times_file_errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            ("0\n0.1\n0.1\n", 3, "not after"),
            ("0\n0.2\n\n0.1\n", 4, "line 2"),
            ("0\nabc\n", 2, "not a number"),
            ("0\nnan\n", 2, "not a number"),
            ("0\n0.1 0.2\n", 2, "expected 1 fields"),
        ];
        for (text, line, needle) in cases {
            let p = write(dir.path(), "t.txt", text);
            let e = read_times_file(&p).unwrap_err().to_string();
            assert!(e.contains(&format!("t.txt:{line}")), "{e}");
            assert!(e.contains(needle), "{e}");
        }
        let p = write(dir.path(), "empty.txt", "# nothing\n");
        assert!(read_times_file(&p).is_err());
        let e = read_times_file(&dir.path().join("missing.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.txt"), "{e}");
    }

    #[test]
    fn uniform_clock() {
        let t = uniform_timestamps(4, 10.0).unwrap();
        assert_eq!(
            t,
            vec![
                Timestamp(0),
                Timestamp(100_000_000),
                Timestamp(200_000_000),
                Timestamp(300_000_000)
            ]
        );
        // 30 Hz: rounded per frame, no drift accumulation.
        let t = uniform_timestamps(31, 30.0).unwrap();
        assert_eq!(t[30], Timestamp(1_000_000_000));
        assert_eq!(t[1], Timestamp(33_333_333));
        assert!(uniform_timestamps(0, 10.0).unwrap().is_empty());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 2e9] {
            assert!(uniform_timestamps(3, bad).is_err(), "{bad}");
        }
        assert!(uniform_timestamps(usize::MAX, 1e-3).is_err());
    }
}
