//! Convex primitives and their exact ray intersections.
//!
//! Every shape is convex (a finite rectangle counts as a flat convex solid), which makes the
//! ray-cast occlusion test exact and cheap: a point `P` on the surface of a convex shape with
//! outward normal `n` is hidden by *that same* shape from a camera at `O` iff `n . (O - P) <= 0`
//! (back-facing), and otherwise only *other* shapes can hide it.
//!
//! Rays are `o + t * d` with `d` not necessarily normalised; intersections return the parameter
//! interval `[t_in, t_out]` of the ray inside the shape and the outward normal at `t_in`
//! (for rectangles: the normal facing the ray origin, and `t_in == t_out`).

use glam::{Mat3, Vec3};

/// Axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub fn translated(self, by: Vec3) -> Self {
        Self {
            min: self.min + by,
            max: self.max + by,
        }
    }

    pub fn corners(&self) -> [Vec3; 8] {
        let (a, b) = (self.min, self.max);
        [
            Vec3::new(a.x, a.y, a.z),
            Vec3::new(b.x, a.y, a.z),
            Vec3::new(a.x, b.y, a.z),
            Vec3::new(b.x, b.y, a.z),
            Vec3::new(a.x, a.y, b.z),
            Vec3::new(b.x, a.y, b.z),
            Vec3::new(a.x, b.y, b.z),
            Vec3::new(b.x, b.y, b.z),
        ]
    }
}

/// A convex primitive in some frame (world or camera).
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    Sphere {
        centre: Vec3,
        radius: f32,
    },
    /// Oriented box: `rot` maps box-local axes to the frame; `half` are the half extents.
    Cuboid {
        centre: Vec3,
        half: Vec3,
        rot: Mat3,
    },
    /// Vertical cylinder (axis parallel to y) over `y in [y_top, y_bottom]` (y points down).
    Pole {
        x: f32,
        z: f32,
        radius: f32,
        y_top: f32,
        y_bottom: f32,
    },
    /// Finite rectangle `centre + s*a + r*b`, `|s| <= ha`, `|r| <= hb`; `a`, `b` orthonormal.
    Rect {
        centre: Vec3,
        a: Vec3,
        b: Vec3,
        ha: f32,
        hb: f32,
    },
}

/// Ray-shape interval and the outward normal at entry.
#[derive(Clone, Copy, Debug)]
pub struct Interval {
    pub t_in: f32,
    pub t_out: f32,
    pub normal: Vec3,
}

impl Shape {
    /// Axis-aligned fronto-parallel box (no rotation).
    pub fn aligned_box(min: Vec3, max: Vec3) -> Self {
        Shape::Cuboid {
            centre: (min + max) * 0.5,
            half: (max - min) * 0.5,
            rot: Mat3::IDENTITY,
        }
    }

    pub fn translated(&self, by: Vec3) -> Self {
        match *self {
            Shape::Sphere { centre, radius } => Shape::Sphere {
                centre: centre + by,
                radius,
            },
            Shape::Cuboid { centre, half, rot } => Shape::Cuboid {
                centre: centre + by,
                half,
                rot,
            },
            Shape::Pole {
                x,
                z,
                radius,
                y_top,
                y_bottom,
            } => Shape::Pole {
                x: x + by.x,
                z: z + by.z,
                radius,
                y_top: y_top + by.y,
                y_bottom: y_bottom + by.y,
            },
            Shape::Rect {
                centre,
                a,
                b,
                ha,
                hb,
            } => Shape::Rect {
                centre: centre + by,
                a,
                b,
                ha,
                hb,
            },
        }
    }

    /// A reference point for texture coordinates (moves with the shape).
    pub fn anchor(&self) -> Vec3 {
        match *self {
            Shape::Sphere { centre, .. }
            | Shape::Cuboid { centre, .. }
            | Shape::Rect { centre, .. } => centre,
            Shape::Pole { x, z, y_bottom, .. } => Vec3::new(x, y_bottom, z),
        }
    }

    pub fn aabb(&self) -> Aabb {
        match *self {
            Shape::Sphere { centre, radius } => Aabb {
                min: centre - Vec3::splat(radius),
                max: centre + Vec3::splat(radius),
            },
            Shape::Cuboid { centre, half, rot } => {
                let abs = Mat3::from_cols(rot.x_axis.abs(), rot.y_axis.abs(), rot.z_axis.abs());
                let e = abs * half;
                Aabb {
                    min: centre - e,
                    max: centre + e,
                }
            }
            Shape::Pole {
                x,
                z,
                radius,
                y_top,
                y_bottom,
            } => Aabb {
                min: Vec3::new(x - radius, y_top, z - radius),
                max: Vec3::new(x + radius, y_bottom, z + radius),
            },
            Shape::Rect {
                centre,
                a,
                b,
                ha,
                hb,
            } => {
                let e = a.abs() * ha + b.abs() * hb;
                Aabb {
                    min: centre - e,
                    max: centre + e,
                }
            }
        }
    }

    /// Interval of the ray `o + t d` inside the shape, if the line meets it (any `t`, the caller
    /// restricts the range).
    pub fn intersect(&self, o: Vec3, d: Vec3) -> Option<Interval> {
        match *self {
            Shape::Sphere { centre, radius } => {
                // Closest-approach form: stable when the origin is far from the sphere
                // (b^2 - a c would cancel catastrophically in f32).
                let dl = d.length();
                if dl == 0.0 {
                    return None;
                }
                let dn = d / dl;
                let oc = o - centre;
                let tc = -oc.dot(dn);
                let q = oc + dn * tc;
                let h2 = radius * radius - q.dot(q);
                if h2 < 0.0 {
                    return None;
                }
                let h = h2.sqrt();
                let (t0, t1) = ((tc - h) / dl, (tc + h) / dl);
                let normal = (o + d * t0 - centre) / radius;
                Some(Interval {
                    t_in: t0,
                    t_out: t1,
                    normal,
                })
            }
            Shape::Cuboid { centre, half, rot } => {
                let rt = rot.transpose();
                let lo = rt * (o - centre);
                let ld = rt * d;
                let mut t_in = f32::NEG_INFINITY;
                let mut t_out = f32::INFINITY;
                let mut axis = 0usize;
                let mut sign = 1.0f32;
                for i in 0..3 {
                    let (oi, di, hi) = (lo[i], ld[i], half[i]);
                    if di.abs() < 1e-12 {
                        if oi.abs() > hi {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / di;
                    let mut ta = (-hi - oi) * inv;
                    let mut tb = (hi - oi) * inv;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t_in {
                        t_in = ta;
                        axis = i;
                        sign = -di.signum();
                    }
                    t_out = t_out.min(tb);
                    if t_in > t_out {
                        return None;
                    }
                }
                let mut n = Vec3::ZERO;
                n[axis] = sign;
                Some(Interval {
                    t_in,
                    t_out,
                    normal: rot * n,
                })
            }
            Shape::Pole {
                x,
                z,
                radius,
                y_top,
                y_bottom,
            } => {
                let (ox, oz) = (o.x - x, o.z - z);
                let l2 = (d.x * d.x + d.z * d.z).sqrt();
                let (tc0, tc1) = if l2 < 1e-6 {
                    if ox * ox + oz * oz > radius * radius {
                        return None;
                    }
                    (f32::NEG_INFINITY, f32::INFINITY)
                } else {
                    // Closest approach in the xz-plane (stable for far origins, see Sphere).
                    let (nx, nz) = (d.x / l2, d.z / l2);
                    let tc = -(ox * nx + oz * nz);
                    let (qx, qz) = (ox + nx * tc, oz + nz * tc);
                    let h2 = radius * radius - (qx * qx + qz * qz);
                    if h2 < 0.0 {
                        return None;
                    }
                    let h = h2.sqrt();
                    ((tc - h) / l2, (tc + h) / l2)
                };
                let (ty0, ty1) = if d.y.abs() < 1e-12 {
                    if o.y < y_top || o.y > y_bottom {
                        return None;
                    }
                    (f32::NEG_INFINITY, f32::INFINITY)
                } else {
                    let ta = (y_top - o.y) / d.y;
                    let tb = (y_bottom - o.y) / d.y;
                    (ta.min(tb), ta.max(tb))
                };
                let t_in = tc0.max(ty0);
                let t_out = tc1.min(ty1);
                if t_in > t_out {
                    return None;
                }
                let normal = if tc0 >= ty0 {
                    let p = o + d * t_in;
                    Vec3::new(p.x - x, 0.0, p.z - z) / radius
                } else if d.y > 0.0 {
                    Vec3::NEG_Y // entering through the top cap (y down)
                } else {
                    Vec3::Y
                };
                Some(Interval {
                    t_in,
                    t_out,
                    normal,
                })
            }
            Shape::Rect {
                centre,
                a,
                b,
                ha,
                hb,
            } => {
                let n = a.cross(b);
                let den = n.dot(d);
                if den.abs() < 1e-12 {
                    return None;
                }
                let t = n.dot(centre - o) / den;
                let q = o + d * t - centre;
                if q.dot(a).abs() > ha || q.dot(b).abs() > hb {
                    return None;
                }
                Some(Interval {
                    t_in: t,
                    t_out: t,
                    normal: if den < 0.0 { n } else { -n },
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shapes() -> Vec<Shape> {
        vec![
            Shape::Sphere {
                centre: Vec3::new(0.3, -0.2, 10.0),
                radius: 1.5,
            },
            Shape::Cuboid {
                centre: Vec3::new(-0.5, 0.4, 8.0),
                half: Vec3::new(1.0, 0.7, 2.0),
                rot: Mat3::from_rotation_y(0.6),
            },
            Shape::Pole {
                x: 0.2,
                z: 6.0,
                radius: 0.3,
                y_top: -2.0,
                y_bottom: 1.5,
            },
            Shape::Rect {
                centre: Vec3::new(0.0, 0.0, 7.0),
                a: Vec3::new(0.8, 0.0, 0.6),
                b: Vec3::Y,
                ha: 2.0,
                hb: 1.0,
            },
        ]
    }

    /// Brute-force membership along the ray agrees with the analytic interval.
    #[test]
    fn intervals_match_point_membership() {
        let inside = |s: &Shape, p: Vec3| -> bool {
            match *s {
                Shape::Sphere { centre, radius } => (p - centre).length() <= radius,
                Shape::Cuboid { centre, half, rot } => {
                    let l = rot.transpose() * (p - centre);
                    l.abs().cmple(half).all()
                }
                Shape::Pole {
                    x,
                    z,
                    radius,
                    y_top,
                    y_bottom,
                } => {
                    ((p.x - x).powi(2) + (p.z - z).powi(2)).sqrt() <= radius
                        && p.y >= y_top
                        && p.y <= y_bottom
                }
                Shape::Rect { .. } => false,
            }
        };
        let mut rng = crate::rng::Rng::new(5);
        for s in shapes().iter().take(3) {
            let bb = s.aabb();
            let mut hits = 0;
            for _ in 0..400 {
                let o = Vec3::new(
                    rng.range(-3.0, 3.0),
                    rng.range(-3.0, 3.0),
                    rng.range(-1.0, 1.0),
                );
                let target = Vec3::new(
                    rng.range(bb.min.x, bb.max.x),
                    rng.range(bb.min.y, bb.max.y),
                    rng.range(bb.min.z, bb.max.z),
                );
                let d = (target - o) * rng.range(0.05, 0.3);
                let iv = s.intersect(o, d);
                for k in 0..200 {
                    let t = k as f32 * 0.1;
                    let p = o + d * t;
                    let inn = inside(s, p);
                    let by_iv = iv.is_some_and(|iv| t >= iv.t_in && t <= iv.t_out);
                    // Allow disagreement within a hair of the boundary.
                    if inn != by_iv {
                        let iv = iv.unwrap();
                        let gap = (t - iv.t_in).abs().min((t - iv.t_out).abs()) * d.length();
                        assert!(gap < 1e-3, "{s:?} t={t} {iv:?}");
                    }
                }
                if let Some(iv) = iv {
                    hits += 1;
                    // Entry normal is a unit vector pointing against the ray.
                    assert!((iv.normal.length() - 1.0).abs() < 1e-4);
                    assert!(iv.normal.dot(d) <= 1e-6);
                    // Entry point lies in the bounding box.
                    let p = o + d * iv.t_in;
                    assert!(p.cmpge(bb.min - 1e-3).all() && p.cmple(bb.max + 1e-3).all());
                }
            }
            assert!(hits > 100, "{s:?}");
        }
    }

    #[test]
    fn rect_hits_facing_origin() {
        let r = &shapes()[3];
        let iv = r.intersect(Vec3::ZERO, Vec3::Z).unwrap();
        assert!((iv.t_in - 7.0).abs() < 1e-5);
        assert!(iv.normal.dot(Vec3::Z) < 0.0);
        assert!(r.intersect(Vec3::new(5.0, 0.0, 0.0), Vec3::Z).is_none());
    }
}
