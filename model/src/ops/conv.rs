//! 2-D and 3-D convolution (stride, padding, dilation per axis) with bias and a fused activation,
//! as one candle custom op with a backward pass.
//!
//! Forward, f32, on a path with a micro-kernel ([`F32Path`]: AVX-512F, AVX2 + FMA, portable):
//! implicit im2col for any stride. The zero-padded input is copied once, split into stride
//! phases per axis, and the offset-table kernel reads it directly (nothing the size of the im2col
//! matrix; output computed over the padded row width, kept columns scattered in the epilogue
//! with bias and activation). Otherwise (f64, or [`F32Path::Im2col`]): im2col + the `gemm` crate.
//!
//! Backward: the activation's derivative is read off the output's sign (ReLU/leaky ReLU are
//! monotone), so the op needs no saved state. Input gradient: for stride 1 with padding at most
//! the kernel span (every "same" convolution) it is itself a forward convolution of the output
//! gradient with the flipped, transposed weights, run on the same micro-kernel; otherwise
//! `dcols = Wᵀ · g` (micro-kernel, plain offsets) then col2im. Weight gradient:
//! `dW = g · colsᵀ` through `gemm`, split over the threads along the long reduction.
//!
//! A 2-D convolution is the 3-D one with depth 1.
//!
//! Figures per path: see the `gemm` module. Training (`cargo bench -p gousm-benches --bench
//! train -- edge quick`, 512x256, 2026-12-16 16:06 UTC, Xeon with load average 9-10, one run
//! each): step 6248 ms with `GOUSM_F32_PATH=im2col` (what a CPU without AVX-512 ran before the
//! AVX2 kernel), 3978 ms with `avx2`, 3838 ms with `avx512`; backward 4316 / 2558 / 2077 ms.
//! A profile of the avx2 run puts the convolution kernels at under 2 % of the step; most of it
//! is candle's elementwise ops and its thread pool waiting (spinning) on the loaded machine.

use super::ConvShape;
use super::float::{Float, FloatOp3, Op3, as_f32, as_f32_mut, op_input, to_vec};
use super::gemm::{self, F32Path, NR, Threading};
use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Activation fused after the bias.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Act {
    #[default]
    None,
    Relu,
    /// Leaky ReLU with this negative slope (> 0).
    Leaky(f32),
}

impl Act {
    /// The activation as `v.max(slope * v)`, a form without a branch that loops vectorise:
    /// 1 for none, 0 for ReLU, the slope of a leaky ReLU (slopes in (0, 1), which
    /// `GousmConfig::validate` checks; above 1 the form would be wrong).
    pub(crate) fn lower_slope(self) -> f32 {
        match self {
            Act::None => 1.0,
            Act::Relu => 0.0,
            Act::Leaky(s) => {
                debug_assert!((0.0..=1.0).contains(&s), "leaky slope {s} outside [0, 1]");
                s
            }
        }
    }
    #[inline]
    fn apply<T: Float>(self, v: T) -> T {
        match self {
            Act::None => v,
            Act::Relu => {
                if v > T::ZERO {
                    v
                } else {
                    T::ZERO
                }
            }
            Act::Leaky(s) => {
                if v > T::ZERO {
                    v
                } else {
                    v * T::of(s as f64)
                }
            }
        }
    }
    /// Derivative, from the activation's output.
    #[inline]
    fn grad_from_out<T: Float>(self, y: T) -> T {
        match self {
            Act::None => T::ONE,
            Act::Relu => {
                if y > T::ZERO {
                    T::ONE
                } else {
                    T::ZERO
                }
            }
            Act::Leaky(s) => {
                if y > T::ZERO {
                    T::ONE
                } else {
                    T::of(s as f64)
                }
            }
        }
    }
}

/// Stride, padding and dilation of a 2-D convolution, per axis (y, x).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dCfg {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
}

impl Default for Conv2dCfg {
    fn default() -> Self {
        Self {
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
        }
    }
}

impl Conv2dCfg {
    /// Square kernel of size `k`, "same" padding for stride 1 at this dilation.
    pub fn same(k: usize, stride: usize, dilation: usize) -> Self {
        let p = dilation * (k - 1) / 2;
        Self {
            stride: (stride, stride),
            padding: (p, p),
            dilation: (dilation, dilation),
        }
    }
}

/// Stride, padding and dilation of a 3-D convolution, per axis (d, y, x).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv3dCfg {
    pub stride: [usize; 3],
    pub padding: [usize; 3],
    pub dilation: [usize; 3],
}

impl Default for Conv3dCfg {
    fn default() -> Self {
        Self {
            stride: [1; 3],
            padding: [0; 3],
            dilation: [1; 3],
        }
    }
}

impl Conv3dCfg {
    /// Cubic kernel of size `k`, stride 1, "same" padding.
    pub fn same(k: usize) -> Self {
        Self {
            stride: [1; 3],
            padding: [(k - 1) / 2; 3],
            dilation: [1; 3],
        }
    }
}

/// The f32 op's check of a geometry: positive kernel, stride and dilation, and an input no
/// smaller than the kernel's span (empty batches and channels give empty outputs).
fn check(g: &ConvShape) -> Result<()> {
    for i in 0..3 {
        let span = g.dilation[i] * (g.kernel[i] - 1) + 1;
        if g.kernel[i] == 0 || g.stride[i] == 0 || g.dilation[i] == 0 {
            candle_core::bail!("conv: zero kernel, stride or dilation in {g:?}");
        }
        if g.input[i] + 2 * g.pad[i] < span {
            candle_core::bail!(
                "conv: input {:?} smaller than the kernel span in {g:?}",
                g.input
            );
        }
    }
    Ok(())
}

/// im2col of one batch item: `cols[k][n]`, k = (c, t0, t1, t2), n = (z, y, x) of the output.
/// `cols` has `k() * n_out()` (+ any slack) values.
pub(crate) fn im2col<T: Float>(x: &[T], g: &ConvShape, cols: &mut [T]) {
    let [od, oh, ow] = g.output();
    let n = od * oh * ow;
    let [id, ih, iw] = g.input;
    let taps = g.taps();
    cols[..g.k() * n]
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(row, out)| {
            let c = row / taps;
            let t = row % taps;
            let [t0, t1, t2] = g.tap(t);
            let xc = &x[c * id * ih * iw..(c + 1) * id * ih * iw];
            for z in 0..od {
                let iz = (z * g.stride[0] + t0 * g.dilation[0]) as isize - g.pad[0] as isize;
                for y in 0..oh {
                    let o = &mut out[(z * oh + y) * ow..(z * oh + y + 1) * ow];
                    let iy = (y * g.stride[1] + t1 * g.dilation[1]) as isize - g.pad[1] as isize;
                    if iz < 0 || iz >= id as isize || iy < 0 || iy >= ih as isize {
                        o.fill(T::ZERO);
                        continue;
                    }
                    let rowp = &xc[(iz as usize * ih + iy as usize) * iw..][..iw];
                    let x0 = (t2 * g.dilation[2]) as isize - g.pad[2] as isize;
                    gather_row(o, rowp, x0, g.stride[2] as isize);
                }
            }
        });
}

/// `o[k] = src[x0 + k s]` (`s >= 1`), 0 where that column is outside `src`: one output row of
/// [`im2col`] and of the phase-split input of [`implicit_input`].
#[inline(always)]
fn gather_row<T: Float>(o: &mut [T], src: &[T], x0: isize, s: isize) {
    let (n, iw) = (o.len(), src.len());
    // Output columns whose input column is inside the row: [lo, hi).
    let lo = if x0 >= 0 {
        0
    } else {
        ((-x0 + s - 1) / s) as usize
    }
    .min(n);
    let hi = if x0 >= iw as isize {
        0
    } else {
        ((iw as isize - 1 - x0) / s + 1) as usize
    }
    .clamp(lo, n);
    o[..lo].fill(T::ZERO);
    o[hi..].fill(T::ZERO);
    if hi > lo {
        let first = (x0 + lo as isize * s) as usize;
        if s == 1 {
            o[lo..hi].copy_from_slice(&src[first..first + hi - lo]);
        } else {
            let su = s as usize;
            for (k, v) in o[lo..hi].iter_mut().enumerate() {
                *v = src[first + k * su];
            }
        }
    }
}

/// Adjoint of [`im2col`]: `dx[c][..] = sum over taps of the shifted rows of dcols`.
pub(crate) fn col2im<T: Float>(dcols: &[T], g: &ConvShape, dx: &mut [T]) {
    let [od, oh, ow] = g.output();
    let n = od * oh * ow;
    let [id, ih, iw] = g.input;
    let taps = g.taps();
    dx[..g.cin * id * ih * iw]
        .par_chunks_mut(id * ih * iw)
        .enumerate()
        .for_each(|(c, xc)| {
            xc.fill(T::ZERO);
            for t in 0..taps {
                let [t0, t1, t2] = g.tap(t);
                let src = &dcols[(c * taps + t) * n..(c * taps + t + 1) * n];
                for z in 0..od {
                    let iz = (z * g.stride[0] + t0 * g.dilation[0]) as isize - g.pad[0] as isize;
                    if iz < 0 || iz >= id as isize {
                        continue;
                    }
                    for y in 0..oh {
                        let iy =
                            (y * g.stride[1] + t1 * g.dilation[1]) as isize - g.pad[1] as isize;
                        if iy < 0 || iy >= ih as isize {
                            continue;
                        }
                        let s = &src[(z * oh + y) * ow..(z * oh + y + 1) * ow];
                        let rowp = &mut xc[(iz as usize * ih + iy as usize) * iw..][..iw];
                        let x0 = (t2 * g.dilation[2]) as isize - g.pad[2] as isize;
                        for (xo, v) in s.iter().enumerate() {
                            let ix = x0 + (xo * g.stride[2]) as isize;
                            if ix >= 0 && ix < iw as isize {
                                rowp[ix as usize] += *v;
                            }
                        }
                    }
                }
            }
        });
}

/// Bias + activation, in place over `(co, n)` rows.
fn epilogue<T: Float>(out: &mut [T], n: usize, bias: &[T], act: Act) {
    out.par_chunks_mut(n.max(1))
        .enumerate()
        .for_each(|(i, row)| {
            let b = bias[i % bias.len()];
            for v in row.iter_mut() {
                *v = act.apply(*v + b);
            }
        });
}

/// Forward of one batch item through im2col + gemm (any dtype).
fn forward_generic<T: Float>(x: &[T], w: &[T], g: &ConvShape, out: &mut [T], cols: &mut Vec<T>) {
    let n = g.n_out();
    let kd = g.k();
    cols.resize(kd * n, T::ZERO);
    im2col(x, g, cols);
    gemm::matmul(
        g.cout,
        n,
        kd,
        w,
        kd,
        1,
        cols,
        n,
        1,
        out,
        false,
        Threading::Pool,
    );
}

/// The implicit im2col of one batch item: the micro-kernel reads `buf[off[k] + n]` for flat
/// column `n < npad`; `map` says where the flat columns land in the output.
struct Implicit {
    off: Vec<usize>,
    npad: usize,
    map: gemm::OutMap,
}

/// Forward of one batch item on the micro-kernel of `path`. Returns false if it has none.
#[allow(clippy::too_many_arguments)]
fn forward_fast(
    path: F32Path,
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    act: Act,
    g: &ConvShape,
    out: &mut [f32],
    buf: &mut Vec<f32>,
) -> bool {
    if !path.has_kernel() || !path.is_available() || bias.len() != g.cout {
        return false;
    }
    let im = implicit_input(x, g, buf);
    gemm::offset_conv_f32(
        path,
        w,
        g.cout,
        g.k(),
        buf,
        &im.off,
        im.npad,
        bias,
        act,
        im.map,
        out,
    )
}

/// Weight gradient of one batch item on the micro-kernel of `path` (`dw` (co x k()) is
/// overwritten): the output gradient `gy` (co x n_out) is spread onto the forward's flat
/// columns (zeros where the forward discards) and reduced against the same padded input and
/// offsets. Returns false if the path has none.
fn dw_fast(
    path: F32Path,
    x: &[f32],
    gy: &[f32],
    g: &ConvShape,
    dw: &mut [f32],
    buf: &mut Vec<f32>,
    gflat: &mut Vec<f32>,
) -> bool {
    if !path.has_kernel() || !path.is_available() {
        return false;
    }
    let im = implicit_input(x, g, buf);
    let (npad, m) = (im.npad, im.map);
    gflat.clear();
    gflat.resize(g.cout * npad, 0.0);
    let n = g.n_out();
    gflat
        .par_chunks_mut(npad)
        .zip(gy.par_chunks(n))
        .for_each(|(dst, src)| {
            for zy in 0..n / m.ow {
                let (z, y) = (zy / m.oh, zy % m.oh);
                let d = (z * m.ph + y) * m.pw;
                dst[d..d + m.ow].copy_from_slice(&src[zy * m.ow..(zy + 1) * m.ow]);
            }
        });
    gemm::offset_dw_f32(path, gflat, g.cout, npad, buf, &im.off, dw)
}

/// Copies one batch item's input into `buf` in the implicit-im2col layout (below) and returns
/// the offsets and the output map.
fn implicit_input(x: &[f32], g: &ConvShape, buf: &mut Vec<f32>) -> Implicit {
    let [od, oh, ow] = g.output();
    let kd = g.k();
    let taps = g.taps();
    // Implicit im2col for any stride: the zero-padded input is split into stride phases per axis
    // (space-to-depth), `buf[c][phase z][phase y][phase x][Z][Y][X] = padded[c][Z*sz+pz][Y*sy+py][X*sx+px]`,
    // so that every tap reads a contiguous run: tap offset q = t * dil on an axis lands in phase
    // q % s at shift q / s. For stride 1 this is just the padded input. Output flat column
    // n = (z * PLy + y) * PLx + x; columns with y >= oh or x >= ow are computed and discarded.
    let s = g.stride;
    let lp: [usize; 3] = std::array::from_fn(|i| g.input[i] + 2 * g.pad[i]);
    let pl: [usize; 3] = std::array::from_fn(|i| lp[i].div_ceil(s[i]));
    let phases = s[0] * s[1] * s[2];
    let pvol = pl[0] * pl[1] * pl[2];
    let cstride = phases * pvol;
    let mut off = Vec::with_capacity(kd);
    for c in 0..g.cin {
        for t in 0..taps {
            let tt = g.tap(t);
            let q: [usize; 3] = std::array::from_fn(|i| tt[i] * g.dilation[i]);
            let phase = ((q[0] % s[0]) * s[1] + q[1] % s[1]) * s[2] + q[2] % s[2];
            let shift = ((q[0] / s[0]) * pl[1] + q[1] / s[1]) * pl[2] + q[2] / s[2];
            off.push(c * cstride + phase * pvol + shift);
        }
    }
    let nflat = ((od - 1) * pl[1] + (oh - 1)) * pl[2] + ow;
    let npad = nflat.div_ceil(NR) * NR;
    let max_off = off.iter().copied().max().unwrap_or(0);
    let total = g.cin * cstride;
    let len = total.max(max_off + npad);
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    buf[total..len].fill(0.0);
    let [id, ih, iw] = g.input;
    let row_len = pl[2];
    // One task per (c, phase, Z) slab of PLy x PLx values.
    buf[..total]
        .par_chunks_mut(pl[1] * pl[2])
        .enumerate()
        .for_each(|(slab_i, slab)| {
            let zz = slab_i % pl[0];
            let phase = (slab_i / pl[0]) % phases;
            let c = slab_i / (pl[0] * phases);
            let (pz, py, px) = (phase / (s[1] * s[2]), (phase / s[2]) % s[1], phase % s[2]);
            let iz = (zz * s[0] + pz) as isize - g.pad[0] as isize;
            if iz < 0 || iz >= id as isize {
                slab.fill(0.0);
                return;
            }
            let plane = &x[(c * id + iz as usize) * ih * iw..][..ih * iw];
            for (yy, row) in slab.chunks_mut(row_len).enumerate() {
                let iy = (yy * s[1] + py) as isize - g.pad[1] as isize;
                if iy < 0 || iy >= ih as isize {
                    row.fill(0.0);
                    continue;
                }
                let src = &plane[iy as usize * iw..][..iw];
                // X with 0 <= X*sx + px - pad < iw.
                gather_row(row, src, px as isize - g.pad[2] as isize, s[2] as isize);
            }
        });
    let map = gemm::OutMap {
        plane: od * oh * ow,
        pw: pl[2],
        ph: pl[1],
        ow,
        oh,
        nflat,
    };
    Implicit { off, npad, map }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The backward's output gradient on the forward's flat columns.
    static SCRATCH_G: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn forward<T: Float>(
    path: F32Path,
    x: &[T],
    w: &[T],
    bias: &[T],
    g: &ConvShape,
    act: Act,
) -> Vec<T> {
    let n = g.n_out();
    let nin = g.cin * g.n_in();
    let mut out = vec![T::ZERO; g.batch * g.cout * n];
    let mut cols: Vec<T> = Vec::new();
    // Scratch of the fast path, kept per thread between calls (no page faults per layer).
    let mut fbuf = SCRATCH.with(|c| std::mem::take(&mut *c.borrow_mut()));
    let mut all_fast = true;
    for b in 0..g.batch {
        let xb = &x[b * nin..(b + 1) * nin];
        let ob = &mut out[b * g.cout * n..(b + 1) * g.cout * n];
        let done = match (as_f32(xb), as_f32(w), as_f32_mut(ob)) {
            (Some(xf), Some(wf), Some(of)) => forward_fast(
                path,
                xf,
                wf,
                as_f32(bias).unwrap_or(&[]),
                act,
                g,
                of,
                &mut fbuf,
            ),
            _ => false,
        };
        if !done {
            all_fast = false;
            forward_generic(xb, w, g, ob, &mut cols);
        }
    }
    SCRATCH.with(|c| *c.borrow_mut() = fbuf);
    if !all_fast {
        // The fast path applies bias and activation itself. Which path runs depends only on the
        // CPU, the dtype and the bias length, so a batch never mixes the two.
        epilogue(&mut out, n, bias, act);
    }
    out
}

/// Sum of a row with 8 partial sums (the additions of one long chain wait on each other).
fn row_sum<T: Float>(row: &[T]) -> T {
    let mut acc = [T::ZERO; 8];
    let mut it = row.chunks_exact(8);
    for c in &mut it {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += *v;
        }
    }
    let mut s = T::ZERO;
    for v in it.remainder() {
        s += *v;
    }
    acc.into_iter().fold(s, |a, v| a + v)
}

/// The custom op: (x, w, bias) -> act(conv(x, w) + bias).
struct ConvOp {
    g: ConvShape,
    act: Act,
    /// The f32 engine (f64 always takes im2col + `gemm`).
    path: F32Path,
    /// Output shape: rank 4 for 2-D, rank 5 for 3-D.
    out_shape: Vec<usize>,
}

impl ConvOp {
    /// The forward pass on the op's three inputs (x, w, bias) in `T`.
    fn fwd_t<T: Float>(&self, [x, w, b]: [(&CpuStorage, &Layout); 3]) -> Result<CpuStorage> {
        let x = op_input::<T>(x.0, x.1, "conv")?;
        let w = op_input::<T>(w.0, w.1, "conv")?;
        let b = op_input::<T>(b.0, b.1, "conv")?;
        Ok(T::storage(forward(self.path, x, w, b, &self.g, self.act)))
    }

    /// `dw (co x kd) = g (co x n) · colsᵀ (n x kd)` of one batch item through im2col and `gemm`:
    /// a long reduction over n, split over the threads by ranges of n (gemm parallelises over
    /// the tiny co x kd output only).
    fn dw_im2col<T: Float>(&self, x: &[T], gb: &[T], cols: &mut Vec<T>, dw: &mut [T]) {
        let g = &self.g;
        let (n, kd) = (g.n_out(), g.k());
        cols.resize(kd * n, T::ZERO);
        im2col(x, g, cols);
        let parts = gemm::threads().min(n.div_ceil(4096)).max(1);
        let step = n.div_ceil(parts);
        let partial: Vec<Vec<T>> = (0..parts)
            .into_par_iter()
            .map(|p| {
                let (lo, hi) = (p * step, ((p + 1) * step).min(n));
                let mut d = vec![T::ZERO; g.cout * kd];
                if hi > lo {
                    gemm::matmul(
                        g.cout,
                        kd,
                        hi - lo,
                        &gb[lo..],
                        n,
                        1,
                        &cols[lo..],
                        1,
                        n,
                        &mut d,
                        false,
                        Threading::Caller,
                    );
                }
                d
            })
            .collect();
        dw.fill(T::ZERO);
        for d in partial {
            for (a, v) in dw.iter_mut().zip(d) {
                *a += v;
            }
        }
    }

    /// The input gradient as a forward convolution, for f32 on a micro-kernel path with stride 1
    /// and padding at most the kernel span on every axis: the output gradient (co channels) is
    /// convolved with the weights flipped on every axis and transposed (c output channels),
    /// padded by `dil * (k - 1) - pad`. Returns that geometry (one batch item).
    fn dx_as_conv(&self) -> Option<ConvShape> {
        let g = &self.g;
        let ok = self.path.has_kernel()
            && self.path.is_available()
            && (0..3).all(|i| g.stride[i] == 1 && g.pad[i] <= g.dilation[i] * (g.kernel[i] - 1));
        if !ok {
            return None;
        }
        let g2 = ConvShape {
            batch: 1,
            cin: g.cout,
            cout: g.cin,
            input: g.output(),
            kernel: g.kernel,
            stride: [1; 3],
            pad: std::array::from_fn(|i| g.dilation[i] * (g.kernel[i] - 1) - g.pad[i]),
            dilation: g.dilation,
        };
        debug_assert_eq!(g2.output(), g.input);
        Some(g2)
    }

    fn bwd_t<T: Float>(
        &self,
        x: &Tensor,
        w: &Tensor,
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<[Tensor; 3]> {
        let g = &self.g;
        let n = g.n_out();
        let kd = g.k();
        let nin = g.cin * g.n_in();
        let xv = to_vec::<T>(x)?;
        let wv = to_vec::<T>(w)?;
        let yv = to_vec::<T>(y)?;
        let mut gv = to_vec::<T>(gy)?;
        if self.act != Act::None {
            let act = self.act;
            gv.par_iter_mut()
                .zip(yv.par_iter())
                .for_each(|(gi, yi)| *gi *= act.grad_from_out(*yi));
        }
        let mut db = vec![T::ZERO; g.cout];
        let sums: Vec<T> = gv.par_chunks(n.max(1)).map(row_sum).collect();
        for (i, v) in sums.into_iter().enumerate() {
            db[i % g.cout] += v;
        }
        let mut dw = vec![T::ZERO; g.cout * kd];
        let mut dx = vec![T::ZERO; g.batch * nin];
        let mut cols = Vec::new();
        // The input gradient as a forward convolution (see the module doc), when it applies.
        let dx_conv = match as_f32(&wv) {
            Some(wf) => self.dx_as_conv().map(|g2| {
                let taps = g.taps();
                let mut wflip = vec![0f32; wf.len()];
                for o in 0..g.cout {
                    for c in 0..g.cin {
                        for t in 0..taps {
                            wflip[(c * g.cout + o) * taps + t] =
                                wf[(o * g.cin + c) * taps + taps - 1 - t];
                        }
                    }
                }
                (g2, wflip)
            }),
            None => None,
        };
        let mut dcols = Vec::new();
        // Scratch kept per thread between calls (no page faults per layer).
        let mut fbuf = SCRATCH.with(|c| std::mem::take(&mut *c.borrow_mut()));
        let mut gflat = SCRATCH_G.with(|c| std::mem::take(&mut *c.borrow_mut()));
        let mut dwb = vec![T::ZERO; g.cout * kd];
        for b in 0..g.batch {
            let gb = &gv[b * g.cout * n..(b + 1) * g.cout * n];
            let xb = &xv[b * nin..(b + 1) * nin];
            let dw_done = match (as_f32(xb), as_f32(gb), as_f32_mut(&mut dwb)) {
                (Some(xf), Some(gf), Some(df)) => {
                    dw_fast(self.path, xf, gf, g, df, &mut fbuf, &mut gflat)
                }
                _ => false,
            };
            if !dw_done {
                self.dw_im2col(xb, gb, &mut cols, &mut dwb);
            }
            for (a, v) in dw.iter_mut().zip(&dwb) {
                *a += *v;
            }
            let dxb = &mut dx[b * nin..(b + 1) * nin];
            if let Some((g2, wflip)) = &dx_conv {
                let done = match (as_f32(gb), as_f32_mut(dxb)) {
                    (Some(gf), Some(df)) => {
                        let zero = vec![0f32; g.cin];
                        forward_fast(self.path, gf, wflip, &zero, Act::None, g2, df, &mut fbuf)
                    }
                    _ => false,
                };
                if done {
                    continue;
                }
            }
            dcols.resize(kd * n, T::ZERO);
            // dcols (kd x n) = Wᵀ (kd x co) · g (co x n): the micro-kernel when it can run.
            let fast = match (as_f32(&wv), as_f32(gb), as_f32_mut(&mut dcols)) {
                (Some(wf), Some(gf), Some(df)) if self.path.has_kernel() => {
                    let mut wt = vec![0f32; kd * g.cout];
                    for o in 0..g.cout {
                        for k in 0..kd {
                            wt[k * g.cout + o] = wf[o * kd + k];
                        }
                    }
                    let npad = n.div_ceil(NR) * NR;
                    let mut gpad = vec![0f32; g.cout * n + NR];
                    gpad[..g.cout * n].copy_from_slice(gf);
                    let off: Vec<usize> = (0..g.cout).map(|o| o * n).collect();
                    gemm::offset_conv_f32(
                        self.path,
                        &wt,
                        kd,
                        g.cout,
                        &gpad,
                        &off,
                        npad,
                        &vec![0.0; kd],
                        Act::None,
                        gemm::OutMap::matrix(n),
                        df,
                    )
                }
                _ => false,
            };
            if !fast {
                gemm::matmul(
                    kd,
                    n,
                    g.cout,
                    &wv,
                    1,
                    kd,
                    gb,
                    n,
                    1,
                    &mut dcols,
                    false,
                    Threading::Pool,
                );
            }
            col2im(&dcols, g, dxb);
        }
        SCRATCH.with(|c| *c.borrow_mut() = fbuf);
        SCRATCH_G.with(|c| *c.borrow_mut() = gflat);
        let dev = x.device();
        Ok([
            Tensor::from_vec(dx, x.shape(), dev)?,
            Tensor::from_vec(dw, w.shape(), dev)?,
            Tensor::from_vec(db, g.cout, dev)?,
        ])
    }
}

impl FloatOp3 for ConvOp {
    const NAME: &'static str = "gousm-conv";
    const SHORT: &'static str = "conv";

    fn out_shape(&self, _x: &Layout) -> Shape {
        Shape::from(self.out_shape.clone())
    }

    fn forward<T: Float>(&self, inputs: [(&CpuStorage, &Layout); 3]) -> Result<CpuStorage> {
        self.fwd_t::<T>(inputs)
    }

    fn backward<T: Float>(
        &self,
        [x, w, _b]: [&Tensor; 3],
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<[Tensor; 3]> {
        self.bwd_t::<T>(x, w, y, gy)
    }
}

fn bias_or_zeros(bias: Option<&Tensor>, co: usize, like: &Tensor) -> Result<Tensor> {
    match bias {
        Some(b) => {
            if b.dims() != [co] {
                candle_core::bail!("conv: bias shape {:?}, expected [{co}]", b.dims());
            }
            b.contiguous()
        }
        None => Tensor::zeros(co, like.dtype(), like.device()),
    }
}

/// A convolution's configuration as the 3-D one it is (a 2-D convolution is a 3-D one of depth
/// 1), and its tensors' dimensions in that form.
pub(crate) trait ConvCfg: Copy {
    /// What the shape errors call the convolution.
    const NAME: &'static str;
    fn into_3d(self) -> Conv3dCfg;
    /// `t`'s dimensions, depth 1 inserted before the last two for a 2-D convolution.
    fn dims5(t: &Tensor) -> Result<[usize; 5]>;
}

impl ConvCfg for Conv2dCfg {
    const NAME: &'static str = "conv2d";
    fn into_3d(self) -> Conv3dCfg {
        Conv3dCfg {
            stride: [1, self.stride.0, self.stride.1],
            padding: [0, self.padding.0, self.padding.1],
            dilation: [1, self.dilation.0, self.dilation.1],
        }
    }
    fn dims5(t: &Tensor) -> Result<[usize; 5]> {
        let (a, b, h, w) = t.dims4()?;
        Ok([a, b, 1, h, w])
    }
}

impl ConvCfg for Conv3dCfg {
    const NAME: &'static str = "conv3d";
    fn into_3d(self) -> Conv3dCfg {
        self
    }
    fn dims5(t: &Tensor) -> Result<[usize; 5]> {
        let (a, b, d, h, w) = t.dims5()?;
        Ok([a, b, d, h, w])
    }
}

/// [`conv2d_act`] or [`conv3d_act`] on a given f32 path (tests run every path the CPU has). The
/// output has the input's rank: (B, Co, OH, OW) for 2-D, (B, Co, OD, OH, OW) for 3-D.
pub(crate) fn conv_act_on<C: ConvCfg>(
    path: F32Path,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    cfg: C,
    act: Act,
) -> Result<Tensor> {
    let [b, c, d, h, wd] = C::dims5(x)?;
    let [co, ci, k0, k1, k2] = C::dims5(w)?;
    if ci != c {
        candle_core::bail!("{}: input has {c} channels, weight expects {ci}", C::NAME);
    }
    let cfg = cfg.into_3d();
    let g = ConvShape {
        batch: b,
        cin: c,
        cout: co,
        input: [d, h, wd],
        kernel: [k0, k1, k2],
        stride: cfg.stride,
        pad: cfg.padding,
        dilation: cfg.dilation,
    };
    check(&g)?;
    let spatial = x.rank() - 2;
    let mut out_shape = vec![g.batch, g.cout];
    out_shape.extend_from_slice(&g.output()[3 - spatial..]);
    let bias = bias_or_zeros(bias, g.cout, x)?;
    let op = ConvOp {
        g,
        act,
        path,
        out_shape,
    };
    x.contiguous()?.apply_op3(&w.contiguous()?, &bias, Op3(op))
}

/// The public entry points of one convolution dimension, on the selected path: `$act` with
/// an activation and `$plain` without. The dimension is in the config type `$cfg`.
macro_rules! conv_entry_points {
    ($(#[$act_doc:meta])* $act:ident, $(#[$plain_doc:meta])* $plain:ident, $cfg:ty) => {
        $(#[$act_doc])*
        pub fn $act(
            x: &Tensor,
            w: &Tensor,
            bias: Option<&Tensor>,
            cfg: $cfg,
            act: Act,
        ) -> Result<Tensor> {
            conv_act_on(F32Path::selected(), x, w, bias, cfg, act)
        }

        $(#[$plain_doc])*
        pub fn $plain(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, cfg: $cfg) -> Result<Tensor> {
            $act(x, w, bias, cfg, Act::None)
        }
    };
}

conv_entry_points!(
    /// `act(conv2d(x, w) + bias)`; x (B, C, H, W), w (Co, C, kh, kw), bias (Co).
    conv2d_act,
    /// `conv2d(x, w) + bias`.
    conv2d,
    Conv2dCfg
);
conv_entry_points!(
    /// `act(conv3d(x, w) + bias)`; x (B, C, D, H, W), w (Co, C, kd, kh, kw), bias (Co).
    conv3d_act,
    /// `conv3d(x, w) + bias`.
    conv3d,
    Conv3dCfg
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor};
    use candle_core::{DType, Device};

    /// Direct loops over the definition (reference).
    /// The direct 3-D convolution of f64 tensors (a 2-D one is `d = kd = 1`), the reference.
    fn naive3d(x: &Tensor, w: &Tensor, bias: &Tensor, g: &ConvShape) -> Vec<f64> {
        let x = to_vec::<f64>(x).unwrap();
        let w = to_vec::<f64>(w).unwrap();
        let bias = to_vec::<f64>(bias).unwrap();
        let [od, oh, ow] = g.output();
        let [id, ih, iw] = g.input;
        let mut out = vec![0.0; g.batch * g.cout * od * oh * ow];
        for b in 0..g.batch {
            for o in 0..g.cout {
                for z in 0..od {
                    for y in 0..oh {
                        for xx in 0..ow {
                            let mut s = bias[o];
                            for c in 0..g.cin {
                                for a in 0..g.kernel[0] {
                                    for p in 0..g.kernel[1] {
                                        for q in 0..g.kernel[2] {
                                            let iz = (z * g.stride[0] + a * g.dilation[0]) as isize
                                                - g.pad[0] as isize;
                                            let iy = (y * g.stride[1] + p * g.dilation[1]) as isize
                                                - g.pad[1] as isize;
                                            let ix = (xx * g.stride[2] + q * g.dilation[2])
                                                as isize
                                                - g.pad[2] as isize;
                                            if iz < 0
                                                || iy < 0
                                                || ix < 0
                                                || iz >= id as isize
                                                || iy >= ih as isize
                                                || ix >= iw as isize
                                            {
                                                continue;
                                            }
                                            let xi = (((b * g.cin + c) * id + iz as usize) * ih
                                                + iy as usize)
                                                * iw
                                                + ix as usize;
                                            let wi = (((o * g.cin + c) * g.kernel[0] + a)
                                                * g.kernel[1]
                                                + p)
                                                * g.kernel[2]
                                                + q;
                                            s += x[xi] * w[wi];
                                        }
                                    }
                                }
                            }
                            out[(((b * g.cout + o) * od + z) * oh + y) * ow + xx] = s;
                        }
                    }
                }
            }
        }
        out
    }

    fn cases2d() -> Vec<(usize, usize, usize, usize, usize, usize, Conv2dCfg)> {
        // (b, c, co, h, w, k, cfg)
        vec![
            (1, 3, 4, 7, 9, 3, Conv2dCfg::same(3, 1, 1)),
            (2, 2, 3, 8, 9, 5, Conv2dCfg::same(5, 2, 1)),
            (1, 4, 2, 11, 10, 3, Conv2dCfg::same(3, 1, 2)),
            (
                1,
                2,
                9,
                13,
                12,
                3,
                Conv2dCfg {
                    stride: (2, 1),
                    padding: (0, 2),
                    dilation: (1, 3),
                },
            ),
            (1, 5, 17, 6, 37, 3, Conv2dCfg::same(3, 1, 1)),
        ]
    }

    /// Every f32 path this CPU has (the others printed as skipped).
    fn f32_paths() -> Vec<F32Path> {
        let p = F32Path::available_noting_skips();
        assert!(p.contains(&F32Path::Portable) && p.contains(&F32Path::Im2col));
        p
    }

    #[test]
    fn conv2d_matches_naive_and_candle_f32_and_f64() {
        let dev = Device::Cpu;
        let paths = f32_paths();
        for (i, (b, c, co, h, w, k, cfg)) in cases2d().into_iter().enumerate() {
            let x = rand_tensor(&[b, c, h, w], 10 + i as u64, DType::F64);
            let wt = rand_tensor(&[co, c, k, k], 20 + i as u64, DType::F64);
            let bias = rand_tensor(&[co], 30 + i as u64, DType::F64);
            let g = ConvShape {
                batch: b,
                cin: c,
                cout: co,
                input: [1, h, w],
                kernel: [1, k, k],
                stride: [1, cfg.stride.0, cfg.stride.1],
                pad: [0, cfg.padding.0, cfg.padding.1],
                dilation: [1, cfg.dilation.0, cfg.dilation.1],
            };
            let want = naive3d(&x, &wt, &bias, &g);
            let got64 = conv2d(&x, &wt, Some(&bias), cfg).unwrap();
            assert_close(
                &to_vec::<f64>(&got64).unwrap(),
                &want,
                1e-10,
                "conv2d f64 vs naive",
            );
            let (x32, w32, b32) = (
                x.to_dtype(DType::F32).unwrap(),
                wt.to_dtype(DType::F32).unwrap(),
                bias.to_dtype(DType::F32).unwrap(),
            );
            for &path in &paths {
                for act in [Act::None, Act::Leaky(0.1)] {
                    let got32 = conv_act_on(path, &x32, &w32, Some(&b32), cfg, act).unwrap();
                    let got32 = f32_values(&got32);
                    let want_act: Vec<f64> = want.iter().map(|v| act.apply(*v)).collect();
                    let what = format!("conv2d f32 {} case {i} {act:?} vs naive", path.name());
                    assert_close(&got32, &want_act, 1e-4, &what);
                    // candle's own conv2d where it applies (same stride/padding/dilation on both axes).
                    if act == Act::None
                        && cfg.stride.0 == cfg.stride.1
                        && cfg.padding.0 == cfg.padding.1
                        && cfg.dilation.0 == cfg.dilation.1
                    {
                        let c_ref = x32
                            .conv2d(&w32, cfg.padding.0, cfg.stride.0, cfg.dilation.0, 1)
                            .unwrap()
                            .broadcast_add(&b32.reshape((1, co, 1, 1)).unwrap())
                            .unwrap();
                        let c_ref = f32_values(&c_ref);
                        let what = format!("conv2d f32 {} case {i} vs candle", path.name());
                        assert_close(&got32, &c_ref, 1e-4, &what);
                    }
                }
            }
            let _ = &dev;
        }
    }

    #[test]
    fn conv3d_matches_naive() {
        let cases = [
            (1, 2, 3, [4, 5, 6], 3, Conv3dCfg::same(3)),
            (
                2,
                3,
                2,
                [3, 6, 7],
                3,
                Conv3dCfg {
                    stride: [2, 1, 2],
                    padding: [1, 0, 1],
                    dilation: [1, 2, 1],
                },
            ),
            (1, 4, 1, [6, 5, 35], 3, Conv3dCfg::same(3)),
            (1, 8, 8, [5, 6, 40], 3, Conv3dCfg::same(3)),
            (
                1,
                5,
                17,
                [5, 6, 23],
                3,
                Conv3dCfg {
                    stride: [1, 2, 1],
                    padding: [2, 1, 3],
                    dilation: [2, 1, 3],
                },
            ),
        ];
        for (i, (b, c, co, dims, k, cfg)) in cases.into_iter().enumerate() {
            let x = rand_tensor(
                &[b, c, dims[0], dims[1], dims[2]],
                40 + i as u64,
                DType::F64,
            );
            let wt = rand_tensor(&[co, c, k, k, k], 50 + i as u64, DType::F64);
            let bias = rand_tensor(&[co], 60 + i as u64, DType::F64);
            let g = ConvShape {
                batch: b,
                cin: c,
                cout: co,
                input: dims,
                kernel: [k; 3],
                stride: cfg.stride,
                pad: cfg.padding,
                dilation: cfg.dilation,
            };
            let want = naive3d(&x, &wt, &bias, &g);
            let got = conv3d(&x, &wt, Some(&bias), cfg).unwrap();
            assert_close(&to_vec::<f64>(&got).unwrap(), &want, 1e-10, "conv3d f64");
            for &path in &f32_paths() {
                let got32 = conv_act_on(
                    path,
                    &x.to_dtype(DType::F32).unwrap(),
                    &wt.to_dtype(DType::F32).unwrap(),
                    Some(&bias.to_dtype(DType::F32).unwrap()),
                    cfg,
                    Act::None,
                )
                .unwrap();
                let got32 = f32_values(&got32);
                let what = format!("conv3d f32 {} case {i}", path.name());
                assert_close(&got32, &want, 1e-4, &what);
            }
        }
    }

    #[test]
    fn conv_gradients_match_finite_differences() {
        for (i, (b, c, co, h, w, k, cfg)) in cases2d().into_iter().take(4).enumerate() {
            for act in [Act::None, Act::Leaky(0.2)] {
                let x = rand_tensor(&[b, c, h, w], 70 + i as u64, DType::F64);
                let wt = rand_tensor(&[co, c, k, k], 80 + i as u64, DType::F64);
                let bias = rand_tensor(&[co], 90 + i as u64, DType::F64);
                fd_check(
                    &[x, wt, bias],
                    |t| conv2d_act(&t[0], &t[1], Some(&t[2]), cfg, act),
                    1e-6,
                    "conv2d",
                );
            }
        }
        let cfg = Conv3dCfg {
            stride: [1, 2, 1],
            padding: [1, 1, 0],
            dilation: [2, 1, 1],
        };
        let x = rand_tensor(&[2, 2, 5, 4, 5], 100, DType::F64);
        let wt = rand_tensor(&[3, 2, 3, 3, 2], 101, DType::F64);
        let bias = rand_tensor(&[3], 102, DType::F64);
        fd_check(
            &[x, wt, bias],
            |t| conv3d_act(&t[0], &t[1], Some(&t[2]), cfg, Act::Relu),
            1e-6,
            "conv3d",
        );
    }

    /// The values of an f32 tensor, as f64 (exact) to compare with the f64 references.
    fn f32_values(t: &Tensor) -> Vec<f64> {
        to_vec::<f32>(t)
            .unwrap()
            .iter()
            .map(|v| *v as f64)
            .collect()
    }

    /// `(dx, dw)` of `sum(conv(x, w) * r)` in `dt` on `path`, as f64.
    fn grads_on(
        path: F32Path,
        dt: DType,
        x: &Tensor,
        wt: &Tensor,
        r: &Tensor,
        conv: &dyn Fn(F32Path, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> (Vec<f64>, Vec<f64>) {
        let xv = candle_core::Var::from_tensor(&x.to_dtype(dt).unwrap()).unwrap();
        let wv = candle_core::Var::from_tensor(&wt.to_dtype(dt).unwrap()).unwrap();
        let y = conv(path, xv.as_tensor(), wv.as_tensor()).unwrap();
        let mut rr = r.clone();
        for (d, &len) in y.dims().iter().enumerate().skip(2) {
            rr = rr.narrow(d, 0, len).unwrap();
        }
        let rr = rr.to_dtype(dt).unwrap();
        let gr = y.mul(&rr).unwrap().sum_all().unwrap().backward().unwrap();
        let f = |t: &Tensor| -> Vec<f64> {
            gr.get(t)
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        (f(xv.as_tensor()), f(wv.as_tensor()))
    }

    /// The gradients of `sum(r * conv(x, w))` on each f32 path against im2col in f64 (case `i`,
    /// its path after `prefix` in the messages).
    fn f32_grads_match_f64<C: ConvCfg>(
        paths: &[F32Path],
        [x, wt, r]: [&Tensor; 3],
        cfg: C,
        act: Act,
        (prefix, i): (&str, usize),
    ) {
        let conv = |p: F32Path, x: &Tensor, w: &Tensor| conv_act_on(p, x, w, None, cfg, act);
        let (dx64, dw64) = grads_on(F32Path::Im2col, DType::F64, x, wt, r, &conv);
        for &path in paths {
            let (dx32, dw32) = grads_on(path, DType::F32, x, wt, r, &conv);
            let what = format!("{prefix}{} case {i}", path.name());
            assert_close(&dx32, &dx64, 1e-4, &format!("dx f32 vs f64, {what}"));
            assert_close(&dw32, &dw64, 1e-4, &format!("dw f32 vs f64, {what}"));
        }
    }

    #[test]
    fn f32_backward_matches_f64_backward_on_every_path() {
        // f64 always takes im2col + gemm; f32 takes the micro-kernel of each path for dx (as a
        // forward convolution at stride 1 and padding within the span, else through dcols).
        let mut cases = cases2d();
        cases.push((
            1,
            3,
            5,
            9,
            10,
            3,
            Conv2dCfg {
                stride: (1, 1),
                padding: (3, 1),
                dilation: (1, 1),
            },
        ));
        cases.push((2, 7, 13, 10, 21, 3, Conv2dCfg::same(3, 1, 2)));
        let paths = f32_paths();
        for (i, (b, c, co, h, w, k, cfg)) in cases.into_iter().enumerate() {
            let x = rand_tensor(&[b, c, h, w], 200 + i as u64, DType::F64);
            let wt = rand_tensor(&[co, c, k, k], 210 + i as u64, DType::F64);
            let r = rand_tensor(&[b, co, h + 8, w + 8], 220, DType::F64);
            f32_grads_match_f64(&paths, [&x, &wt, &r], cfg, Act::Leaky(0.1), ("", i));
        }
        let cases3 = [
            (1, 5, 6, [5, 6, 19], [3, 3, 3], Conv3dCfg::same(3)),
            (
                2,
                3,
                4,
                [4, 7, 9],
                [3, 2, 3],
                Conv3dCfg {
                    stride: [1; 3],
                    padding: [2, 0, 1],
                    dilation: [1, 2, 2],
                },
            ),
            (
                1,
                4,
                3,
                [5, 6, 8],
                [3, 3, 3],
                Conv3dCfg {
                    stride: [2, 1, 1],
                    padding: [1, 1, 1],
                    dilation: [1; 3],
                },
            ),
        ];
        for (i, (b, c, co, d, k, cfg)) in cases3.into_iter().enumerate() {
            let x = rand_tensor(&[b, c, d[0], d[1], d[2]], 300 + i as u64, DType::F64);
            let wt = rand_tensor(&[co, c, k[0], k[1], k[2]], 310 + i as u64, DType::F64);
            let r = rand_tensor(&[b, co, d[0] + 4, d[1] + 4, d[2] + 4], 320, DType::F64);
            f32_grads_match_f64(&paths, [&x, &wt, &r], cfg, Act::Relu, ("3-D ", i));
        }
    }

    #[test]
    fn conv2d_odd_stride2_backward_works() {
        // candle's own conv2d backward fails for 8x9 at stride 2; ours must not.
        let x = rand_tensor(&[1, 2, 8, 9], 1, DType::F32);
        let w = rand_tensor(&[3, 2, 5, 5], 2, DType::F32);
        let v = candle_core::Var::from_tensor(&x).unwrap();
        let y = conv2d(v.as_tensor(), &w, None, Conv2dCfg::same(5, 2, 1)).unwrap();
        assert_eq!(y.dims(), &[1, 3, 4, 5]);
        let gr = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(gr.get(v.as_tensor()).unwrap().dims(), &[1, 2, 8, 9]);
    }
}
