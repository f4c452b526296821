//! The map's background model: one learnable linear-RGB colour composited behind the Gaussians
//! (the rasterizer's `T_final x background`), so that the sky of an outdoor frame, a third of
//! the image, renders as sky instead of black.
//!
//! The reference renders on black and has no sky handling (it even inserts sky points: its
//! pointmap insertion applies no confidence or sky mask); this is ours.
//!
//! - The colour is optimised with the bundle adjustment through the rasterizer's
//!   `dL/dbackground` (Adam, its own moments kept across keyframes: it belongs to the map).
//! - Where a view has a **sky mask** (1 = sky), the mapping loss adds
//!   `sky_opacity_weight x mean_p(sky_p x opacity_p)`, which drives Gaussians out of the sky so
//!   that the background shows there, and [`Background::initialise_from_sky`] can start the
//!   colour at the mean observed sky colour.
//! - The colour is clamped to `[0, 1]` after each step (a background outside the displayable
//!   range is never what the images show).

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;
use crate::optim::{AdamHyper, SmallAdam};

/// Settings of the background model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackgroundConfig {
    /// Whether the colour is optimised (false: it stays at its initial value, e.g. black as the
    /// reference).
    pub learnable: bool,
    /// Initial colour, linear RGB.
    pub initial: [f32; 3],
    /// Adam learning rate of the colour (0.01, as the exposure's).
    pub lr: f64,
    /// Weight of the sky-opacity term where a view has a sky mask (0 disables it).
    pub sky_opacity_weight: f32,
}

impl Default for BackgroundConfig {
    /// Learnable, starting black, lr 0.01, sky-opacity weight 0.1.
    fn default() -> Self {
        Self {
            learnable: true,
            initial: [0.0; 3],
            lr: 0.01,
            sky_opacity_weight: 0.1,
        }
    }
}

impl BackgroundConfig {
    /// Checks every field (errors name it).
    pub fn validate(&self) -> Result<()> {
        if !self.initial.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                "background.initial",
                format!("{:?} is not finite", self.initial),
            ));
        }
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return Err(Error::invalid(
                "background.lr",
                format!("{} is not finite and >= 0", self.lr),
            ));
        }
        if !(self.sky_opacity_weight.is_finite() && self.sky_opacity_weight >= 0.0) {
            return Err(Error::invalid(
                "background.sky_opacity_weight",
                format!("{} is not finite and >= 0", self.sky_opacity_weight),
            ));
        }
        Ok(())
    }
}

/// The learnable background colour and its optimiser state.
#[derive(Debug, Clone, PartialEq)]
pub struct Background {
    config: BackgroundConfig,
    color: [f32; 3],
    adam: SmallAdam<3>,
}

impl Background {
    /// A background at `config.initial`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an invalid configuration.
    pub fn new(config: BackgroundConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            color: config.initial,
            adam: SmallAdam::new([config.lr; 3], AdamHyper::TORCH_DEFAULT)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &BackgroundConfig {
        &self.config
    }

    /// The current colour (linear RGB), to put in `RenderOptions::background`.
    pub fn color(&self) -> [f32; 3] {
        self.color
    }

    /// Sets the colour (clamped to [0, 1]) and clears the optimiser's moments.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite colour; nothing changes then.
    pub fn set_color(&mut self, color: [f32; 3]) -> Result<()> {
        if !color.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                "background colour",
                format!("{color:?} is not finite"),
            ));
        }
        self.color = color.map(|v| v.clamp(0.0, 1.0));
        self.adam.reset();
        Ok(())
    }

    /// Sets the colour to the mean of `images` over their sky pixels (`sky > 0.5`); returns the
    /// number of sky pixels used, and leaves the colour unchanged when there are none.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] when a mask's size differs from its image's or an image lacks
    /// three channels.
    pub fn initialise_from_sky(&mut self, images: &[(&ImageF32, &ImageF32)]) -> Result<usize> {
        let mut sum = [0.0f64; 3];
        let mut count = 0usize;
        for (k, (img, sky)) in images.iter().enumerate() {
            check_mask(img, sky, &format!("sky mask {k}"))?;
            for (p, &s) in sky.data().iter().enumerate() {
                if s > 0.5 {
                    for (c, acc) in sum.iter_mut().enumerate() {
                        *acc += f64::from(img.plane(c)[p]);
                    }
                    count += 1;
                }
            }
        }
        if count > 0 {
            self.set_color(sum.map(|v| (v / count as f64) as f32))?;
        }
        Ok(count)
    }

    /// One Adam step on `dL/dbackground`; a no-op when not learnable.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite gradient; nothing changes then.
    pub fn step(&mut self, grad: &[f64; 3]) -> Result<()> {
        if !self.config.learnable {
            return Ok(());
        }
        let delta = self.adam.step(grad)?;
        for (c, d) in self.color.iter_mut().zip(delta) {
            *c = (f64::from(*c) + d).clamp(0.0, 1.0) as f32;
        }
        Ok(())
    }
}

/// Checks that a 1-channel mask matches a 3-channel image's size.
pub(crate) fn check_mask(img: &ImageF32, mask: &ImageF32, what: &str) -> Result<()> {
    if img.channels() < 3
        || mask.channels() != 1
        || (mask.width(), mask.height()) != (img.width(), img.height())
    {
        return Err(Error::size_mismatch(
            what,
            format!(
                "{}x{}x1 (with a 3-channel image)",
                img.width(),
                img.height()
            ),
            format!("{}x{}x{}", mask.width(), mask.height(), mask.channels()),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn initialise_from_sky_takes_the_mean_sky_colour() {
        let mut img = ImageF32::zeros(4, 2, 3).unwrap();
        let mut sky = ImageF32::zeros(4, 2, 1).unwrap();
        for x in 0..4 {
            sky.set(x, 0, 0, 1.0);
            for (c, v) in [0.4f32, 0.6, 0.9].iter().enumerate() {
                img.set(x, 0, c, *v + 0.01 * x as f32);
                img.set(x, 1, c, 0.1);
            }
        }
        let mut bg = Background::new(BackgroundConfig::default()).unwrap();
        assert_eq!(bg.initialise_from_sky(&[(&img, &sky)]).unwrap(), 4);
        let c = bg.color();
        for (a, b) in c.iter().zip([0.415f32, 0.615, 0.915]) {
            assert!((a - b).abs() < 1e-6, "{c:?}");
        }
        let bad = ImageF32::zeros(3, 2, 1).unwrap();
        assert!(bg.initialise_from_sky(&[(&img, &bad)]).is_err());
        let none = ImageF32::zeros(4, 2, 1).unwrap();
        assert_eq!(bg.initialise_from_sky(&[(&img, &none)]).unwrap(), 0);
        assert_eq!(bg.color(), c);
    }

    #[test]
    fn step_descends_and_clamps_and_can_be_frozen() {
        let mut bg = Background::new(BackgroundConfig::default()).unwrap();
        // d/dc of 0.5 |c - target|^2.
        let target = [0.3f64, 0.7, 1.4];
        for _ in 0..400 {
            let c = bg.color();
            let g = [0, 1, 2].map(|k| f64::from(c[k]) - target[k]);
            bg.step(&g).unwrap();
        }
        let c = bg.color();
        assert!(
            (c[0] - 0.3).abs() < 0.02 && (c[1] - 0.7).abs() < 0.02,
            "{c:?}"
        );
        assert_eq!(c[2], 1.0);
        assert!(bg.step(&[f64::NAN, 0.0, 0.0]).is_err());
        let mut frozen = Background::new(BackgroundConfig {
            learnable: false,
            ..BackgroundConfig::default()
        })
        .unwrap();
        frozen.step(&[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(frozen.color(), [0.0; 3]);
        assert!(
            Background::new(BackgroundConfig {
                lr: -1.0,
                ..BackgroundConfig::default()
            })
            .is_err()
        );
    }
}
