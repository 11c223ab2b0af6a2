//! Convex upsampling of a refinement stage (not in the paper; the upsampling of RAFT, Teed and
//! Deng 2020, with a gate that starts it at the paper's bilinear one).
//!
//! The paper's refinement adds a residual to the bilinearly upsampled disparity. At a depth
//! edge the bilinear value blends the two surfaces over a whole coarse cell, and a residual of a
//! few pixels cannot undo a blend of tens. Here a stage's last convolution also gives, at every
//! fine pixel, a gate `g` and 9 logits over the 3x3 coarse neighbours of its coarse cell; the
//! output is
//!
//! `relu(up + res + g * (sum_k softmax(logits)_k * coarse_k - up))`
//!
//! (`g` and the logits are [`CONVEX_SCALE`] times the conv's outputs)
//! so a pixel can take the value of the neighbour on its own side of the edge. With `g = 0`
//! (the zero-initialised channels of weights grown from a bilinear stage) it is the paper's
//! `relu(up + res)` exactly. Measured first as an oracle on held-out synthetic scenes: giving
//! each pixel the best of its 3x3 coarse neighbours at 1/8 took D1-all from 22.6 % (bilinear) to
//! 10.8 %, and D1 beside depth edges from 54 to 19 % (`cargo run --release -p gousm-train
//! --example upsample_oracle -- CONFIG WEIGHTS`; `model/weights/README.md`).
//!
//! # Inference pass
//! [`convex_refine_infer`] runs a row at a time in blocks of 64 pixels, each coarse row
//! expanded to the fine grid once per block, so that its loops vectorise (on the f32
//! convolutions' SIMD path, [`F32Path`]); per pixel it computes what the pixel-by-pixel formula
//! does, in the same order (the tests compare bit for bit on every path). Most of the gain over
//! the first, pixel-by-pixel pass is [`exp_neg`]'s exponent taken from the float's bits: its
//! float-to-int conversion had compiled to scalar code inside the vector loop.
//!
//! The int8 network gives the pass its conv's output channels-last
//! ([`convex_refine_infer_channels_last`], 12 values a pixel, transposed here a block at a
//! time): the int8 conv then stores a pixel's channels as one vector instead of scattering
//! them to 11 planes, which costs more than the transposition here.
//!
//! Measured with `RAYON_NUM_THREADS=1 cargo bench -p gousm-benches --bench ops -- convex`,
//! 2026-12-25 09:52 UTC, 2-core AMD EPYC (Zen 5), idle, medians, pixel-by-pixel pass / this pass
//! on AVX-512 / on AVX2 (`GOUSM_F32_PATH=avx2`), channels-first, then channels-last:
//!
//! | fine size | pixel by pixel | AVX-512 | AVX2 | AVX-512, channels last | AVX2, channels last |
//! |---|---|---|---|---|---|
//! | 312x96 | 1.86 ms | 0.32 | 0.35 | 0.43 | 0.45 |
//! | 624x192 | 8.71 | 1.15 | 1.37 | 1.86 | 1.80 |
//! | 1248x384 | 30.7 | 5.6 | 7.5 | 8.4 | 10.1 |
//!
//! The whole int8 forward at 1248x384 of a network with convex upsampling in its first two
//! refinement stages against the same without (`wide-convex6` against `wide-win7`; `cargo bench
//! -p gousm-benches --bench quant -- forward vs`, 200 alternated pairs, 2 threads, the same
//! machine): per-pair median ratio 1.081-1.093 in three runs (1.101-1.112 with the conv's output
//! channels-first), 1.104-1.113 in three runs with the AVX2 paths forced
//! (`GOUSM_QUANT_PATH=avx2-rows GOUSM_F32_PATH=avx2`).

use candle_core::{Result, Tensor};

use super::F32Path;
use super::float::{exp_neg, op_input};

/// Channels of a convex stage's last convolution: the residual, the gate, 9 neighbour logits.
pub const CONVEX_CHANNELS: usize = 11;

/// The gate and the logits are this many times the conv's outputs: an optimiser's steps, about
/// the learning rate each for RMSprop, then move them as fast as a weight of their scale would
/// move. Grown from zero at the fine-tuning rate (1e-4), unscaled gates had reached only 0.2 %
/// of their weights' scale after 500 steps, and the stage was still the bilinear one.
pub const CONVEX_SCALE: f64 = 16.0;

/// `x` (B, C, H, W) with its border replicated one pixel on every side.
fn pad1_replicate(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let x = Tensor::cat(&[&x.narrow(3, 0, 1)?, x, &x.narrow(3, w - 1, 1)?], 3)?;
    Tensor::cat(&[&x.narrow(2, 0, 1)?, &x, &x.narrow(2, h - 1, 1)?], 2)
}

/// Nearest-neighbour upsampling by 2 of (B, C, H, W) (differentiable: a broadcast).
fn nearest2x(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h, 1, w, 1))?
        .broadcast_as((b, c, h, 2, w, 2))?
        .reshape((b, c, 2 * h, 2 * w))
}

/// The 3x3 coarse neighbours of every fine pixel's coarse cell, (B, 9, 2H, 2W), row-major
/// (dy, dx) in (-1..=1)^2, the border replicated.
pub fn coarse_neighbours(coarse: &Tensor) -> Result<Tensor> {
    let (_, _, hc, wc) = coarse.dims4()?;
    let p = pad1_replicate(coarse)?;
    let mut nb = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            nb.push(nearest2x(&p.narrow(2, dy, hc)?.narrow(3, dx, wc)?)?);
        }
    }
    Tensor::cat(&nb, 1)
}

/// The module doc's output from `up` (B, 1, H, W), the bilinear upsampling of `coarse`
/// (B, 1, H/2, W/2), and `out` (B, [`CONVEX_CHANNELS`], H, W): residual, gate, logits.
pub fn convex_refine(up: &Tensor, coarse: &Tensor, out: &Tensor) -> Result<Tensor> {
    check_shapes(up, coarse, out)?;
    let nb = coarse_neighbours(coarse)?;
    let res = out.narrow(1, 0, 1)?;
    let gate = (out.narrow(1, 1, 1)? * CONVEX_SCALE)?;
    let p = candle_nn::ops::softmax(&(out.narrow(1, 2, 9)? * CONVEX_SCALE)?, 1)?;
    let pick = (p * nb)?.sum_keepdim(1)?;
    let y = ((up + res)? + (gate * (pick - up)?)?)?;
    y.relu()
}

/// The shapes [`convex_refine`] needs: `up` (B, 1, H, W), `coarse` (B, 1, H/2, W/2), `out`
/// (B, [`CONVEX_CHANNELS`], H, W). Returns (B, H, W, H/2, W/2).
fn check_shapes(
    up: &Tensor,
    coarse: &Tensor,
    out: &Tensor,
) -> Result<(usize, usize, usize, usize, usize)> {
    let (b, c, h, w) = up.dims4()?;
    let (bc, cc, hc, wc) = coarse.dims4()?;
    let (bo, co, ho, wo) = out.dims4()?;
    if c != 1 || cc != 1 || bc != b || bo != b || (2 * hc, 2 * wc) != (h, w) || (ho, wo) != (h, w) {
        candle_core::bail!(
            "convex refine: up {:?}, coarse {:?}, out {:?}",
            up.dims(),
            coarse.dims(),
            out.dims()
        );
    }
    if co != CONVEX_CHANNELS {
        candle_core::bail!("convex refine: {co} channels, expected {CONVEX_CHANNELS}");
    }
    Ok((b, h, w, hc, wc))
}

/// [`convex_refine`] for inference (f32, no gradient), in one pass over the fine pixels on
/// rayon's pool, on the SIMD path of the f32 convolutions ([`F32Path::selected`]): no
/// (B, 9, H, W) tensors, and the inputs read where they are (a custom op). Equal to
/// [`convex_refine`] to rounding (the softmax by [`exp_neg`]).
pub fn convex_refine_infer(up: &Tensor, coarse: &Tensor, out: &Tensor) -> Result<Tensor> {
    convex_refine_infer_on(F32Path::selected(), up, coarse, out)
}

/// [`convex_refine_infer`] with the conv's output channels-last, `out` (B, H, W, ld) with
/// `ld >= `[`CONVEX_CHANNELS`] (the first ones used): the layout an int8 conv writes without
/// scattering a pixel's channels (`crate::quant::OutKind::F32Cl`). The same values.
pub fn convex_refine_infer_channels_last(
    up: &Tensor,
    coarse: &Tensor,
    out: &Tensor,
) -> Result<Tensor> {
    convex_refine_infer_cl_on(F32Path::selected(), up, coarse, out)
}

/// [`convex_refine_infer`] on a given path (one the CPU can run; another falls back to the
/// portable loops).
fn convex_refine_infer_on(
    path: F32Path,
    up: &Tensor,
    coarse: &Tensor,
    out: &Tensor,
) -> Result<Tensor> {
    let dims = check_shapes(up, coarse, out)?;
    run_convex_infer(path, dims, Channels::First, up, coarse, out)
}

/// [`convex_refine_infer_channels_last`] on a given path.
fn convex_refine_infer_cl_on(
    path: F32Path,
    up: &Tensor,
    coarse: &Tensor,
    out: &Tensor,
) -> Result<Tensor> {
    let ld = out.dims4()?.3;
    if ld < CONVEX_CHANNELS {
        candle_core::bail!("convex refine: {ld} channels last, expected {CONVEX_CHANNELS}+");
    }
    // The channels-first pass's shape check, on a view of the used channels.
    let view = out.narrow(3, 0, CONVEX_CHANNELS)?.permute((0, 3, 1, 2))?;
    let dims = check_shapes(up, coarse, &view)?;
    run_convex_infer(path, dims, Channels::Last { ld }, up, coarse, out)
}

fn run_convex_infer(
    path: F32Path,
    (b, h, w, hc, wc): (usize, usize, usize, usize, usize),
    channels: Channels,
    up: &Tensor,
    coarse: &Tensor,
    out: &Tensor,
) -> Result<Tensor> {
    let f32c = |t: &Tensor| t.to_dtype(candle_core::DType::F32)?.contiguous();
    let path = if path.is_available() {
        path
    } else {
        F32Path::Portable
    };
    f32c(up)?.apply_op3_no_bwd(
        &f32c(coarse)?,
        &f32c(out)?,
        &ConvexInfer {
            b,
            h,
            w,
            hc,
            wc,
            path,
            channels,
        },
    )
}

/// The layout of the conv's output that the inference pass reads.
#[derive(Clone, Copy)]
enum Channels {
    /// (B, [`CONVEX_CHANNELS`], H, W).
    First,
    /// (B, H, W, ld).
    Last { ld: usize },
}

/// The op of [`convex_refine_infer`] over checked shapes.
struct ConvexInfer {
    b: usize,
    h: usize,
    w: usize,
    hc: usize,
    wc: usize,
    path: F32Path,
    channels: Channels,
}

/// One fine row of the conv's output, as [`convex_row`] reads it.
#[derive(Clone, Copy)]
enum ChannelRows<'a> {
    /// Each channel's row.
    First(&'a [&'a [f32]; CONVEX_CHANNELS]),
    /// The row's pixels, `ld` values each.
    Last { row: &'a [f32], ld: usize },
}

impl candle_core::CustomOp3 for ConvexInfer {
    fn name(&self) -> &'static str {
        "gousm-convex-refine"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        const OP: &str = "convex refine";
        let (u, c, o) = (
            op_input::<f32>(s1, l1, OP)?,
            op_input::<f32>(s2, l2, OP)?,
            op_input::<f32>(s3, l3, OP)?,
        );
        let Self {
            b,
            h,
            w,
            hc,
            wc,
            path,
            channels,
        } = *self;
        let hw = h * w;
        let mut y = vec![0f32; b * hw];
        y.par_chunks_mut(w).enumerate().for_each(|(row, dst)| {
            let (bi, yy) = (row / h, row % h);
            let cy = yy / 2;
            let crow = |r: usize| &c[(bi * hc + r) * wc..][..wc];
            let coarse = [
                crow(cy.saturating_sub(1)),
                crow(cy),
                crow((cy + 1).min(hc - 1)),
            ];
            let up = &u[row * w..][..w];
            match channels {
                Channels::First => {
                    let rows: [&[f32]; CONVEX_CHANNELS] = std::array::from_fn(|k| {
                        &o[(bi * CONVEX_CHANNELS + k) * hw + yy * w..][..w]
                    });
                    convex_row_on(path, dst, up, ChannelRows::First(&rows), &coarse);
                }
                Channels::Last { ld } => {
                    let row = &o[row * w * ld..][..w * ld];
                    convex_row_on(path, dst, up, ChannelRows::Last { row, ld }, &coarse);
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(y), (b, 1, h, w).into()))
    }
}

/// [`convex_row`] compiled for `path`'s instruction set (the crate's baseline is SSE2).
fn convex_row_on(
    path: F32Path,
    dst: &mut [f32],
    up: &[f32],
    chans: ChannelRows,
    coarse: &[&[f32]; 3],
) {
    #[cfg(target_arch = "x86_64")]
    match path {
        // SAFETY: the op runs a path only where `is_available` says the CPU has it.
        F32Path::Avx512 => return unsafe { convex_row_avx512(dst, up, chans, coarse) },
        F32Path::Avx2 => return unsafe { convex_row_avx2(dst, up, chans, coarse) },
        F32Path::Im2col | F32Path::Portable => {}
    }
    let _ = path;
    convex_row(dst, up, chans, coarse)
}

/// # Safety
/// On a CPU with AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn convex_row_avx2(dst: &mut [f32], up: &[f32], chans: ChannelRows, coarse: &[&[f32]; 3]) {
    convex_row(dst, up, chans, coarse)
}

/// # Safety
/// On a CPU with AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn convex_row_avx512(dst: &mut [f32], up: &[f32], chans: ChannelRows, coarse: &[&[f32]; 3]) {
    convex_row(dst, up, chans, coarse)
}

/// Fine pixels per block of [`convex_row`]: its per-pixel arrays stay in L1, its inner loops
/// are long enough to vectorise.
const BLOCK: usize = 64;

/// One fine row of the module doc's output: `dst[x]` from the bilinear `up[x]`, the conv's
/// [`CONVEX_CHANNELS`] channels `chans` (residual, gate, 9 logits; channels-last ones are
/// transposed a block at a time) and the coarse rows above, at and below the row's coarse row
/// (`coarse`, replicated at the border). Per pixel the arithmetic is the brute-force formula's,
/// in its order (the tests compare bit for bit); written as loops over blocks of pixels so
/// that they vectorise, with each coarse row expanded to the fine grid once per block: the
/// neighbour `dx` of fine pixel `x` is the expanded row's entry at `x + 2 dx`.
#[inline(always)]
fn convex_row(dst: &mut [f32], up: &[f32], chans: ChannelRows, coarse: &[&[f32]; 3]) {
    let scale = CONVEX_SCALE as f32;
    let wc = coarse[0].len();
    for x0 in (0..dst.len()).step_by(BLOCK) {
        let n = BLOCK.min(dst.len() - x0);
        // ext[r][j]: coarse row r at fine position x0 + j - 2 (x0 is even).
        let mut ext = [[0f32; BLOCK + 4]; 3];
        for (e, row) in ext.iter_mut().zip(coarse) {
            for (j, v) in e[..n + 4].iter_mut().enumerate() {
                *v = row[((x0 + j) / 2).saturating_sub(1).min(wc - 1)];
            }
        }
        // The block's channels copied into one stack array (transposed when channels-last):
        // the loops below then read fixed-size arrays of their own, which the compiler
        // vectorises without the alias checks between the output and slices of unknown origin
        // that had sent them to scalar code.
        let mut ch = [[0f32; BLOCK]; CONVEX_CHANNELS];
        match chans {
            ChannelRows::First(rows) => {
                for (c, row) in ch.iter_mut().zip(rows) {
                    c[..n].copy_from_slice(&row[x0..x0 + n]);
                }
            }
            ChannelRows::Last { row, ld } => {
                let px = &row[x0 * ld..(x0 + n) * ld];
                for (k, c) in ch.iter_mut().enumerate() {
                    for (c, &v) in c.iter_mut().zip(px[k..].iter().step_by(ld)) {
                        *c = v;
                    }
                }
            }
        }
        let logit = |k: usize| &ch[2 + k][..n];
        let mut m = [f32::NEG_INFINITY; BLOCK];
        for k in 0..9 {
            for (m, &l) in m[..n].iter_mut().zip(logit(k)) {
                *m = m.max(l);
            }
        }
        let (mut num, mut den) = ([0f32; BLOCK], [0f32; BLOCK]);
        for (r, e) in ext.iter().enumerate() {
            for dx in 0..3 {
                let nb = &e[2 * dx..2 * dx + n];
                let l = logit(r * 3 + dx);
                for i in 0..n {
                    let p = exp_neg(scale * (m[i] - l[i]));
                    num[i] += p * nb[i];
                    den[i] += p;
                }
            }
        }
        let (res, gate) = (&ch[0][..n], &ch[1][..n]);
        let (u, d) = (&up[x0..x0 + n], &mut dst[x0..x0 + n]);
        for i in 0..n {
            let v = u[i] + res[i] + scale * gate[i] * (num[i] / den[i] - u[i]);
            d[i] = v.max(0.0);
        }
    }
}

/// Index of the neighbour `(dy, dx)` in (-1..=1)^2 in [`coarse_neighbours`]' channel order.
pub fn neighbour_index(dy: isize, dx: isize) -> usize {
    ((dy + 1) * 3 + (dx + 1)) as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{fd_check, rand_tensor};
    use candle_core::{DType, Device};

    fn vals(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn neighbours_are_the_coarse_cells_around() {
        // coarse 2x3 with values 10 * y + x.
        let c = Tensor::from_vec(
            vec![0.0f64, 1.0, 2.0, 10.0, 11.0, 12.0],
            (1, 1, 2, 3),
            &Device::Cpu,
        )
        .unwrap();
        let nb = coarse_neighbours(&c).unwrap();
        assert_eq!(nb.dims(), &[1, 9, 4, 6]);
        let v = vals(&nb);
        let at = |k: usize, y: usize, x: usize| v[(k * 4 + y) * 6 + x];
        // Fine pixel (3, 2) lies in coarse cell (1, 1).
        assert_eq!(at(neighbour_index(0, 0), 3, 2), 11.0);
        assert_eq!(at(neighbour_index(-1, -1), 3, 2), 0.0);
        assert_eq!(at(neighbour_index(-1, 1), 3, 2), 2.0);
        // Beyond the border the edge cell repeats: (1, 1) + (1, 1) -> (1, 2).
        assert_eq!(at(neighbour_index(1, 1), 3, 2), 12.0);
        // Fine pixel (0, 5) lies in coarse cell (0, 2); its left neighbour is (0, 1).
        assert_eq!(at(neighbour_index(0, -1), 0, 5), 1.0);
    }

    #[test]
    fn zero_gate_is_the_bilinear_stage_and_a_sharp_logit_picks_a_neighbour() {
        let dev = Device::Cpu;
        let coarse = (rand_tensor(&[1, 1, 3, 4], 1, DType::F64) * 20.0)
            .unwrap()
            .abs()
            .unwrap();
        let up = crate::ops::resize_bilinear(&coarse, 6, 8).unwrap();
        let res = (rand_tensor(&[1, 1, 6, 8], 2, DType::F64) * 0.5).unwrap();
        let mut out = vec![
            res.clone(),
            Tensor::zeros((1, 1, 6, 8), DType::F64, &dev).unwrap(),
        ];
        out.push(rand_tensor(&[1, 9, 6, 8], 3, DType::F64));
        let o = Tensor::cat(&out, 1).unwrap();
        let got = vals(&convex_refine(&up, &coarse, &o).unwrap());
        let want = vals(&(&up + &res).unwrap().relu().unwrap());
        assert_eq!(got, want);
        // Gate 1 (its output 1 / CONVEX_SCALE), no residual, logit 50 on the (0, +1) neighbour: the right-hand coarse cell.
        let mut logits = vec![0.0f64; 9 * 48];
        let k = neighbour_index(0, 1);
        for i in 0..48 {
            logits[k * 48 + i] = 50.0;
        }
        let o = Tensor::cat(
            &[
                Tensor::zeros((1, 1, 6, 8), DType::F64, &dev).unwrap(),
                Tensor::full(1.0 / CONVEX_SCALE, (1, 1, 6, 8), &dev).unwrap(),
                Tensor::from_vec(logits, (1, 9, 6, 8), &dev).unwrap(),
            ],
            1,
        )
        .unwrap();
        let got = vals(&convex_refine(&up, &coarse, &o).unwrap());
        let c = vals(&coarse);
        for y in 0..6 {
            for x in 0..8 {
                let (cy, cx) = (y / 2, (x / 2 + 1).min(3));
                assert!((got[y * 8 + x] - c[cy * 4 + cx]).abs() < 1e-9, "({y}, {x})");
            }
        }
    }

    /// The inference pass's formula pixel by pixel, as first written: the reference of the
    /// blocked, vectorised rows.
    fn brute_force_infer(up: &[f32], coarse: &[f32], out: &[f32], dims: [usize; 5]) -> Vec<f32> {
        let [b, h, w, hc, wc] = dims;
        let (hw, scale) = (h * w, CONVEX_SCALE as f32);
        let mut y = vec![0f32; b * hw];
        for bi in 0..b {
            let ch =
                |k: usize, yy: usize, x: usize| out[(bi * CONVEX_CHANNELS + k) * hw + yy * w + x];
            for yy in 0..h {
                let cy = yy / 2;
                let rows = [cy.saturating_sub(1), cy, (cy + 1).min(hc - 1)];
                for x in 0..w {
                    let cx = x / 2;
                    let cols = [cx.saturating_sub(1), cx, (cx + 1).min(wc - 1)];
                    let mut m = f32::NEG_INFINITY;
                    for k in 0..9 {
                        m = m.max(ch(2 + k, yy, x));
                    }
                    let (mut num, mut den) = (0f32, 0f32);
                    for (i, &ry) in rows.iter().enumerate() {
                        for (j, &rx) in cols.iter().enumerate() {
                            let e = exp_neg(scale * (m - ch(2 + i * 3 + j, yy, x)));
                            num += e * coarse[(bi * hc + ry) * wc + rx];
                            den += e;
                        }
                    }
                    let u = up[(bi * h + yy) * w + x];
                    let v = u + ch(0, yy, x) + scale * ch(1, yy, x) * (num / den - u);
                    y[(bi * h + yy) * w + x] = v.max(0.0);
                }
            }
        }
        y
    }

    fn f32s(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn inference_pass_equals_brute_force_on_every_path_and_the_differentiable_pass_to_rounding() {
        // Widths below, at and across the 64-pixel blocks, odd coarse sizes, a batch of two.
        for (b, hc, wc, seed) in [
            (1, 3, 4, 1),
            (2, 5, 2, 7),
            (1, 1, 1, 3),
            (1, 4, 32, 9),
            (2, 3, 45, 11),
        ] {
            let coarse = rand_tensor(&[b, 1, hc, wc], seed, DType::F32)
                .affine(30.0, 30.0)
                .unwrap();
            let up = crate::ops::resize_bilinear(&coarse, 2 * hc, 2 * wc).unwrap();
            let out = (rand_tensor(&[b, CONVEX_CHANNELS, 2 * hc, 2 * wc], seed + 1, DType::F32)
                * 4.0)
                .unwrap();
            let want = brute_force_infer(
                &f32s(&up),
                &f32s(&coarse),
                &f32s(&out),
                [b, 2 * hc, 2 * wc, hc, wc],
            );
            // Channels last with 11 values a pixel, and padded to 12 (an int8 conv's layout).
            let last = out.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
            let pad = Tensor::full(7f32, (b, 2 * hc, 2 * wc, 1), &Device::Cpu).unwrap();
            let padded = Tensor::cat(&[&last, &pad], 3).unwrap();
            for path in F32Path::available_noting_skips() {
                let got = f32s(&convex_refine_infer_on(path, &up, &coarse, &out).unwrap());
                assert_eq!(got, want, "{} {b}x{hc}x{wc}", path.name());
                for cl in [&last, &padded] {
                    let got = f32s(&convex_refine_infer_cl_on(path, &up, &coarse, cl).unwrap());
                    assert_eq!(got, want, "{} {b}x{hc}x{wc} channels last", path.name());
                }
            }
            let a = vals(&convex_refine(&up, &coarse, &out).unwrap());
            assert_eq!(a.len(), want.len());
            for (i, (x, &y)) in a.iter().zip(&want).enumerate() {
                let y = y as f64;
                assert!(
                    (x - y).abs() < 1e-3 * (1.0 + x.abs()),
                    "{b}x{hc}x{wc} px {i}: {x} vs {y}"
                );
            }
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let coarse = rand_tensor(&[1, 1, 2, 3], 4, DType::F64)
            .affine(10.0, 20.0)
            .unwrap();
        let up = rand_tensor(&[1, 1, 4, 6], 5, DType::F64)
            .affine(10.0, 20.0)
            .unwrap();
        let out = rand_tensor(&[1, CONVEX_CHANNELS, 4, 6], 6, DType::F64);
        fd_check(
            &[up, coarse, out],
            |t| convex_refine(&t[0], &t[1], &t[2]),
            1e-6,
            "convex refine",
        );
    }

    #[test]
    fn shapes_are_checked() {
        let dev = Device::Cpu;
        let up = Tensor::zeros((1, 1, 6, 8), DType::F32, &dev).unwrap();
        let coarse = Tensor::zeros((1, 1, 3, 4), DType::F32, &dev).unwrap();
        let bad = Tensor::zeros((1, 1, 2, 4), DType::F32, &dev).unwrap();
        let out = Tensor::zeros((1, CONVEX_CHANNELS, 6, 8), DType::F32, &dev).unwrap();
        let short = Tensor::zeros((1, 2, 6, 8), DType::F32, &dev).unwrap();
        assert!(convex_refine(&up, &coarse, &out).is_ok());
        assert!(convex_refine(&up, &bad, &out).is_err());
        assert!(convex_refine(&up, &coarse, &short).is_err());
        assert!(convex_refine_infer(&up, &bad, &out).is_err());
        assert!(convex_refine_infer(&up, &coarse, &short).is_err());
        let last = Tensor::zeros((1, 6, 8, 12), DType::F32, &dev).unwrap();
        let narrow = Tensor::zeros((1, 6, 8, 10), DType::F32, &dev).unwrap();
        let tall = Tensor::zeros((1, 8, 8, 12), DType::F32, &dev).unwrap();
        assert!(convex_refine_infer_channels_last(&up, &coarse, &last).is_ok());
        assert!(convex_refine_infer_channels_last(&up, &coarse, &narrow).is_err());
        assert!(convex_refine_infer_channels_last(&up, &coarse, &tall).is_err());
        assert!(convex_refine_infer_channels_last(&up, &bad, &last).is_err());
    }
}
