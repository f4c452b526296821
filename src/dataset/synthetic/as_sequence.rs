//! The synthetic street (or highway) as a [`Sequence`], so frame lists, the CLI and the pipeline
//! read it like any recorded dataset (ground truth included).

use image::RgbImage;

use super::SyntheticStreet;
use crate::dataset::{Calibration, FrameInfo, Sequence};
use crate::error::Result;

impl Sequence for SyntheticStreet {
    fn description(&self) -> String {
        let k = self.intrinsics();
        let scene = self.config().scene.name();
        format!(
            "synthetic {scene} ({} frames, {}x{})",
            self.len(),
            k.width,
            k.height
        )
    }

    fn len(&self) -> usize {
        SyntheticStreet::len(self)
    }

    fn calibration(&self) -> Calibration {
        // Rendered through an ideal pinhole: no distortion.
        Calibration::pinhole(SyntheticStreet::intrinsics(self))
    }

    fn has_ground_truth(&self) -> bool {
        true
    }

    fn camera_height_m(&self) -> Option<f64> {
        Some(self.drive.camera_height_m)
    }

    fn info(&self, index: usize) -> Result<FrameInfo> {
        Ok(FrameInfo {
            source_index: index,
            timestamp: self.timestamp(index)?,
            ground_truth_t_cw: Some(self.t_cw(index)?),
        })
    }

    fn image(&self, index: usize) -> Result<RgbImage> {
        Ok(self.render(index)?.rgb)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synthetic::writer::{DepthFormat, ImageFormat, Layout, WriteOptions};
    use crate::dataset::synthetic::{SyntheticConfig, writer::write_sequence};
    use crate::dataset::{KittiCamera, TumOptions, open_kitti, open_tum};

    fn street() -> SyntheticStreet {
        SyntheticStreet::new(SyntheticConfig {
            width: 64,
            height: 40,
            frames: 4,
            supersampling: 3,
            ..SyntheticConfig::default()
        })
        .unwrap()
    }

    fn assert_pose_close(a: &crate::geometry::Se3, b: &crate::geometry::Se3, tol: f64) {
        let d = (a.matrix() - b.matrix()).abs().max();
        assert!(d < tol, "poses differ by {d}");
    }

    /// What the writer puts on disk reads back through the real TUM and KITTI readers: same
    /// images, timestamps and ground truth (KITTI's relative to the first camera).
    #[test]
    fn written_layouts_read_back_through_the_readers() {
        let s = street();
        let dir = tempfile::tempdir().unwrap();
        for layout in [Layout::Tum, Layout::Kitti] {
            let out = dir.path().join(format!("{layout:?}"));
            let opts = WriteOptions {
                layout,
                image_format: ImageFormat::Png,
                depth: DepthFormat::None,
            };
            write_sequence(&s, &out, &opts, |_, _| {}).unwrap();
            let seq = match layout {
                Layout::Tum => open_tum(
                    &out,
                    &TumOptions {
                        max_time_diff_s: 1e-3,
                    },
                )
                .unwrap(),
                Layout::Kitti => {
                    open_kitti(&out.join("sequences/00"), KittiCamera::Colour2).unwrap()
                }
            };
            assert_eq!(Sequence::len(&seq), s.len());
            let k_read = seq.intrinsics();
            let k = s.intrinsics();
            assert_eq!((k_read.width, k_read.height), (k.width, k.height));
            assert!((k_read.fx - k.fx).abs() < 1e-6 && (k_read.cx - k.cx).abs() < 1e-6);
            let t_cw0 = s.t_cw(0).unwrap();
            for i in 0..s.len() {
                let read = seq.frame(i).unwrap();
                assert_eq!(
                    read.image,
                    s.image(i).unwrap(),
                    "{layout:?} frame {i} image"
                );
                let gt = read.ground_truth_t_cw.expect("ground truth");
                let expected = match layout {
                    Layout::Tum => s.t_cw(i).unwrap(),
                    // KITTI poses are T_world_cam with world = camera 0.
                    Layout::Kitti => s.t_cw(i).unwrap() * t_cw0.inverse(),
                };
                assert_pose_close(&gt, &expected, 1e-6);
                let dt = (read.timestamp.nanos() - s.timestamp(i).unwrap().nanos()).abs();
                assert!(dt < 1_000, "{layout:?} frame {i} timestamp off by {dt} ns");
            }
        }
    }

    #[test]
    fn sequence_view_matches_the_generator() {
        let s = street();
        assert!(Sequence::has_ground_truth(&s));
        assert_eq!(
            s.info(2).unwrap().ground_truth_t_cw,
            Some(s.t_cw(2).unwrap())
        );
        assert!(s.info(4).is_err(), "out-of-range frame must be an error");
    }
}
