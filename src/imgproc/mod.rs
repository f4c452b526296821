//! Image processing: planar f32 images and the image operators the pipeline needs.
//!
//! Named `imgproc` so it never shadows the `image` crate.

pub(crate) mod corners;
pub(crate) mod frame;
pub(crate) mod image;
pub(crate) mod klt;
pub(crate) mod masks;
pub(crate) mod pixels;
pub(crate) mod pyramid;
pub(crate) mod resample;
pub(crate) mod ssim;
pub(crate) mod undistort;

pub(crate) use self::frame::{FrameConfig, FramePreparer, PreparedFrame, WorkingSize};
pub use self::image::ImageF32;
pub use self::pixels::{ImageView, PixelFormat};
pub(crate) use self::undistort::UndistortMap;
