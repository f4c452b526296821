//! Camera calibration of a sequence and the `intrinsics.txt` file that carries it for layouts
//! without their own calibration format.
//!
//! # `intrinsics.txt`
//! One data line, `fx fy cx cy width height [k1 k2 p1 p2 k3]`: pinhole intrinsics in pixels at
//! the images' native resolution (pixel-centre convention of [`Intrinsics`]), the image size, and
//! optionally the five OpenCV radial-tangential distortion coefficients. `#` starts a comment;
//! blank lines are ignored; any second data line is an error (so a stray edit cannot silently
//! pick the wrong camera). Example:
//! ```text
//! # fx fy cx cy width height k1 k2 p1 p2 k3
//! 517.3 516.5 318.6 255.3 640 480 0.2624 -0.9531 -0.0054 0.0026 1.1633
//! ```

use std::path::Path;

use super::text::{data_lines, parse_f64, parse_side, read_text};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RadialTangential};

/// The file name readers look for next to a sequence's images.
pub const INTRINSICS_FILE: &str = "intrinsics.txt";

/// What a reader knows about the camera whose images it delivers.
///
/// Readers deliver raw (distorted) images together with the distortion; undistortion happens once,
/// when a frame is prepared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Pinhole intrinsics at the images' native resolution.
    pub intrinsics: Intrinsics,
    /// The lens model of the raw images, or `None` when the layout gives none (the images are
    /// taken as already undistorted, e.g. KITTI's rectified ones).
    ///
    /// `Some` with all-zero coefficients is kept distinct from `None` (a file that lists five
    /// zeros writes them back), but both mean "no resampling": use [`Calibration::is_distorted`]
    /// or [`Calibration::lens`] to decide whether to undistort.
    pub distortion: Option<RadialTangential>,
}

impl Calibration {
    /// A pinhole calibration without distortion.
    pub fn pinhole(intrinsics: Intrinsics) -> Self {
        Self {
            intrinsics,
            distortion: None,
        }
    }

    /// True when a distortion model is present and is not the identity.
    pub fn is_distorted(&self) -> bool {
        self.distortion.is_some_and(|d| !d.is_identity())
    }

    /// The distortion to undo, `None` when there is nothing to undo (no model, or the identity).
    pub fn lens(&self) -> Option<RadialTangential> {
        self.distortion.filter(|d| !d.is_identity())
    }

    /// Checks the intrinsics and the distortion coefficients ([`RadialTangential::validate`]).
    pub fn validate(&self) -> Result<()> {
        self.intrinsics.validate()?;
        if let Some(d) = &self.distortion {
            d.validate()?;
        }
        Ok(())
    }

    /// Reads an `intrinsics.txt` file (format in the module docs).
    pub fn read(path: &Path) -> Result<Self> {
        Self::parse(&read_text(path)?, path)
    }

    /// Parses the content of an `intrinsics.txt`; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let lines = data_lines(text);
        let Some(line) = lines.first() else {
            return Err(Error::parse(
                path,
                0,
                "no data line (expected `fx fy cx cy width height [k1 k2 p1 p2 k3]`)",
            ));
        };
        if let Some(extra) = lines.get(1) {
            return Err(Error::parse(
                path,
                extra.number,
                format!(
                    "a second data line (the calibration is the one line at line {})",
                    line.number
                ),
            ));
        }
        let n = line.number;
        let f = &line.fields;
        if f.len() != 6 && f.len() != 11 {
            return Err(Error::parse(
                path,
                n,
                format!(
                    "expected 6 fields (fx fy cx cy width height) or 11 (... k1 k2 p1 p2 k3), found {}",
                    f.len()
                ),
            ));
        }
        let fx = parse_f64(path, n, f[0], "fx")?;
        let fy = parse_f64(path, n, f[1], "fy")?;
        let cx = parse_f64(path, n, f[2], "cx")?;
        let cy = parse_f64(path, n, f[3], "cy")?;
        let width = parse_side(path, n, f[4], "width")?;
        let height = parse_side(path, n, f[5], "height")?;
        let intrinsics = Intrinsics::new(fx, fy, cx, cy, width, height)
            .map_err(|e| Error::parse(path, n, e.to_string()))?;
        let distortion = if f.len() == 11 {
            let mut d = [0.0; 5];
            for (k, (slot, name)) in d.iter_mut().zip(["k1", "k2", "p1", "p2", "k3"]).enumerate() {
                *slot = parse_f64(path, n, f[6 + k], name)?;
            }
            Some(
                RadialTangential::from_opencv(d)
                    .map_err(|e| Error::parse(path, n, e.to_string()))?,
            )
        } else {
            None
        };
        Ok(Self {
            intrinsics,
            distortion,
        })
    }

    /// The `intrinsics.txt` content (a header comment and the data line). Numbers are written
    /// in Rust's shortest round-trip form, so [`Calibration::parse`] gives back the same values.
    pub fn to_text(&self) -> String {
        let k = &self.intrinsics;
        let mut out = String::from("# fx fy cx cy width height");
        if self.distortion.is_some() {
            out.push_str(" k1 k2 p1 p2 k3");
        }
        out.push('\n');
        out.push_str(&format!(
            "{} {} {} {} {} {}",
            k.fx, k.fy, k.cx, k.cy, k.width, k.height
        ));
        if let Some(d) = &self.distortion {
            for c in d.to_opencv() {
                out.push_str(&format!(" {c}"));
            }
        }
        out.push('\n');
        out
    }

    /// Writes an `intrinsics.txt` file. Errors (without writing) on an invalid calibration.
    pub fn write(&self, path: &Path) -> Result<()> {
        self.validate()?;
        std::fs::write(path, self.to_text()).map_err(|e| Error::io(path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("intrinsics.txt")
    }

    #[test]
    fn parses_with_and_without_distortion() {
        let c = Calibration::parse("# cam\n707.0912 707.0912 601.8873 183.1104 1226 370\n", p())
            .unwrap();
        assert_eq!(
            c.intrinsics,
            Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).unwrap()
        );
        assert_eq!(c.distortion, None);
        assert!(!c.is_distorted());
        assert_eq!(c.lens(), None);

        let c = Calibration::parse(
            "\n517.3 516.5 318.6 255.3 640 480 0.2624 -0.9531 -0.0054 0.0026 1.1633 # fr1\n",
            p(),
        )
        .unwrap();
        let d = c.distortion.unwrap();
        assert_eq!(
            (d.k1, d.k2, d.p1, d.p2, d.k3),
            (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
        );
        assert!(c.is_distorted());
        assert_eq!(c.lens(), Some(d));

        // Five zeros: a model is present (and written back) but there is nothing to undo.
        let c = Calibration::parse("1 1 0 0 10 10 0 0 0 -0 0\n", p()).unwrap();
        assert_eq!(c.distortion, Some(RadialTangential::none()));
        assert!(!c.is_distorted());
        assert_eq!(c.lens(), None);
        assert!(c.to_text().contains("k1 k2 p1 p2 k3"));
    }

    #[test]
    fn write_then_read_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(INTRINSICS_FILE);
        let c = Calibration {
            intrinsics: Intrinsics::new(
                1.0 / 3.0 * 1000.0,
                517.3,
                318.600000000001,
                255.3,
                640,
                480,
            )
            .unwrap(),
            distortion: Some(
                RadialTangential::from_opencv([0.1 + 0.2, -1e-17, 0.0, -0.0026, 1.1633]).unwrap(),
            ),
        };
        c.write(&path).unwrap();
        assert_eq!(Calibration::read(&path).unwrap(), c);
        let plain = Calibration::pinhole(c.intrinsics);
        plain.write(&path).unwrap();
        assert_eq!(Calibration::read(&path).unwrap(), plain);
    }

    #[test]
    fn bad_files_name_file_and_line() {
        let cases = [
            ("", 0, "no data line"),
            ("# only a comment\n", 0, "no data line"),
            ("1 1 0 0 10\n", 1, "expected 6 fields"),
            ("\n1 1 0 0 10 10 0.1\n", 2, "found 7"),
            ("1 1 0 0 10 10\n1 1 0 0 10 10\n", 2, "second data line"),
            ("1 x 0 0 10 10\n", 1, "fy 'x'"),
            ("1 1 nan 0 10 10\n", 1, "cx 'nan'"),
            ("1 1 0 0 10.5 10\n", 1, "width"),
            ("1 1 0 0 10 0\n", 1, "height"),
            ("-1 1 0 0 10 10\n", 1, "fx"),
            ("1 1 0 0 10 10 0 0 0 0 inf\n", 1, "k3 'inf'"),
            ("# c\n\n1 1 0 0 10 10 0 NaN 0 0 0\n", 3, "k2 'NaN'"),
            ("1 1 0 0 10 10 0 0 x 0 0\n", 1, "p1 'x'"),
        ];
        for (text, line, needle) in cases {
            let e = Calibration::parse(text, p()).unwrap_err().to_string();
            assert!(
                e.contains(&format!("intrinsics.txt:{line}")),
                "{text:?}: {e}"
            );
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let e = Calibration::read(Path::new("/nonexistent/intrinsics.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/intrinsics.txt"), "{e}");
    }

    #[test]
    fn writer_refuses_invalid_calibration() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(INTRINSICS_FILE);
        let mut c = Calibration::pinhole(Intrinsics::new(1.0, 1.0, 0.0, 0.0, 4, 4).unwrap());
        // The fields are public, so an invalid model can be built without its constructor.
        c.distortion = Some(RadialTangential {
            k2: f64::NAN,
            ..RadialTangential::none()
        });
        assert!(c.write(&path).is_err());
        assert!(!path.exists());
    }
}
