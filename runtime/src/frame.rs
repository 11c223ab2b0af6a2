//! Frame buffers that move between the pipeline's stages, and the per-pixel work on them.
//!
//! A [`FrameSlot`] holds every buffer one frame needs from receive to publish, sized at start for
//! the stream's [`FrameFormat`]. Slots are created once (`Pipeline::start`), travel stage to stage
//! by value (a `Box` moved through lock-free queues: one owner at a time, no locks, no copies of
//! the buffers), and return to a free list after publishing. Nothing here allocates after `new`.

use glam::{Vec2, Vec3};
use half::f16;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};

use crate::deadline::MAX_STAGES;
use crate::model::{ForwardOut, StereoInput};

/// Size of the stereo stream. The pipeline starts with one and follows the stream when it
/// changes (see `pipeline`'s module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameFormat {
    pub width: usize,
    pub height: usize,
}

impl FrameFormat {
    pub fn pixels(&self) -> usize {
        self.width * self.height
    }
}

/// Pinhole stereo rig of one frame: focal length in pixels, baseline in metres, principal point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoRig {
    pub focal_px: f32,
    pub baseline_m: f32,
    pub principal: Vec2,
}

impl StereoRig {
    /// Depth along the optical axis (m) of a pixel with disparity `d` (px); 0 for no value
    /// (`d <= 0` or not finite), as in the disparity convention.
    #[inline]
    pub fn depth(&self, d: f32) -> f32 {
        if d > 0.0 && d.is_finite() {
            self.focal_px * self.baseline_m / d
        } else {
            0.0
        }
    }

    /// Back-projects left pixel (u, v) with disparity `d` to camera coordinates (m):
    /// x right, y down, z forward. `None` without a valid disparity.
    pub fn point(&self, u: f32, v: f32, d: f32) -> Option<Vec3> {
        let z = self.depth(d);
        (z > 0.0).then(|| {
            let uv = (Vec2::new(u, v) - self.principal) * (z / self.focal_px);
            uv.extend(z)
        })
    }
}

/// Per-frame facts and stage stamps (all stamps `clock::now_ns`, 0 = not reached).
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameMeta {
    pub frame_id: u64,
    /// Capture stamp from the camera (same monotonic clock across processes).
    pub capture_ns: u64,
    pub focal_px: f32,
    pub baseline_m: f32,
    /// Principal point of the left view (pixels), from the camera.
    pub cx: f32,
    pub cy: f32,
    pub t_receive_start: u64,
    pub t_received: u64,
    pub t_preprocessed: u64,
    pub t_forward_start: u64,
    pub t_forward_done: u64,
    pub t_post_done: u64,
    pub t_published: u64,
    /// Anytime stage the forward pass stopped at.
    pub stage: u8,
    /// Size of that stage's raw output.
    pub stage_width: u32,
    pub stage_height: u32,
}

impl FrameMeta {
    pub fn rig(&self) -> StereoRig {
        StereoRig {
            focal_px: self.focal_px,
            baseline_m: self.baseline_m,
            principal: Vec2::new(self.cx, self.cy),
        }
    }
}

/// Bilinear upsampling of the anytime stages of one frame size to full resolution, with the
/// taps of every lower stage computed once (`gousm_model::ops::PlaneResize`): the post stage's
/// upsampling of the disparity and the forward stage's of the prediction its confidence
/// compares with. A stage size it did not foresee gives the same values through
/// `resize_plane`, which computes the taps as it goes.
#[derive(Clone, Debug)]
pub struct StageUpsampler {
    to: (usize, usize),
    resizers: Vec<gousm_model::ops::PlaneResize>,
}

impl StageUpsampler {
    pub fn new(format: FrameFormat) -> Self {
        let to = (format.width, format.height);
        Self {
            to,
            resizers: (0..MAX_STAGES - 1)
                .filter_map(|k| gousm_model::ops::PlaneResize::new(stage_size(k, to.0, to.1), to))
                .collect(),
        }
    }

    /// The frame size it upsamples to.
    pub fn size(&self) -> (usize, usize) {
        self.to
    }

    /// Stage sizes whose taps are ready.
    pub fn prepared(&self) -> usize {
        self.resizers.len()
    }

    /// `src` (`sw x sh`) upsampled into `dst` (the frame size); equal sizes copy. No allocation.
    pub fn upsample(&self, src: &[f32], (sw, sh): (usize, usize), dst: &mut [f32]) {
        let (w, h) = self.to;
        match self
            .resizers
            .iter()
            .find(|r| r.sizes() == ((sw, sh), (w, h)))
        {
            Some(r) => r.apply(src, dst),
            None => gousm_model::ops::resize_plane(src, sw, sh, dst, w, h),
        }
    }
}

/// Every buffer of one frame, preallocated for one [`FrameFormat`].
#[derive(Debug)]
pub struct FrameSlot {
    pub format: FrameFormat,
    pub meta: FrameMeta,
    /// Network input, planar CHW 8-bit (the value / 255 is the network's [0, 1] input),
    /// `3 * width * height` each: a source writes the received rows straight into it
    /// ([`Self::write_row`]). 8 bits, as the cameras send them: a quarter of the f32 planes
    /// (at 1248x384, 2.9 MB a slot instead of 11.5 MB); the forward stage converts them once,
    /// into its input tensors ([`crate::model::DepthModel::forward`]).
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    /// Raw output of the last stage run when it is a lower-resolution stage,
    /// `stage_width * stage_height` used (capacity: the half-resolution stage's); a
    /// full-resolution stage writes straight into `disparity` ([`Self::forward_io`]).
    pub stage_disp: Vec<f32>,
    /// Full-resolution disparity (px) after upsampling and GOAPP.
    pub disparity: gousm_model::DisparityMap,
    /// Occlusion mask of `disparity` before GOAPP (1 = occluded / left-exclusive).
    pub mask: gousm_model::Mask,
    /// Per-pixel confidence in [0, 1], full resolution: the network's (forward stage), then
    /// lowered on the masked pixels (post stage).
    pub confidence: Vec<f32>,
    // The published forms (disparity as f16 bits, confidence in 8 bits, depth) have no buffer
    // here: the sink computes them straight into the published sample
    // ([`Self::disparity_f16_into`], [`Self::confidence_u8_into`], [`Self::depth_into`]),
    // which spares 1.4 MB per slot at 1248x384 and a copy.
    /// Upsampling of the lower anytime stages to the frame size, taps computed once per slot.
    pub upsampler: StageUpsampler,
}

impl FrameSlot {
    pub fn new(format: FrameFormat) -> Self {
        let n = format.pixels();
        Self {
            format,
            meta: FrameMeta::default(),
            left: vec![0; 3 * n],
            right: vec![0; 3 * n],
            stage_disp: {
                let (sw, sh) = stage_size(MAX_STAGES - 2, format.width, format.height);
                vec![0.0; sw * sh]
            },
            disparity: gousm_model::Plane::new(format.width, format.height),
            mask: gousm_model::Plane::new(format.width, format.height),
            confidence: vec![0.0; n],
            upsampler: StageUpsampler::new(format),
        }
    }

    /// Makes the slot hold frames of `format`: every buffer is allocated anew when the size
    /// differs (a resolution change of the stream: the only allocation after `new`), nothing
    /// happens when it is the same. Returns whether the size changed.
    pub fn reformat(&mut self, format: FrameFormat) -> bool {
        if format == self.format {
            return false;
        }
        let meta = self.meta;
        *self = FrameSlot::new(format);
        self.meta = meta;
        true
    }

    /// Row `y` of both views, as the source holds them (`width` pixels of interleaved RGB8 or
    /// grey), converted straight into the network's planar 8-bit input: the one pass from the
    /// received bytes to the input. A source calls it on the rows where they lie (the loaned
    /// shared-memory sample, which stays valid while held).
    pub fn write_row(&mut self, y: usize, left: &[u8], right: &[u8], px: RowPixels) {
        let (w, n) = (self.format.width, self.format.pixels());
        row_to_planar(left, px, &mut self.left, n, y * w, w);
        row_to_planar(right, px, &mut self.right, n, y * w, w);
    }

    /// Both views whole, interleaved RGB8 (`3 * width * height` each), into the input.
    pub fn write_rgb8(&mut self, left: &[u8], right: &[u8]) {
        let n = self.format.pixels();
        row_to_planar(left, RowPixels::Rgb8, &mut self.left, n, 0, n);
        row_to_planar(right, RowPixels::Rgb8, &mut self.right, n, 0, n);
    }

    /// Whether anytime stage `stage` has the frame's size (then it is written straight into
    /// `disparity`).
    pub fn is_full_resolution(&self, stage: usize) -> bool {
        let (w, h) = (self.format.width, self.format.height);
        stage_size(stage, w, h) == (w, h)
    }

    /// What the forward pass of anytime stage `stage` reads (both views) and writes: the
    /// disparity into `disparity` itself at full resolution, else into `stage_disp` (which
    /// [`Self::upsample`] then brings to full resolution), and the confidence.
    pub fn forward_io(
        &mut self,
        stage: usize,
    ) -> crate::error::Result<(StereoInput<'_>, ForwardOut<'_>)> {
        let full = self.is_full_resolution(stage);
        let (w, h) = (self.format.width, self.format.height);
        let out = ForwardOut {
            disparity: if full {
                &mut self.disparity.data
            } else {
                &mut self.stage_disp
            },
            confidence: &mut self.confidence,
        };
        Ok((StereoInput::new(&self.left, &self.right, w, h)?, out))
    }

    /// Bilinear upsampling of `stage_disp` (stage size in `meta`) into `disparity`.
    /// Values stay as they are: the network gives every stage in full-resolution pixels.
    /// A full-resolution stage costs nothing: the forward pass wrote it into `disparity`.
    pub fn upsample(&mut self) {
        let (sw, sh) = (
            self.meta.stage_width as usize,
            self.meta.stage_height as usize,
        );
        if self.is_full_resolution(self.meta.stage as usize) {
            return;
        }
        self.upsampler.upsample(
            &self.stage_disp[..sw * sh],
            (sw, sh),
            &mut self.disparity.data,
        );
    }

    /// The published f16 disparity (bits) of `disparity`, into `out` (`width * height`, a
    /// published sample's disparity section).
    pub fn disparity_f16_into(&self, out: &mut [u16]) {
        // In bulk (F16C / NEON when the CPU has it, detected at run time).
        out.reinterpret_cast_mut::<f16>()
            .convert_from_f32_slice(&self.disparity.data);
    }

    /// Depth (m, 0 = no value) of `disparity` with this frame's focal length and baseline, into
    /// `out` (`width * height`, a published sample's depth section).
    pub fn depth_into(&self, out: &mut [f32]) {
        // Not through `on_wide_lanes`: compiled for AVX2 this loop ran 5x slower (0.15 -> 0.8
        // ms at 1248x384, frame bench, AMD EPYC Zen 5).
        let rig = self.meta.rig();
        for (d, z) in self.disparity.data.iter().zip(out.iter_mut()) {
            *z = rig.depth(*d);
        }
    }

    /// The confidence to publish from the network's and the occlusion mask: the masked
    /// pixels' confidence times `occluded_factor` (`gousm_model::confidence::lower_occluded`,
    /// as `confidence_map_with_mask` does). No allocation.
    pub fn finish_confidence(&mut self, occluded_factor: f32) -> crate::error::Result<()> {
        let (confidence, mask) = (&mut self.confidence, &self.mask.data);
        on_wide_lanes(|| {
            gousm_model::confidence::lower_occluded(confidence, mask, occluded_factor)
        })?;
        Ok(())
    }

    /// The published 8-bit confidence (`round(255 c)`) into `out` (`width * height`, a
    /// published sample's confidence section).
    pub fn confidence_u8_into(&self, out: &mut [u8]) -> crate::error::Result<()> {
        on_wide_lanes(|| gousm_model::confidence::confidence_to_u8_into(&self.confidence, out))?;
        Ok(())
    }

    /// The scalar form of [`FrameSlot::disparity_f16_into`] (reference for its test).
    pub fn disparity_f16_into_scalar(&self, out: &mut [u16]) {
        for (d, h) in self.disparity.data.iter().zip(out.iter_mut()) {
            *h = f16::from_f32(*d).to_bits();
        }
    }
}

/// Runs `f` compiled for AVX2 where the CPU has it, else as the crate is built. The per-pixel
/// loops of the published confidence vectorise, but for baseline x86-64 only 4
/// lanes wide (SSE2); inlined into this wrapper they are 8 lanes wide. The same operations in
/// the same order, so the values are those of the baseline build (tested).
#[inline(always)]
fn on_wide_lanes<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { avx2(f) };
    }
    f()
}

/// How the pixels of a received row are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowPixels {
    /// Interleaved R, G, B bytes.
    Rgb8,
    /// One grey byte, the same in all three input channels.
    Gray8,
}

/// Interleaved RGB8 (`3 * n`) to planar 8-bit (`3 * n`), the slot's input layout.
pub fn rgb8_to_planar(src: &[u8], dst: &mut [u8], n: usize) {
    row_to_planar(src, RowPixels::Rgb8, dst, n, 0, n);
}

/// `len` pixels of `src` (stored as `px`) into the three planes of `dst` (each `n` long) at
/// pixel offset `at`.
fn row_to_planar(src: &[u8], px: RowPixels, dst: &mut [u8], n: usize, at: usize, len: usize) {
    let (r, gb) = dst[..3 * n].split_at_mut(n);
    let (g, b) = gb.split_at_mut(n);
    let (r, g, b) = (
        &mut r[at..at + len],
        &mut g[at..at + len],
        &mut b[at..at + len],
    );
    match px {
        RowPixels::Rgb8 => deinterleave_rgb8(&src[..3 * len], r, g, b),
        RowPixels::Gray8 => {
            let src = &src[..len];
            r.copy_from_slice(src);
            g.copy_from_slice(src);
            b.copy_from_slice(src);
        }
    }
}

/// Interleaved RGB8 `src` (`3 * r.len()` bytes) into the planes `r`, `g`, `b`: 16 pixels a
/// step by byte shuffles where the CPU has SSSE3 (every x86-64 CPU a vehicle carries today;
/// the rest scalar), else [`deinterleave_rgb8_scalar`].
fn deinterleave_rgb8(src: &[u8], r: &mut [u8], g: &mut [u8], b: &mut [u8]) {
    let n = r.len();
    assert!(src.len() >= 3 * n && g.len() == n && b.len() == n);
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("ssse3") {
        // SAFETY: SSSE3 detected; the lengths were checked above.
        done = unsafe { deinterleave_rgb8_ssse3(src, r, g, b) };
    }
    deinterleave_rgb8_scalar(
        &src[3 * done..],
        &mut r[done..],
        &mut g[done..],
        &mut b[done..],
    );
}

/// The reference: pixel `i` is `src[3i..3i + 3]`.
fn deinterleave_rgb8_scalar(src: &[u8], r: &mut [u8], g: &mut [u8], b: &mut [u8]) {
    for (i, p) in src.chunks_exact(3).take(r.len()).enumerate() {
        (r[i], g[i], b[i]) = (p[0], p[1], p[2]);
    }
}

/// The whole blocks of 16 pixels (48 bytes: three loads, each channel gathered from them by
/// one shuffle per load and two ORs); returns the pixels done.
///
/// # Safety
/// The CPU has SSSE3; `src` holds `3 * r.len()` bytes and `g`, `b` are `r.len()` long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "ssse3")]
unsafe fn deinterleave_rgb8_ssse3(src: &[u8], r: &mut [u8], g: &mut [u8], b: &mut [u8]) -> usize {
    use std::arch::x86_64::*;
    // Byte k of a channel's 16 comes from byte 3k + c of the 48: in load 0 for 3k + c < 16,
    // load 1 below 32, load 2 above; -1 (high bit set) writes 0 for the other loads.
    const fn mask(c: usize, part: usize) -> [i8; 16] {
        let mut m = [-1i8; 16];
        let mut k = 0;
        while k < 16 {
            let at = 3 * k + c;
            if at / 16 == part {
                m[k] = (at % 16) as i8;
            }
            k += 1;
        }
        m
    }
    const MASKS: [[[i8; 16]; 3]; 3] = [
        [mask(0, 0), mask(0, 1), mask(0, 2)],
        [mask(1, 0), mask(1, 1), mask(1, 2)],
        [mask(2, 0), mask(2, 1), mask(2, 2)],
    ];
    let blocks = r.len() / 16;
    unsafe {
        let m: [[__m128i; 3]; 3] =
            MASKS.map(|c| c.map(|p| _mm_loadu_si128(p.as_ptr() as *const __m128i)));
        for k in 0..blocks {
            let s = src.as_ptr().add(48 * k);
            let v = [
                _mm_loadu_si128(s as *const __m128i),
                _mm_loadu_si128(s.add(16) as *const __m128i),
                _mm_loadu_si128(s.add(32) as *const __m128i),
            ];
            for (c, plane) in [&mut *r, &mut *g, &mut *b].into_iter().enumerate() {
                let x = _mm_or_si128(
                    _mm_or_si128(
                        _mm_shuffle_epi8(v[0], m[c][0]),
                        _mm_shuffle_epi8(v[1], m[c][1]),
                    ),
                    _mm_shuffle_epi8(v[2], m[c][2]),
                );
                _mm_storeu_si128(plane.as_mut_ptr().add(16 * k) as *mut __m128i, x);
            }
        }
    }
    16 * blocks
}

/// Size of anytime stage `stage`'s output for a `w x h` input: ceil(w / 2^(3 - stage)).
pub fn stage_size(stage: usize, w: usize, h: usize) -> (usize, usize) {
    let f = 1usize << (MAX_STAGES - 1 - stage.min(MAX_STAGES - 1));
    (w.div_ceil(f), h.div_ceil(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_written_one_by_one_equal_the_whole_image_and_grey_fills_every_channel() {
        let f = FrameFormat {
            width: 5,
            height: 3,
        };
        let n = f.pixels();
        let l: Vec<u8> = (0..3 * n).map(|i| (i * 37 % 256) as u8).collect();
        let r: Vec<u8> = (0..3 * n).map(|i| (i * 11 % 256) as u8).collect();
        let mut whole = FrameSlot::new(f);
        whole.write_rgb8(&l, &r);
        let mut rows = FrameSlot::new(f);
        for y in 0..f.height {
            let span = 3 * f.width * y..3 * f.width * (y + 1);
            rows.write_row(y, &l[span.clone()], &r[span], RowPixels::Rgb8);
        }
        assert_eq!(whole.left, rows.left);
        assert_eq!(whole.right, rows.right);
        let mut want = vec![0; 3 * n];
        rgb8_to_planar(&l, &mut want, n);
        assert_eq!(whole.left, want);
        // Grey: row y, pixel x of every channel is the byte.
        let grey: Vec<u8> = (0..n).map(|i| (i * 53 % 256) as u8).collect();
        let mut g = FrameSlot::new(f);
        for y in 0..f.height {
            let span = f.width * y..f.width * (y + 1);
            g.write_row(y, &grey[span.clone()], &grey[span], RowPixels::Gray8);
        }
        for c in 0..3 {
            for (i, &v) in grey.iter().enumerate() {
                assert_eq!(g.left[c * n + i], v);
                assert_eq!(g.right[c * n + i], v);
            }
        }
    }

    #[test]
    fn published_confidence_equals_the_per_pixel_reference() {
        // The lowering on the mask and the 8-bit form run compiled for AVX2 (`on_wide_lanes`);
        // against the per-pixel functions of the baseline build, bit for bit, with the values
        // that take the other branches (NaN, infinities, negatives, out of [0, 1]).
        let f = FrameFormat {
            width: 37,
            height: 3,
        };
        let mut s = FrameSlot::new(f);
        let special = [
            0.0,
            -0.0,
            -3.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-30,
            1e30,
        ];
        let conf_in: Vec<f32> = (0..f.pixels())
            .map(|i| special.get(i).copied().unwrap_or(i as f32 / 90.0 - 0.1))
            .collect();
        s.confidence.copy_from_slice(&conf_in);
        for (i, m) in s.mask.data.iter_mut().enumerate() {
            *m = u8::from(i % 3 == 0);
        }
        s.finish_confidence(0.5).unwrap();
        let mut u8s = vec![0u8; f.pixels()];
        s.confidence_u8_into(&mut u8s).unwrap();
        for (i, (&c, &m)) in conf_in.iter().zip(&s.mask.data).enumerate() {
            let lowered = c * if m != 0 { 0.5 } else { 1.0 };
            assert_eq!(
                s.confidence[i].to_bits(),
                lowered.to_bits(),
                "confidence {i}"
            );
            let want = gousm_model::confidence::confidence_to_u8(lowered);
            assert_eq!(u8s[i], want, "8-bit confidence {i} ({lowered})");
        }
    }

    #[test]
    fn deinterleave_equals_the_scalar_reference_at_every_length() {
        // Lengths around the 16-pixel blocks; pixel values that differ per channel.
        for n in [0, 1, 15, 16, 17, 31, 32, 33, 100, 1248] {
            let src: Vec<u8> = (0..3 * n).map(|i| (i * 7 + i / 3) as u8).collect();
            let mut got = vec![vec![0xAAu8; n]; 3];
            let mut want = vec![vec![0x55u8; n]; 3];
            let [r, g, b] = &mut got[..] else {
                unreachable!()
            };
            deinterleave_rgb8(&src, r, g, b);
            let [r, g, b] = &mut want[..] else {
                unreachable!()
            };
            deinterleave_rgb8_scalar(&src, r, g, b);
            assert_eq!(got, want, "{n} pixels");
        }
    }

    #[test]
    fn planar_conversion_by_hand() {
        // Pixels (0, 255, 51) and (255, 0, 102): planes R, G, B.
        let src = [0u8, 255, 51, 255, 0, 102];
        let mut dst = [9u8; 6];
        rgb8_to_planar(&src, &mut dst, 2);
        assert_eq!(dst, [0, 255, 255, 0, 51, 102]);
    }

    #[test]
    fn depth_and_backprojection() {
        let rig = StereoRig {
            focal_px: 720.0,
            baseline_m: 0.54,
            principal: Vec2::new(620.0, 187.0),
        };
        assert!((rig.depth(38.88) - 10.0).abs() < 1e-4);
        assert_eq!(rig.depth(0.0), 0.0);
        assert_eq!(rig.depth(f32::NAN), 0.0);
        let p = rig.point(620.0 + 72.0, 187.0, 38.88).unwrap();
        assert!((p - Vec3::new(1.0, 0.0, 10.0)).length() < 1e-3);
        assert!(rig.point(0.0, 0.0, -1.0).is_none());
    }

    #[test]
    fn stage_sizes() {
        assert_eq!(stage_size(0, 1248, 384), (156, 48));
        assert_eq!(stage_size(3, 1248, 384), (1248, 384));
        assert_eq!(stage_size(1, 1242, 375), (311, 94));
    }

    #[test]
    fn upsampling_every_stage_equals_the_plane_resize() {
        let (w, h) = (1242, 375);
        let mut s = FrameSlot::new(FrameFormat {
            width: w,
            height: h,
        });
        for k in 0..MAX_STAGES {
            let (sw, sh) = stage_size(k, w, h);
            let src: Vec<f32> = (0..sw * sh).map(|i| (i % 89) as f32 * 0.25).collect();
            s.forward_io(k).unwrap().1.disparity[..sw * sh].copy_from_slice(&src);
            (s.meta.stage_width, s.meta.stage_height) = (sw as u32, sh as u32);
            s.meta.stage = k as u8;
            s.upsample();
            let mut want = vec![0.0; w * h];
            gousm_model::ops::resize_plane(&src, sw, sh, &mut want, w, h);
            assert!(
                s.disparity
                    .data
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "stage {k}"
            );
        }
        // The three lower stages have their taps ready.
        assert_eq!(s.upsampler.prepared(), MAX_STAGES - 1);
    }

    #[test]
    fn outputs_from_disparity() {
        let mut s = FrameSlot::new(FrameFormat {
            width: 2,
            height: 1,
        });
        s.meta.focal_px = 100.0;
        s.meta.baseline_m = 0.5;
        s.disparity.data = vec![10.0, 0.0];
        let mut f = vec![0u16; 2];
        s.disparity_f16_into(&mut f);
        let mut depth = vec![9.0; 2];
        s.depth_into(&mut depth);
        assert_eq!(depth, vec![5.0, 0.0]);
        assert_eq!(f16::from_bits(f[0]).to_f32(), 10.0);
        // bulk f16 conversion equals the scalar one, rounding included
        let mut s = FrameSlot::new(FrameFormat {
            width: 64,
            height: 3,
        });
        s.meta.focal_px = 700.0;
        s.meta.baseline_m = 0.5;
        for (i, d) in s.disparity.data.iter_mut().enumerate() {
            *d = i as f32 * 0.731 - 3.0;
        }
        let (mut f, mut g) = (vec![0u16; 64 * 3], vec![1u16; 64 * 3]);
        s.disparity_f16_into(&mut f);
        s.disparity_f16_into_scalar(&mut g);
        assert_eq!(f, g);
    }
}
