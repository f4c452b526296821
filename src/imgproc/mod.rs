//! Image processing: planar f32 images and the image operators the pipeline needs.
//!
//! Named `imgproc` so it never shadows the `image` crate.

pub mod corners;
pub mod image;
pub mod klt;
pub mod pyramid;
pub mod ssim;
pub mod undistort;

pub use self::image::ImageF32;
pub use self::undistort::UndistortMap;
