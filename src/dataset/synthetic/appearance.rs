//! What the street (and, in `highway`, the highway) looks like: albedo of every material as a
//! function of its surface coordinates, fixed Lambertian sun-and-sky shading, and the sky.
//!
//! Nothing here depends on the viewing direction except the band limiting (the footprint), so a
//! surface point has the same colour from every camera: the scene is photometrically
//! consistent, the property the multi-view test checks.

use nalgebra::Vector3;

use super::scene::{Block, Car, KERB_M, KERB_WIDTH_M, LANES_HALF_M, Material, SurfaceHit};
use super::texture::{coverage, fbm, hash2, hash3, mix64, unit};

mod highway;

/// Linear-ish RGB in [0, 1] (display values; no tone mapping).
pub(crate) type Rgb = [f64; 3];

/// Direction towards the sun (world, unit): azimuth 30 degrees, elevation 40 degrees.
fn sun_dir() -> Vector3<f64> {
    let (az, el) = (30f64.to_radians(), 40f64.to_radians());
    Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
}

fn mix(a: Rgb, b: Rgb, w: f64) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

fn scale(a: Rgb, k: f64) -> Rgb {
    [a[0] * k, a[1] * k, a[2] * k]
}

/// The sky's colour in a world direction (unit): a vertical gradient with a glow round the sun.
pub(crate) fn sky(dir: &Vector3<f64>) -> Rgb {
    let horizon = [0.80, 0.85, 0.92];
    let zenith = [0.30, 0.50, 0.82];
    let elev = dir.z.clamp(-1.0, 1.0).asin().max(0.0);
    let w = (elev / std::f64::consts::FRAC_PI_2).powf(0.55);
    let base = mix(horizon, zenith, w);
    let glow = dir.dot(&sun_dir()).max(0.0).powi(12) * 0.25;
    [
        (base[0] + glow).min(1.0),
        (base[1] + glow * 0.9).min(1.0),
        (base[2] + glow * 0.7).min(1.0),
    ]
}

/// Palette of facade base colours (plaster, brick, stone, concrete, painted).
const FACADE_PALETTE: [Rgb; 10] = [
    [0.78, 0.72, 0.62],
    [0.62, 0.34, 0.26],
    [0.70, 0.68, 0.64],
    [0.55, 0.55, 0.57],
    [0.82, 0.78, 0.70],
    [0.48, 0.40, 0.34],
    [0.74, 0.60, 0.44],
    [0.60, 0.66, 0.70],
    [0.86, 0.84, 0.80],
    [0.66, 0.50, 0.42],
];

/// Palette of car colours.
const CAR_PALETTE: [Rgb; 8] = [
    [0.62, 0.08, 0.07],
    [0.12, 0.22, 0.50],
    [0.72, 0.73, 0.75],
    [0.07, 0.07, 0.08],
    [0.88, 0.88, 0.86],
    [0.15, 0.35, 0.20],
    [0.45, 0.45, 0.47],
    [0.80, 0.62, 0.15],
];

/// Everything the shading of one sample needs besides the hit.
pub(crate) struct Appearance<'a> {
    pub blocks: &'a [Block],
    pub cars: &'a [Car],
    pub seed: u64,
}

impl Appearance<'_> {
    /// The shaded colour of a surface hit; `footprint_m` is the sample spacing on the surface.
    pub fn shade(&self, hit: &SurfaceHit, footprint_m: f64) -> Rgb {
        let albedo = match hit.material {
            Material::Ground => self.ground(hit.uv, footprint_m),
            Material::Facade { block } => self.facade(block, hit.uv, footprint_m),
            Material::Wall { block } => self.wall(block, hit.uv, footprint_m),
            Material::EndWall => self.end_wall(hit.uv, footprint_m),
            Material::CarBody { car } => self.car_body(car, hit.uv, footprint_m),
            Material::CarCabin { car } => self.car_cabin(car, hit, footprint_m),
            Material::Wheel => [0.06, 0.06, 0.065],
            Material::Pole => {
                let n = fbm(
                    self.seed ^ 0x90,
                    hit.uv[0],
                    hit.uv[1],
                    1.5,
                    4,
                    0.5,
                    footprint_m,
                );
                scale([0.42, 0.43, 0.45], 1.0 + 0.12 * n)
            }
            Material::Lamp => [0.25, 0.26, 0.28],
            Material::Pavement => self.pavement(hit.uv, footprint_m),
            Material::Grass => self.grass(hit.uv, footprint_m),
            Material::Hill => self.hill(hit.uv, footprint_m),
            Material::Rail => self.rail(hit.uv, footprint_m),
            Material::RailPost => [0.34, 0.35, 0.37],
            Material::Trunk => self.trunk(hit.uv, footprint_m),
            Material::Foliage { tree } => self.foliage(tree, hit.uv, footprint_m),
            Material::TruckBox { car } => self.truck_box(car, hit, footprint_m),
        };
        // Lambert with a sky ambient term; the normal comes from the analytic road frame, so
        // the shading is smooth across tessellation edges.
        let light = 0.55 + 0.5 * hit.normal.dot(&sun_dir()).max(0.0);
        scale(albedo, light)
    }

    fn ground(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let (s, l) = (uv[0], uv[1]);
        let al = l.abs();
        let seed = self.seed ^ 0x6a09_e667;
        if al < KERB_M {
            // Asphalt: fine grain, mid-scale mottling and large repaired patches.
            let grain = fbm(seed, s, l, 0.6, 6, 0.62, fw);
            let mottle = fbm(seed ^ 1, s, l, 5.0, 3, 0.5, fw);
            let patch = fbm(seed ^ 2, s, l, 18.0, 2, 0.5, fw);
            let v = 0.30 + 0.09 * grain + 0.08 * mottle + 0.06 * patch;
            let mut c = [v * 0.97, v * 0.98, v * 1.03];
            // Lane markings: dashed centre line (3 m dashes every 9 m, each dash's start jittered
            // so the pattern is not periodic) and solid edge lines; worn by noise.
            let paint = [0.86, 0.86, 0.82];
            let wear = 0.8 + 0.2 * fbm(seed ^ 3, s, l, 0.8, 4, 0.5, fw);
            let dash = (s / 9.0).floor();
            let j = 0.8 * unit(hash2(seed, dash as i64, 7));
            let along = coverage(s - dash * 9.0, j, j + 3.0, fw);
            let centre = coverage(l, -0.075, 0.075, fw) * along;
            let edge_in = LANES_HALF_M - 0.2;
            let edge = coverage(al, edge_in, edge_in + 0.15, fw);
            c = mix(c, paint, (centre + edge).min(1.0) * wear);
            c
        } else if al < KERB_M + KERB_WIDTH_M {
            let n = fbm(seed ^ 4, s, l, 1.0, 5, 0.5, fw);
            scale([0.66, 0.65, 0.62], 1.0 + 0.08 * n)
        } else {
            // Sidewalk: pale concrete with stains.
            let n = fbm(seed ^ 5, s, l, 1.2, 6, 0.6, fw);
            let stain = fbm(seed ^ 6, s, l, 9.0, 2, 0.5, fw);
            scale([0.58, 0.56, 0.52], 1.0 + 0.2 * n + 0.12 * stain)
        }
    }

    fn block_colour(&self, block: &Block) -> Rgb {
        let h = mix64(block.seed);
        let base = FACADE_PALETTE[(h % FACADE_PALETTE.len() as u64) as usize];
        let tint = 0.9 + 0.2 * unit(mix64(h));
        scale(base, tint)
    }

    fn facade(&self, block: u32, uv: [f64; 2], fw: f64) -> Rgb {
        let Some(b) = self.blocks.get(block as usize) else {
            return [0.5, 0.5, 0.5];
        };
        let (x, h) = (uv[0], uv[1]);
        let seed = b.seed;
        let r = |k: i64| unit(hash2(seed, k, 0));
        let base = self.block_colour(b);
        let grain = fbm(seed, x, h, 0.9 + 1.5 * r(1), 6, 0.55, fw);
        let broad = fbm(seed ^ 1, x, h, 6.0, 2, 0.5, fw);
        let mut c = scale(base, 1.0 + 0.18 * grain + 0.12 * broad);
        // A darker plinth and a cornice band under the roof line.
        c = scale(c, 1.0 - 0.25 * coverage(h, -1.0, 0.5, fw));
        c = scale(
            c,
            1.0 - 0.18 * coverage(h, b.height - 0.45, b.height + 1.0, fw),
        );
        // Windows on a per-block grid; each window varies (glass tone, blinds).
        let floor_h = 3.0 + 0.6 * r(2);
        let spacing = 2.4 + 1.4 * r(3);
        let win_w = (0.9 + 0.7 * r(4)).min(spacing - 0.7);
        let win_h = 1.2 + 0.5 * r(5);
        let sill = 0.8 + 0.2 * r(6);
        let offset = spacing * r(7);
        let floor = (h / floor_h).floor();
        let column = ((x - offset) / spacing).floor();
        let cx = offset + (column + 0.5) * spacing;
        let y0 = floor * floor_h + sill;
        let fits = y0 + win_h < b.height - 0.6 && floor >= 0.0;
        if fits {
            let wx = coverage(x, cx - 0.5 * win_w, cx + 0.5 * win_w, fw);
            let wy = coverage(h, y0, y0 + win_h, fw);
            let fx = coverage(x, cx - 0.5 * win_w - 0.1, cx + 0.5 * win_w + 0.1, fw);
            let fy = coverage(h, y0 - 0.12, y0 + win_h + 0.1, fw);
            let frame = fx * fy;
            let cell = hash3(seed, column as i64, floor as i64, 5);
            let tone = unit(cell);
            let glass = if tone < 0.15 {
                // Blinds down: light fabric.
                [0.62, 0.58, 0.50]
            } else {
                let g = 0.10 + 0.16 * tone;
                let streak = fbm(cell, x, h, 0.7, 3, 0.5, fw);
                let v = g * (1.0 + 0.25 * streak) + 0.06 * (h - y0) / win_h;
                [v * 0.9, v * 0.98, v * 1.1]
            };
            let frame_colour = [0.85, 0.84, 0.80];
            c = mix(c, frame_colour, frame);
            c = mix(c, glass, wx * wy);
        }
        c
    }

    fn wall(&self, block: u32, uv: [f64; 2], fw: f64) -> Rgb {
        let Some(b) = self.blocks.get(block as usize) else {
            return [0.5, 0.5, 0.5];
        };
        let n = fbm(b.seed ^ 7, uv[0], uv[1], 1.5, 5, 0.55, fw);
        scale(self.block_colour(b), 0.82 + 0.15 * n)
    }

    fn end_wall(&self, uv: [f64; 2], fw: f64) -> Rgb {
        let n = fbm(self.seed ^ 0xe0, uv[0], uv[1], 3.0, 6, 0.6, fw);
        let m = fbm(self.seed ^ 0xe1, uv[0], uv[1], 20.0, 2, 0.5, fw);
        scale([0.64, 0.60, 0.55], 1.0 + 0.12 * n + 0.1 * m)
    }

    fn car_colour(&self, car: u32) -> (Rgb, u64) {
        let seed = self.cars.get(car as usize).map_or(0, |c| c.seed);
        let base = CAR_PALETTE[(seed % CAR_PALETTE.len() as u64) as usize];
        (scale(base, 0.9 + 0.2 * unit(mix64(seed))), seed)
    }

    fn car_body(&self, car: u32, uv: [f64; 2], fw: f64) -> Rgb {
        let (base, seed) = self.car_colour(car);
        let n = fbm(seed, uv[0], uv[1], 0.8, 4, 0.5, fw);
        scale(base, 1.0 + 0.06 * n)
    }

    fn car_cabin(&self, car: u32, hit: &SurfaceHit, fw: f64) -> Rgb {
        let (base, seed) = self.car_colour(car);
        // Roof in body colour; the sides are glass framed by pillars (a 7 cm border).
        if hit.normal.dot(&Vector3::new(0.0, 0.0, 1.0)) > 0.9 {
            return base;
        }
        let (u, v) = (hit.uv[0], hit.uv[1]);
        let glass_v = 0.12 + 0.05 * fbm(seed ^ 3, u, v, 0.5, 3, 0.5, fw);
        // Box coordinates are relative to the cabin's centre: a pillar down the middle of each
        // face and a band under the roof frame the glass.
        let pillar = coverage(u, -0.05, 0.05, fw);
        let top = coverage(v, 0.17, 1.0, fw);
        let glass = [glass_v * 0.9, glass_v, glass_v * 1.1];
        mix(glass, base, (pillar + top).min(1.0))
    }
}
