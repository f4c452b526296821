//! Image processing: planar f32 images and the image operators the pipeline needs.
//!
//! Named `imgproc` so it never shadows the `image` crate.

pub mod corners;
pub mod frame;
pub mod image;
pub mod klt;
pub mod masks;
pub mod pixels;
pub mod pyramid;
pub mod resample;
pub mod ssim;
pub mod undistort;

pub use self::frame::{FrameConfig, FramePreparer, PreparedFrame, PyramidLevel, WorkingSize};
pub use self::image::ImageF32;
pub use self::pixels::{ImageView, PixelFormat};
pub use self::resample::AreaResampler;
pub use self::undistort::UndistortMap;
