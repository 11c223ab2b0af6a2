//! Differentiable bilinear resize of (B, C, H, W) tensors.
//!
//! Convention: `align_corners = false` (pixel centres at half-integers, as PyTorch's default and
//! OpenCV's `INTER_LINEAR`): output pixel `o` samples input coordinate `(o + 0.5) * in / out - 0.5`,
//! clamped to the border. Separable, two taps per axis, so a x2 upsampling costs 4 reads per output.
//! Forward and its exact adjoint are custom ops whose backward is each other.

use super::float::{Float, Linear, PlaneMap, map_planes, op_input};
use candle_core::{Result, Tensor};
use rayon::prelude::*;

/// The two input taps of output index `o` on one axis and their weights: `(i0, i1, w0, w1)`.
/// The one definition of the resampling grid, for the tensor op and for [`resize_plane`].
#[inline]
fn tap(o: usize, inp: usize, out: usize) -> (usize, usize, f64, f64) {
    let scale = inp as f64 / out as f64;
    let s = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (inp - 1) as f64);
    let i0 = s.floor() as usize;
    let i1 = (i0 + 1).min(inp - 1);
    let w1 = s - i0 as f64;
    (i0, i1, 1.0 - w1, w1)
}

/// Interpolation taps for one axis: (i0, i1, w0, w1) per output index.
fn taps(inp: usize, out: usize) -> Vec<(usize, usize, f64, f64)> {
    (0..out).map(|o| tap(o, inp, out)).collect()
}

/// Bilinear resize of one row-major plane `src` (`sw x sh`) into `dst` (`w x h`), the same grid as
/// [`resize_bilinear`], without allocating. Equal sizes copy. It computes the taps as it goes;
/// [`PlaneResize`] computes them once for a pair of sizes that recurs (the runtime's frames).
///
/// # Panics
/// If a size is 0 or a buffer is shorter than its size.
pub fn resize_plane(src: &[f32], sw: usize, sh: usize, dst: &mut [f32], w: usize, h: usize) {
    assert!(
        sw > 0 && sh > 0 && w > 0 && h > 0,
        "resize_plane: empty size"
    );
    resize_rows(
        src,
        (sw, sh),
        dst,
        (w, h),
        |y| tap32(tap(y, sh, h)),
        |x| tap32(tap(x, sw, w)),
    );
}

/// A tap with f32 weights (what the plane resizes compute with).
type Tap32 = (usize, usize, f32, f32);

fn tap32((i0, i1, w0, w1): (usize, usize, f64, f64)) -> Tap32 {
    (i0, i1, w0 as f32, w1 as f32)
}

/// The plane resize given its taps per output row and column (inlined into both callers).
#[inline(always)]
fn resize_rows(
    src: &[f32],
    (sw, sh): (usize, usize),
    dst: &mut [f32],
    (w, h): (usize, usize),
    row_tap: impl Fn(usize) -> Tap32,
    col_tap: impl Fn(usize) -> Tap32,
) {
    let (src, dst) = (&src[..sw * sh], &mut dst[..w * h]);
    if (sw, sh) == (w, h) {
        dst.copy_from_slice(src);
        return;
    }
    for (y, out) in dst.chunks_exact_mut(w).enumerate() {
        let (y0, y1, wy0, wy1) = row_tap(y);
        let (r0, r1) = (&src[y0 * sw..(y0 + 1) * sw], &src[y1 * sw..(y1 + 1) * sw]);
        for (x, v) in out.iter_mut().enumerate() {
            let (x0, x1, wx0, wx1) = col_tap(x);
            *v = wy0 * (wx0 * r0[x0] + wx1 * r0[x1]) + wy1 * (wx0 * r1[x0] + wx1 * r1[x1]);
        }
    }
}

/// [`resize_plane`] for one pair of sizes, its taps computed once: built when the sizes are
/// known (the runtime: one per anytime stage when a frame slot is made), applied to every
/// frame without allocating. Gives exactly what [`resize_plane`] gives.
#[derive(Clone, Debug)]
pub struct PlaneResize {
    from: (usize, usize),
    to: (usize, usize),
    rows: Vec<Tap32>,
    cols: Vec<Tap32>,
}

impl PlaneResize {
    /// `None` when a size is 0 (nothing to resize).
    pub fn new(from: (usize, usize), to: (usize, usize)) -> Option<Self> {
        if from.0 == 0 || from.1 == 0 || to.0 == 0 || to.1 == 0 {
            return None;
        }
        Some(Self {
            from,
            to,
            rows: (0..to.1).map(|y| tap32(tap(y, from.1, to.1))).collect(),
            cols: (0..to.0).map(|x| tap32(tap(x, from.0, to.0))).collect(),
        })
    }

    /// (source size, destination size), `(width, height)` each.
    pub fn sizes(&self) -> ((usize, usize), (usize, usize)) {
        (self.from, self.to)
    }

    /// Resizes `src` (the source size) into `dst` (the destination size).
    ///
    /// # Panics
    /// If a buffer is shorter than its size.
    pub fn apply(&self, src: &[f32], dst: &mut [f32]) {
        resize_rows(
            src,
            self.from,
            dst,
            self.to,
            |y| self.rows[y],
            |x| self.cols[x],
        );
    }
}

/// Bilinear resize from `small` (H, W) to `large` (names of the roles: either may be the
/// larger size).
#[derive(Clone, Copy)]
struct Resize {
    small: (usize, usize),
    large: (usize, usize),
}

impl Resize {
    /// Both axes' taps in `T`.
    fn taps<T: Float>(&self) -> [Vec<(usize, usize, T, T)>; 2] {
        let ((ih, iw), (oh, ow)) = (self.small, self.large);
        [(ih, oh), (iw, ow)].map(|(i, o)| {
            taps(i, o)
                .into_iter()
                .map(|(a, b, c, d)| (a, b, T::of(c), T::of(d)))
                .collect()
        })
    }
}

impl PlaneMap for Resize {
    const NAME: &'static str = "gousm-resize-bilinear";
    const SHORT: &'static str = "resize";

    fn sizes(&self) -> ((usize, usize), (usize, usize)) {
        (self.small, self.large)
    }

    fn forward<T: Float>(&self, x: &[T], planes: usize) -> Vec<T> {
        let ((ih, iw), (oh, ow)) = (self.small, self.large);
        let [ty, tx] = self.taps::<T>();
        map_planes(x, planes, (ih * iw, oh * ow), |o, xp| {
            for (oy, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
                let r0 = &xp[y0 * iw..(y0 + 1) * iw];
                let r1 = &xp[y1 * iw..(y1 + 1) * iw];
                for (v, &(x0, x1, wx0, wx1)) in o[oy * ow..(oy + 1) * ow].iter_mut().zip(&tx) {
                    *v = wy0 * (wx0 * r0[x0] + wx1 * r0[x1]) + wy1 * (wx0 * r1[x0] + wx1 * r1[x1]);
                }
            }
        })
    }

    /// The gradient at the large size scattered back to the small one.
    fn adjoint<T: Float>(&self, g: &[T], planes: usize) -> Vec<T> {
        let ((ih, iw), (oh, ow)) = (self.small, self.large);
        let [ty, tx] = self.taps::<T>();
        map_planes(g, planes, (oh * ow, ih * iw), |o, gp| {
            for (oy, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
                for (gx, &(x0, x1, wx0, wx1)) in gp[oy * ow..(oy + 1) * ow].iter().zip(&tx) {
                    let g = *gx;
                    o[y0 * iw + x0] += g * wy0 * wx0;
                    o[y0 * iw + x1] += g * wy0 * wx1;
                    o[y1 * iw + x0] += g * wy1 * wx0;
                    o[y1 * iw + x1] += g * wy1 * wx1;
                }
            }
        })
    }
}

/// Bilinear resize of `x` (B, C, H, W) to (B, C, oh, ow), `align_corners = false`. Differentiable.
pub fn resize_bilinear(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        candle_core::bail!("resize: empty size {h}x{w} -> {oh}x{ow}");
    }
    Linear::apply(
        x,
        Resize {
            small: (h, w),
            large: (oh, ow),
        },
    )
}

/// [`resize_bilinear`]'s values of `x` (B, C, H, W) at `oh x ow`, written into `dst`
/// (B * C * oh * ow values, planes in order) instead of a new tensor: the same taps and
/// arithmetic ([`PlaneResize`]), so the same bits.
pub fn resize_bilinear_into(x: &Tensor, oh: usize, ow: usize, dst: &mut [f32]) -> Result<()> {
    let (b, c, h, w) = x.dims4()?;
    let Some(plane) = PlaneResize::new((w, h), (ow, oh)) else {
        candle_core::bail!("resize: empty size {h}x{w} -> {oh}x{ow}");
    };
    if dst.len() != b * c * oh * ow {
        candle_core::bail!("resize: {} values for {b}x{c}x{oh}x{ow}", dst.len());
    }
    let x = x.contiguous()?;
    let (st, l) = x.storage_and_layout();
    let candle_core::Storage::Cpu(st) = &*st else {
        candle_core::bail!("resize into: CPU tensors only");
    };
    let src = op_input::<f32>(st, l, "resize")?;
    dst.par_chunks_mut(oh * ow)
        .zip(src.par_chunks(h * w))
        .for_each(|(d, s)| plane.apply(s, d));
    Ok(())
}

/// Resize `x` to the spatial size of `like`.
pub fn resize_to(x: &Tensor, like: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = like.dims4()?;
    resize_bilinear(x, h, w)
}

/// Upsamples an anytime stage `(B,1,h_s,w_s)` to `(B,1,H,W)`. The network's stage `s` is the
/// top-left `ceil(H/f) x ceil(W/f)` of a grid with factor `f` (inputs padded to a multiple of 8), so
/// the stage is resized by exactly `f` and cropped; sizes that fit no power-of-two factor are
/// resized directly. Values are unchanged: every stage is in full-resolution pixels.
pub fn stage_to_full(d: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let (_, _, hs, ws) = d.dims4()?;
    for f in [1usize, 2, 4, 8, 16, 32] {
        if height.div_ceil(f) == hs && width.div_ceil(f) == ws {
            if f == 1 {
                return Ok(d.clone());
            }
            let up = resize_bilinear(d, hs * f, ws * f)?;
            return up.narrow(2, 0, height)?.narrow(3, 0, width);
        }
    }
    resize_bilinear(d, height, width)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor};
    use candle_core::DType;

    fn naive(x: &[f64], planes: usize, ih: usize, iw: usize, oh: usize, ow: usize) -> Vec<f64> {
        let mut out = vec![0.0; planes * oh * ow];
        for p in 0..planes {
            for oy in 0..oh {
                for ox in 0..ow {
                    let sy = ((oy as f64 + 0.5) * ih as f64 / oh as f64 - 0.5)
                        .clamp(0.0, (ih - 1) as f64);
                    let sx = ((ox as f64 + 0.5) * iw as f64 / ow as f64 - 0.5)
                        .clamp(0.0, (iw - 1) as f64);
                    let (y0, x0) = (sy.floor() as usize, sx.floor() as usize);
                    let (y1, x1) = ((y0 + 1).min(ih - 1), (x0 + 1).min(iw - 1));
                    let (fy, fx) = (sy - y0 as f64, sx - x0 as f64);
                    let at = |yy: usize, xx: usize| x[(p * ih + yy) * iw + xx];
                    out[(p * oh + oy) * ow + ox] = (1.0 - fy)
                        * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1))
                        + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1));
                }
            }
        }
        out
    }

    #[test]
    fn resize_into_gives_the_bits_of_resize_bilinear() {
        let x = Tensor::rand(0f32, 1.0, (2, 3, 7, 10), &candle_core::Device::Cpu).unwrap();
        for (oh, ow) in [(14, 20), (28, 40), (7, 10), (3, 5), (9, 13)] {
            let want = resize_bilinear(&x, oh, ow).unwrap();
            let want: Vec<u32> = want
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect();
            let mut got = vec![f32::NAN; 2 * 3 * oh * ow];
            resize_bilinear_into(&x, oh, ow, &mut got).unwrap();
            let got: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert_eq!(got, want, "{oh}x{ow}");
        }
        let mut short = vec![0f32; 5];
        assert!(resize_bilinear_into(&x, 14, 20, &mut short).is_err());
    }

    #[test]
    fn resize_plane_matches_naive_without_allocating() {
        for (ih, iw, oh, ow) in [
            (3, 5, 6, 10),
            (4, 4, 7, 3),
            (5, 7, 5, 14),
            (8, 6, 1, 1),
            (2, 3, 2, 3),
        ] {
            let x = rand_tensor(&[1, 1, ih, iw], 9, DType::F64);
            let xv: Vec<f64> = x.flatten_all().unwrap().to_vec1().unwrap();
            let src: Vec<f32> = xv.iter().map(|&v| v as f32).collect();
            // The output buffer may be longer than the plane (a slot sized for the largest frame).
            let mut dst = vec![f32::NAN; oh * ow + 3];
            resize_plane(&src, iw, ih, &mut dst, ow, oh);
            let want = naive(&xv, 1, ih, iw, oh, ow);
            let got: Vec<f64> = dst[..oh * ow].iter().map(|&v| v as f64).collect();
            assert_close(&got, &want, 1e-5, "resize_plane");
            assert!(
                dst[oh * ow..].iter().all(|v| v.is_nan()),
                "wrote past the plane"
            );
            // The same sizes with their taps computed once: the same values, bit for bit.
            let r = PlaneResize::new((iw, ih), (ow, oh)).unwrap();
            assert_eq!(r.sizes(), ((iw, ih), (ow, oh)));
            let mut once = vec![f32::NAN; oh * ow + 3];
            r.apply(&src, &mut once);
            assert!(
                once.iter()
                    .zip(&dst)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "PlaneResize differs from resize_plane at {ih}x{iw} -> {oh}x{ow}"
            );
        }
        assert!(PlaneResize::new((0, 3), (4, 4)).is_none());
    }

    #[test]
    fn resize_matches_naive_and_candle_nearest_cases() {
        for (ih, iw, oh, ow) in [(3, 5, 6, 10), (4, 4, 7, 3), (5, 7, 5, 14), (8, 6, 1, 1)] {
            let x = rand_tensor(&[2, 3, ih, iw], 5, DType::F64);
            let got = resize_bilinear(&x, oh, ow).unwrap();
            let want = naive(
                &x.flatten_all().unwrap().to_vec1().unwrap(),
                6,
                ih,
                iw,
                oh,
                ow,
            );
            assert_close(
                &got.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
                &want,
                1e-12,
                "resize",
            );
        }
        // Hand value: 2 -> 4 upsampling of [0, 1]: samples at -0.25 (clamped), 0.25, 0.75, 1.25 (clamped).
        let x = Tensor::from_vec(vec![0f32, 1.0], (1, 1, 1, 2), &candle_core::Device::Cpu).unwrap();
        let y: Vec<f32> = resize_bilinear(&x, 1, 4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y, vec![0.0, 0.25, 0.75, 1.0]);
        // A constant stays constant.
        let c = Tensor::full(3.5f32, (1, 2, 5, 7), &candle_core::Device::Cpu).unwrap();
        let y: Vec<f32> = resize_bilinear(&c, 11, 3)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(y.iter().all(|v| (v - 3.5).abs() < 1e-6));
    }

    #[test]
    fn resize_gradient_matches_finite_differences() {
        for (ih, iw, oh, ow) in [(3, 4, 6, 8), (6, 5, 3, 2), (2, 3, 5, 7)] {
            let x = rand_tensor(&[1, 2, ih, iw], 6, DType::F64);
            fd_check(&[x], |t| resize_bilinear(&t[0], oh, ow), 1e-7, "resize");
        }
    }
}
