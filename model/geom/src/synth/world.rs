//! Scenes: objects with materials, a ground plane, lighting; and the random street generator.
//!
//! A [`Scene`] is expressed in the LEFT camera frame of one frame: left camera centre at the
//! origin, x right, y DOWN, z forward (the viewing direction); the right camera is at
//! `(baseline, 0, 0)`. The ground is the plane `y = ground.height` (the camera height).

use glam::{Mat3, Vec3};

use super::geometry::Shape;
use super::texture::{Material, Pattern};
use crate::rng::Rng;

/// One opaque convex object.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

/// The ground plane `y = height` with the road texture. `z_offset` is the world position of the
/// camera along the road (metres), so that the road texture stays fixed to the world while the
/// rig moves.
#[derive(Clone, Debug, PartialEq)]
pub struct Ground {
    pub height: f32,
    pub z_offset: f64,
    pub seed: u32,
}

/// Lambertian lighting: `exposure * (ambient + diffuse * max(0, n . sun))`. View-independent,
/// so both cameras see the same radiance from a surface point.
#[derive(Clone, Debug, PartialEq)]
pub struct Lighting {
    /// Unit vector towards the sun (y down, so a high sun has a negative y).
    pub sun: Vec3,
    pub ambient: f32,
    pub diffuse: f32,
    pub exposure: f32,
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            sun: Vec3::new(0.3, -0.8, -0.5).normalize(),
            ambient: 0.45,
            diffuse: 0.6,
            exposure: 1.0,
        }
    }
}

impl Lighting {
    pub fn random(rng: &mut Rng) -> Self {
        let az = rng.range(0.0, std::f32::consts::TAU);
        let el = rng.range(0.35, 1.2);
        Self {
            sun: Vec3::new(el.cos() * az.cos(), -el.sin(), el.cos() * az.sin()),
            ambient: rng.range(0.35, 0.55),
            diffuse: rng.range(0.45, 0.75),
            exposure: rng.range(0.85, 1.1),
        }
    }

    #[inline]
    pub fn shade(&self, n: Vec3) -> f32 {
        self.exposure * (self.ambient + self.diffuse * n.dot(self.sun).max(0.0))
    }
}

/// A scene in the left camera frame of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub objects: Vec<Object>,
    pub ground: Option<Ground>,
    pub light: Lighting,
    pub sky_seed: u32,
}

impl Scene {
    pub fn empty() -> Self {
        Self {
            objects: Vec::new(),
            ground: None,
            light: Lighting::default(),
            sky_seed: 0,
        }
    }
}

fn seed32(rng: &mut Rng) -> u32 {
    (rng.next_u64() >> 32) as u32
}

fn colour(rng: &mut Rng) -> Vec3 {
    Vec3::new(
        rng.range(0.08, 0.92),
        rng.range(0.08, 0.92),
        rng.range(0.08, 0.92),
    )
}

fn unit(rng: &mut Rng) -> Vec3 {
    loop {
        let v = Vec3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        );
        let l = v.length();
        if l > 0.1 && l <= 1.0 {
            return v / l;
        }
    }
}

/// A random material: any pattern, random albedos, log-uniform scale.
pub fn random_material(rng: &mut Rng) -> Material {
    let pattern = match rng.below(6) {
        0 => Pattern::Flat,
        1 => Pattern::Noise,
        2 => Pattern::Stripes,
        3 => Pattern::Checker,
        4 => Pattern::Gradient,
        _ => Pattern::Cells,
    };
    let c0 = colour(rng);
    let c1 = if rng.bool(0.5) {
        colour(rng)
    } else {
        c0 * rng.range(0.3, 0.7)
    };
    Material {
        pattern,
        c0,
        c1,
        scale: 0.08 * 25f32.powf(rng.f32()),
        dir: unit(rng),
        detail: rng.range(0.1, 0.45),
        seed: seed32(rng),
    }
}

fn noise_material(rng: &mut Rng, c0: Vec3, c1: Vec3, scale: f32) -> Material {
    Material {
        pattern: Pattern::Noise,
        c0,
        c1,
        scale,
        dir: Vec3::X,
        detail: rng.range(0.15, 0.35),
        seed: seed32(rng),
    }
}

/// Which part of the cross-section a generated object may occupy.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Lane {
    /// Only the roadsides and the oncoming lane: the ego lane (|x| < 1.7 m) stays clear, so a
    /// rig driving along x = 0 never runs into anything.
    KeepEgoClear,
    /// Anything, including vehicles ahead in the ego lane.
    Anywhere,
}

/// Street furniture for the road stretch `z in [z0, z1)` (camera frame), ground at `y = h`.
pub fn street_segment(rng: &mut Rng, z0: f32, z1: f32, h: f32, lane: Lane, out: &mut Vec<Object>) {
    let len = z1 - z0;
    let z_at = |rng: &mut Rng| z0 + rng.f32() * len;
    // Street lamps / sign posts at both road edges: thin poles.
    let poles = 1 + rng.below(2);
    for _ in 0..poles {
        let right = rng.bool(0.6);
        let x = if right {
            rng.range(2.1, 3.2)
        } else {
            rng.range(-7.0, -5.8)
        };
        let height = rng.range(2.5, 7.0);
        let radius = rng.range(0.04, 0.14);
        let grey = rng.range(0.25, 0.8);
        out.push(Object {
            shape: Shape::Pole {
                x,
                z: z_at(rng),
                radius,
                y_top: h - height,
                y_bottom: h,
            },
            material: noise_material(rng, Vec3::splat(grey), Vec3::splat(grey * 0.6), 0.3),
        });
        // Some posts carry a sign: a small slanted rectangle.
        if rng.bool(0.35) {
            let yaw = rng.range(-0.6, 0.6);
            let last = out.last().map(|o| o.shape.clone());
            if let Some(Shape::Pole { x, z, y_top, .. }) = last {
                let a = Vec3::new(yaw.cos(), 0.0, yaw.sin());
                out.push(Object {
                    shape: Shape::Rect {
                        centre: Vec3::new(x, y_top + 0.5, z - 0.2),
                        a,
                        b: Vec3::Y,
                        ha: rng.range(0.3, 0.8),
                        hb: rng.range(0.25, 0.5),
                    },
                    material: random_material(rng),
                });
            }
        }
    }
    // Trees: trunk + crown.
    if rng.bool(0.5) {
        let x = if rng.bool(0.5) {
            rng.range(3.0, 6.0)
        } else {
            rng.range(-10.0, -7.0)
        };
        let z = z_at(rng);
        let trunk = rng.range(1.5, 3.0);
        let crown = rng.range(0.8, 2.2);
        out.push(Object {
            shape: Shape::Pole {
                x,
                z,
                radius: rng.range(0.1, 0.25),
                y_top: h - trunk - 0.5 * crown,
                y_bottom: h,
            },
            material: noise_material(
                rng,
                Vec3::new(0.35, 0.25, 0.15),
                Vec3::new(0.2, 0.14, 0.08),
                0.2,
            ),
        });
        out.push(Object {
            shape: Shape::Sphere {
                centre: Vec3::new(x, h - trunk - crown, z),
                radius: crown,
            },
            material: noise_material(
                rng,
                Vec3::new(0.15, 0.45, 0.12),
                Vec3::new(0.35, 0.6, 0.2),
                0.4,
            ),
        });
    }
    // Parked and oncoming vehicles, and vehicles ahead when the ego lane is allowed.
    let cars = rng.below(3);
    for _ in 0..cars {
        let slot = rng.below(if lane == Lane::Anywhere { 3 } else { 2 });
        let x = match slot {
            0 => rng.range(2.6, 3.4),   // parked on the right
            1 => rng.range(-4.4, -2.6), // oncoming lane
            _ => rng.range(-0.4, 0.4),  // ahead in the ego lane
        };
        let (w, ht, l) = (
            rng.range(1.6, 2.1),
            rng.range(1.3, 2.6),
            rng.range(3.8, 6.0),
        );
        let yaw = rng.range(-0.08, 0.08);
        let mut m = random_material(rng);
        if rng.bool(0.5) {
            m.pattern = Pattern::Flat;
        }
        out.push(Object {
            shape: Shape::Cuboid {
                centre: Vec3::new(x, h - 0.5 * ht, z_at(rng)),
                half: Vec3::new(0.5 * w, 0.5 * ht, 0.5 * l),
                rot: Mat3::from_rotation_y(yaw),
            },
            material: m,
        });
    }
    // Buildings on either side.
    for side in [-1.0f32, 1.0] {
        if rng.bool(0.65) {
            let width = rng.range(4.0, 14.0);
            let depth = rng.range(5.0, len.min(18.0));
            let height = rng.range(4.0, 18.0);
            let edge = if side > 0.0 {
                rng.range(6.0, 14.0)
            } else {
                -rng.range(9.0, 17.0)
            };
            let mut m = random_material(rng);
            m.pattern = if rng.bool(0.6) {
                Pattern::Cells
            } else {
                m.pattern
            };
            m.scale = rng.range(0.8, 3.0);
            out.push(Object {
                shape: Shape::Cuboid {
                    centre: Vec3::new(edge + side * 0.5 * width, h - 0.5 * height, z_at(rng)),
                    half: Vec3::new(0.5 * width, 0.5 * height, 0.5 * depth),
                    rot: Mat3::from_rotation_y(rng.range(-0.25, 0.25)),
                },
                material: m,
            });
        }
    }
    // Slanted planes (walls, billboards, fences) and balls on the roadside.
    if rng.bool(0.6) {
        let x = if rng.bool(0.5) {
            rng.range(2.5, 9.0)
        } else {
            rng.range(-12.0, -5.8)
        };
        let yaw = rng.range(-1.2, 1.2);
        let tilt = rng.range(-0.4, 0.4);
        let a = Vec3::new(yaw.cos(), 0.0, yaw.sin());
        let b = Mat3::from_axis_angle(a, tilt) * Vec3::Y;
        let hb = rng.range(0.5, 2.0);
        out.push(Object {
            shape: Shape::Rect {
                centre: Vec3::new(x, h - hb - rng.range(0.0, 1.5), z_at(rng)),
                a,
                b,
                ha: rng.range(0.8, 4.0),
                hb,
            },
            material: random_material(rng),
        });
    }
    if rng.bool(0.4) {
        let r = rng.range(0.3, 1.2);
        let x = if rng.bool(0.5) {
            rng.range(2.5, 6.0)
        } else {
            rng.range(-9.0, -5.8)
        };
        out.push(Object {
            shape: Shape::Sphere {
                centre: Vec3::new(x, h - r - rng.range(0.0, 1.0), z_at(rng)),
                radius: r,
            },
            material: random_material(rng),
        });
    }
}

/// A random object anywhere in the view frustum at a log-uniform depth in `[z_near, z_far]`
/// (boxes, slanted planes, thin poles, spheres), for scenes with many depth layers.
pub fn clutter_object(rng: &mut Rng, z_near: f32, z_far: f32, h: f32, half_fov_x: f32) -> Object {
    let z = z_near * (z_far / z_near).powf(rng.f32());
    let x = rng.range(-1.0, 1.0) * half_fov_x * z;
    let material = random_material(rng);
    let shape = match rng.below(4) {
        0 => {
            let half = Vec3::new(
                rng.range(0.2, 2.0),
                rng.range(0.2, 1.5),
                rng.range(0.2, 2.0),
            );
            let on_ground = rng.bool(0.6);
            let y = if on_ground {
                h - half.y
            } else {
                rng.range(-3.0, h - half.y)
            };
            Shape::Cuboid {
                centre: Vec3::new(x, y, z + half.z),
                half,
                rot: Mat3::from_rotation_y(rng.range(-0.8, 0.8)),
            }
        }
        1 => {
            let yaw = rng.range(-1.3, 1.3);
            let tilt = rng.range(-0.6, 0.6);
            let a = Vec3::new(yaw.cos(), 0.0, yaw.sin());
            let b = Mat3::from_axis_angle(a, tilt) * Vec3::Y;
            let (ha, hb) = (rng.range(0.3, 3.0), rng.range(0.3, 2.0));
            let ext = (a.z.abs() * ha + b.z.abs() * hb) + 0.01;
            Shape::Rect {
                centre: Vec3::new(x, rng.range(-2.5, h - 0.3), z + ext),
                a,
                b,
                ha,
                hb,
            }
        }
        2 => {
            let radius = rng.range(0.03, 0.15);
            Shape::Pole {
                x,
                z: z + radius,
                radius,
                y_top: h - rng.range(1.5, 8.0),
                y_bottom: h,
            }
        }
        _ => {
            let r = rng.range(0.2, 1.5);
            Shape::Sphere {
                centre: Vec3::new(x, rng.range(-2.5, h - r), z + r),
                radius: r,
            }
        }
    };
    Object { shape, material }
}

/// The inside of a room around the rig, in the camera frame: walls at `x = left` and
/// `x = right`, the floor `y = floor`, the ceiling `y = ceiling` (y down, so `ceiling < 0 <
/// floor`), the back wall at `z = back`. Everything nearer than `z_near` is left open (the rig
/// sees nothing there).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Room {
    pub left: f32,
    pub right: f32,
    pub floor: f32,
    pub ceiling: f32,
    pub z_near: f32,
    pub back: f32,
}

impl Room {
    /// A random room: 2.4-10 m wide, 2.3-3.4 m high, the back wall 3-18 m away, the rig
    /// 0.6-1.7 m above the floor and anywhere across the room.
    pub fn random(rng: &mut Rng, z_near: f32) -> Self {
        let width = rng.range(2.4, 10.0);
        let left = -rng.range(0.2, 0.8) * width;
        let floor = rng.range(0.6, 1.7);
        Self {
            left,
            right: left + width,
            floor,
            ceiling: floor - rng.range(2.3, 3.4),
            z_near,
            back: z_near + rng.range(3.0, 18.0),
        }
    }

    /// Whether a point lies inside the room (walls excluded).
    pub fn contains(&self, p: Vec3) -> bool {
        p.x > self.left
            && p.x < self.right
            && p.y > self.ceiling
            && p.y < self.floor
            && p.z > self.z_near
            && p.z < self.back
    }

    /// Floor, ceiling and the three walls as rectangles, each a little larger than the room so
    /// that no seam shows what is behind. Walls are textureless (one pale albedo) with
    /// probability `p_plain`, the ceiling almost always, the floor rarely: real rooms' large
    /// uniform regions are walls and ceilings at a finite depth, which the sky of the street
    /// world (textureless, at infinity) must not teach the network to confuse.
    pub fn surfaces(&self, rng: &mut Rng, p_plain: f32, out: &mut Vec<Object>) {
        const SEAM: f32 = 0.05;
        let (xc, hx) = (
            0.5 * (self.left + self.right),
            0.5 * (self.right - self.left),
        );
        let (yc, hy) = (
            0.5 * (self.floor + self.ceiling),
            0.5 * (self.floor - self.ceiling),
        );
        let (zc, hz) = (
            0.5 * (self.z_near + self.back),
            0.5 * (self.back - self.z_near),
        );
        let rect = |centre: Vec3, a: Vec3, b: Vec3, ha: f32, hb: f32| Shape::Rect {
            centre,
            a,
            b,
            ha: ha + SEAM,
            hb: hb + SEAM,
        };
        let walls = [
            (
                rect(Vec3::new(xc, yc, self.back), Vec3::X, Vec3::Y, hx, hy),
                p_plain,
            ),
            (
                rect(Vec3::new(self.left, yc, zc), Vec3::Z, Vec3::Y, hz, hy),
                p_plain,
            ),
            (
                rect(Vec3::new(self.right, yc, zc), Vec3::Z, Vec3::Y, hz, hy),
                p_plain,
            ),
            (
                rect(Vec3::new(xc, self.ceiling, zc), Vec3::X, Vec3::Z, hx, hz),
                0.9,
            ),
            (
                rect(Vec3::new(xc, self.floor, zc), Vec3::X, Vec3::Z, hx, hz),
                0.15,
            ),
        ];
        for (shape, plain) in walls {
            let material = if rng.bool(plain) {
                plain_material(rng)
            } else {
                random_material(rng)
            };
            out.push(Object { shape, material });
        }
    }
}

/// A textureless surface: one pale, slightly tinted albedo, no detail noise.
fn plain_material(rng: &mut Rng) -> Material {
    let grey = rng.range(0.55, 0.95);
    let tint = Vec3::new(
        rng.range(0.9, 1.05),
        rng.range(0.9, 1.05),
        rng.range(0.85, 1.05),
    );
    Material::flat((tint * grey).min(Vec3::ONE))
}
