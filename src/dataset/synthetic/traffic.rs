//! The highway's other vehicles, which move: a time-dependent part of the scene.
//!
//! The static scene and its BVH stay as they are; each frame poses the vehicles at its capture
//! time (rigid boxes in the road frame at their arc length) and every ray is traced against the
//! BVH and these boxes together, the closest hit winning, so the ground-truth depth includes
//! them. Two kinds, both repeating along the road so that any sequence length meets some:
//! - cars in the left lane that overtake the camera at +4.5 m/s relative (the first starts
//!   level with the camera, so it enters the view in the first frames; the next every 250 m
//!   behind it);
//! - trucks in the right lane at a steady 18 m/s, slower than the camera (21 .. 29 m/s), which
//!   passes them: the first is 24 m ahead at t = 0 and is passed about 3.5 s later, the next
//!   every 320 m ahead of it.

use nalgebra::Vector3;

use super::raycast::{Ray, Shape};
use super::scene::{Material, Scene, SurfaceHit, resolve_box};
use super::texture::hash3;
use super::trajectory::Drive;

/// Lateral centre of the lane left of the camera's (overtaking cars), m.
const CAR_LANE_M: f64 = 3.5;
/// Lateral centre of the lane right of the camera's (trucks), m.
const TRUCK_LANE_M: f64 = -3.5;
/// Speed of the cars relative to the camera, m/s.
const CAR_RELATIVE_MPS: f64 = 4.5;
/// Spacing of successive cars at t = 0, m.
const CAR_SPACING_M: f64 = 250.0;
/// Speed of the trucks, m/s.
const TRUCK_MPS: f64 = 18.0;
/// Where the first truck's centre is at t = 0, m of arc length.
const FIRST_TRUCK_M: f64 = 24.0;
/// Spacing of the trucks, m.
const TRUCK_SPACING_M: f64 = 320.0;
/// Vehicles farther than this ahead of the camera (or behind it) are left out of a frame, m.
const VISIBLE_AHEAD_M: f64 = 900.0;
const VISIBLE_BEHIND_M: f64 = 60.0;
/// Margin kept from the scene's ends, m (the road must be under a vehicle).
const END_MARGIN_M: f64 = 15.0;

/// How a vehicle's arc length depends on time.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    /// `s(t) = s_camera(t) + offset_m + relative_mps t`.
    RelativeToCamera { offset_m: f64, relative_mps: f64 },
    /// `s(t) = s0_m + speed_mps t`.
    Steady { s0_m: f64, speed_mps: f64 },
}

/// What a vehicle is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Car,
    Truck,
}

/// One moving vehicle of the highway.
#[derive(Debug, Clone)]
pub(crate) struct Vehicle {
    pub kind: Kind,
    /// Lateral offset of its centre, m.
    lane_m: f64,
    motion: Motion,
    /// Seed of its colour and proportions.
    pub seed: u64,
}

/// A vehicle posed at one time: its parts in the world and a box bounding them.
#[derive(Debug, Clone)]
pub(crate) struct PosedVehicle {
    bound: Shape,
    parts: Vec<(Shape, Material)>,
}

/// One frame's world: the static scene and the vehicles posed at the frame's time.
pub(crate) struct FrameScene<'a> {
    pub scene: &'a Scene,
    pub vehicles: Vec<PosedVehicle>,
}

/// A traced hit, and whether it is on a moving vehicle.
pub(crate) struct FrameHit {
    pub surface: SurfaceHit,
    /// Read by the tests' dynamic-pixel mask.
    #[cfg_attr(not(test), allow(dead_code))]
    pub dynamic: bool,
}

impl Vehicle {
    /// The vehicles that come within view during the first `duration_s` seconds of `drive`
    /// on a road ending at `s_end`.
    pub fn plan(seed: u64, drive: &Drive, duration_s: f64, s_end: f64) -> Vec<Self> {
        // Sample the camera's distance once a second (vehicles move < 30 m in between, far less
        // than the visible range's margins).
        let times: Vec<f64> = (0..=duration_s.ceil() as usize)
            .map(|i| (i as f64).min(duration_s))
            .collect();
        let mut out = Vec::new();
        let near = |v: &Vehicle| {
            times.iter().any(|&t| {
                let rel = v.arc_m(drive, t) - drive.speed.distance_at(t);
                (-VISIBLE_BEHIND_M..VISIBLE_AHEAD_M).contains(&rel)
            })
        };
        for k in 0..10_000i64 {
            let v = Vehicle {
                kind: Kind::Car,
                lane_m: CAR_LANE_M,
                motion: Motion::RelativeToCamera {
                    offset_m: -CAR_SPACING_M * k as f64,
                    relative_mps: CAR_RELATIVE_MPS,
                },
                seed: hash3(seed, 50, k, 99),
            };
            // Car k is level with the camera at t = 250 k / 4.5 s.
            if CAR_SPACING_M * k as f64 > CAR_RELATIVE_MPS * duration_s + VISIBLE_BEHIND_M {
                break;
            }
            if near(&v) {
                out.push(v);
            }
        }
        for k in 0..10_000i64 {
            let s0_m = FIRST_TRUCK_M + TRUCK_SPACING_M * k as f64;
            if s0_m > s_end {
                break;
            }
            let v = Vehicle {
                kind: Kind::Truck,
                lane_m: TRUCK_LANE_M,
                motion: Motion::Steady {
                    s0_m,
                    speed_mps: TRUCK_MPS,
                },
                seed: hash3(seed, 51, k, 99),
            };
            if near(&v) {
                out.push(v);
            }
        }
        out
    }

    /// Arc length of the vehicle's centre at time `t_s`, m.
    pub fn arc_m(&self, drive: &Drive, t_s: f64) -> f64 {
        match self.motion {
            Motion::RelativeToCamera {
                offset_m,
                relative_mps,
            } => drive.speed.distance_at(t_s) + offset_m + relative_mps * t_s,
            Motion::Steady { s0_m, speed_mps } => s0_m + speed_mps * t_s,
        }
    }

    /// Length of the vehicle, m (for tests).
    #[cfg(test)]
    pub fn length_m(&self) -> f64 {
        self.dims().0
    }

    /// Lateral centre of the vehicle, m (for tests).
    #[cfg(test)]
    pub fn lane_m(&self) -> f64 {
        self.lane_m
    }

    /// (length, width) of the whole vehicle, m.
    fn dims(&self) -> (f64, f64) {
        let r = |slot: i64| super::texture::unit(hash3(self.seed, 0, 0, slot));
        match self.kind {
            Kind::Car => (4.2 + 0.6 * r(1), 1.75 + 0.1 * r(2)),
            Kind::Truck => (12.0 + 1.5 * r(1), 2.55),
        }
    }

    /// The vehicle posed at arc length `s` on the scene's road (index `car` into the scene's
    /// vehicle seeds).
    fn posed(&self, scene: &Scene, s: f64, car: u32) -> PosedVehicle {
        let f = scene.line.frame(s);
        let axes = [f.t, f.n, f.u];
        let r = |slot: i64| super::texture::unit(hash3(self.seed, 0, 0, slot));
        let (len, width) = self.dims();
        let l = self.lane_m;
        let mut parts = Vec::new();
        // A box centred `ds` ahead of the vehicle's centre, `dl` left, `h` up.
        let mut part = |ds: f64, dl: f64, h: f64, half: [f64; 3], m: Material| {
            parts.push((
                Shape::Box {
                    centre: f.point(l + dl, h) + f.t * ds,
                    axes,
                    half: Vector3::from(half),
                },
                m,
            ));
        };
        let top = match self.kind {
            Kind::Car => {
                let body_top = 0.95 + 0.15 * r(3);
                let cabin_h = 0.45 + 0.1 * r(4);
                let (b0, half_w) = (0.3, 0.5 * width);
                part(
                    0.0,
                    0.0,
                    0.5 * (b0 + body_top),
                    [0.5 * len, half_w, 0.5 * (body_top - b0)],
                    Material::CarBody { car },
                );
                part(
                    -0.1 * len,
                    0.0,
                    body_top + 0.5 * cabin_h,
                    [0.27 * len, half_w - 0.08, 0.5 * cabin_h],
                    Material::CarCabin { car },
                );
                for (ds, dl) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                    part(
                        ds * (0.5 * len - 0.75),
                        dl * (half_w - 0.14),
                        0.3,
                        [0.32, 0.12, 0.33],
                        Material::Wheel,
                    );
                }
                body_top + cabin_h
            }
            Kind::Truck => {
                let cab_len = 2.3;
                let box_len = len - cab_len - 0.4;
                let half_w = 0.5 * width;
                let front = 0.5 * len;
                // Cab at the front, the box body behind it.
                part(
                    front - 0.5 * cab_len,
                    0.0,
                    0.5 * (0.6 + 3.0),
                    [0.5 * cab_len, half_w - 0.05, 0.5 * (3.0 - 0.6)],
                    Material::CarBody { car },
                );
                part(
                    -front + 0.5 * box_len,
                    0.0,
                    0.5 * (1.1 + 4.0),
                    [0.5 * box_len, half_w, 0.5 * (4.0 - 1.1)],
                    Material::TruckBox { car },
                );
                for ds in [front - 1.2, -front + 1.4, -front + 2.8] {
                    for dl in [1.0, -1.0] {
                        part(
                            ds,
                            dl * (half_w - 0.2),
                            0.5,
                            [0.5, 0.2, 0.5],
                            Material::Wheel,
                        );
                    }
                }
                4.0
            }
        };
        let bound = Shape::Box {
            centre: f.point(l, 0.5 * top),
            axes,
            half: Vector3::new(0.5 * len + 0.05, 0.5 * width + 0.05, 0.5 * top + 0.05),
        };
        PosedVehicle { bound, parts }
    }
}

impl<'a> FrameScene<'a> {
    /// The world of the frame at time `t_s`: the scene's vehicles posed there (those near the
    /// camera and on the road).
    pub fn at(scene: &'a Scene, drive: &Drive, t_s: f64, s_start: f64) -> Self {
        let camera_s = drive.speed.distance_at(t_s);
        let s_max = scene.line.s_max() - END_MARGIN_M;
        let vehicles = scene
            .traffic
            .iter()
            .enumerate()
            .filter_map(|(i, v)| {
                let s = v.arc_m(drive, t_s);
                let rel = s - camera_s;
                let on_road = s > s_start + END_MARGIN_M && s < s_max;
                (on_road && (-VISIBLE_BEHIND_M..VISIBLE_AHEAD_M).contains(&rel))
                    .then(|| v.posed(scene, s, i as u32))
            })
            .collect();
        Self { scene, vehicles }
    }

    /// The static world alone (the street: no vehicles move).
    pub fn still(scene: &'a Scene) -> Self {
        Self {
            scene,
            vehicles: Vec::new(),
        }
    }

    /// The nearest surface along the ray, static or moving; `None` for sky.
    pub fn trace(&self, ray: &Ray) -> Option<FrameHit> {
        let mut best = self.scene.trace(ray).map(|surface| FrameHit {
            surface,
            dynamic: false,
        });
        for v in &self.vehicles {
            let t_max = best.as_ref().map_or(f64::INFINITY, |b| b.surface.t);
            if v.bound.intersect(ray, 1e-6, t_max).is_none() {
                continue;
            }
            for (shape, material) in &v.parts {
                let t_max = best.as_ref().map_or(f64::INFINITY, |b| b.surface.t);
                if let (Some(hit), Shape::Box { axes, .. }) =
                    (shape.intersect(ray, 1e-6, t_max), shape)
                {
                    best = Some(FrameHit {
                        surface: resolve_box(*material, axes, &hit),
                        dynamic: true,
                    });
                }
            }
        }
        best
    }
}
