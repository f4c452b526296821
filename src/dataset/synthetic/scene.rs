//! The street's content, laid out in the road's local frame (s, l, h) and turned into analytic
//! primitives for the ray caster (the highway's layout is in `highway`, with the same
//! primitives).
//!
//! Cross-section (l positive to the left, metres from the centreline): two 3.5 m lanes
//! (|l| < 3.5), parking strips to the kerb at |l| = 5.75, sidewalks to the facades at |l| = 9.75
//! (13.75 for set-back blocks). Buildings are solids `s in [s0, s1], |l| in [front, front + 8],
//! h in [-0.3, height]` (they start below the road so no crack can open between facade and
//! road). The ground covers |l| <= 14.75. Curved surfaces (ground, facades, roofs) are
//! tessellated into triangles every metre or less along s (the ground also into ten lateral
//! strips) with vertices on the exact `W(s, l, h)`: the triangles are the scene, so poses,
//! depth and images agree exactly whatever the tessellation. Cars and lamp heads are rigid boxes
//! in the road frame at their centre; poles are vertical cylinders. With the peak curvature
//! 0.03 /m every offset stays under 27 m < 1 / 0.03, so the road frame never folds over itself.
//!
//! Every surface point carries texture coordinates that are a function of the point alone
//! (barycentric interpolation of per-vertex road coordinates, or box / cylinder coordinates),
//! which is what makes the images multi-view consistent.

use nalgebra::Vector3;

use super::raycast::{Bvh, Ray, Shape, ShapeHit};
use super::texture::{hash3, unit};
use super::trajectory::{Centreline, Drive, circuit};

pub(crate) mod highway;

/// Half width of the carriageway (two lanes), m.
pub(crate) const LANES_HALF_M: f64 = 3.5;
/// Lateral position of the kerb, m.
pub(crate) const KERB_M: f64 = 5.75;
/// Width of the kerb stone, m.
pub(crate) const KERB_WIDTH_M: f64 = 0.2;
/// Lateral position of the facades of blocks that are not set back, m.
pub(crate) const FACADE_M: f64 = 9.75;
/// Extra lateral distance of set-back blocks, m.
const SETBACK_M: f64 = 4.0;
/// Depth of the building solids, m.
const BUILDING_DEPTH_M: f64 = 8.0;
/// Lateral half width of the ground strip, m.
const GROUND_HALF_M: f64 = FACADE_M + SETBACK_M + 1.0;
/// How far solids reach below the road surface, m.
const BELOW_M: f64 = 0.3;
/// Longest tessellation step along s, m.
const MESH_STEP_M: f64 = 1.0;
/// Where the scene starts behind the first camera, m (it never looks back).
pub(crate) const SCENE_START_M: f64 = -30.0;
/// Height of the wall that closes the street at its far end, m.
const END_WALL_HEIGHT_M: f64 = 30.0;
/// Lateral position of the poles, m.
const POLE_M: f64 = 6.2;

/// Offset between the random streams of two stretches (see [`Stretch`]): no stretch has this
/// many blocks, cars or poles.
const STREAM_STRIDE: i64 = 1 << 20;

/// A stretch of road whose buildings, parked cars and poles are drawn from their own random
/// stream `key`: two stretches of equal length with the same key get the same objects at the
/// same road coordinates (the loop's aliased variant: a place that looks like another). The
/// spiral street is one stretch with key 0.
#[derive(Debug, Clone, Copy)]
struct Stretch {
    s0: f64,
    s1: f64,
    key: i64,
}

impl Stretch {
    /// The index object `k` of this stretch draws its random numbers with.
    fn stream(&self, k: i64) -> i64 {
        self.key * STREAM_STRIDE + k
    }
}

/// The direction a surface faces, in the road frame at its `s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Facing {
    /// Along `u`.
    Up,
    /// Along `+n` (left).
    Left,
    /// Along `-n` (right).
    Right,
    /// Along `+t`.
    Forward,
    /// Along `-t`.
    Backward,
    /// The triangle's own normal, turned upwards (world-fixed surfaces: terrain, hills).
    Geometric,
}

/// What a primitive is made of (and which object's parameters its appearance uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Material {
    /// Road, parking strips, kerbs and sidewalks. Coordinates (s, l).
    Ground,
    /// The street-facing facade of a building block. Coordinates (facade arc length from the
    /// block start, h).
    Facade { block: u32 },
    /// Roof, side and back walls of a block. Coordinates: a plane parameterisation in metres.
    Wall { block: u32 },
    /// The wall closing the far end of the street. Coordinates (l, h).
    EndWall,
    /// The lower body of a parked car (box).
    CarBody { car: u32 },
    /// The cabin (windows) of a parked car (box).
    CarCabin { car: u32 },
    /// A wheel (box).
    Wheel,
    /// A lamp pole (cylinder).
    Pole,
    /// A lamp head (box).
    Lamp,
    /// Highway pavement: lanes, shoulders, markings and the gravel verge. Coordinates (s, l).
    Pavement,
    /// Grass of the embankments and of the terrain plane. Coordinates world (x, y).
    Grass,
    /// The far hills. Coordinates world (x, z).
    Hill,
    /// A guard-rail beam. Coordinates (s, h).
    Rail,
    /// A guard-rail post (box).
    RailPost,
    /// A tree trunk (cylinder).
    Trunk,
    /// A tree crown (sphere).
    Foliage { tree: u32 },
    /// The box body of a truck (box); `car` indexes the scene's vehicles like the cars'.
    TruckBox { car: u32 },
}

/// A building block on one side of the street.
#[derive(Debug, Clone)]
pub(crate) struct Block {
    /// +1 left side, -1 right side.
    pub side: f64,
    /// Arc-length extent of the block.
    pub s0: f64,
    pub s1: f64,
    /// Signed lateral position of the facade.
    pub front_l: f64,
    /// Roof height above the road, m.
    pub height: f64,
    /// Seed of its textures and windows.
    pub seed: u64,
}

/// A parked car, axis-aligned in the road frame at `s` (on the highway: a moving vehicle).
#[derive(Debug, Clone)]
pub(crate) struct Car {
    /// Seed of its colour and texture.
    pub seed: u64,
}

/// What a primitive (the shape of the same index) is made of and, for triangles, its
/// per-vertex texture coordinates (x, y in metres, and the road arc length `s` used for the
/// shading normal).
#[derive(Debug, Clone, Copy)]
struct Primitive {
    material: Material,
    facing: Facing,
    coords: [[f64; 3]; 3],
}

/// A resolved ray hit: what the appearance functions need.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SurfaceHit {
    /// Distance along the (unit) ray, m.
    pub t: f64,
    /// The material.
    pub material: Material,
    /// Texture coordinates in metres (meaning depends on the material).
    pub uv: [f64; 2],
    /// Unit shading normal, world.
    pub normal: Vector3<f64>,
}

/// The scene: its centreline, objects and the acceleration structure.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    pub line: Centreline,
    pub blocks: Vec<Block>,
    pub cars: Vec<Car>,
    /// The highway's traffic (empty on the street): moving vehicles, posed per frame.
    pub traffic: Vec<super::traffic::Vehicle>,
    /// World height of an unbounded horizontal terrain plane (grass) under everything, traced
    /// analytically beside the BVH; `None` on the street.
    terrain_z: Option<f64>,
    prims: Vec<Primitive>,
    shapes: Vec<Shape>,
    bvh: Bvh,
}

/// Per-object random numbers: object kind tag, index, and a parameter slot.
fn rnd(seed: u64, tag: i64, index: i64, slot: i64) -> f64 {
    unit(hash3(seed, tag, index, slot))
}

impl Scene {
    /// A scene on `line` with nothing laid out yet (and the terrain plane at `terrain_z`).
    fn empty(line: Centreline, terrain_z: Option<f64>) -> Self {
        Self {
            line,
            blocks: Vec::new(),
            cars: Vec::new(),
            traffic: Vec::new(),
            terrain_z,
            prims: Vec::new(),
            shapes: Vec::new(),
            bvh: Bvh::build(&[]),
        }
    }

    /// Lays out the street from the seed over arc lengths `[SCENE_START_M, s_end]`.
    pub fn new(seed: u64, s_end: f64) -> Self {
        let mut scene = Self::empty(Centreline::new(s_end + 1.0), None);
        let street = [Stretch {
            s0: SCENE_START_M,
            s1: s_end,
            key: 0,
        }];
        scene.add_ground(SCENE_START_M, s_end);
        scene.add_buildings(seed, &street);
        scene.add_cars(seed, &street);
        scene.add_poles(seed, &street);
        scene.add_end_wall(s_end);
        scene.bvh = Bvh::build(&scene.shapes);
        tracing::debug!(
            primitives = scene.prims.len(),
            blocks = scene.blocks.len(),
            cars = scene.cars.len(),
            "synthetic street laid out"
        );
        scene
    }

    /// Lays out the loop route's circuit from the seed (see [`circuit`]): one lap of street,
    /// which every lap drives through, on a centreline covering the camera's arc lengths up to
    /// `s_camera_max`. Each leg is a stretch of its own; with `aliased`, leg 2 repeats leg 0's
    /// buildings, cars and poles (the legs are geometrically identical).
    pub fn circuit(seed: u64, aliased: bool, s_camera_max: f64) -> Self {
        let lap = circuit::lap_length_m();
        let mut scene = Self::empty(circuit::centreline(s_camera_max.max(lap) + 1.0), None);
        let legs: Vec<Stretch> = (0..4)
            .map(|leg| Stretch {
                s0: circuit::leg_start_m(0, leg),
                s1: circuit::leg_start_m(0, leg) + circuit::leg_length_m(leg),
                key: if aliased && leg == 2 { 0 } else { leg as i64 },
            })
            .collect();
        scene.add_ground(0.0, lap);
        scene.add_buildings(seed, &legs);
        scene.add_cars(seed, &legs);
        scene.add_poles(seed, &legs);
        scene.bvh = Bvh::build(&scene.shapes);
        tracing::debug!(
            primitives = scene.prims.len(),
            blocks = scene.blocks.len(),
            aliased,
            "synthetic circuit laid out"
        );
        scene
    }

    /// Lays out the highway of `drive` from the seed over `[SCENE_START_M, s_end]`; its traffic
    /// covers the first `duration_s` seconds.
    pub fn highway(seed: u64, drive: &Drive, s_end: f64, duration_s: f64) -> Self {
        let mut scene = Self::empty(drive.centreline(s_end + 1.0), Some(highway::TERRAIN_Z_M));
        highway::lay_out(&mut scene, seed, s_end);
        scene.traffic = super::traffic::Vehicle::plan(seed, drive, duration_s, s_end);
        scene.cars = scene.traffic.iter().map(|v| Car { seed: v.seed }).collect();
        scene.bvh = Bvh::build(&scene.shapes);
        tracing::debug!(
            primitives = scene.prims.len(),
            vehicles = scene.traffic.len(),
            "synthetic highway laid out"
        );
        scene
    }

    fn push(&mut self, shape: Shape, prim: Primitive) {
        self.shapes.push(shape);
        self.prims.push(prim);
    }

    /// Adds the quad (a, b, c, d) in road coordinates (s, l, h), as two triangles, with the
    /// given texture coordinates (x, y) at the four corners.
    fn quad(&mut self, rc: [[f64; 3]; 4], tex: [[f64; 2]; 4], material: Material, facing: Facing) {
        // Neighbouring quads compute their shared corners with the same arithmetic, so shared
        // edges are bit-identical (no cracks).
        let w = rc.map(|c| self.line.point(c[0], c[1], c[2]));
        let co = |i: usize| [tex[i][0], tex[i][1], rc[i][0]];
        for (i, j, k) in [(0, 1, 2), (0, 2, 3)] {
            self.push(
                Shape::Triangle {
                    v0: w[i],
                    e1: w[j] - w[i],
                    e2: w[k] - w[i],
                },
                Primitive {
                    material,
                    facing,
                    coords: [co(i), co(j), co(k)],
                },
            );
        }
    }

    fn add_ground(&mut self, s_start: f64, s_end: f64) {
        // Lateral strips too: across a turn the two rungs of a quad are not parallel (and with
        // the grade not coplanar), and narrow strips keep the triangles within millimetres of
        // the exact ruled surface W(s, l, 0).
        const STRIPS: usize = 10;
        let n = ((s_end - s_start) / MESH_STEP_M).ceil() as usize;
        let g = GROUND_HALF_M;
        for i in 0..n {
            let a = s_start + (s_end - s_start) * i as f64 / n as f64;
            let b = s_start + (s_end - s_start) * (i + 1) as f64 / n as f64;
            for j in 0..STRIPS {
                let l0 = -g + 2.0 * g * j as f64 / STRIPS as f64;
                let l1 = -g + 2.0 * g * (j + 1) as f64 / STRIPS as f64;
                self.quad(
                    [[a, l0, 0.0], [b, l0, 0.0], [b, l1, 0.0], [a, l1, 0.0]],
                    [[a, l0], [b, l0], [b, l1], [a, l1]],
                    Material::Ground,
                    Facing::Up,
                );
            }
        }
    }

    fn add_buildings(&mut self, seed: u64, stretches: &[Stretch]) {
        for stretch in stretches {
            self.add_stretch_buildings(seed, stretch);
        }
    }

    fn add_stretch_buildings(&mut self, seed: u64, stretch: &Stretch) {
        let s_end = stretch.s1;
        for (side_index, side) in [(0i64, -1.0f64), (1, 1.0)] {
            let mut s0 = stretch.s0;
            let mut j = 0i64;
            while s0 < s_end {
                let k = stretch.stream(j);
                let tag = 10 + side_index;
                let len = 9.0 + 19.0 * rnd(seed, tag, k, 0);
                let set_back = rnd(seed, tag, k, 1) < 0.2;
                let height = if set_back {
                    3.5 + 3.5 * rnd(seed, tag, k, 2)
                } else {
                    4.5 + 7.0 * rnd(seed, tag, k, 2)
                };
                let s1 = (s0 + len).min(s_end);
                let front = side * (FACADE_M + if set_back { SETBACK_M } else { 0.0 });
                let block = Block {
                    side,
                    s0,
                    s1,
                    front_l: front,
                    height,
                    seed: hash3(seed, tag, k, 99),
                };
                self.mesh_block(&block, self.blocks.len() as u32);
                self.blocks.push(block);
                s0 = s1;
                j += 1;
            }
        }
    }

    /// The facade arc length of lateral offset `l` at `s`, from the block start `s0`: for a flat
    /// road `d sigma / ds = 1 - kappa l`, so `sigma = (s - s0) - l (psi(s) - psi(s0))`.
    fn facade_arc(&self, s: f64, s0: f64, l: f64) -> f64 {
        (s - s0) - l * (self.line.heading(s) - self.line.heading(s0))
    }

    fn mesh_block(&mut self, b: &Block, index: u32) {
        let n = ((b.s1 - b.s0) / MESH_STEP_M).ceil().max(1.0) as usize;
        let (lf, lb) = (b.front_l, b.front_l + b.side * BUILDING_DEPTH_M);
        let (h0, h1) = (-BELOW_M, b.height);
        let facade = Material::Facade { block: index };
        let wall = Material::Wall { block: index };
        let (toward_street, away) = if b.side > 0.0 {
            (Facing::Right, Facing::Left)
        } else {
            (Facing::Left, Facing::Right)
        };
        for i in 0..n {
            let a = b.s0 + (b.s1 - b.s0) * i as f64 / n as f64;
            let c = b.s0 + (b.s1 - b.s0) * (i + 1) as f64 / n as f64;
            let (fa, fc) = (self.facade_arc(a, b.s0, lf), self.facade_arc(c, b.s0, lf));
            self.quad(
                [[a, lf, h0], [c, lf, h0], [c, lf, h1], [a, lf, h1]],
                [[fa, h0], [fc, h0], [fc, h1], [fa, h1]],
                facade,
                toward_street,
            );
            let (ba, bc) = (self.facade_arc(a, b.s0, lb), self.facade_arc(c, b.s0, lb));
            self.quad(
                [[a, lb, h0], [c, lb, h0], [c, lb, h1], [a, lb, h1]],
                [[ba, h0], [bc, h0], [bc, h1], [ba, h1]],
                wall,
                away,
            );
            self.quad(
                [[a, lf, h1], [c, lf, h1], [c, lb, h1], [a, lb, h1]],
                [
                    [fa, 0.0],
                    [fc, 0.0],
                    [bc, BUILDING_DEPTH_M],
                    [ba, BUILDING_DEPTH_M],
                ],
                wall,
                Facing::Up,
            );
        }
        for (s, facing) in [(b.s0, Facing::Backward), (b.s1, Facing::Forward)] {
            self.quad(
                [[s, lf, h0], [s, lb, h0], [s, lb, h1], [s, lf, h1]],
                [[lf, h0], [lb, h0], [lb, h1], [lf, h1]],
                wall,
                facing,
            );
        }
    }

    /// A rigid box axis-aligned with the road frame at `s`: extents in (s, l, h).
    fn road_box(&mut self, s: f64, l: f64, h: f64, half: [f64; 3], material: Material) {
        let f = self.line.frame(s);
        self.push(
            Shape::Box {
                centre: f.point(l, h),
                axes: [f.t, f.n, f.u],
                half: Vector3::from(half),
            },
            Primitive {
                material,
                facing: Facing::Up,
                coords: [[0.0; 3]; 3],
            },
        );
    }

    fn add_cars(&mut self, seed: u64, stretches: &[Stretch]) {
        for stretch in stretches {
            self.add_stretch_cars(seed, stretch);
        }
    }

    fn add_stretch_cars(&mut self, seed: u64, stretch: &Stretch) {
        const SLOT_M: f64 = 6.5;
        for (side_index, side) in [(0i64, -1.0f64), (1, 1.0)] {
            let tag = 20 + side_index;
            let slots = ((stretch.s1 - 10.0 - stretch.s0) / SLOT_M).floor() as i64;
            for j in 0..slots {
                let k = stretch.stream(j);
                if rnd(seed, tag, k, 0) > 0.5 {
                    continue;
                }
                let len = 3.9 + 0.7 * rnd(seed, tag, k, 1);
                let width = 1.7 + 0.15 * rnd(seed, tag, k, 2);
                let body_top = 0.95 + 0.15 * rnd(seed, tag, k, 3);
                let cabin_h = 0.45 + 0.12 * rnd(seed, tag, k, 4);
                let s = stretch.s0 + 5.0 + j as f64 * SLOT_M + 1.2 * (rnd(seed, tag, k, 5) - 0.5);
                let l = side * (4.6 + 0.2 * (rnd(seed, tag, k, 6) - 0.5));
                let car = self.cars.len() as u32;
                self.cars.push(Car {
                    seed: hash3(seed, tag, k, 99),
                });
                let body_bottom = 0.3;
                self.road_box(
                    s,
                    l,
                    0.5 * (body_bottom + body_top),
                    [0.5 * len, 0.5 * width, 0.5 * (body_top - body_bottom)],
                    Material::CarBody { car },
                );
                let cabin_len = len * (0.48 + 0.12 * rnd(seed, tag, k, 7));
                let cabin_shift = 0.25 * (rnd(seed, tag, k, 8) - 0.5);
                self.road_box(
                    s + cabin_shift,
                    l,
                    body_top + 0.5 * cabin_h,
                    [0.5 * cabin_len, 0.5 * width - 0.08, 0.5 * cabin_h],
                    Material::CarCabin { car },
                );
                for (ds, dl) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                    self.road_box(
                        s + ds * (0.5 * len - 0.75),
                        l + dl * (0.5 * width - 0.14),
                        0.29,
                        [0.32, 0.12, 0.34],
                        Material::Wheel,
                    );
                }
            }
        }
    }

    fn add_poles(&mut self, seed: u64, stretches: &[Stretch]) {
        for stretch in stretches {
            self.add_stretch_poles(seed, stretch);
        }
    }

    fn add_stretch_poles(&mut self, seed: u64, stretch: &Stretch) {
        for (side_index, side) in [(0i64, -1.0f64), (1, 1.0)] {
            let tag = 30 + side_index;
            let mut s = stretch.s0 + 8.0 + 12.0 * rnd(seed, tag, stretch.stream(-1), 0);
            let mut j = 0i64;
            while s < stretch.s1 - 5.0 {
                let k = stretch.stream(j);
                let height = 6.0 + 1.5 * rnd(seed, tag, k, 1);
                let f = self.line.frame(s);
                let base = f.point(side * POLE_M, 0.0) - Vector3::new(0.0, 0.0, BELOW_M);
                self.push(
                    Shape::Cylinder {
                        base,
                        radius: 0.09,
                        height: height + BELOW_M,
                    },
                    Primitive {
                        material: Material::Pole,
                        facing: Facing::Up,
                        coords: [[0.0; 3]; 3],
                    },
                );
                // The lamp head reaches over the road, level (built on the horizontal tangent).
                let th = Vector3::new(f.t.x, f.t.y, 0.0).normalize();
                let up = Vector3::new(0.0, 0.0, 1.0);
                self.push(
                    Shape::Box {
                        centre: base + up * (BELOW_M + height) - f.n * (side * 0.75),
                        axes: [th, f.n, up],
                        half: Vector3::new(0.22, 0.8, 0.08),
                    },
                    Primitive {
                        material: Material::Lamp,
                        facing: Facing::Up,
                        coords: [[0.0; 3]; 3],
                    },
                );
                s += 18.0 + 14.0 * rnd(seed, tag, k, 2);
                j += 1;
            }
        }
    }

    fn add_end_wall(&mut self, s_end: f64) {
        let g = GROUND_HALF_M + SETBACK_M + BUILDING_DEPTH_M;
        let (h0, h1) = (-BELOW_M, END_WALL_HEIGHT_M);
        self.quad(
            [
                [s_end, -g, h0],
                [s_end, g, h0],
                [s_end, g, h1],
                [s_end, -g, h1],
            ],
            [[-g, h0], [g, h0], [g, h1], [-g, h1]],
            Material::EndWall,
            Facing::Backward,
        );
    }

    /// Number of primitives (for logs and tests).
    pub fn primitive_count(&self) -> usize {
        self.prims.len()
    }

    /// The nearest static surface along the ray, `None` for sky.
    pub fn trace(&self, ray: &Ray) -> Option<SurfaceHit> {
        let static_hit = self
            .bvh
            .closest(&self.shapes, ray, 1e-6)
            .map(|(index, hit)| self.resolve(&self.prims[index], &self.shapes[index], &hit));
        let Some(z0) = self.terrain_z else {
            return static_hit;
        };
        // The terrain plane: seen from above only (it lies below every camera).
        let t = (z0 - ray.origin.z) / ray.dir.z;
        if !(ray.dir.z < 0.0 && t > 1e-6 && static_hit.is_none_or(|h| t < h.t)) {
            return static_hit;
        }
        let p = ray.origin + ray.dir * t;
        Some(SurfaceHit {
            t,
            material: Material::Grass,
            uv: [p.x, p.y],
            normal: Vector3::new(0.0, 0.0, 1.0),
        })
    }

    fn resolve(&self, prim: &Primitive, shape: &Shape, hit: &ShapeHit) -> SurfaceHit {
        match *shape {
            Shape::Triangle { e1, e2, .. } => {
                let (a, b) = (hit.param.x, hit.param.y);
                let w0 = 1.0 - a - b;
                let c = |k: usize| {
                    w0 * prim.coords[0][k] + a * prim.coords[1][k] + b * prim.coords[2][k]
                };
                let normal = if prim.facing == Facing::Geometric {
                    let g = e1.cross(&e2).normalize();
                    if g.z < 0.0 { -g } else { g }
                } else {
                    let (t, n, u) = self.line.axes(c(2));
                    match prim.facing {
                        Facing::Up | Facing::Geometric => u,
                        Facing::Left => n,
                        Facing::Right => -n,
                        Facing::Forward => t,
                        Facing::Backward => -t,
                    }
                };
                SurfaceHit {
                    t: hit.t,
                    material: prim.material,
                    uv: [c(0), c(1)],
                    normal,
                }
            }
            Shape::Box { axes, .. } => resolve_box(prim.material, &axes, hit),
            Shape::Cylinder { radius, .. } => {
                let p = hit.param;
                let (normal, uv) = match hit.face {
                    0 => (
                        Vector3::new(p.x, p.y, 0.0) / radius,
                        [p.y.atan2(p.x) * radius, p.z],
                    ),
                    1 => (Vector3::new(0.0, 0.0, 1.0), [p.x, p.y]),
                    _ => (Vector3::new(0.0, 0.0, -1.0), [p.x, p.y]),
                };
                SurfaceHit {
                    t: hit.t,
                    material: prim.material,
                    uv,
                    normal,
                }
            }
            Shape::Sphere { radius, .. } => {
                let p = hit.param;
                SurfaceHit {
                    t: hit.t,
                    material: prim.material,
                    uv: [p.y.atan2(p.x) * radius, p.z],
                    normal: p / radius,
                }
            }
        }
    }
}

/// The hit on an oriented box: texture coordinates in the face's plane (box coordinates, metres
/// from the centre) and the face normal.
pub(crate) fn resolve_box(
    material: Material,
    axes: &[Vector3<f64>; 3],
    hit: &ShapeHit,
) -> SurfaceHit {
    let axis = usize::from(hit.face / 2);
    let sign = if hit.face % 2 == 1 { 1.0 } else { -1.0 };
    // Texture plane: the two box coordinates other than the face normal's.
    let (i, j) = match axis {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    SurfaceHit {
        t: hit.t,
        material,
        uv: [hit.param[i], hit.param[j]],
        normal: axes[axis] * sign,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn down_ray(line: &Centreline, s: f64, l: f64) -> Ray {
        let f = line.frame(s);
        Ray {
            origin: f.point(l, 3.0),
            dir: -f.u,
        }
    }

    #[test]
    fn the_road_is_where_the_road_frame_says() {
        let scene = Scene::new(1, 200.0);
        // Straight down from 3 m above the road anywhere on the carriageway (in the turn, on
        // the slope) the first hit is the ground 3 m below, to tessellation accuracy: where
        // heading and grade change together a 1 m x 2.95 m quad twists by about 1 mm.
        for i in 0..200 {
            let s = i as f64 * 0.93 + 0.2;
            let l = (i % 7) as f64 - 3.0;
            let hit = scene.trace(&down_ray(&scene.line, s, l)).expect("ground");
            assert_eq!(hit.material, Material::Ground, "s {s} l {l}");
            assert!((hit.t - 3.0).abs() < 2.5e-3, "s {s} l {l}: t = {}", hit.t);
            assert!(
                (hit.uv[0] - s).abs() < 2e-2 && (hit.uv[1] - l).abs() < 2e-2,
                "s {s} l {l}: uv {:?}",
                hit.uv
            );
        }
    }

    #[test]
    fn facades_stand_at_their_lateral_offset() {
        let scene = Scene::new(4, 150.0);
        // A horizontal ray from the centreline along n reaches the left facade at its offset.
        for i in 0..60 {
            let s = i as f64 * 2.1 + 1.0;
            let f = scene.line.frame(s);
            let ray = Ray {
                origin: f.point(0.0, 2.0),
                dir: f.n,
            };
            let hit = scene.trace(&ray).expect("facade");
            let Some(block) = scene
                .blocks
                .iter()
                .find(|b| b.side > 0.0 && b.s0 <= s && s < b.s1)
            else {
                panic!("no block at {s}");
            };
            // Lamp heads and poles may sit in front; skip those rays.
            if matches!(hit.material, Material::Facade { .. }) {
                assert!(
                    (hit.t - block.front_l).abs() < 2e-2,
                    "s {s}: {} vs {}",
                    hit.t,
                    block.front_l
                );
                assert!((hit.normal + f.n).norm() < 1e-3, "left facade faces right");
            }
        }
    }

    #[test]
    fn layout_is_deterministic_and_seeded() {
        let a = Scene::new(3, 120.0);
        let b = Scene::new(3, 120.0);
        let c = Scene::new(4, 120.0);
        assert_eq!(a.primitive_count(), b.primitive_count());
        let heights = |s: &Scene| s.blocks.iter().map(|b| b.height).collect::<Vec<_>>();
        assert_eq!(heights(&a), heights(&b));
        assert_ne!(heights(&a), heights(&c));
    }
}
