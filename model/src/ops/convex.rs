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

use candle_core::{Result, Tensor};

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
/// rayon's pool: no (B, 9, H, W) tensors, and the inputs read where they are (a custom op).
/// Equal to [`convex_refine`] to rounding (the softmax by [`exp_neg`]).
pub fn convex_refine_infer(up: &Tensor, coarse: &Tensor, out: &Tensor) -> Result<Tensor> {
    let (b, h, w, hc, wc) = check_shapes(up, coarse, out)?;
    let f32c = |t: &Tensor| t.to_dtype(candle_core::DType::F32)?.contiguous();
    f32c(up)?.apply_op3_no_bwd(
        &f32c(coarse)?,
        &f32c(out)?,
        &ConvexInfer { b, h, w, hc, wc },
    )
}

/// The op of [`convex_refine_infer`] over checked shapes.
struct ConvexInfer {
    b: usize,
    h: usize,
    w: usize,
    hc: usize,
    wc: usize,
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
        let Self { b, h, w, hc, wc } = *self;
        let hw = h * w;
        let scale = CONVEX_SCALE as f32;
        let mut y = vec![0f32; b * hw];
        y.par_chunks_mut(w).enumerate().for_each(|(row, dst)| {
            let (bi, yy) = (row / h, row % h);
            let cy = yy / 2;
            let cm = &c[bi * hc * wc..(bi + 1) * hc * wc];
            let om = &o[bi * CONVEX_CHANNELS * hw..(bi + 1) * CONVEX_CHANNELS * hw];
            let ch = |k: usize, x: usize| om[k * hw + yy * w + x];
            let rows = [cy.saturating_sub(1), cy, (cy + 1).min(hc - 1)];
            for (x, d) in dst.iter_mut().enumerate() {
                let cx = x / 2;
                let cols = [cx.saturating_sub(1), cx, (cx + 1).min(wc - 1)];
                let mut m = f32::NEG_INFINITY;
                for k in 0..9 {
                    m = m.max(ch(2 + k, x));
                }
                let (mut num, mut den) = (0f32, 0f32);
                for (i, &ry) in rows.iter().enumerate() {
                    for (j, &rx) in cols.iter().enumerate() {
                        let e = exp_neg(scale * (m - ch(2 + i * 3 + j, x)));
                        num += e * cm[ry * wc + rx];
                        den += e;
                    }
                }
                let up = u[row * w + x];
                let v = up + ch(0, x) + scale * ch(1, x) * (num / den - up);
                *d = v.max(0.0);
            }
        });
        Ok((candle_core::CpuStorage::F32(y), (b, 1, h, w).into()))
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

    #[test]
    fn inference_pass_equals_the_differentiable_one() {
        for (b, hc, wc, seed) in [(1, 3, 4, 1), (2, 5, 2, 7), (1, 1, 1, 3)] {
            let coarse = rand_tensor(&[b, 1, hc, wc], seed, DType::F32)
                .affine(30.0, 30.0)
                .unwrap();
            let up = crate::ops::resize_bilinear(&coarse, 2 * hc, 2 * wc).unwrap();
            let out = (rand_tensor(&[b, CONVEX_CHANNELS, 2 * hc, 2 * wc], seed + 1, DType::F32)
                * 4.0)
                .unwrap();
            let a = vals(&convex_refine(&up, &coarse, &out).unwrap());
            let f = vals(&convex_refine_infer(&up, &coarse, &out).unwrap());
            assert_eq!(a.len(), f.len());
            for (i, (x, y)) in a.iter().zip(&f).enumerate() {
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
    }
}
