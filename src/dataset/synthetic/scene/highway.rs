//! The highway's content: open terrain around a raised carriageway with guard rails, sparse
//! trees and far hills (the traffic, which moves, is in `traffic`).
//!
//! Cross-section (l positive to the left, metres from the centreline, which is the middle of
//! three 3.5 m lanes): lanes |l| < 5.25, paved shoulders to |l| = 7.75 (15.5 m of pavement),
//! a gravel verge to |l| = 9.5 with the guard-rail beams at |l| = 8.3 (posts every 2 m behind
//! them). The road stands on an embankment (slope 1 : 2) down to the terrain, an unbounded
//! horizontal plane at z = -1 m traced analytically beside the BVH (the road never goes below
//! z = 0, see `trajectory::highway`). Trees (trunk cylinder, sphere crown) stand on the terrain
//! 12 .. 40 m from the centreline, never on the embankment. The hills are two ridges along
//! world x (the highway's mean direction), their foot 400 .. 900 m from the middle of the path's
//! lateral range and their crest 400 m farther, 105 .. 245 m high: 300 m or more from every
//! camera. Road-frame surfaces are meshed every 2 m (the curvature is 0.004 /m at most, so the
//! chords stay within millimetres of the exact surface); terrain-fixed ones (embankment, hills)
//! carry world coordinates as texture coordinates, so their grass continues into the plane's.

use nalgebra::Vector3;

use super::{Facing, Material, Primitive, SCENE_START_M, Scene, rnd};
use crate::dataset::synthetic::raycast::Shape;
use crate::dataset::synthetic::texture::fbm;

/// World height of the terrain plane, m (the road's lowest point is at z = 0).
pub(crate) const TERRAIN_Z_M: f64 = -1.0;
/// Half width of the three lanes, m.
pub(crate) const LANES_HALF_M: f64 = 5.25;
/// Lateral edge of the paved shoulders, m.
pub(crate) const SHOULDER_M: f64 = 7.75;
/// Lateral edge of the verge (where the embankment starts), m.
pub(crate) const VERGE_M: f64 = 9.5;
/// Lateral position of the guard-rail beams' road-facing side, m.
const RAIL_M: f64 = 8.3;
/// Bottom and top of the rail beam above the road, m.
const RAIL_BOTTOM_M: f64 = 0.45;
const RAIL_TOP_M: f64 = 0.8;
/// Spacing of the guard-rail posts, m.
const POST_SPACING_M: f64 = 2.0;
/// Horizontal run of the embankment per metre of drop.
const EMBANKMENT_RUN: f64 = 2.0;
/// Longest tessellation step along s, m.
const MESH_STEP_M: f64 = 2.0;
/// Lateral strips of the road surface.
const ROAD_STRIPS: usize = 10;
/// Tree slots along each side, m.
const TREE_SLOT_M: f64 = 22.0;
/// Probability of a tree in a slot.
const TREE_PROBABILITY: f64 = 0.45;
/// Segment length of the hills along x, m.
const HILL_STEP_M: f64 = 60.0;

/// Lays the highway's static content into `scene` over `[SCENE_START_M, s_end]`.
pub(super) fn lay_out(scene: &mut Scene, seed: u64, s_end: f64) {
    let n = ((s_end - SCENE_START_M) / MESH_STEP_M).ceil() as usize;
    let s_at = |i: usize| SCENE_START_M + (s_end - SCENE_START_M) * i as f64 / n as f64;
    for i in 0..n {
        let (a, b) = (s_at(i), s_at(i + 1));
        add_road(scene, a, b);
        add_embankments(scene, a, b);
        add_rails(scene, a, b);
    }
    add_posts(scene, s_end);
    add_trees(scene, seed, s_end);
    add_hills(scene, seed, s_end);
}

fn add_road(scene: &mut Scene, a: f64, b: f64) {
    let g = VERGE_M;
    for j in 0..ROAD_STRIPS {
        let l0 = -g + 2.0 * g * j as f64 / ROAD_STRIPS as f64;
        let l1 = -g + 2.0 * g * (j + 1) as f64 / ROAD_STRIPS as f64;
        scene.quad(
            [[a, l0, 0.0], [b, l0, 0.0], [b, l1, 0.0], [a, l1, 0.0]],
            [[a, l0], [b, l0], [b, l1], [a, l1]],
            Material::Pavement,
            Facing::Up,
        );
    }
}

/// The embankment's outer edge at `s` on `side`: lateral offset and height in the road frame,
/// 5 cm below the terrain plane (so the plane covers the seam).
fn embankment_foot(scene: &Scene, s: f64, side: f64) -> (f64, f64) {
    let p = scene.line.position(s);
    let cos_pitch = scene.line.pitch(s).cos();
    let drop_m = p.z - TERRAIN_Z_M + 0.05;
    (
        side * (VERGE_M + EMBANKMENT_RUN * drop_m),
        -drop_m / cos_pitch,
    )
}

/// The embankment's outer lateral offset at `s` (magnitude), m.
fn embankment_width(scene: &Scene, s: f64) -> f64 {
    embankment_foot(scene, s, 1.0).0
}

/// A world-fixed quad (two triangles) with per-vertex texture coordinates.
fn world_quad(scene: &mut Scene, w: [Vector3<f64>; 4], tex: [[f64; 2]; 4], material: Material) {
    for (i, j, k) in [(0, 1, 2), (0, 2, 3)] {
        scene.push(
            Shape::Triangle {
                v0: w[i],
                e1: w[j] - w[i],
                e2: w[k] - w[i],
            },
            Primitive {
                material,
                facing: Facing::Geometric,
                coords: [
                    [tex[i][0], tex[i][1], 0.0],
                    [tex[j][0], tex[j][1], 0.0],
                    [tex[k][0], tex[k][1], 0.0],
                ],
            },
        );
    }
}

fn add_embankments(scene: &mut Scene, a: f64, b: f64) {
    for side in [-1.0f64, 1.0] {
        let (la, ha) = embankment_foot(scene, a, side);
        let (lb, hb) = embankment_foot(scene, b, side);
        let w = [
            scene.line.point(a, side * VERGE_M, 0.0),
            scene.line.point(b, side * VERGE_M, 0.0),
            scene.line.point(b, lb, hb),
            scene.line.point(a, la, ha),
        ];
        let tex = w.map(|p| [p.x, p.y]);
        world_quad(scene, w, tex, Material::Grass);
    }
}

fn add_rails(scene: &mut Scene, a: f64, b: f64) {
    for side in [-1.0f64, 1.0] {
        let l = side * RAIL_M;
        let lo = side * (RAIL_M + 0.08);
        let toward_road = if side > 0.0 {
            Facing::Right
        } else {
            Facing::Left
        };
        let (h0, h1) = (RAIL_BOTTOM_M, RAIL_TOP_M);
        scene.quad(
            [[a, l, h0], [b, l, h0], [b, l, h1], [a, l, h1]],
            [[a, h0], [b, h0], [b, h1], [a, h1]],
            Material::Rail,
            toward_road,
        );
        scene.quad(
            [[a, l, h1], [b, l, h1], [b, lo, h1], [a, lo, h1]],
            [[a, h1 + 0.1], [b, h1 + 0.1], [b, h1 + 0.18], [a, h1 + 0.18]],
            Material::Rail,
            Facing::Up,
        );
    }
}

fn add_posts(scene: &mut Scene, s_end: f64) {
    let first = (SCENE_START_M / POST_SPACING_M).ceil() as i64;
    let last = (s_end / POST_SPACING_M).floor() as i64;
    for k in first..=last {
        let s = k as f64 * POST_SPACING_M;
        for side in [-1.0f64, 1.0] {
            scene.road_box(
                s,
                side * (RAIL_M + 0.16),
                0.3,
                [0.05, 0.07, 0.45],
                Material::RailPost,
            );
        }
    }
}

fn add_trees(scene: &mut Scene, seed: u64, s_end: f64) {
    let mut tree = 0u32;
    for (side_index, side) in [(0i64, -1.0f64), (1, 1.0)] {
        let tag = 40 + side_index;
        let slots = ((s_end - SCENE_START_M) / TREE_SLOT_M).floor() as i64;
        for k in 0..slots {
            if rnd(seed, tag, k, 0) > TREE_PROBABILITY {
                continue;
            }
            let s = SCENE_START_M + (k as f64 + rnd(seed, tag, k, 1)) * TREE_SLOT_M;
            let crown_r = 2.0 + 2.5 * rnd(seed, tag, k, 2);
            // On the terrain beyond the embankment, 12 .. 40 m out.
            let clear = embankment_width(scene, s) + crown_r + 1.0;
            let l = side * (12.0 + 28.0 * rnd(seed, tag, k, 3)).max(clear);
            let mut base = scene.line.point(s, l, 0.0);
            base.z = TERRAIN_Z_M - 0.3;
            let trunk_h = 2.0 + 2.5 * rnd(seed, tag, k, 4) + 0.3;
            let trunk_r = 0.18 + 0.15 * rnd(seed, tag, k, 5);
            scene.push(
                Shape::Cylinder {
                    base,
                    radius: trunk_r,
                    height: trunk_h + 0.8 * crown_r,
                },
                Primitive {
                    material: Material::Trunk,
                    facing: Facing::Up,
                    coords: [[0.0; 3]; 3],
                },
            );
            scene.push(
                Shape::Sphere {
                    centre: base + Vector3::new(0.0, 0.0, trunk_h + crown_r * 0.9),
                    radius: crown_r,
                },
                Primitive {
                    material: Material::Foliage { tree },
                    facing: Facing::Up,
                    coords: [[0.0; 3]; 3],
                },
            );
            tree += 1;
        }
    }
}

fn add_hills(scene: &mut Scene, seed: u64, s_end: f64) {
    // The middle of the path's lateral range, and its extent along x.
    let (mut y_lo, mut y_hi) = (f64::MAX, f64::MIN);
    let steps = (s_end / 10.0).ceil().max(1.0) as usize;
    for i in 0..=steps {
        let p = scene.line.position(s_end * i as f64 / steps as f64);
        y_lo = y_lo.min(p.y);
        y_hi = y_hi.max(p.y);
    }
    let y_mid = 0.5 * (y_lo + y_hi);
    let x_end = scene.line.position(s_end).x + 4000.0;
    let x_start = -3000.0;
    let n = ((x_end - x_start) / HILL_STEP_M).ceil() as usize;
    for (side_index, side) in [(0u64, -1.0f64), (1, 1.0)] {
        let s_foot = seed ^ (0x4111 + side_index);
        let s_crest = seed ^ (0x4222 + side_index);
        let edge = |x: f64| {
            let foot = 650.0 + 250.0 * fbm(s_foot, x, 0.0, 1500.0, 3, 0.5, 1e-3);
            let height = 175.0 + 70.0 * fbm(s_crest, x, 0.0, 700.0, 4, 0.55, 1e-3);
            (
                Vector3::new(x, y_mid + side * foot, TERRAIN_Z_M - 0.5),
                Vector3::new(x, y_mid + side * (foot + 400.0), TERRAIN_Z_M + height),
            )
        };
        for i in 0..n {
            let xa = x_start + i as f64 * HILL_STEP_M;
            let xb = xa + HILL_STEP_M;
            let ((fa, ca), (fb, cb)) = (edge(xa), edge(xb));
            let w = [fa, fb, cb, ca];
            let tex = w.map(|p| [p.x, p.z]);
            world_quad(scene, w, tex, Material::Hill);
        }
    }
}
