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

#[cfg(test)]
mod tests {
    use super::*;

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
