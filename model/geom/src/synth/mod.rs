//! Synthetic stereo world with exact ground truth (paper Sec 3.1 and Table 1).
//!
//! A driving-like world (road with lane markings and verges, street lamps and sign posts as
//! thin poles, trees, parked / oncoming / leading vehicles as boxes, buildings, slanted
//! rectangles, spheres, sky at infinity) is ray cast into a rectified stereo rig:
//!
//! * **Frame**: left camera centre at the origin, right camera at `(baseline_m, 0, 0)`, both
//!   looking along +z; x right, **y down** (the image row direction), so the ground is the plane
//!   `y = camera_height_m`. Pixel `(u, v)` has its centre at image coordinates `(u, v)`, the
//!   principal point is the image centre, and the ray of a pixel has direction
//!   `((u - cx)/f, (v - cy)/f, 1)`, whose parameter is the depth `Z`.
//! * **Ground truth** at the left pixel centres, from the centre ray even when colours are
//!   supersampled: disparity `d = f B / Z` (KITTI convention, `0.0` = no value for sky),
//!   and the occlusion mask: 1 when the point projects outside the right image (`u - d < 0`,
//!   left-exclusive, Eq 8) or when the segment from the point to the right camera centre meets
//!   an opaque surface (occluded, Eq 7's geometric definition); sky pixels 0. Because every
//!   primitive is convex, self-occlusion is the back-facing test and only other objects need
//!   a segment test, so the mask is exact up to f32 rounding.
//! * **Textures** are functions of the surface point (object-anchored, the road in world
//!   coordinates), band-limited by a footprint computed identically for both views, and lit by
//!   a Lambertian sun + ambient model (view independent): both views see the same radiance.
//!   Sky is a function of the ray direction only (points at infinity, disparity 0).
//! * **Max disparity**: the world is cut by the near plane `z = f B / max_disp` (shared by both
//!   rectified cameras): an object reaching nearer is clipped and shows its cut face (normal -z,
//!   solid texture) at exactly that depth, i.e. disparity `max_disp`, in both views and in the
//!   occlusion test (the segment to the right camera only counts at depths beyond the plane;
//!   the clipped solids are still convex, so the mask stays exact). [`render_pair`] places its
//!   objects beyond `max(near_m, f B / max_disp)`; in a default drive, roadside objects leave
//!   the view before reaching the plane (no cut face in frames 0..400 of seed 3), so cut faces
//!   only appear with other rigs or custom scenes. Ground nearer than that depth shows as sky (never with
//!   the default rig). So every GT disparity is `<= max_disp`.
//! * **Nuisance** on the right view only: global gain and per-channel tint jitter, vignetting
//!   `1 - k r^2` (r = 1 at the image corners), additive Gaussian noise (0-255 units).
//!
//! * **Rooms** ([`SynthConfig::indoor`]): a share of the [`render_pair`] scenes are the inside of
//!   a room instead of a street: floor, ceiling and three walls (rectangles, most walls and
//!   ceilings textureless) around the rig, a few pieces of furniture, no sky. Real indoor pairs
//!   showed why: a network trained on streets alone reads a large textureless bright region as
//!   the sky, at infinity, and answers "no value" on white walls.
//!
//! [`render_pair`] draws an independent street scene plus clutter at many depths per seed;
//! [`Drive`] moves the rig forward along one endless street generated in 20 m chunks from the
//! seed, so [`Drive::frame`] of any index is rendered directly.
//! [`table1()`] reproduces the paper's Table 1 statistics on such pairs.
//!
//! Departures: the paper measures Table 1 on SceneFlow; we use this world (no SceneFlow here).
//! Rendering is single-threaded plain loops (no extra thread crate).

pub mod geometry;
mod render;
pub mod table1;
pub mod texture;
pub mod world;

use glam::Vec3;
use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use geometry::{Aabb, Shape};
pub use render::render_scene;
pub use table1::{Table1, table1, warp_right_to_left};
pub use texture::{Material, Pattern};
pub use world::{Ground, Lane, Lighting, Object, Scene};

use crate::error::{GeomError, Result};
use crate::plane::{DisparityMap, Mask};
use crate::rng::Rng;

/// Rig, image and world parameters. Plain fields; every field has a default (serde too).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SynthConfig {
    /// Image width and height in pixels.
    pub width: usize,
    pub height: usize,
    /// Focal length in pixels (both cameras).
    pub focal_px: f32,
    /// Stereo baseline in metres.
    pub baseline_m: f32,
    /// Largest disparity allowed in a frame (px): nothing nearer than `f B / max_disp` is placed.
    pub max_disp: f32,
    /// Camera height above the ground in metres.
    pub camera_height_m: f32,
    /// Objects of [`render_pair`] are placed at depths of at least this (and of `f B / max_disp`).
    pub near_m: f32,
    /// The world is generated this far ahead of the camera (metres).
    pub far_m: f32,
    /// Extra random objects at log-uniform depths per [`render_pair`] scene.
    pub clutter: usize,
    /// Colour supersampling per axis (1 = one centre ray per pixel; GT always from the centre).
    pub supersample: u32,
    /// Right view: gain jitter (gain uniform in `1 +- right_gain`, per-channel tint half that).
    pub right_gain: f32,
    /// Right view: Gaussian noise sigma, 0-255 units.
    pub right_noise: f32,
    /// Right view: vignetting strength `k` in `1 - k r^2`.
    pub right_vignetting: f32,
    /// [`Drive`]: metres travelled per frame.
    pub drive_speed_m: f32,
    /// Probability that an object's material is replaced by a natural-statistics texture
    /// (dead leaves or multi-scale colour noise, same palette and scale); 0 = the classic world.
    pub natural_textures: f32,
    /// Probability that a [`render_pair`] scene is the inside of a room (textureless walls and
    /// ceiling at finite depths, furniture at 1-18 m) instead of a street; 0 = the classic world.
    pub indoor: f32,
    /// Probability that a wall of such a room is textureless.
    pub plain_walls: f32,
    /// Amplitude of a fine surface detail laid over every object and the ground: fractal
    /// noise from 0.5 m down to the pixel footprint (ten octaves, each 0.75 of the previous
    /// one's amplitude, band-limited), the albedo scaled by `1 + a (2 n - 1)` with `a` this
    /// value times 0.3-1 per surface ([`texture::fine_detail`]). Real surfaces have texture at
    /// the pixel scale; the patterns above fade to flat colour there. 0 = the classic world.
    pub fine_detail: f32,
}

impl Default for SynthConfig {
    /// KITTI-like rig scaled to 640 px width: f = 370 px, B = 0.54 m, camera 1.65 m high.
    fn default() -> Self {
        Self {
            width: 640,
            height: 192,
            focal_px: 370.0,
            baseline_m: 0.54,
            max_disp: 128.0,
            camera_height_m: 1.65,
            near_m: 2.0,
            far_m: 100.0,
            clutter: 12,
            supersample: 1,
            right_gain: 0.05,
            right_noise: 1.5,
            right_vignetting: 0.15,
            drive_speed_m: 1.0,
            natural_textures: 0.0,
            indoor: 0.0,
            plain_walls: 0.6,
            fine_detail: 0.0,
        }
    }
}

impl SynthConfig {
    /// The default rig's field of view at another image size: the focal length scales with the
    /// width (370 px per 640 px); every other field keeps its default, `max_disp` included.
    pub fn sized(width: usize, height: usize) -> Self {
        let d = Self::default();
        Self {
            width,
            height,
            focal_px: d.focal_px * width as f32 / d.width as f32,
            ..d
        }
    }

    /// The smallest depth that can appear: `f B / max_disp`.
    pub fn min_depth_m(&self) -> f32 {
        self.focal_px * self.baseline_m / self.max_disp
    }

    /// The same rig with every photometric nuisance switched off.
    pub fn without_nuisance(mut self) -> Self {
        self.right_gain = 0.0;
        self.right_noise = 0.0;
        self.right_vignetting = 0.0;
        self
    }

    /// Checks every field; the error names the field and value.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: String| Err(GeomError::Invalid(format!("synth: {what} = {v}")));
        if self.width == 0 || self.width > 16384 {
            return bad("width (1..=16384)", self.width.to_string());
        }
        if self.height == 0 || self.height > 16384 {
            return bad("height (1..=16384)", self.height.to_string());
        }
        let pos = [
            ("focal_px", self.focal_px),
            ("baseline_m", self.baseline_m),
            ("max_disp", self.max_disp),
            ("camera_height_m", self.camera_height_m),
            ("far_m", self.far_m),
        ];
        for (name, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return bad(&format!("{name} (must be > 0)"), v.to_string());
            }
        }
        let nonneg = [
            ("near_m", self.near_m),
            ("right_noise", self.right_noise),
            ("right_vignetting", self.right_vignetting),
            ("drive_speed_m", self.drive_speed_m),
        ];
        if !(self.fine_detail.is_finite() && (0.0..1.0).contains(&self.fine_detail)) {
            return bad("fine_detail (0 <= a < 1)", self.fine_detail.to_string());
        }
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return bad(&format!("{name} (must be >= 0)"), v.to_string());
            }
        }
        let probabilities = [
            ("natural_textures", self.natural_textures),
            ("indoor", self.indoor),
            ("plain_walls", self.plain_walls),
        ];
        for (name, p) in probabilities {
            if !(0.0..=1.0).contains(&p) {
                return bad(&format!("{name} (probability, 0..=1)"), p.to_string());
            }
        }
        if !(self.right_gain.is_finite() && (0.0..0.9).contains(&self.right_gain)) {
            return bad("right_gain (0 <= g < 0.9)", self.right_gain.to_string());
        }
        if !(1..=8).contains(&self.supersample) {
            return bad("supersample (1..=8)", self.supersample.to_string());
        }
        if self.far_m <= self.near_m.max(self.min_depth_m()) {
            return bad(
                "far_m (must exceed near_m and f*B/max_disp)",
                self.far_m.to_string(),
            );
        }
        Ok(())
    }
}

/// One rendered stereo pair with exact left-view ground truth.
#[derive(Clone, Debug)]
pub struct StereoSample {
    pub left: RgbImage,
    pub right: RgbImage,
    /// Left-view disparity (px), `0.0` where the pixel sees the sky (no value).
    pub disparity: DisparityMap,
    /// 1 = occluded in or outside the right view, 0 = visible (and sky).
    pub occlusion: Mask,
    pub focal_px: f32,
    pub baseline_m: f32,
}

const CHUNK_M: f32 = 20.0;

fn lighting_for(seed: u64) -> (world::Lighting, u32) {
    let mut r = Rng::new(seed).fork(0x11647);
    (world::Lighting::random(&mut r), (r.next_u64() >> 32) as u32)
}

/// The independent random scene that [`render_pair`] renders for `seed`: a street, or with
/// probability [`SynthConfig::indoor`] a room. The choice has its own random stream, so the
/// street scenes of a world with rooms are those of the same seeds without them.
pub fn scene_for_seed(cfg: &SynthConfig, seed: u64) -> Scene {
    if cfg.indoor > 0.0 && Rng::new(seed).fork(0x1D00).bool(cfg.indoor) {
        return room_for_seed(cfg, seed);
    }
    let base = Rng::new(seed);
    let (light, sky_seed) = lighting_for(seed);
    let h = cfg.camera_height_m;
    let z_place = cfg.near_m.max(cfg.min_depth_m());
    let mut objects = Vec::new();
    let mut z0 = 0.0;
    let mut k = 0;
    while z0 < cfg.far_m {
        let mut r = base.fork(k);
        world::street_segment(&mut r, z0, z0 + CHUNK_M, h, Lane::Anywhere, &mut objects);
        z0 += CHUNK_M;
        k += 1;
    }
    objects.retain(|o| o.shape.aabb().min.z >= z_place);
    let half_fov = (cfg.width as f32 * 0.5) / cfg.focal_px;
    let mut r = base.fork(0xC1u64 << 32);
    let mut placed = 0;
    let mut tries = 0;
    while placed < cfg.clutter && tries < cfg.clutter * 20 {
        tries += 1;
        let o = world::clutter_object(&mut r, z_place, cfg.far_m * 0.6, h, half_fov);
        if o.shape.aabb().min.z >= z_place {
            objects.push(o);
            placed += 1;
        }
    }
    naturalise(&mut objects, cfg.natural_textures, &mut base.fork(0xAA7));
    let mut gr = base.fork(0x6A0);
    Scene {
        objects,
        ground: Some(Ground {
            height: h,
            z_offset: gr.range(0.0, 2000.0) as f64,
            seed: (gr.next_u64() >> 32) as u32,
        }),
        light,
        sky_seed,
    }
}

/// A room around the rig ([`world::Room`]) from the near plane `f B / max_disp` on, with
/// furniture ([`world::clutter_object`], up to a third of [`SynthConfig::clutter`] pieces, those
/// whose centre lies inside the room; more would hide the walls) on its floor. No sky and no road: every pixel has a finite depth.
fn room_for_seed(cfg: &SynthConfig, seed: u64) -> Scene {
    let base = Rng::new(seed).fork(0x1D01);
    let (light, sky_seed) = lighting_for(seed);
    let z_near = cfg.min_depth_m();
    let mut r = base.fork(1);
    let room = world::Room::random(&mut r, z_near);
    let half_fov = (cfg.width as f32 * 0.5) / cfg.focal_px;
    let mut r2 = base.fork(2);
    let mut objects: Vec<Object> = (0..cfg.clutter.div_ceil(3))
        .map(|_| world::clutter_object(&mut r2, z_near, room.back, room.floor, half_fov))
        .filter(|o| {
            let bb = o.shape.aabb();
            room.contains(0.5 * (bb.min + bb.max)) && bb.min.z >= z_near
        })
        .collect();
    // Furniture may get natural textures; the walls keep theirs (plain ones stay plain).
    naturalise(&mut objects, cfg.natural_textures, &mut base.fork(3));
    room.surfaces(&mut r, cfg.plain_walls, &mut objects);
    Scene {
        objects,
        ground: None,
        light,
        sky_seed,
    }
}

/// Gives each object, with probability `p`, a natural-statistics pattern (dead leaves or colour
/// noise) in place of its own, keeping its palette and scale. Uses its own random stream, so the
/// scene's geometry is the same for every `p` (and `p = 0` is the classic world exactly).
fn naturalise(objects: &mut [world::Object], p: f32, rng: &mut Rng) {
    if p <= 0.0 {
        return;
    }
    for o in objects {
        if rng.bool(p) {
            o.material.pattern = if rng.bool(0.5) {
                texture::Pattern::DeadLeaves
            } else {
                texture::Pattern::ColourNoise
            };
        }
    }
}

/// Renders the independent random street scene of `seed` (deterministic in `(cfg, seed)`).
/// A `cfg` that fails [`SynthConfig::validate`] renders whatever it describes (possibly
/// nothing); check it first when it comes from a user.
pub fn render_pair(cfg: &SynthConfig, seed: u64) -> StereoSample {
    render_scene(cfg, &scene_for_seed(cfg, seed), seed)
}

/// A rig driving forward along x = 0 through one endless street (ego lane kept clear).
#[derive(Clone, Debug)]
pub struct Drive {
    cfg: SynthConfig,
    seed: u64,
    light: world::Lighting,
    sky_seed: u32,
    ground_seed: u32,
}

impl Drive {
    pub fn new(cfg: SynthConfig, seed: u64) -> Self {
        let (light, sky_seed) = lighting_for(seed ^ 0xD21E);
        let ground_seed = (Rng::new(seed).fork(0x6A0D).next_u64() >> 32) as u32;
        Self {
            cfg,
            seed,
            light,
            sky_seed,
            ground_seed,
        }
    }

    pub fn config(&self) -> &SynthConfig {
        &self.cfg
    }

    /// Distance travelled at frame `index` (metres).
    pub fn camera_z(&self, index: u64) -> f64 {
        index as f64 * self.cfg.drive_speed_m as f64
    }

    /// The scene seen at frame `index`, in that frame's left camera frame.
    pub fn scene(&self, index: u64) -> Scene {
        let cz = self.camera_z(index);
        let c = CHUNK_M as f64;
        let first = ((cz - c) / c).floor() as i64;
        let last = ((cz + self.cfg.far_m as f64) / c).floor() as i64;
        let base = Rng::new(self.seed);
        let mut objects = Vec::new();
        let mut chunk = Vec::new();
        for k in first..=last {
            chunk.clear();
            let mut r = base.fork(k as u64 ^ 0xD517_0000_0000);
            world::street_segment(
                &mut r,
                0.0,
                CHUNK_M,
                self.cfg.camera_height_m,
                Lane::KeepEgoClear,
                &mut chunk,
            );
            // per chunk, so an object keeps its texture from frame to frame
            naturalise(
                &mut chunk,
                self.cfg.natural_textures,
                &mut base.fork(k as u64 ^ 0xAA70_0000_0000),
            );
            let off = Vec3::new(0.0, 0.0, (k as f64 * c - cz) as f32);
            objects.extend(chunk.drain(..).map(|o| Object {
                shape: o.shape.translated(off),
                material: o.material,
            }));
        }
        Scene {
            objects,
            ground: Some(Ground {
                height: self.cfg.camera_height_m,
                z_offset: cz,
                seed: self.ground_seed,
            }),
            light: self.light.clone(),
            sky_seed: self.sky_seed,
        }
    }

    /// Renders frame `index` (deterministic; needs no earlier frame).
    pub fn frame(&self, index: u64) -> StereoSample {
        let nuisance = Rng::new(self.seed)
            .fork(index ^ 0x4652_0000_0000_0000)
            .next_u64();
        render_scene(&self.cfg, &self.scene(index), nuisance)
    }
}

#[cfg(test)]
mod tests;
