//! Ray casting of a [`Scene`] into the rectified rig: both views, exact GT disparity at the
//! left pixel centres, exact ray-cast occlusion mask, photometric nuisance on the right view.
//!
//! Pixel convention: pixel `(u, v)` (column, row) has its centre at image coordinates `(u, v)`;
//! the principal point is the image centre `((W-1)/2, (H-1)/2)`; the ray of a pixel in either
//! camera has direction `((u - cx)/f, (v - cy)/f, 1)`, so the ray parameter IS the depth `Z`.
//! A surface point at depth `Z` seen at left column `u` projects to right column `u - f B / Z`.
//!
//! Culling: both views and every occlusion ray of row `v` lie in the same epipolar plane
//! `y = z (v - cy) / f`, so a per-row list of the objects whose projected bounding box covers
//! row `v` is complete for all three; within a row, the projected column range of each object
//! in the left / right view filters primary rays, and an occlusion ray (from the point to the
//! right camera centre) projects to the single right column `u - d`, so the right column range
//! filters it too.

use glam::Vec3;
use image::{Rgb, RgbImage};

use super::geometry::Shape;
use super::texture::{fine_detail, road_albedo, sky};
use super::world::Scene;
use super::{StereoSample, SynthConfig};
use crate::plane::{DisparityMap, Mask};
use crate::rng::Rng;

const GROUND: u32 = u32::MAX;

struct CamObject {
    shape: Shape,
    anchor: Vec3,
    index: usize,
    /// Nearest depth of the bounding box: candidates are sorted by it for early exits.
    zmin: f32,
    v: (f32, f32),
    ul: (f32, f32),
    ur: (f32, f32),
}

struct Hit {
    t: f32,
    id: u32,
    normal: Vec3,
}

pub(super) struct Rig<'a> {
    scene: &'a Scene,
    objs: Vec<CamObject>,
    f: f32,
    b: f32,
    cx: f32,
    cy: f32,
    z_clip: f32,
    mid: Vec3,
    fine_detail: f32,
}

impl<'a> Rig<'a> {
    pub(super) fn new(cfg: &SynthConfig, scene: &'a Scene) -> Self {
        let f = cfg.focal_px;
        let b = cfg.baseline_m;
        let cx = (cfg.width as f32 - 1.0) * 0.5;
        let cy = (cfg.height as f32 - 1.0) * 0.5;
        let z_clip = cfg.min_depth_m();
        let mut objs = Vec::with_capacity(scene.objects.len());
        for (index, o) in scene.objects.iter().enumerate() {
            let bb = o.shape.aabb();
            // The world is cut at the near plane z = z_clip (max-disparity depth): objects
            // wholly nearer are dropped, the others clipped (see `trace`).
            if bb.max.z < z_clip || !bb.min.is_finite() || !bb.max.is_finite() {
                continue;
            }
            let mut v = (f32::INFINITY, f32::NEG_INFINITY);
            let mut ul = v;
            let mut ur = v;
            for mut c in bb.corners() {
                c.z = c.z.max(z_clip); // the clipped object lies in the clipped box
                let iz = f / c.z;
                let pv = cy + c.y * iz;
                let pl = cx + c.x * iz;
                let pr = cx + (c.x - b) * iz;
                v = (v.0.min(pv), v.1.max(pv));
                ul = (ul.0.min(pl), ul.1.max(pl));
                ur = (ur.0.min(pr), ur.1.max(pr));
            }
            objs.push(CamObject {
                shape: o.shape.clone(),
                anchor: o.shape.anchor(),
                index,
                zmin: bb.min.z.max(z_clip),
                v,
                ul,
                ur,
            });
        }
        objs.sort_by(|a, b| a.zmin.total_cmp(&b.zmin));
        Self {
            scene,
            objs,
            f,
            b,
            cx,
            cy,
            z_clip,
            mid: Vec3::new(0.5 * b, 0.0, 0.0),
            fine_detail: cfg.fine_detail,
        }
    }

    /// Candidate objects for image rows `[v - 0.5, v + 0.5]`, nearest bounding box first.
    fn row_candidates(&self, v: f32, out: &mut Vec<u32>) {
        out.clear();
        for (i, o) in self.objs.iter().enumerate() {
            if o.v.0 <= v + 0.5 && o.v.1 >= v - 0.5 {
                out.push(i as u32);
            }
        }
    }

    /// Nearest hit of the ray from camera `right` through image point `(u, v)`.
    fn trace(&self, cands: &[u32], u: f32, v: f32, right: bool) -> Option<Hit> {
        let o = if right {
            Vec3::new(self.b, 0.0, 0.0)
        } else {
            Vec3::ZERO
        };
        let d = Vec3::new((u - self.cx) / self.f, (v - self.cy) / self.f, 1.0);
        let mut best: Option<Hit> = None;
        if let Some(g) = &self.scene.ground
            && d.y > 0.0
        {
            let t = g.height / d.y;
            // The ground nearer than the max-disparity depth is clipped (it shows as sky).
            if t >= self.z_clip {
                best = Some(Hit {
                    t,
                    id: GROUND,
                    normal: Vec3::NEG_Y,
                });
            }
        }
        for &ci in cands {
            let ob = &self.objs[ci as usize];
            if best.as_ref().is_some_and(|h| ob.zmin >= h.t) {
                break; // sorted by nearest depth: nothing further can be nearer
            }
            let r = if right { ob.ur } else { ob.ul };
            if u < r.0 - 0.5 || u > r.1 + 0.5 {
                continue;
            }
            let Some(iv) = ob.shape.intersect(o, d) else {
                continue;
            };
            if iv.t_in > iv.t_out {
                continue;
            }
            // Both cameras sit at z = 0 and the rays have d.z = 1, so t is the depth. A solid
            // cut by the near plane shows its cut face (normal -z) at exactly z_clip.
            let (t, normal) = if iv.t_in >= self.z_clip {
                (iv.t_in, iv.normal)
            } else if iv.t_out >= self.z_clip && iv.t_out > iv.t_in {
                (self.z_clip, Vec3::NEG_Z)
            } else {
                continue;
            };
            if best.as_ref().is_none_or(|h| t < h.t) {
                best = Some(Hit { t, id: ci, normal });
            }
        }
        best
    }

    /// Linear radiance of a hit of the ray through `(u, v)` from camera `right`.
    fn radiance(&self, hit: &Option<Hit>, u: f32, v: f32, right: bool) -> Vec3 {
        let d = Vec3::new((u - self.cx) / self.f, (v - self.cy) / self.f, 1.0);
        let Some(h) = hit else {
            return sky(d.normalize(), self.scene.sky_seed);
        };
        let o = if right {
            Vec3::new(self.b, 0.0, 0.0)
        } else {
            Vec3::ZERO
        };
        let p = o + d * h.t;
        // Footprint from depth and the incidence seen from the baseline middle: identical for
        // both views, so a surface point gets the same colour in both.
        let cos = h.normal.dot((self.mid - p).normalize()).abs().max(0.02);
        let fp = h.t / (self.f * cos);
        let (albedo, detail) = if h.id == GROUND {
            let g = self.scene.ground.as_ref();
            let (zo, seed) = g.map_or((0.0, 0), |g| (g.z_offset, g.seed));
            let q = Vec3::new(p.x, p.y, ((zo + p.z as f64).rem_euclid(4096.0)) as f32);
            let a = self.fine_detail;
            (
                road_albedo(q, fp, seed),
                fine_detail(q, fp, a, seed ^ 0xF1E),
            )
        } else {
            let ob = &self.objs[h.id as usize];
            let m = &self.scene.objects[ob.index].material;
            let q = p - ob.anchor;
            // 0.3-1 of the configured amplitude per surface, from its material's seed; the
            // textureless surfaces (no detail noise: plain walls) stay textureless.
            let a = if m.detail > 0.0 {
                self.fine_detail * (0.3 + 0.7 * (m.seed % 1024) as f32 / 1023.0)
            } else {
                0.0
            };
            (m.albedo(q, fp), fine_detail(q, fp, a, m.seed ^ 0xF1E))
        };
        albedo * detail * self.scene.light.shade(h.normal)
    }

    /// Exact visibility of the left-view surface point of `hit` (at left column `u`) from the
    /// right camera: 1 when outside the right image (`u - d < 0`) or hidden, else 0.
    fn occluded(&self, cands: &[u32], hit: &Hit, u: f32, v: f32) -> u8 {
        let disp = self.f * self.b / hit.t;
        let ur = u - disp;
        if ur < 0.0 {
            return 1;
        }
        let d = Vec3::new((u - self.cx) / self.f, (v - self.cy) / self.f, 1.0);
        let p = d * hit.t;
        let o2 = Vec3::new(self.b, 0.0, 0.0);
        let seg = o2 - p;
        // Convex surfaces hide themselves exactly when back-facing.
        if hit.normal.dot(seg) <= 0.0 {
            return 1;
        }
        // Only the part of the segment at depths >= z_clip is in the (clipped) world: the
        // segment runs from depth Z (s = 0) to 0 (s = 1).
        let s_max = 1.0 - self.z_clip / p.z;
        // The ground cannot hide anything: both the point and the right camera are on or above it.
        for &ci in cands {
            if ci == hit.id {
                continue;
            }
            let ob = &self.objs[ci as usize];
            if ob.zmin >= p.z {
                break; // the segment to the right camera only spans depths [0, Z]
            }
            if ur < ob.ur.0 - 0.5 || ur > ob.ur.1 + 0.5 {
                continue;
            }
            if let Some(iv) = ob.shape.intersect(p, seg)
                && iv.t_in <= iv.t_out
                && iv.t_out > 1e-5
                && iv.t_in < s_max - 1e-5
            {
                return 1;
            }
        }
        0
    }
}

/// Test reference: the left pixel `(u, v)` with disparity `d` is visible from the right camera
/// iff the right-camera ray through the sub-pixel point `(u - d, v)` first meets a surface at
/// the same depth.
#[cfg(test)]
pub(super) fn occlusion_by_right_ray(rig: &Rig<'_>, u: usize, v: usize, d: f32) -> u8 {
    let mut cands = Vec::new();
    rig.row_candidates(v as f32, &mut cands);
    let z = rig.f * rig.b / d;
    match rig.trace(&cands, u as f32 - d, v as f32, true) {
        Some(h) if (h.t - z).abs() <= 1e-4 * z => 0,
        _ => 1,
    }
}

#[inline]
fn to_u8(x: f32) -> u8 {
    // `as` saturates (and maps NaN to 0); adding 0.5 rounds the non-negative values.
    (x * 255.0 + 0.5) as u8
}

/// Three standard normal samples (Box-Muller, both outputs of the first pair used).
fn gauss3(rng: &mut Rng) -> Vec3 {
    let r = (-2.0 * rng.f32().max(1e-12).ln()).sqrt();
    let (s, c) = (std::f32::consts::TAU * rng.f32()).sin_cos();
    Vec3::new(r * c, r * s, rng.normal())
}

/// Renders `scene` (in the left camera frame) with the rig and image size of `cfg`. The right
/// view gets the photometric nuisance of `cfg`, drawn from `nuisance_seed`.
pub fn render_scene(cfg: &SynthConfig, scene: &Scene, nuisance_seed: u64) -> StereoSample {
    let (w, h) = (cfg.width, cfg.height);
    let rig = Rig::new(cfg, scene);
    let mut left = RgbImage::new(w as u32, h as u32);
    let mut right = RgbImage::new(w as u32, h as u32);
    let mut disparity = DisparityMap::new(w, h);
    let mut occlusion = Mask::new(w, h);

    let ss = cfg.supersample.clamp(1, 8) as usize;
    let offsets: Vec<f32> = (0..ss)
        .map(|i| (i as f32 + 0.5) / ss as f32 - 0.5)
        .collect();
    let inv_n = 1.0 / (ss * ss) as f32;

    // Photometric nuisance of the right view.
    let mut rng = Rng::new(nuisance_seed).fork(0x4E55_4953_414E_4345);
    let g = cfg.right_gain.clamp(0.0, 0.9);
    let gain = 1.0 + g * rng.range(-1.0, 1.0);
    let tint = Vec3::new(
        1.0 + 0.5 * g * rng.range(-1.0, 1.0),
        1.0 + 0.5 * g * rng.range(-1.0, 1.0),
        1.0 + 0.5 * g * rng.range(-1.0, 1.0),
    ) * gain;
    let r2max = (rig.cx * rig.cx + rig.cy * rig.cy).max(1e-6);
    let sigma = cfg.right_noise.max(0.0) / 255.0;

    let mut cands = Vec::with_capacity(rig.objs.len());
    for y in 0..h {
        let v = y as f32;
        rig.row_candidates(v, &mut cands);
        for view_right in [false, true] {
            for x in 0..w {
                let u = x as f32;
                let centre = rig.trace(&cands, u, v, view_right);
                let mut c = Vec3::ZERO;
                if ss == 1 {
                    c = rig.radiance(&centre, u, v, view_right);
                } else {
                    for &oy in &offsets {
                        let vs = v + oy;
                        // Sub-rows stay within the +-0.5 row margin of the candidate list.
                        for &ox in &offsets {
                            let hs = rig.trace(&cands, u + ox, vs, view_right);
                            c += rig.radiance(&hs, u + ox, vs, view_right);
                        }
                    }
                    c *= inv_n;
                }
                if view_right {
                    if sigma > 0.0 || g > 0.0 || cfg.right_vignetting > 0.0 {
                        let r2 = ((u - rig.cx).powi(2) + (v - rig.cy).powi(2)) / r2max;
                        let vig = (1.0 - cfg.right_vignetting * r2).max(0.0);
                        c = c * tint * vig;
                        if sigma > 0.0 {
                            c += gauss3(&mut rng) * sigma;
                        }
                    }
                    right.put_pixel(
                        x as u32,
                        y as u32,
                        Rgb([to_u8(c.x), to_u8(c.y), to_u8(c.z)]),
                    );
                } else {
                    left.put_pixel(
                        x as u32,
                        y as u32,
                        Rgb([to_u8(c.x), to_u8(c.y), to_u8(c.z)]),
                    );
                    if let Some(hit) = &centre {
                        disparity.set(x, y, rig.f * rig.b / hit.t);
                        occlusion.set(x, y, rig.occluded(&cands, hit, u, v));
                    }
                }
            }
        }
    }
    StereoSample {
        left,
        right,
        disparity,
        occlusion,
        focal_px: cfg.focal_px,
        baseline_m: cfg.baseline_m,
    }
}
