//! The per-pixel photometric terms of the loss as single candle ops with their own backward
//! passes: the reconstruction cost of Eq 9 (SSIM over 3x3 windows and L1) and the horizontal
//! warp that produces its second input.
//!
//! Why: written with candle's element-wise ops, Eq 9 is about 80 tensor ops per anytime stage
//! (five box filters of shifted sums, the SSIM fraction, the channel means) and the warp another
//! dozen; every op allocates a full-size tensor and its backward allocates more, so a GOAT step
//! spent most of its time in candle's element-wise maps, in the allocator and in page faults, not
//! in arithmetic. Here each term is one pass forward and one pass backward over the pixels.
//!
//! The functions are the same as the composed ones they replace (kept in the tests as the
//! reference, with their gradients from candle's autograd): replicate padding of the 3x3 windows,
//! `C1 = 0.01^2`, `C2 = 0.03^2`, `d|x|/dx = 1` at 0 (candle's convention); the warp samples
//! `x - d` clamped to `[0, W - 1]` between columns `x0 = min(floor, W - 2)` and `x0 + 1`, and the
//! disparity's gradient is zero where the clamp holds (`x - d` outside `[0, W - 1]`).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use gousm_model::ops::op_input;

const C1: f32 = 0.01 * 0.01;
const C2: f32 = 0.03 * 0.03;

/// `(b, c, h, w)` of an input.
type Dims4 = (usize, usize, usize, usize);

/// The gradients of an op's two inputs; `None`: the second gets none.
type Grads = (Vec<f32>, Option<Vec<f32>>);

/// One op of this module on two f32 4-D tensors: its output shape, its forward pass on the
/// inputs' data, its backward pass on the inputs' and the output gradient's data. [`Fused`]
/// makes it candle's `CustomOp2`, so the storage plumbing is written once.
trait PixelOp: Send + Sync {
    const NAME: &'static str;
    /// The output shape, or why the inputs do not fit together.
    fn out_shape(&self, a: &Shape, b: &Shape) -> Result<Shape>;
    fn forward(&self, a: &[f32], b: &[f32], da: Dims4, db: Dims4) -> Vec<f32>;
    fn backward(&self, a: &[f32], b: &[f32], g: &[f32], da: Dims4, db: Dims4) -> Grads;
}

/// A [`PixelOp`] as candle's `CustomOp2`.
struct Fused<O>(O);

impl<O: PixelOp> CustomOp2 for Fused<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let shape = self.0.out_shape(l1.shape(), l2.shape())?;
        let (a, b) = (op_input(s1, l1, O::NAME)?, op_input(s2, l2, O::NAME)?);
        let out = self
            .0
            .forward(a, b, l1.shape().dims4()?, l2.shape().dims4()?);
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (av, bv, gv) = (f32_vec(a)?, f32_vec(b)?, f32_vec(g)?);
        let (ga, gb) = self.0.backward(&av, &bv, &gv, a.dims4()?, b.dims4()?);
        let dev = a.device();
        Ok((
            Some(Tensor::from_vec(ga, a.shape(), dev)?),
            gb.map(|v| Tensor::from_vec(v, b.shape(), dev))
                .transpose()?,
        ))
    }
}

/// `op` on `a` and `b` (made contiguous).
fn apply<O: PixelOp + 'static>(a: &Tensor, b: &Tensor, op: O) -> Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, Fused(op))
}

/// The data of a tensor as a contiguous f32 vector.
fn f32_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// `d[x] = s[x - 1] + s[x] + s[x + 1]`, the taps beyond either end replicated. As a matrix this
/// is symmetric (rows `[2 1 0 ..]`, `[1 1 1 ..]`, ..., `[.. 0 1 2]`), so it is its own adjoint.
fn sum3_clamped(s: &[f32], d: &mut [f32]) {
    let n = s.len();
    if n == 1 {
        d[0] = 3.0 * s[0];
        return;
    }
    d[0] = 2.0 * s[0] + s[1];
    d[n - 1] = s[n - 2] + 2.0 * s[n - 1];
    for (o, t) in d[1..n - 1].iter_mut().zip(s.windows(3)) {
        *o = t[0] + t[1] + t[2];
    }
}

/// `out = box(src)`: the 3x3 mean with replicate padding of one `h` x `w` plane (`tmp` holds the
/// horizontal pass). Separable into two [`sum3_clamped`] passes, each symmetric, so the box is
/// its own adjoint: the backward pass spreads gradients with this same function.
fn box3(src: &[f32], h: usize, w: usize, tmp: &mut [f32], out: &mut [f32]) {
    for (s, t) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        sum3_clamped(s, t);
    }
    for y in 0..h {
        let (a, c) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (ra, rb, rc) = (&tmp[a * w..][..w], &tmp[y * w..][..w], &tmp[c * w..][..w]);
        for (o, ((p, q), r)) in out[y * w..][..w].iter_mut().zip(ra.iter().zip(rb).zip(rc)) {
            *o = (p + q + r) * (1.0 / 9.0);
        }
    }
}

/// The five window statistics of one channel plane pair: means of x, y, x², y², xy.
struct Stats {
    mx: Vec<f32>,
    my: Vec<f32>,
    exx: Vec<f32>,
    eyy: Vec<f32>,
    exy: Vec<f32>,
}

impl Stats {
    fn new(x: &[f32], y: &[f32], h: usize, w: usize, tmp: &mut [f32]) -> Self {
        let n = h * w;
        let mut s = Self {
            mx: vec![0.0; n],
            my: vec![0.0; n],
            exx: vec![0.0; n],
            eyy: vec![0.0; n],
            exy: vec![0.0; n],
        };
        let mut prod = vec![0.0; n];
        box3(x, h, w, tmp, &mut s.mx);
        box3(y, h, w, tmp, &mut s.my);
        prod.iter_mut().zip(x).for_each(|(p, a)| *p = a * a);
        box3(&prod, h, w, tmp, &mut s.exx);
        prod.iter_mut().zip(y).for_each(|(p, b)| *p = b * b);
        box3(&prod, h, w, tmp, &mut s.eyy);
        prod.iter_mut()
            .zip(x.iter().zip(y))
            .for_each(|(p, (a, b))| *p = a * b);
        box3(&prod, h, w, tmp, &mut s.exy);
        s
    }

    /// The SSIM fraction's factors at pixel `i`: numerator `a1 a2`, denominator `b1 b2`.
    fn factors(&self, i: usize) -> [f32; 4] {
        let (mx, my) = (self.mx[i], self.my[i]);
        let sxx = self.exx[i] - mx * mx;
        let syy = self.eyy[i] - my * my;
        let sxy = self.exy[i] - mx * my;
        [
            2.0 * mx * my + C1,
            2.0 * sxy + C2,
            mx * mx + my * my + C1,
            sxx + syy + C2,
        ]
    }
}

/// Eq 9 per pixel: `(B, C, H, W)` left and reconstructed images to `(B, 1, H, W)`.
struct ReconstructionCost {
    alpha: f32,
}

impl PixelOp for ReconstructionCost {
    const NAME: &'static str = "gousm-reconstruction-cost";

    fn out_shape(&self, left: &Shape, recon: &Shape) -> Result<Shape> {
        if left != recon {
            candle_core::bail!("reconstruction cost: images {left:?} and {recon:?} differ");
        }
        let (b, _, h, w) = left.dims4()?;
        Ok(Shape::from((b, 1, h, w)))
    }

    fn forward(&self, xs: &[f32], ys: &[f32], (b, c, h, w): Dims4, _: Dims4) -> Vec<f32> {
        let n = h * w;
        let mut out = vec![0f32; b * n];
        let mut tmp = vec![0f32; n];
        let (ws, wl) = (self.alpha / (2.0 * c as f32), (1.0 - self.alpha) / c as f32);
        for bi in 0..b {
            let o = &mut out[bi * n..(bi + 1) * n];
            for ci in 0..c {
                let at = (bi * c + ci) * n;
                let (x, y) = (&xs[at..at + n], &ys[at..at + n]);
                let st = Stats::new(x, y, h, w, &mut tmp);
                for i in 0..n {
                    let [a1, a2, b1, b2] = st.factors(i);
                    let ssim = a1 * a2 / (b1 * b2);
                    o[i] += ws * (1.0 - ssim) + wl * (x[i] - y[i]).abs();
                }
            }
        }
        out
    }

    fn backward(&self, xs: &[f32], ys: &[f32], gs: &[f32], (b, c, h, w): Dims4, _: Dims4) -> Grads {
        let n = h * w;
        let (ws, wl) = (self.alpha / (2.0 * c as f32), (1.0 - self.alpha) / c as f32);
        let mut dx = vec![0f32; xs.len()];
        let mut dy = vec![0f32; ys.len()];
        let mut tmp = vec![0f32; n];
        // Gradients with respect to the five window statistics, then through the box filter.
        let mut g_stat: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; n]);
        let mut t_stat: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; n]);
        for bi in 0..b {
            let g = &gs[bi * n..(bi + 1) * n];
            for ci in 0..c {
                let at = (bi * c + ci) * n;
                let (x, y) = (&xs[at..at + n], &ys[at..at + n]);
                let st = Stats::new(x, y, h, w, &mut tmp);
                let [gmx, gmy, gxx, gyy, gxy] = &mut g_stat;
                for i in 0..n {
                    let [a1, a2, b1, b2] = st.factors(i);
                    let den = b1 * b2;
                    let ssim = a1 * a2 / den;
                    let ds = -ws * g[i];
                    let (da1, da2) = (ds * a2 / den, ds * a1 / den);
                    let (db1, db2) = (-ds * ssim / b1, -ds * ssim / b2);
                    let (mx, my) = (st.mx[i], st.my[i]);
                    gmx[i] = 2.0 * my * (da1 - da2) + 2.0 * mx * (db1 - db2);
                    gmy[i] = 2.0 * mx * (da1 - da2) + 2.0 * my * (db1 - db2);
                    gxx[i] = db2;
                    gyy[i] = db2;
                    gxy[i] = 2.0 * da2;
                }
                for (gk, tk) in g_stat.iter().zip(t_stat.iter_mut()) {
                    box3(gk, h, w, &mut tmp, tk);
                }
                let [tmx, tmy, txx, tyy, txy] = &t_stat;
                let (dxc, dyc) = (&mut dx[at..at + n], &mut dy[at..at + n]);
                for i in 0..n {
                    let diff = x[i] - y[i];
                    let l1 = wl * g[i] * if diff >= 0.0 { 1.0 } else { -1.0 };
                    dxc[i] = tmx[i] + 2.0 * x[i] * txx[i] + y[i] * txy[i] + l1;
                    dyc[i] = tmy[i] + 2.0 * y[i] * tyy[i] + x[i] * txy[i] - l1;
                }
            }
        }
        (dx, Some(dy))
    }
}

/// Eq 9 per pixel: `alpha (1 - SSIM)/2 + (1 - alpha) |I - I~|`, channel mean, `(B,1,H,W)`, for
/// `(B,C,H,W)` images in `[0, 1]`. One op forward, one backward (gradients to both images).
pub fn reconstruction_cost(left: &Tensor, recon: &Tensor, alpha: f32) -> Result<Tensor> {
    apply(left, recon, ReconstructionCost { alpha })
}

/// Horizontal linear sampling of `(B, C, H, W)` images by a `(B, 1, H, W)` disparity.
struct WarpHorizontal;

/// Where pixel `x` of a row of `w` samples for disparity `d`: the left column, the weight of the
/// right one, and whether the sample lies inside the row (else the clamp holds it at the border).
fn sample_at(x: usize, d: f32, w: usize) -> (usize, f32, bool) {
    let raw = x as f32 - d;
    let src = raw.clamp(0.0, (w - 1) as f32);
    let x0 = src.floor().min((w - 2) as f32);
    (x0 as usize, src - x0, (0.0..=(w - 1) as f32).contains(&raw))
}

impl PixelOp for WarpHorizontal {
    const NAME: &'static str = "gousm-warp-horizontal";

    fn out_shape(&self, img: &Shape, _disp: &Shape) -> Result<Shape> {
        Ok(img.clone())
    }

    fn forward(&self, img: &[f32], disp: &[f32], (b, c, h, w): Dims4, _: Dims4) -> Vec<f32> {
        let mut out = vec![0f32; img.len()];
        for bi in 0..b {
            for y in 0..h {
                let drow = &disp[(bi * h + y) * w..(bi * h + y + 1) * w];
                for ci in 0..c {
                    let at = ((bi * c + ci) * h + y) * w;
                    let (row, o) = (&img[at..at + w], &mut out[at..at + w]);
                    for x in 0..w {
                        let (x0, f, _) = sample_at(x, drow[x], w);
                        o[x] = row[x0] + (row[x0 + 1] - row[x0]) * f;
                    }
                }
            }
        }
        out
    }

    fn backward(&self, iv: &[f32], dv: &[f32], gv: &[f32], (b, c, h, w): Dims4, _: Dims4) -> Grads {
        let mut di = vec![0f32; iv.len()];
        let mut dd = vec![0f32; dv.len()];
        for bi in 0..b {
            for y in 0..h {
                let drow = (bi * h + y) * w;
                for ci in 0..c {
                    let at = ((bi * c + ci) * h + y) * w;
                    for x in 0..w {
                        let (x0, f, inside) = sample_at(x, dv[drow + x], w);
                        let g = gv[at + x];
                        di[at + x0] += g * (1.0 - f);
                        di[at + x0 + 1] += g * f;
                        if inside {
                            // d out / d src = right - left column; d src / d disp = -1.
                            dd[drow + x] -= g * (iv[at + x0 + 1] - iv[at + x0]);
                        }
                    }
                }
            }
        }
        (di, Some(dd))
    }
}

/// Horizontal linear sampling: `out[b,c,y,x] = img[b,c,y, x - disp[b,0,y,x]]`, linear between the
/// two neighbouring columns, clamped to the border. Gradients flow to `img` and to `disp` (through
/// the interpolation weight). `img` `(B,C,H,W)`, `disp` `(B,1,H,W)`, `W >= 2`, f32.
pub fn warp_horizontal(img: &Tensor, disp: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = img.dims4()?;
    let (db, dc, dh, dw) = disp.dims4()?;
    if (db, dc, dh, dw) != (b, 1, h, w) || w < 2 || c == 0 {
        candle_core::bail!(
            "warp_horizontal: image {:?} and disparity {:?} do not match (need W >= 2)",
            img.dims(),
            disp.dims()
        );
    }
    apply(img, disp, WarpHorizontal)
}

/// The edge-aware disparity gradients of Eq 11 on a normalised `(B, 1, H, W)` disparity, with the
/// image weights of [`smoothness_weights`]: `|dx d| w_x + |dy d| w_y`, forward differences, zero
/// in the last column / row. The weights carry no gradient (as `detach` in the composed form).
struct SmoothnessTerms;

/// Visits every forward difference of one `h` x `w` plane: `(i, j, weight)` with `j` the right
/// (`wx`) or lower (`wy`) neighbour of pixel `i`.
fn for_each_difference(
    wx: &[f32],
    wy: &[f32],
    h: usize,
    w: usize,
    mut f: impl FnMut(usize, usize, f32),
) {
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if x + 1 < w {
                f(i, i + 1, wx[i]);
            }
            if y + 1 < h {
                f(i, i + w, wy[i]);
            }
        }
    }
}

/// The image weights of Eq 11 for the `(B, C, H, W)` left image, `(B, 2, H, W)`: channel 0
/// `exp(-mean_c |I(x+1) - I(x)|)`, channel 1 the same downwards, 0 where there is no
/// neighbour. A constant of the loss (no gradient): computed once per image, shared by the
/// anytime stages.
pub fn smoothness_weights(left: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = left.dims4()?;
    let img = f32_vec(left)?;
    let n = h * w;
    let mut out = vec![0f32; b * 2 * n];
    let weight = |p: &[f32], i: usize, j: usize| -> f32 {
        let s: f32 = (0..c).map(|ci| (p[ci * n + j] - p[ci * n + i]).abs()).sum();
        (-s / c as f32).exp()
    };
    for bi in 0..b {
        let p = &img[bi * c * n..][..c * n];
        let (wx, wy) = out[bi * 2 * n..][..2 * n].split_at_mut(n);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if x + 1 < w {
                    wx[i] = weight(p, i, i + 1);
                }
                if y + 1 < h {
                    wy[i] = weight(p, i, i + w);
                }
            }
        }
    }
    Tensor::from_vec(out, (b, 2, h, w), left.device())
}

impl PixelOp for SmoothnessTerms {
    const NAME: &'static str = "gousm-smoothness";

    fn out_shape(&self, disp: &Shape, weights: &Shape) -> Result<Shape> {
        let (b, one, h, w) = disp.dims4()?;
        if one != 1 || weights.dims4()? != (b, 2, h, w) {
            candle_core::bail!(
                "smoothness: disparity {disp:?} and weights {weights:?} do not match"
            );
        }
        Ok(disp.clone())
    }

    fn forward(&self, d: &[f32], weights: &[f32], (b, _, h, w): Dims4, _: Dims4) -> Vec<f32> {
        let n = h * w;
        let mut out = vec![0f32; b * n];
        for bi in 0..b {
            let (d, o) = (&d[bi * n..][..n], &mut out[bi * n..][..n]);
            let (wx, wy) = weights[bi * 2 * n..][..2 * n].split_at(n);
            for_each_difference(wx, wy, h, w, |i, j, e| {
                o[i] += (d[j] - d[i]).abs() * e;
            });
        }
        out
    }

    fn backward(&self, dv: &[f32], wv: &[f32], gv: &[f32], (b, _, h, w): Dims4, _: Dims4) -> Grads {
        let n = h * w;
        let mut dd = vec![0f32; dv.len()];
        for bi in 0..b {
            let (d, g) = (&dv[bi * n..][..n], &gv[bi * n..][..n]);
            let o = &mut dd[bi * n..][..n];
            let (wx, wy) = wv[bi * 2 * n..][..2 * n].split_at(n);
            for_each_difference(wx, wy, h, w, |i, j, e| {
                // d|t|/dt = 1 at 0, as candle's abs.
                let s = if d[j] - d[i] >= 0.0 {
                    g[i] * e
                } else {
                    -g[i] * e
                };
                o[j] += s;
                o[i] -= s;
            });
        }
        (dd, None)
    }
}

/// Eq 11's per-pixel terms on an already normalised disparity with the image's
/// [`smoothness_weights`] (see [`SmoothnessTerms`]).
pub fn smoothness_terms(disp: &Tensor, weights: &Tensor) -> Result<Tensor> {
    apply(disp, weights, SmoothnessTerms)
}

#[cfg(test)]
mod tests {
    use super::super::{SmoothNorm, composed};
    use super::*;
    use candle_core::{Device, Var};
    use gousm_model::rng::Rng;

    fn rand_t(shape: (usize, usize, usize, usize), lo: f32, hi: f32, rng: &mut Rng) -> Tensor {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f32> = (0..n).map(|_| rng.range(lo, hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// `|a - b| <= tol * (1 + |b|)` everywhere.
    fn assert_close(a: &Tensor, b: &Tensor, tol: f32, what: &str) {
        let (a, b) = (f32_vec(a).unwrap(), f32_vec(b).unwrap());
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "{what} [{i}]: {x} vs {y}"
            );
        }
    }

    /// `f(x, y)`, and the gradients of its sum weighted by `r` with respect to `x` and (where it
    /// has one) `y`, by candle's backward pass.
    fn value_and_grads(
        f: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
        x: &Tensor,
        y: &Tensor,
        r: &Tensor,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        let (vx, vy) = (Var::from_tensor(x).unwrap(), Var::from_tensor(y).unwrap());
        let out = f(vx.as_tensor(), vy.as_tensor()).unwrap();
        let g = out.mul(r).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = g.get(vx.as_tensor()).unwrap().clone();
        let gy = g.get(vy.as_tensor()).cloned();
        (out, gx, gy)
    }

    #[test]
    fn reconstruction_cost_and_its_gradients_equal_the_composed_ops() {
        // Every border case of the 3x3 windows: a 5x7 image, its 1-pixel-thin versions, and a
        // recon equal to the left image in places (the L1 term's kink).
        let mut rng = Rng::new(21);
        for (b, c, h, w) in [(2, 3, 5, 7), (1, 3, 1, 6), (1, 2, 4, 1), (1, 1, 2, 2)] {
            let x = rand_t((b, c, h, w), 0.0, 1.0, &mut rng);
            let mut yv = f32_vec(&rand_t((b, c, h, w), 0.0, 1.0, &mut rng)).unwrap();
            let xv = f32_vec(&x).unwrap();
            for i in (0..yv.len()).step_by(4) {
                yv[i] = xv[i];
            }
            let y = Tensor::from_vec(yv, (b, c, h, w), &Device::Cpu).unwrap();
            let r = rand_t((b, 1, h, w), -1.0, 1.0, &mut rng);
            for alpha in [0.8f32, 0.0, 1.0] {
                let want = value_and_grads(
                    |p, q| composed::reconstruction_cost(p, q, alpha),
                    &x,
                    &y,
                    &r,
                );
                let got = value_and_grads(|p, q| reconstruction_cost(p, q, alpha), &x, &y, &r);
                let what = format!("{b}x{c}x{h}x{w} alpha {alpha}");
                assert_close(&got.0, &want.0, 1e-5, &format!("{what} value"));
                assert_close(&got.1, &want.1, 1e-4, &format!("{what} d/dleft"));
                assert_close(
                    got.2.as_ref().unwrap(),
                    want.2.as_ref().unwrap(),
                    1e-4,
                    &format!("{what} d/drecon"),
                );
            }
        }
    }

    #[test]
    fn warp_and_its_gradients_equal_the_composed_ops() {
        // Disparities inside the row, beyond both borders (the clamp: no disparity gradient) and
        // at fractions away from the integers (the map is piecewise linear there).
        let mut rng = Rng::new(5);
        let (b, c, h, w) = (2, 3, 4, 11);
        let img = rand_t((b, c, h, w), 0.0, 1.0, &mut rng);
        let dv: Vec<f32> = (0..b * h * w)
            .map(|i| {
                let f = rng.range(0.1, 0.9);
                match i % 5 {
                    0 => -3.0 - f,
                    1 => 14.0 + f,
                    _ => rng.below(9) as f32 + f,
                }
            })
            .collect();
        let disp = Tensor::from_vec(dv, (b, 1, h, w), &Device::Cpu).unwrap();
        let r = rand_t((b, c, h, w), -1.0, 1.0, &mut rng);
        let want = value_and_grads(composed::warp_horizontal, &img, &disp, &r);
        let got = value_and_grads(warp_horizontal, &img, &disp, &r);
        assert_close(&got.0, &want.0, 1e-6, "value");
        assert_close(&got.1, &want.1, 1e-5, "d/dimage");
        assert_close(
            got.2.as_ref().unwrap(),
            want.2.as_ref().unwrap(),
            1e-5,
            "d/ddisparity",
        );
    }

    #[test]
    fn smoothness_and_its_gradient_equal_the_composed_ops() {
        // Flat steps of the disparity (the |.| kink), thin planes, every normalisation.
        let mut rng = Rng::new(13);
        for (b, h, w) in [(2, 5, 7), (1, 1, 6), (1, 4, 1), (1, 2, 2)] {
            let img = rand_t((b, 3, h, w), 0.0, 1.0, &mut rng);
            let mut dv = f32_vec(&rand_t((b, 1, h, w), 0.5, 9.0, &mut rng)).unwrap();
            for i in (1..dv.len()).step_by(3) {
                dv[i] = dv[i - 1];
            }
            let disp = Tensor::from_vec(dv, (b, 1, h, w), &Device::Cpu).unwrap();
            let r = rand_t((b, 1, h, w), -1.0, 1.0, &mut rng);
            for norm in [SmoothNorm::Width, SmoothNorm::Pixels, SmoothNorm::Mean] {
                let want = value_and_grads(
                    |d, i| composed::smoothness_cost(d, &i.detach(), norm),
                    &disp,
                    &img,
                    &r,
                );
                let got = value_and_grads(
                    |d, i| super::super::smoothness_cost(d, &smoothness_weights(i)?, norm),
                    &disp,
                    &img,
                    &r,
                );
                let what = format!("{b}x{h}x{w} {norm:?}");
                assert_close(&got.0, &want.0, 1e-5, &format!("{what} value"));
                assert_close(&got.1, &want.1, 1e-4, &format!("{what} d/ddisparity"));
                assert!(
                    got.2.is_none() && want.2.is_none(),
                    "{what}: the image got a gradient"
                );
            }
        }
    }

    #[test]
    fn the_box_is_its_own_adjoint() {
        // <box(u), v> = <u, box(v)> for random planes, every size up to 4x5 (the backward pass
        // relies on it), and box(u) is the 3x3 mean over replicate-padded windows.
        let mut rng = Rng::new(9);
        for h in 1..=4 {
            for w in 1..=5 {
                let n = h * w;
                let u: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
                let v: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
                let (mut tmp, mut bu, mut btv) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
                box3(&u, h, w, &mut tmp, &mut bu);
                box3(&v, h, w, &mut tmp, &mut btv);
                let lhs: f32 = bu.iter().zip(&v).map(|(a, b)| a * b).sum();
                let rhs: f32 = u.iter().zip(&btv).map(|(a, b)| a * b).sum();
                assert!((lhs - rhs).abs() < 1e-5, "{h}x{w}: {lhs} vs {rhs}");
                for y in 0..h {
                    for x in 0..w {
                        let mut m = 0.0;
                        for dy in -1isize..=1 {
                            for dx in -1isize..=1 {
                                let yy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                                let xx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                                m += u[yy * w + xx] / 9.0;
                            }
                        }
                        let got = bu[y * w + x];
                        assert!((got - m).abs() < 1e-6, "{h}x{w} ({x},{y}): {got} vs {m}");
                    }
                }
            }
        }
    }
}
