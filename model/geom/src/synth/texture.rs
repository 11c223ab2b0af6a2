//! Procedural surface textures fixed to the surfaces (functions of a surface point, never of the
//! viewing camera), so that the left and the right view see exactly the same albedo.
//!
//! Anti-aliasing without supersampling: every pattern is band-limited by a *footprint* (metres
//! covered by one pixel at that point). The renderer computes the footprint from the camera depth
//! `Z` (identical in both rectified views) and the incidence angle seen from the middle of the
//! baseline, so the two views still evaluate the very same colour for the same surface point.

use glam::Vec3;

/// Integer lattice hash to [0, 1).
#[inline]
fn hash3(x: i32, y: i32, z: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ (z as u32).wrapping_mul(0xCB1A_B31F)
        ^ seed.wrapping_mul(0x165_667B1);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// Floor for |x| < 2^31 without a libm call (baseline x86-64 has no SSE4.1 `roundps`).
#[inline]
fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    i - ((i as f32) > x) as i32
}

/// Trilinear value noise in [0, 1] with one lattice cell per unit.
pub fn value_noise(p: Vec3, seed: u32) -> f32 {
    let (ix, iy, iz) = (ifloor(p.x), ifloor(p.y), ifloor(p.z));
    let (fx, fy, fz) = (ix as f32, iy as f32, iz as f32);
    let (tx, ty, tz) = (fade(p.x - fx), fade(p.y - fy), fade(p.z - fz));
    let c = |dx: i32, dy: i32, dz: i32| hash3(ix + dx, iy + dy, iz + dz, seed);
    let x00 = lerp(c(0, 0, 0), c(1, 0, 0), tx);
    let x10 = lerp(c(0, 1, 0), c(1, 1, 0), tx);
    let x01 = lerp(c(0, 0, 1), c(1, 0, 1), tx);
    let x11 = lerp(c(0, 1, 1), c(1, 1, 1), tx);
    lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz)
}

/// Weight of a pattern of wavelength `lambda` seen with pixel footprint `fp`: 1 while the
/// wavelength spans at least 4 pixels, fading to 0 at 2 pixels (Nyquist).
#[inline]
pub fn band_weight(lambda: f32, fp: f32) -> f32 {
    ((lambda / fp.max(1e-6) - 2.0) * 0.5).clamp(0.0, 1.0)
}

/// Fractal value noise in [0, 1]: `octaves` octaves starting at wavelength `scale` (metres),
/// octaves finer than the footprint replaced by their mean.
pub fn fbm(p: Vec3, scale: f32, octaves: u32, fp: f32, seed: u32) -> f32 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut lambda = scale;
    let mut amp = 1.0;
    for k in 0..octaves {
        let w = band_weight(lambda, fp);
        let n = if w > 0.0 {
            value_noise(p * (1.0 / lambda), seed.wrapping_add(k * 7919))
        } else {
            0.5
        };
        sum += amp * (0.5 + w * (n - 0.5));
        norm += amp;
        lambda *= 0.5;
        amp *= 0.6;
    }
    sum / norm
}

/// The fine detail factor of [`SynthConfig::fine_detail`](super::SynthConfig::fine_detail) at
/// surface point `p` (footprint `fp`): `1 + amp (2 n - 1)`, `n` fractal noise in [0, 1] from
/// wavelength 0.5 m down over ten octaves (each 0.75 of the previous amplitude), octaves finer
/// than the footprint left out (band-limited: no aliasing, and the same value in both views).
pub fn fine_detail(p: Vec3, fp: f32, amp: f32, seed: u32) -> f32 {
    if amp <= 0.0 {
        return 1.0;
    }
    let (mut sum, mut norm, mut a, mut lambda) = (0.0, 0.0, 1.0, 0.5f32);
    for k in 0..10u32 {
        let w = band_weight(lambda, fp);
        if w <= 0.0 {
            // Every finer octave is left out too: their amplitudes (a geometric series) count
            // at their mean, 0.5, as in `fbm`.
            let rest = a * (1.0 - 0.75f32.powi((10 - k) as i32)) / 0.25;
            norm += rest;
            sum += 0.5 * rest;
            break;
        }
        let n = value_noise(p * (1.0 / lambda), seed.wrapping_add(k * 104_729));
        sum += a * (0.5 + w * (n - 0.5));
        norm += a;
        a *= 0.75;
        lambda *= 0.5;
    }
    1.0 + amp * (2.0 * sum / norm - 1.0)
}

/// Smooth square wave in [-1, 1] with period `2*size`, edges widened to about the footprint.
#[inline]
fn soft_sign(t: f32, size: f32, fp: f32) -> f32 {
    let s = (std::f32::consts::PI * t / size).sin();
    (s * size / (std::f32::consts::PI * fp.max(1e-6) * 1.5)).clamp(-1.0, 1.0)
}

/// Base pattern of a material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// One albedo (`c0`), plus the detail noise.
    Flat,
    /// Fractal noise between `c0` and `c1` with wavelength `scale`.
    Noise,
    /// Sinusoidal stripes across `dir` with period `scale`.
    Stripes,
    /// 3-D checker of cell size `scale`.
    Checker,
    /// Slow ramp along `dir` (period `scale`, triangular, smooth).
    Gradient,
    /// Random-albedo cells (Voronoi-free blocks) of size `scale`: a new colour per cell.
    Cells,
    /// Dead leaves: opaque discs of random colour at four scales (`scale` down to `scale / 8`,
    /// finer ones on top), the occlusion model behind natural images' scale-invariant statistics.
    DeadLeaves,
    /// Multi-scale colour noise: luminance and per-channel fractal noise with a 1/f spectrum over
    /// six octaves from `scale` down.
    ColourNoise,
}

/// Surface material: albedo pattern and colours. Lighting is applied by the renderer.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub pattern: Pattern,
    pub c0: Vec3,
    pub c1: Vec3,
    /// Wavelength of the pattern in metres.
    pub scale: f32,
    /// Unit direction for stripes and gradients.
    pub dir: Vec3,
    /// Relative amplitude of a fine detail noise laid over every pattern (0 = none).
    pub detail: f32,
    pub seed: u32,
}

impl Material {
    pub fn flat(c: Vec3) -> Self {
        Self {
            pattern: Pattern::Flat,
            c0: c,
            c1: c,
            scale: 1.0,
            dir: Vec3::X,
            detail: 0.0,
            seed: 0,
        }
    }

    /// Albedo at surface point `p` (in the object's texture frame), footprint `fp` in metres.
    pub fn albedo(&self, p: Vec3, fp: f32) -> Vec3 {
        let s = self.scale;
        let t = match self.pattern {
            Pattern::DeadLeaves => return self.dead_leaves(p, fp),
            Pattern::ColourNoise => return self.colour_noise(p, fp),
            Pattern::Flat => 0.0,
            Pattern::Noise => fbm(p, s, 4, fp, self.seed),
            Pattern::Stripes => {
                let w = band_weight(s, fp);
                let x = p.dot(self.dir) * (std::f32::consts::TAU / s);
                0.5 + 0.5 * w * x.sin()
            }
            Pattern::Checker => {
                let h = 0.5 * s;
                0.5 + 0.5 * soft_sign(p.x, h, fp) * soft_sign(p.y, h, fp) * soft_sign(p.z, h, fp)
            }
            Pattern::Gradient => {
                let x = p.dot(self.dir) / s;
                let tri = (x - (x + 0.5).floor()).abs() * 2.0; // 0..1 triangle wave
                fade(tri)
            }
            Pattern::Cells => {
                let w = band_weight(s, fp);
                let q = p * (1.0 / s);
                let r = hash3(ifloor(q.x), ifloor(q.y), ifloor(q.z), self.seed);
                0.5 + w * (r - 0.5)
            }
        };
        let c = self.c0.lerp(self.c1, t);
        self.with_detail(c, p, fp)
    }

    fn with_detail(&self, c: Vec3, p: Vec3, fp: f32) -> Vec3 {
        if self.detail > 0.0 {
            let d = fbm(p, 0.25, 2, fp, self.seed ^ 0x5A5A_5A5A);
            c * (1.0 + self.detail * (2.0 * d - 1.0))
        } else {
            c
        }
    }

    /// A colour near the material's palette from three hashes in [0, 1).
    fn leaf_colour(&self, h: [f32; 3]) -> Vec3 {
        let base = self.c0.lerp(self.c1, h[0]);
        let tint = Vec3::new(0.6 + 0.8 * h[1], 0.6 + 0.8 * h[2], 0.6 + 0.8 * h[0] * h[1]);
        (base * tint * (0.45 + 1.1 * h[2])).min(Vec3::ONE)
    }

    fn dead_leaves(&self, p: Vec3, fp: f32) -> Vec3 {
        let mut c = self.c0.lerp(self.c1, 0.5);
        // coarse to fine: every finer layer is painted over the coarser ones
        for level in 0..4u32 {
            let lambda = self.scale / (1 << level) as f32;
            let w = band_weight(lambda, fp);
            if w <= 0.0 {
                break;
            }
            let q = p * (1.0 / lambda);
            let (ix, iy, iz) = (ifloor(q.x), ifloor(q.y), ifloor(q.z));
            let seed = self.seed.wrapping_add(level.wrapping_mul(0x9E37));
            let h = |k: u32| hash3(ix, iy, iz, seed.wrapping_add(k * 0x51ED));
            if h(0) < 0.35 {
                continue; // an empty cell: the coarser layer shows through
            }
            // disc centre inside the cell, radius within it (no straight cuts at cell borders)
            let centre = Vec3::new(0.2 + 0.6 * h(1), 0.2 + 0.6 * h(2), 0.2 + 0.6 * h(3));
            let r_max = centre.min(Vec3::ONE - centre).min_element();
            let radius = r_max * (0.6 + 0.4 * h(4));
            let local = q - Vec3::new(ix as f32, iy as f32, iz as f32);
            let dist = (local - centre).length() - radius;
            let cover = (0.5 - dist * lambda / fp.max(1e-6)).clamp(0.0, 1.0) * w;
            if cover > 0.0 {
                c = c.lerp(self.leaf_colour([h(5), h(6), h(7)]), cover);
            }
        }
        self.with_detail(c, p, fp)
    }

    fn colour_noise(&self, p: Vec3, fp: f32) -> Vec3 {
        let lum = fbm(p, self.scale, 6, fp, self.seed);
        let ch = |k: u32| {
            fbm(
                p,
                self.scale,
                6,
                fp,
                self.seed ^ (0x3C6E_F372u32.wrapping_mul(k)),
            )
        };
        let tint = Vec3::new(ch(1), ch(2), ch(3));
        (self.c0.lerp(self.c1, lum) * (Vec3::splat(0.55) + 0.9 * tint)).min(Vec3::ONE)
    }
}

/// Albedo of the road surface at world point `p` (x across, z along the road; the ego lane is
/// centred on x = 0, the road spans `[-road_left, road_right]`).
pub fn road_albedo(p: Vec3, fp: f32, seed: u32) -> Vec3 {
    const ROAD_LEFT: f32 = 5.25;
    const ROAD_RIGHT: f32 = 1.75;
    let x = p.x;
    // Coverage of a line of half width `hw` centred at `c`, softened over the footprint.
    let line = |c: f32, hw: f32| {
        let e = (x - c).abs() - hw;
        (0.5 - e / fp.max(1e-4)).clamp(0.0, 1.0)
    };
    let on_road = (x > -ROAD_LEFT && x < ROAD_RIGHT) as u8 as f32;
    let asphalt = {
        let n = fbm(p, 0.6, 4, fp, seed);
        let g = 0.22 + 0.22 * n;
        Vec3::new(g, g, g * 1.03)
    };
    let verge = {
        let n = fbm(p, 1.5, 4, fp, seed ^ 0x77);
        let m = fbm(p, 0.3, 2, fp, seed ^ 0x99);
        Vec3::new(0.25 + 0.25 * n, 0.33 + 0.2 * m, 0.12 + 0.1 * n)
    };
    let mut c = verge.lerp(asphalt, on_road);
    // Solid edge lines and a dashed centre line (3 m dash, 6 m gap).
    let dash = {
        let ph = (p.z / 9.0).rem_euclid(1.0) * 9.0;
        ((3.0 - ph) / fp.max(1e-4) + 0.5).clamp(0.0, 1.0)
            * (ph / fp.max(1e-4) + 0.5).clamp(0.0, 1.0)
    };
    let paint = (line(-ROAD_LEFT + 0.15, 0.075)
        + line(ROAD_RIGHT - 0.15, 0.075)
        + line(-1.75, 0.075) * dash)
        .clamp(0.0, 1.0);
    c = c.lerp(Vec3::splat(0.85), paint);
    c
}

/// Sky colour for a unit viewing direction `dir` (y down): a gradient with clouds. A function
/// of direction only, so it is the same in both views (points at infinity, disparity 0).
pub fn sky(dir: Vec3, seed: u32) -> Vec3 {
    let up = (-dir.y).max(0.0);
    let horizon = Vec3::new(0.80, 0.86, 0.93);
    let zenith = Vec3::new(0.30, 0.50, 0.85);
    let base = horizon.lerp(zenith, up.sqrt());
    // Clouds on a plane at unit height, projected along the direction.
    let k = 1.0 / (up + 0.08);
    let q = Vec3::new(dir.x * k, 0.0, dir.z * k);
    let c = fbm(q, 2.0, 4, 0.02, seed);
    let cover = ((c - 0.5) * 3.0).clamp(0.0, 1.0);
    base.lerp(Vec3::splat(0.95), cover * 0.8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_deterministic() {
        for i in 0..500 {
            let p = Vec3::new(i as f32 * 0.37, -(i as f32) * 0.11, i as f32 * 1.3 - 40.0);
            let a = fbm(p, 1.0, 5, 0.01, 3);
            assert!((0.0..=1.0).contains(&a));
            assert_eq!(a, fbm(p, 1.0, 5, 0.01, 3));
            let v = value_noise(p, 9);
            assert!((0.0..=1.0).contains(&v));
        }
    }

    #[test]
    fn fine_detail_is_bounded_band_limited_and_off_at_zero() {
        let mut r = crate::rng::Rng::new(4);
        let mut spread = (f32::MAX, f32::MIN);
        for _ in 0..2000 {
            let p = Vec3::new(r.range(-5.0, 5.0), r.range(-5.0, 5.0), r.range(-5.0, 5.0));
            let v = fine_detail(p, 0.002, 0.4, 9);
            assert!((0.6..=1.4).contains(&v), "{v}");
            spread = (spread.0.min(v), spread.1.max(v));
            assert_eq!(fine_detail(p, 0.002, 0.0, 9), 1.0);
            // A footprint wider than every octave sees only their mean.
            assert_eq!(fine_detail(p, 10.0, 0.4, 9), 1.0);
        }
        assert!(spread.1 - spread.0 > 0.2, "no contrast: {spread:?}");
    }

    #[test]
    fn natural_patterns_are_bounded_deterministic_and_varied() {
        for pattern in [Pattern::DeadLeaves, Pattern::ColourNoise] {
            let m = Material {
                pattern,
                c0: Vec3::new(0.8, 0.3, 0.2),
                c1: Vec3::new(0.1, 0.4, 0.9),
                scale: 1.0,
                dir: Vec3::X,
                detail: 0.2,
                seed: 4,
            };
            let mut seen = Vec::new();
            for i in 0..400 {
                let p = Vec3::new(i as f32 * 0.173, (i % 7) as f32 * 0.31, i as f32 * 0.05);
                let a = m.albedo(p, 0.001);
                assert!(
                    a.min_element() >= 0.0 && a.max_element() <= 1.2,
                    "{pattern:?} {a}"
                );
                assert_eq!(a, m.albedo(p, 0.001));
                seen.push(a);
            }
            let spread = seen
                .iter()
                .map(|c| (*c - seen[0]).abs().max_element())
                .fold(0.0f32, f32::max);
            assert!(spread > 0.2, "{pattern:?} is nearly constant ({spread})");
            // a footprint far above the coarsest scale leaves no structure
            let flat: Vec<Vec3> = (0..20)
                .map(|i| m.albedo(Vec3::new(i as f32 * 0.37, 0.0, 0.0), 100.0))
                .collect();
            assert!(
                flat.iter()
                    .all(|c| (*c - flat[0]).abs().max_element() < 1e-5)
            );
        }
    }

    #[test]
    fn band_limit_flattens_fine_patterns() {
        // With a footprint far above the wavelength every pattern collapses to its mean.
        let m = Material {
            pattern: Pattern::Stripes,
            c0: Vec3::ZERO,
            c1: Vec3::ONE,
            scale: 0.1,
            dir: Vec3::X,
            detail: 0.0,
            seed: 1,
        };
        for i in 0..20 {
            let a = m.albedo(Vec3::new(i as f32 * 0.013, 0.0, 0.0), 10.0);
            assert!((a - Vec3::splat(0.5)).abs().max_element() < 1e-6);
        }
    }
}
