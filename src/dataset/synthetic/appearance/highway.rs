//! The highway's materials: low-contrast asphalt with strictly periodic markings and a chevron
//! gore area, grass fields, hazy hills, galvanised guard rails, trees and truck bodies.
//!
//! The markings repeat exactly (dashes 3 m long every 12 m, chevrons every 4 m): the aliasing a
//! tracker meets on a real highway at 2 .. 3 m per frame. The asphalt's contrast is about a third
//! of the street's.

use nalgebra::Vector3;

use super::{Appearance, Rgb, mix, scale};
use crate::dataset::synthetic::scene::SurfaceHit;
use crate::dataset::synthetic::scene::highway::{LANES_HALF_M, SHOULDER_M};
use crate::dataset::synthetic::texture::{coverage, fbm, hash2, hash3, mix64, unit};

/// Lateral positions of the dashed lane lines, m.
const LANE_LINES_M: [f64; 2] = [-1.75, 1.75];
/// Dash length and period of the lane lines, m.
const DASH_M: f64 = 3.0;
const DASH_PERIOD_M: f64 = 12.0;
/// The gore area: a chevron-striped region on the right shoulder, `GORE_LEN_M` long, starting
/// at `GORE_START_M` and repeating every `GORE_PERIOD_M`.
const GORE_START_M: f64 = 60.0;
const GORE_LEN_M: f64 = 200.0;
const GORE_PERIOD_M: f64 = 1300.0;
/// Chevron period along s and stripe width, m.
const CHEVRON_PERIOD_M: f64 = 4.0;
const CHEVRON_WIDTH_M: f64 = 0.6;
/// Slope of the chevron arms (metres of s per metre of l).
const CHEVRON_SLOPE: f64 = 1.5;

/// Palette of field colours (grass, dry grass, stubble, ploughed soil).
const FIELD_PALETTE: [Rgb; 5] = [
    [0.34, 0.44, 0.20],
    [0.44, 0.48, 0.24],
    [0.58, 0.54, 0.32],
    [0.42, 0.34, 0.24],
    [0.30, 0.40, 0.18],
];

/// Coverage of a periodic stripe `[0, width)` in `x` with period `period` under footprint `fw`.
fn periodic_stripe(x: f64, period: f64, width: f64, fw: f64) -> f64 {
    let r = x - period * (x / period).floor();
    (coverage(r, 0.0, width, fw) + coverage(r - period, 0.0, width, fw)).min(1.0)
}

impl Appearance<'_> {
    pub(super) fn pavement(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let (s, l) = (uv[0], uv[1]);
        let al = l.abs();
        let seed = self.seed ^ 0x7a11_0ad5;
        if al >= SHOULDER_M {
            // Gravel verge.
            let n = fbm(seed ^ 9, s, l, 0.4, 5, 0.6, fw);
            let m = fbm(seed ^ 10, s, l, 4.0, 2, 0.5, fw);
            return scale([0.52, 0.49, 0.44], 1.0 + 0.14 * n + 0.08 * m);
        }
        // Asphalt, worn lighter in the wheel tracks; shoulders a shade darker.
        let grain = fbm(seed, s, l, 0.6, 6, 0.62, fw);
        let mottle = fbm(seed ^ 1, s, l, 5.0, 3, 0.5, fw);
        let patch = fbm(seed ^ 2, s, l, 25.0, 2, 0.5, fw);
        let base = if al < LANES_HALF_M { 0.38 } else { 0.35 };
        let v = base + 0.03 * grain + 0.03 * mottle + 0.02 * patch;
        let mut c = [v * 0.98, v * 0.98, v * 1.02];
        let paint = [0.84, 0.84, 0.80];
        let wear = 0.85 + 0.15 * fbm(seed ^ 3, s, l, 0.8, 4, 0.5, fw);
        let mut cover = 0.0;
        // Dashed lane lines: strictly periodic.
        let along = periodic_stripe(s, DASH_PERIOD_M, DASH_M, fw);
        for x in LANE_LINES_M {
            cover += coverage(l, x - 0.075, x + 0.075, fw) * along;
        }
        // Solid edge lines on both sides of the carriageway.
        cover += coverage(al, LANES_HALF_M, LANES_HALF_M + 0.2, fw);
        // The gore area on the right shoulder: chevrons between a solid outer line.
        let g = s - GORE_START_M;
        let in_gore = g - GORE_PERIOD_M * (g / GORE_PERIOD_M).floor();
        if l < 0.0 && in_gore < GORE_LEN_M && g >= 0.0 {
            let (inner, outer) = (LANES_HALF_M + 0.2, SHOULDER_M - 0.25);
            let mid = 0.5 * (inner + outer);
            let region = coverage(al, inner, outer, fw);
            let q = s + CHEVRON_SLOPE * (al - mid).abs();
            let fq = fw * (1.0 + CHEVRON_SLOPE * CHEVRON_SLOPE).sqrt();
            cover += region * periodic_stripe(q, CHEVRON_PERIOD_M, CHEVRON_WIDTH_M, fq);
            cover += coverage(al, outer, outer + 0.2, fw);
        }
        c = mix(c, paint, cover.min(1.0) * wear);
        c
    }

    pub(super) fn grass(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let (x, y) = (uv[0], uv[1]);
        let seed = self.seed ^ 0x6a55;
        // Fields: cells of about 150 x 110 m with their own crop colour.
        let warp = 25.0 * fbm(seed ^ 1, x, y, 200.0, 2, 0.5, fw);
        let (cx, cy) = (((x + warp) / 150.0).floor(), ((y - warp) / 110.0).floor());
        let cell = hash2(seed, cx as i64, cy as i64);
        let base = FIELD_PALETTE[(cell % FIELD_PALETTE.len() as u64) as usize];
        let fine = fbm(seed ^ 2, x, y, 1.5, 6, 0.6, fw);
        let mid = fbm(seed ^ 3, x, y, 12.0, 3, 0.5, fw);
        scale(base, 0.95 + 0.22 * fine + 0.15 * mid)
    }

    pub(super) fn hill(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let (x, z) = (uv[0], uv[1]);
        let seed = self.seed ^ 0x4111;
        // Distant forest and meadows, washed towards the horizon's blue by the haze.
        let n = fbm(seed, x, z, 120.0, 5, 0.55, fw);
        let forest = fbm(seed ^ 1, x, z, 400.0, 2, 0.5, fw);
        let green = mix(
            [0.40, 0.48, 0.38],
            [0.30, 0.38, 0.32],
            (0.5 + forest).clamp(0.0, 1.0),
        );
        scale(mix(green, [0.62, 0.68, 0.76], 0.35), 1.0 + 0.12 * n)
    }

    pub(super) fn rail(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let (s, h) = (uv[0], uv[1]);
        let n = fbm(self.seed ^ 0x4a11, s, h, 1.2, 4, 0.5, fw);
        // The W-beam's fold: a darker band along the middle of the face.
        let fold = coverage(h, 0.58, 0.67, fw);
        scale([0.66, 0.68, 0.70], (1.0 + 0.08 * n) * (1.0 - 0.35 * fold))
    }

    pub(super) fn trunk(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let n = fbm(self.seed ^ 0x7e, uv[0], uv[1], 0.3, 4, 0.55, fw);
        scale([0.30, 0.23, 0.16], 1.0 + 0.2 * n)
    }

    pub(super) fn foliage(&self, tree: u32, uv: [f64; 2], fw: f64) -> Rgb {
        let h = hash2(self.seed ^ 0xf0, i64::from(tree), 0);
        let tint = unit(h);
        let base = mix([0.16, 0.30, 0.10], [0.30, 0.40, 0.14], tint);
        // Leaf clumps: strong mid-scale contrast, with dark gaps.
        let clumps = fbm(mix64(h), uv[0], uv[1], 1.1, 5, 0.6, fw);
        let gaps = coverage(clumps, -1.0, -0.25, 0.05);
        scale(base, (1.0 + 0.45 * clumps) * (1.0 - 0.5 * gaps))
    }

    pub(super) fn truck_box(&self, car: u32, hit: &SurfaceHit, fw: f64) -> Rgb {
        let seed = self.cars.get(car as usize).map_or(0, |c| c.seed);
        let r = |k: i64| unit(hash3(seed, 7, 0, k));
        let base = if r(0) < 0.6 {
            [0.86, 0.86, 0.84]
        } else {
            mix([0.75, 0.72, 0.62], [0.55, 0.62, 0.72], r(1))
        };
        if hit.normal.dot(&Vector3::new(0.0, 0.0, 1.0)) > 0.9 {
            return scale(base, 0.92);
        }
        let (u, v) = (hit.uv[0], hit.uv[1]);
        // Corrugated panels: ribs every 0.3 m, a dark band along the bottom rail, grime.
        let ribs = periodic_stripe(u, 0.3, 0.05, fw);
        let rail = coverage(v, -1.6, -1.3, fw);
        let grime = fbm(seed, u, v, 1.0, 4, 0.5, fw);
        let c = scale(base, (1.0 - 0.15 * ribs) * (1.0 + 0.06 * grime));
        mix(c, [0.2, 0.2, 0.22], rail)
    }
}
