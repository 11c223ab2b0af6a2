//! The int8 kernels as candle custom ops, so a quantised model stays a graph of candle tensors.
//!
//! Quantised activations travel as U8 tensors in channels-last layout, `(B, H, W, Cp)` for 2-D and
//! `(B, D, H, W, Cp)` for 3-D, `Cp` = channels rounded up to a multiple of 4, with their
//! per-tensor scale and zero point in a [`QAct`] beside the tensor (real = scale * (q - zp)).
//! f32 tensors keep candle's channels-first layout, `(B, C, H, W)` / `(B, C, D, H, W)`.
//!
//! * [`QuantizeOp`]: f32 channels-first -> u8 channels-last.
//! * [`DequantizeOp`]: u8 channels-last -> f32 channels-first.
//! * [`QConv`]: the convolution. Input: a u8 tensor (already quantised with the layer's input
//!   scale) or an f32 tensor (quantised inside the op). Output: requantised u8 (feeding the next
//!   int8 layer) or dequantised f32 (feeding f32 code: cost volume, soft-argmin, residual sums).
//!   The epilogue computes in f32 `post(act(acc * s_in * s_w[n] + bias[n]) + residual)`, the
//!   residual (f32 channels-first, or u8 channels-last with its own scale) being the optional
//!   second operand ([`QConv::forward`]): residual additions are done in f32.
//!
//! These ops have no backward (inference only).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor};

use super::kernel::{self, ConvShape, PackedWeights, Path, SyncPtr, TileSink, round_up4};
use super::norm::normalised;
use crate::ops::{contiguous_range, op_input};

fn err(msg: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(msg.into())
}

/// The activation fused into the conv epilogues (one enum with the f32 ops).
pub use crate::ops::Act;

/// Per-tensor affine u8 quantisation: real = scale * (q - zp).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QParams {
    pub scale: f32,
    pub zp: u8,
}

impl QParams {
    /// Parameters covering `[lo, hi]` (always including 0, so that padding is exact).
    pub fn from_range(lo: f32, hi: f32) -> Self {
        let lo = lo.min(0.0);
        let hi = hi.max(0.0);
        let span = (hi - lo).max(1e-8);
        let scale = span / 255.0;
        let zp = (-lo / scale).round().clamp(0.0, 255.0) as u8;
        Self { scale, zp }
    }

    #[inline(always)]
    pub fn quantize(self, v: f32) -> u8 {
        (v / self.scale + self.zp as f32 + 0.5).clamp(0.0, 255.0) as u8
    }

    #[inline(always)]
    pub fn dequantize(self, q: u8) -> f32 {
        self.scale * (q as i32 - self.zp as i32) as f32
    }
}

/// A quantised activation: U8 channels-last tensor plus its parameters and real channel count.
#[derive(Clone, Debug)]
pub struct QAct {
    pub t: Tensor,
    pub q: QParams,
    pub c: usize,
}

/// Splits a channels-first f32 shape into (batch, channels, spatial dims).
fn cf_dims(dims: &[usize], what: &str) -> candle_core::Result<(usize, usize, Vec<usize>)> {
    match dims.len() {
        4 | 5 => Ok((dims[0], dims[1], dims[2..].to_vec())),
        _ => Err(err(format!(
            "{what}: expected a 4-D or 5-D tensor, got {dims:?}"
        ))),
    }
}

/// f32 channels-first -> u8 channels-last (padding channels set to the zero point).
pub fn quantize_cf_to_cl(x: &[f32], b: usize, c: usize, s: usize, q: QParams) -> Vec<u8> {
    let cp = round_up4(c);
    let mut out = vec![q.zp; b * s * cp];
    let inv = 1.0 / q.scale;
    let zpf = q.zp as f32 + 0.5;
    const BLK: usize = 256;
    for bi in 0..b {
        let mut s0 = 0;
        while s0 < s {
            let s1 = (s0 + BLK).min(s);
            for ci in 0..c {
                let src = &x[(bi * c + ci) * s + s0..(bi * c + ci) * s + s1];
                let dst = &mut out[(bi * s + s0) * cp..];
                for (i, v) in src.iter().enumerate() {
                    dst[i * cp + ci] = (v * inv + zpf).clamp(0.0, 255.0) as u8;
                }
            }
            s0 = s1;
        }
    }
    out
}

/// A u8 channels-last activation's layout, `(B, [D,] H, W, Cp)` holding `c` real channels, and
/// the channels-first shape `(B, C, [D,] H, W)` it dequantises to: read once from the tensor's
/// dims for the dequantising op and for the int8 graph's kept f32 tensors.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelsLast {
    /// Batch items.
    pub b: usize,
    /// Real channels.
    pub c: usize,
    /// Channels stored per position (`c` rounded up to a multiple of 4).
    pub cp: usize,
    /// Positions per batch item.
    pub s: usize,
    /// The channels-first dims.
    pub cf_dims: Vec<usize>,
}

impl ChannelsLast {
    /// The layout of a u8 channels-last tensor of `dims` (batch, spatial dims, stored channels)
    /// with `c` real channels.
    pub fn of(dims: &[usize], c: usize) -> Self {
        let (b, cp) = (dims[0], dims[dims.len() - 1]);
        let spatial = &dims[1..dims.len() - 1];
        let mut cf_dims = vec![b, c];
        cf_dims.extend_from_slice(spatial);
        Self {
            b,
            c,
            cp,
            s: spatial.iter().product(),
            cf_dims,
        }
    }
}

/// u8 channels-last -> f32 channels-first with the real channels of `l`.
pub fn dequantize_cl_to_cf(x: &[u8], l: &ChannelsLast, q: QParams) -> Vec<f32> {
    let mut out = vec![0f32; l.b * l.c * l.s];
    dequantize_cl_to_cf_into(x, l, q, &mut out);
    out
}

/// [`dequantize_cl_to_cf`] into `out` (`b * c * s` values).
pub fn dequantize_cl_to_cf_into(x: &[u8], l: &ChannelsLast, q: QParams, out: &mut [f32]) {
    let (b, c, cp, s) = (l.b, l.c, l.cp, l.s);
    for bi in 0..b {
        for ci in 0..c {
            let dst = &mut out[(bi * c + ci) * s..(bi * c + ci + 1) * s];
            for (si, d) in dst.iter_mut().enumerate() {
                *d = q.dequantize(x[(bi * s + si) * cp + ci]);
            }
        }
    }
}

/// f32 `(B, C, [D,] H, W)` -> u8 `(B, [D,] H, W, Cp)`.
#[derive(Clone, Copy, Debug)]
pub struct QuantizeOp(pub QParams);

impl CustomOp1 for QuantizeOp {
    fn name(&self) -> &'static str {
        "gousm-quantize"
    }
    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_input::<f32>(st, l, "quantize")?;
        let (b, c, sp) = cf_dims(l.dims(), "quantize")?;
        let s: usize = sp.iter().product();
        let out = quantize_cf_to_cl(x, b, c, s, self.0);
        let mut dims = vec![b];
        dims.extend_from_slice(&sp);
        dims.push(round_up4(c));
        Ok((CpuStorage::U8(out), Shape::from(dims)))
    }
}

/// u8 `(B, [D,] H, W, Cp)` -> f32 `(B, C, [D,] H, W)`.
#[derive(Clone, Copy, Debug)]
pub struct DequantizeOp {
    pub q: QParams,
    pub c: usize,
}

impl CustomOp1 for DequantizeOp {
    fn name(&self) -> &'static str {
        "gousm-dequantize"
    }
    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_input::<u8>(st, l, "dequantize")?;
        let dims = l.dims();
        if dims.len() < 4 || dims[dims.len() - 1] < self.c {
            return Err(err(format!(
                "dequantize: bad shape {dims:?} for {} channels",
                self.c
            )));
        }
        let cl = ChannelsLast::of(dims, self.c);
        let out = dequantize_cl_to_cf(x, &cl, self.q);
        Ok((CpuStorage::F32(out), Shape::from(cl.cf_dims)))
    }
}

impl QAct {
    /// Quantises an f32 channels-first tensor.
    pub fn quantize(x: &Tensor, q: QParams) -> candle_core::Result<Self> {
        let c = x.dim(1)?;
        let t = x.contiguous()?.apply_op1_no_bwd(&QuantizeOp(q))?;
        Ok(Self { t, q, c })
    }

    /// Back to f32 channels-first.
    pub fn dequantize(&self) -> candle_core::Result<Tensor> {
        self.t.apply_op1_no_bwd(&DequantizeOp {
            q: self.q,
            c: self.c,
        })
    }
}

/// What a [`QConv`] produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OutKind {
    /// f32 channels-first.
    F32,
    /// f32 channels-last, `(B, [D,] H, W, cl_stride(cout))`: a position's channels side by side
    /// (padded as the u8 layout, `kernel::cl_stride`), one vector store a position where
    /// channels-first scatters them; for a consumer that reads positions, such as the convex
    /// upsampling ([`crate::ops::convex_refine_infer_channels_last`]). Not with batch norm.
    F32Cl,
    /// u8 channels-last with these parameters.
    U8(QParams),
}

/// A quantised 2-D or 3-D convolution (weights packed once).
#[derive(Clone, Debug)]
pub struct QConv {
    pub cin: usize,
    pub cout: usize,
    /// (kd, kh, kw); kd = 1 for a 2-D conv.
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    pub dilation: [usize; 3],
    pub is3d: bool,
    pub w: Arc<PackedWeights>,
    /// Per-channel weight scales.
    pub w_scale: Vec<f32>,
    pub bias: Vec<f32>,
    pub input_q: QParams,
    pub act: Act,
    pub post_act: Act,
    pub out: OutKind,
    pub threads: usize,
    pub path: Path,
    /// A batch norm by the output's own statistics after the convolution
    /// ([`crate::net::NormStats::Batch`]): `act` and `post_act` are then none and the norm's own
    /// activation, residual and post activation follow the normalisation.
    pub norm: Option<Arc<BatchStatsNorm>>,
}

/// A batch norm by the statistics of the batch being run, with what follows it:
/// `post(act(gamma * (y - mean) / sqrt(var + eps) + beta) + residual)` per channel, the mean and
/// the biased variance over the batch and every position (what `candle_nn::BatchNorm` computes
/// in training mode). The statistics need the whole output, so the convolution writes f32 into
/// a scratch kept between calls (a fresh buffer the size of conv1's output costs more in page
/// faults than the arithmetic), and one more pass normalises and quantises.
#[derive(Clone, Debug)]
pub struct BatchStatsNorm {
    pub gamma: Vec<f64>,
    pub beta: Vec<f64>,
    pub eps: f64,
    pub act: Act,
    pub post: Act,
}

/// Symmetric per-output-channel int8 quantisation of f32 weights `[cout][...]`:
/// returns the i8 values and the scales.
pub fn quantize_weights(w: &[f32], cout: usize) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / cout.max(1);
    let mut q = vec![0i8; w.len()];
    let mut scales = vec![0f32; cout];
    for n in 0..cout {
        let row = &w[n * per..(n + 1) * per];
        let amax = row.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if amax > 0.0 { amax / 127.0 } else { 1.0 };
        scales[n] = s;
        for (d, v) in q[n * per..(n + 1) * per].iter_mut().zip(row) {
            *d = (v / s).round().clamp(-127.0, 127.0) as i8;
        }
    }
    (q, scales)
}

/// The int8 weights of one convolution: symmetric per-output-channel values
/// `(cout, cin, [kd,] kh, kw)` with their scales, the f32 bias (BN already folded) and the sizes
/// they are for. From f32 weights ([`Self::from_f32`]) or as loaded from an int8 file.
#[derive(Clone, Debug)]
pub struct QuantizedWeights {
    pub wq: Vec<i8>,
    /// Per-channel weight scales.
    pub scales: Vec<f32>,
    pub bias: Vec<f32>,
    pub cin: usize,
    pub cout: usize,
    /// (kd, kh, kw); kd = 1 for a 2-D conv.
    pub kernel: [usize; 3],
    pub is3d: bool,
}

impl QuantizedWeights {
    /// Quantises f32 weights `(cout, cin, [kd,] kh, kw)` and takes the bias (zeros when absent).
    pub fn from_f32(weight: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Self> {
        let dims = weight.dims().to_vec();
        let (cout, cin, kernel, is3d) = match dims.len() {
            4 => (dims[0], dims[1], [1, dims[2], dims[3]], false),
            5 => (dims[0], dims[1], [dims[2], dims[3], dims[4]], true),
            _ => return Err(err(format!("qconv: weight shape {dims:?}"))),
        };
        let wf: Vec<f32> = weight.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        let (wq, scales) = quantize_weights(&wf, cout);
        let bias = match bias {
            Some(b) => b.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?,
            None => vec![0.0; cout],
        };
        Ok(Self {
            wq,
            scales,
            bias,
            cin,
            cout,
            kernel,
            is3d,
        })
    }
}

impl QConv {
    /// The convolution of `weights` with the same stride, padding and dilation on every spatial
    /// axis (a 2-D conv's depth axis is the identity), packing the weights once.
    pub fn new(
        weights: QuantizedWeights,
        stride: usize,
        pad: usize,
        dilation: usize,
        input_q: QParams,
        act: Act,
        out: OutKind,
    ) -> candle_core::Result<Self> {
        let QuantizedWeights {
            wq,
            scales: w_scale,
            bias,
            cin,
            cout,
            kernel,
            is3d,
        } = weights;
        if w_scale.len() != cout || bias.len() != cout {
            return Err(err("qconv: scale/bias length differs from cout"));
        }
        let w = PackedWeights::pack(&wq, cout, cin, kernel).map_err(err)?;
        let (s3, p3, d3) = if is3d {
            ([stride; 3], [pad; 3], [dilation; 3])
        } else {
            ([1, stride, stride], [0, pad, pad], [1, dilation, dilation])
        };
        Ok(Self {
            cin,
            cout,
            kernel,
            stride: s3,
            pad: p3,
            dilation: d3,
            is3d,
            w: Arc::new(w),
            w_scale,
            bias,
            input_q,
            act,
            post_act: Act::None,
            out,
            threads: default_threads(),
            path: Path::best(),
            norm: None,
        })
    }

    fn shape_for(&self, batch: usize, sp: &[usize]) -> ConvShape {
        let input = if self.is3d {
            [sp[0], sp[1], sp[2]]
        } else {
            [1, sp[0], sp[1]]
        };
        ConvShape {
            batch,
            cin: self.cin,
            cout: self.cout,
            input,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
            dilation: self.dilation,
        }
    }

    /// Runs the conv on `x`: an f32 channels-first tensor (quantised here with `input_q`) or a
    /// u8 channels-last tensor quantised with `input_q`; optionally adds `residual` before
    /// `post_act`.
    pub fn forward(&self, x: &Tensor, residual: Option<&Residual>) -> candle_core::Result<Tensor> {
        self.forward_ex_in(x, self.input_q, residual, self.out, None)
    }

    /// Runs the conv on a quantised activation (its own parameters are used).
    pub fn forward_q(&self, x: &QAct, residual: Option<&Residual>) -> candle_core::Result<Tensor> {
        if x.c != self.cin {
            return Err(err(format!(
                "qconv: input has {} channels, want {}",
                x.c, self.cin
            )));
        }
        self.forward_ex_in(&x.t, x.q, residual, self.out, None)
    }

    /// As [`Self::forward`] / [`Self::forward_q`] with the input parameters and the output kind
    /// given here (`input_q` describes a u8 input, or quantises an f32 one), the output written
    /// into the tensor of `slot` when it has the output's dims and type (see [`OutSlot`]).
    pub fn forward_ex_in(
        &self,
        x: &Tensor,
        input_q: QParams,
        residual: Option<&Residual>,
        out: OutKind,
        slot: Option<&mut OutSlot>,
    ) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        if let Some(slot) = slot {
            return self.call_in(&x, input_q, residual, out, slot);
        }
        let mut op = ConvCall {
            conv: self,
            input_q,
            rq: None,
            out,
        };
        match residual {
            None => x.apply_op1_no_bwd(&op),
            Some(Residual::F32(r)) => x.apply_op2_no_bwd(&r.contiguous()?, &op),
            Some(Residual::U8(r)) => {
                op.rq = Some(r.q);
                x.apply_op2_no_bwd(&r.t.contiguous()?, &op)
            }
        }
    }

    /// [`Self::forward_ex_in`] with a u8 output kept in `slot`.
    fn call_in(
        &self,
        x: &Tensor,
        input_q: QParams,
        residual: Option<&Residual>,
        out: OutKind,
        slot: &mut OutSlot,
    ) -> candle_core::Result<Tensor> {
        let (res_t, rq) = match residual {
            None => (None, None),
            Some(Residual::F32(r)) => (Some(r.contiguous()?), None),
            Some(Residual::U8(r)) => (Some(r.t.contiguous()?), Some(r.q)),
        };
        let (xs, xl) = x.storage_and_layout();
        let candle_core::Storage::Cpu(xs) = &*xs else {
            return Err(err("qconv: CPU tensors only"));
        };
        let rg = res_t.as_ref().map(|r| r.storage_and_layout());
        let res = match &rg {
            None => None,
            Some((st, l)) => match &**st {
                candle_core::Storage::Cpu(st) => Some((st, *l)),
                _ => return Err(err("qconv residual: CPU tensors only")),
            },
        };
        let (_, shape) = self.input_data(xs, xl)?;
        let o = shape.output();
        let spatial = if self.is3d { &o[..] } else { &o[1..] };
        let (dims, dtype) = self.out_dims(out, shape.batch, spatial);
        let mut inputs = vec![x];
        inputs.extend(res_t.as_ref());
        output_in(Some(slot), &dims, dtype, &inputs, |dest| {
            let res = res
                .map(|(st, l)| res_data(st, l).map(|r| (r, rq)))
                .transpose()?;
            self.run(input_q, xs, xl, res, out, dest)
        })
    }

    /// The input (u8 channels-last, or f32 channels-first) and the conv shape.
    fn input_data<'a>(
        &self,
        st: &'a CpuStorage,
        l: &Layout,
    ) -> candle_core::Result<(kernel::RowInput<'a>, ConvShape)> {
        let dims = l.dims();
        let rank = if self.is3d { 5 } else { 4 };
        if dims.len() != rank {
            return Err(err(format!(
                "qconv: input rank {} (dims {dims:?}), want {rank}",
                dims.len()
            )));
        }
        match st {
            CpuStorage::F32(d) => {
                let x = &d[contiguous_range(l, "qconv")?];
                if dims[1] != self.cin {
                    return Err(err(format!(
                        "qconv: {} input channels, want {}",
                        dims[1], self.cin
                    )));
                }
                let input = kernel::RowInput::F32 {
                    data: x,
                    scale: 0.0,
                };
                Ok((input, self.shape_for(dims[0], &dims[2..])))
            }
            CpuStorage::U8(d) => {
                let x = &d[contiguous_range(l, "qconv")?];
                if dims[rank - 1] != round_up4(self.cin) {
                    return Err(err(format!(
                        "qconv: {} stored input channels, want {}",
                        dims[rank - 1],
                        round_up4(self.cin)
                    )));
                }
                Ok((
                    kernel::RowInput::U8(x),
                    self.shape_for(dims[0], &dims[1..rank - 1]),
                ))
            }
            _ => Err(err("qconv: input must be f32 or u8")),
        }
    }

    /// The conv of the input in `st` / `l`; a u8 output into `dest` when given (then no storage
    /// is returned), else into a fresh buffer.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        input_q: QParams,
        st: &CpuStorage,
        l: &Layout,
        res: Option<(ResData, Option<QParams>)>,
        out_kind: OutKind,
        dest: Dest,
    ) -> candle_core::Result<(Option<CpuStorage>, Shape)> {
        let (input, shape) = self.input_data(st, l)?;
        shape.validate().map_err(err)?;
        let rows = kernel::uses_rows(self.path, &shape, &self.w);
        let tmp: Vec<u8>;
        let input = match input {
            kernel::RowInput::F32 { data, .. } if rows => kernel::RowInput::F32 {
                data,
                scale: input_q.scale,
            },
            kernel::RowInput::F32 { data, .. } => {
                let s: usize = shape.input.iter().product();
                tmp = quantize_cf_to_cl(data, shape.batch, self.cin, s, input_q);
                kernel::RowInput::U8(&tmp)
            }
            u8_input => u8_input,
        };
        let o = shape.output();
        let spatial: Vec<usize> = if self.is3d {
            o.to_vec()
        } else {
            o[1..].to_vec()
        };
        let s: usize = spatial.iter().product();
        let m = shape.m();
        let mult: Vec<f32> = self.w_scale.iter().map(|w| w * input_q.scale).collect();
        let residual = match res {
            None => ResView::None,
            Some((ResData::F32(r), _)) => {
                if r.len() != m * self.cout {
                    return Err(err("qconv: residual size differs from output"));
                }
                ResView::F32(r)
            }
            Some((ResData::U8(r), q)) => {
                let cp = round_up4(self.cout);
                if r.len() != m * cp {
                    return Err(err("qconv: residual size differs from output"));
                }
                ResView::U8(r, cp, q.unwrap_or(QParams { scale: 1.0, zp: 0 }))
            }
        };
        let input = match input {
            kernel::RowInput::U8(x) if !rows => x,
            _ => {
                return self.run_rows(
                    &shape, input, input_q.zp, &mult, residual, out_kind, &spatial, dest,
                );
            }
        };
        if let Some(norm) = &self.norm {
            let run = |out: *mut f32| {
                let epi = Epi {
                    mult: &mult,
                    bias: &self.bias,
                    act: Act::None,
                    post: Act::None,
                    residual: ResView::None,
                    spatial: s,
                    cout: self.cout,
                };
                let sink = F32ClSink {
                    epi,
                    out: SyncPtr(out),
                    ld: kernel::cl_stride(self.cout),
                };
                self.run_tiles(&shape, input, input_q.zp, &sink)
            };
            return normalised(
                norm,
                shape.batch,
                self.cout,
                &spatial,
                residual,
                out_kind,
                dest,
                run,
            );
        }
        let epi = Epi {
            mult: &mult,
            bias: &self.bias,
            act: self.act,
            post: self.post_act,
            residual,
            spatial: s,
            cout: self.cout,
        };
        let (dims, _) = self.out_dims(out_kind, shape.batch, &spatial);
        let n: usize = dims.iter().product();
        match out_kind {
            OutKind::F32 | OutKind::F32Cl => {
                let mut fresh = Vec::new();
                let out = SyncPtr(filled_dest(dest.f32()?, n, 0.0, &mut fresh)?.as_mut_ptr());
                if out_kind == OutKind::F32 {
                    self.run_tiles(&shape, input, input_q.zp, &F32Sink { epi, out })?;
                } else {
                    let ld = kernel::cl_stride(self.cout);
                    self.run_tiles(&shape, input, input_q.zp, &F32ClSink { epi, out, ld })?;
                }
                let st = (!fresh.is_empty()).then_some(CpuStorage::F32(fresh));
                Ok((st, Shape::from(dims)))
            }
            OutKind::U8(q) => {
                let cp = round_up4(self.cout);
                let mut fresh = Vec::new();
                let out = SyncPtr(filled_dest(dest.u8()?, n, q.zp, &mut fresh)?.as_mut_ptr());
                let sink = U8Sink { epi, out, cp, q };
                self.run_tiles(&shape, input, input_q.zp, &sink)?;
                let st = (!fresh.is_empty()).then_some(CpuStorage::U8(fresh));
                Ok((st, Shape::from(dims)))
            }
        }
    }
}

/// `dest` (checked to hold `n` values) or else `fresh`, grown to `n`, all set to `fill`: the
/// output of the tile kernels, which write only the values they compute.
fn filled_dest<'a, T: Copy>(
    dest: Option<&'a mut [T]>,
    n: usize,
    fill: T,
    fresh: &'a mut Vec<T>,
) -> candle_core::Result<&'a mut [T]> {
    match dest {
        Some(d) => {
            check_len(d, n)?;
            d.fill(fill);
            Ok(d)
        }
        None => {
            *fresh = vec![fill; n];
            Ok(&mut fresh[..])
        }
    }
}

/// One part of a conv input given without concatenating it (see [`QConv::forward_parts`]).
pub enum Part<'a> {
    /// f32 channels-first `(B, C, [D,] H, W)`, mapped by `v * mul + add` before quantisation.
    F32 { t: &'a Tensor, mul: f32, add: f32 },
    /// A quantised activation (u8 channels-last).
    U8(&'a QAct),
    /// The group-wise correlation volume `(B, groups, levels, H, W)` of f32 features
    /// `(B, C, H, W)`, computed row by row while quantising (as `crate::ops::gwc_volume`, the
    /// same f32 values): the volume itself is never stored.
    Gwc {
        left: &'a Tensor,
        right: &'a Tensor,
        groups: usize,
        levels: usize,
    },
}

impl Part<'_> {
    fn tensor(&self) -> &Tensor {
        match self {
            Part::F32 { t, .. } => t,
            Part::U8(a) => &a.t,
            Part::Gwc { left, .. } => left,
        }
    }
    /// (batch, channels, spatial dims).
    fn dims(&self) -> (usize, usize, Vec<usize>) {
        let d = self.tensor().dims();
        match self {
            Part::F32 { .. } => (d[0], d[1], d[2..].to_vec()),
            Part::U8(a) => (d[0], a.c, d[1..d.len() - 1].to_vec()),
            Part::Gwc { groups, levels, .. } => {
                let mut sp = vec![*levels];
                sp.extend_from_slice(&d[2..]);
                (d[0], *groups, sp)
            }
        }
    }
}

impl QConv {
    /// The conv of the concatenation of `parts`, along the batch (`along_batch`: each part
    /// holds all input channels) or along the channels (in order; the batch is the first
    /// part's, later parts may hold more items, the extra ones unused), quantised with
    /// `input_q` while the row kernels pad the input: no concatenated tensor, no separate
    /// quantisation pass. `None` when the row kernels do not cover this conv on this CPU
    /// (the caller concatenates and calls [`Self::forward`]).
    pub fn forward_parts(
        &self,
        parts: &[Part],
        along_batch: bool,
        out_kind: OutKind,
    ) -> candle_core::Result<Option<Tensor>> {
        self.forward_parts_in(parts, along_batch, out_kind, None)
    }

    /// [`Self::forward_parts`], the output written into the tensor of `slot` when it has the
    /// output's dims and type (see [`OutSlot`]).
    pub fn forward_parts_in(
        &self,
        parts: &[Part],
        along_batch: bool,
        out_kind: OutKind,
        slot: Option<&mut OutSlot>,
    ) -> candle_core::Result<Option<Tensor>> {
        let Some(first) = parts.first() else {
            return Err(err("qconv: no input parts"));
        };
        let (b0, _, sp) = first.dims();
        if sp.len() != if self.is3d { 3 } else { 2 } {
            return Err(err(format!("qconv parts: spatial dims {sp:?}")));
        }
        let mut batch = if along_batch { 0 } else { b0 };
        let mut chans = 0;
        for p in parts {
            let (pb, pc, psp) = p.dims();
            if psp != sp {
                return Err(err(format!("qconv parts: spatial {psp:?} vs {sp:?}")));
            }
            if along_batch {
                batch += pb;
                if pc != self.cin {
                    return Err(err("qconv parts: channels differ from the conv's"));
                }
            } else {
                chans += pc;
                if pb < b0 {
                    return Err(err("qconv parts: fewer batch items than the first part"));
                }
            }
        }
        if !along_batch && chans != self.cin {
            return Err(err(format!(
                "qconv parts: {chans} channels, want {}",
                self.cin
            )));
        }
        let shape = self.shape_for(batch, &sp);
        shape.validate().map_err(err)?;
        if !kernel::uses_rows(self.path, &shape, &self.w) {
            return Ok(None);
        }
        let plane: usize = sp.iter().product();
        for p in parts {
            if let Part::Gwc { left, right, .. } = p {
                let d = left.dims();
                if d.len() != 4 || right.dims() != d || d[1] % self.cin != 0 {
                    return Err(err(format!(
                        "qconv gwc part: features {d:?} / {:?} for {} groups",
                        right.dims(),
                        self.cin
                    )));
                }
            }
        }
        let conts: Vec<Tensor> = parts
            .iter()
            .map(|p| p.tensor().contiguous())
            .collect::<candle_core::Result<_>>()?;
        let conts2: Vec<Option<Tensor>> = parts
            .iter()
            .map(|p| match p {
                Part::Gwc { right, .. } => right.contiguous().map(Some),
                _ => Ok(None),
            })
            .collect::<candle_core::Result<_>>()?;
        let guards: Vec<_> = conts.iter().map(|t| t.storage_and_layout()).collect();
        let guards2: Vec<_> = conts2
            .iter()
            .map(|t| t.as_ref().map(|t| t.storage_and_layout()))
            .collect();
        let inv = 1.0 / self.input_q.scale;
        let zpf = self.input_q.zp as f32 + 0.5;
        let mut srcs = Vec::new();
        let (mut b_at, mut c_at) = (0, 0);
        for ((p, (st, l)), g2) in parts.iter().zip(&guards).zip(&guards2) {
            let (pb, pc, _) = p.dims();
            let items = if along_batch { pb } else { batch };
            let (a, _) = l
                .contiguous_offsets()
                .ok_or_else(|| err("qconv parts: not contiguous"))?;
            for bi in 0..items {
                let (b, c0) = if along_batch {
                    (b_at + bi, 0)
                } else {
                    (bi, c_at)
                };
                let src = match (p, &**st) {
                    (Part::F32 { mul, add, .. }, candle_core::Storage::Cpu(CpuStorage::F32(d))) => {
                        kernel::Src {
                            b,
                            c0,
                            c: pc,
                            data: kernel::SrcData::F32(&d[a + bi * pc * plane..][..pc * plane]),
                            mul: mul * inv,
                            add: add * inv + zpf,
                        }
                    }
                    (Part::U8(q), candle_core::Storage::Cpu(CpuStorage::U8(d))) => {
                        let cp = round_up4(q.c);
                        kernel::Src {
                            b,
                            c0,
                            c: pc,
                            data: kernel::SrcData::U8 {
                                data: &d[a + bi * plane * cp..][..plane * cp],
                                cp,
                                zp: q.q.zp,
                            },
                            mul: q.q.scale * inv,
                            add: zpf,
                        }
                    }
                    (Part::Gwc { left, .. }, candle_core::Storage::Cpu(CpuStorage::F32(dl))) => {
                        let Some((st2, l2)) = g2 else {
                            return Err(err("qconv gwc part: no right features"));
                        };
                        let candle_core::Storage::Cpu(CpuStorage::F32(dr)) = &**st2 else {
                            return Err(err("qconv gwc part: f32 CPU features only"));
                        };
                        let (a2, _) = l2
                            .contiguous_offsets()
                            .ok_or_else(|| err("qconv parts: not contiguous"))?;
                        let fd = left.dims();
                        let n = fd[1] * fd[2] * fd[3];
                        kernel::Src {
                            b,
                            c0,
                            c: pc,
                            data: kernel::SrcData::Gwc {
                                left: &dl[a + bi * n..][..n],
                                right: &dr[a2 + bi * n..][..n],
                                channels: fd[1],
                            },
                            mul: inv,
                            add: zpf,
                        }
                    }
                    _ => return Err(err("qconv parts: f32 or u8 CPU tensors only")),
                };
                srcs.push(src);
            }
            b_at += pb;
            c_at += pc;
        }
        let o = shape.output();
        let spatial: Vec<usize> = if self.is3d {
            o.to_vec()
        } else {
            o[1..].to_vec()
        };
        let mult: Vec<f32> = self
            .w_scale
            .iter()
            .map(|w| w * self.input_q.scale)
            .collect();
        let run = |dest: Dest| {
            self.run_rows(
                &shape,
                kernel::RowInput::Parts(&srcs),
                self.input_q.zp,
                &mult,
                ResView::None,
                out_kind,
                &spatial,
                dest,
            )
        };
        let (dims, dtype) = self.out_dims(out_kind, shape.batch, &spatial);
        let mut inputs: Vec<&Tensor> = conts.iter().collect();
        inputs.extend(conts2.iter().flatten());
        output_in(slot, &dims, dtype, &inputs, run).map(Some)
    }

    /// The dims and type of this conv's output: u8 `(batch, spatial.., Cp)` or f32
    /// `(batch, cout, spatial..)`.
    fn out_dims(&self, out: OutKind, batch: usize, spatial: &[usize]) -> (Vec<usize>, DType) {
        let mut d = Vec::with_capacity(spatial.len() + 2);
        d.push(batch);
        match out {
            OutKind::U8(_) => {
                d.extend_from_slice(spatial);
                d.push(round_up4(self.cout));
                (d, DType::U8)
            }
            OutKind::F32 => {
                d.push(self.cout);
                d.extend_from_slice(spatial);
                (d, DType::F32)
            }
            OutKind::F32Cl => {
                d.extend_from_slice(spatial);
                d.push(kernel::cl_stride(self.cout));
                (d, DType::F32)
            }
        }
    }

    /// The tile kernels of this conv's path and threads into `sink`.
    fn run_tiles(
        &self,
        shape: &ConvShape,
        input: &[u8],
        zp: u8,
        sink: &impl TileSink,
    ) -> candle_core::Result<()> {
        kernel::conv_run(self.path, shape, input, zp, &self.w, self.threads, sink).map_err(err)
    }

    /// [`Self::run`] by the row kernels with their fused epilogue.
    #[allow(clippy::too_many_arguments)]
    fn run_rows(
        &self,
        shape: &ConvShape,
        input: kernel::RowInput,
        zp: u8,
        mult: &[f32],
        residual: ResView,
        out_kind: OutKind,
        spatial: &[usize],
        dest: Dest,
    ) -> candle_core::Result<(Option<CpuStorage>, Shape)> {
        let slope = |a: Act| match a {
            Act::None => None,
            Act::Relu => Some(0.0),
            Act::Leaky(s) => Some(s),
        };
        if let Some(norm) = &self.norm {
            let run = |out: *mut f32| {
                let epi = kernel::RowEpi {
                    mult,
                    bias: &self.bias,
                    act: None,
                    post: None,
                    residual: kernel::RowRes::None,
                    out: kernel::RowOut::F32Cl(SyncPtr(out)),
                    spatial: spatial.iter().product(),
                };
                kernel::conv_rows(self.path, shape, input, zp, &self.w, self.threads, &epi)
                    .map_err(err)
            };
            return normalised(
                norm,
                shape.batch,
                self.cout,
                spatial,
                residual,
                out_kind,
                dest,
                run,
            );
        }
        let residual = match residual {
            ResView::None => kernel::RowRes::None,
            ResView::F32(r) => kernel::RowRes::F32(r),
            ResView::U8(data, _, q) => kernel::RowRes::U8 {
                data,
                scale: q.scale,
                zp: q.zp,
            },
        };
        let m = shape.m();
        let s: usize = spatial.iter().product();
        let mut epi = kernel::RowEpi {
            mult,
            bias: &self.bias,
            act: slope(self.act),
            post: slope(self.post_act),
            residual,
            out: kernel::RowOut::I32(SyncPtr(std::ptr::null_mut())),
            spatial: s,
        };
        match out_kind {
            OutKind::F32 | OutKind::F32Cl => {
                // Every value (channels-last: padding channels included) is written by the
                // kernels: no memset first.
                let (dims, _) = self.out_dims(out_kind, shape.batch, spatial);
                let n: usize = dims.iter().product();
                let mut out: Vec<f32> = Vec::new();
                let dest = dest.f32()?;
                let fresh = dest.is_none();
                let ptr = SyncPtr(out_ptr(dest, n, &mut out)?);
                epi.out = if out_kind == OutKind::F32 {
                    kernel::RowOut::F32(ptr)
                } else {
                    kernel::RowOut::F32Cl(ptr)
                };
                kernel::conv_rows(self.path, shape, input, zp, &self.w, self.threads, &epi)
                    .map_err(err)?;
                if !fresh {
                    return Ok((None, Shape::from(dims)));
                }
                // SAFETY: conv_rows succeeded, so all n values are initialised.
                unsafe { out.set_len(n) };
                Ok((Some(CpuStorage::F32(out)), Shape::from(dims)))
            }
            OutKind::U8(q) => {
                let cp = round_up4(self.cout);
                let n = m * cp;
                // With 4+ output channels every stored byte (padding channels included) is
                // written by the kernels: no memset first. One channel writes byte 0 of 4.
                let full = kernel::row_cb(self.cout) > 1;
                let mut out: Vec<u8> = Vec::new();
                let dest = dest.u8()?;
                let fresh = dest.is_none();
                let ptr = match dest {
                    Some(d) => {
                        check_len(d, n)?;
                        if !full {
                            d.fill(q.zp);
                        }
                        d.as_mut_ptr()
                    }
                    None if full => {
                        out.reserve_exact(n);
                        out.as_mut_ptr()
                    }
                    None => {
                        out = vec![q.zp; n];
                        out.as_mut_ptr()
                    }
                };
                epi.out = kernel::RowOut::U8 {
                    ptr: SyncPtr(ptr),
                    scale: q.scale,
                    zp: q.zp,
                };
                kernel::conv_rows(self.path, shape, input, zp, &self.w, self.threads, &epi)
                    .map_err(err)?;
                if fresh && full {
                    // SAFETY: conv_rows succeeded and wrote all n bytes (see above).
                    unsafe { out.set_len(n) };
                }
                let mut dims = vec![shape.batch];
                dims.extend_from_slice(spatial);
                dims.push(cp);
                Ok((fresh.then_some(CpuStorage::U8(out)), Shape::from(dims)))
            }
        }
    }
}

/// The number of threads the ops use: `GOUSM_THREADS`, else min(2, available cores).
pub fn default_threads() -> usize {
    std::env::var("GOUSM_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
                .min(2)
        })
}

/// A residual operand for [`QConv::forward`].
pub enum Residual {
    F32(Tensor),
    U8(QAct),
}

enum ResData<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

#[derive(Clone, Copy)]
pub(super) enum ResView<'a> {
    None,
    /// channels-first, `[b][cout][s]`.
    F32(&'a [f32]),
    /// channels-last, `[m][cp]`.
    U8(&'a [u8], usize, QParams),
}

struct Epi<'a> {
    mult: &'a [f32],
    bias: &'a [f32],
    act: Act,
    post: Act,
    residual: ResView<'a>,
    spatial: usize,
    cout: usize,
}

struct F32Sink<'a> {
    epi: Epi<'a>,
    out: SyncPtr<f32>,
}

impl TileSink for F32Sink<'_> {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize) {
        let e = &self.epi;
        let mut vals = [0f32; 32];
        let vals = &mut vals[..ncols];
        for r in 0..rows {
            let m = m0 + r;
            let (b, s) = (m / e.spatial, m % e.spatial);
            e.row(m, n0, &acc[r * ld..r * ld + ncols], vals);
            for (j, v) in vals.iter().enumerate() {
                // SAFETY: index inside the b x cout x s output; tiles write disjoint (m, n).
                unsafe { *self.out.0.add((b * e.cout + n0 + j) * e.spatial + s) = *v };
            }
        }
    }
}

/// The f32 values channels-last with `ld` values a position, the padding channels
/// `cout..ld` as 0 (the batch-statistics norm's scratch, [`super::norm`]).
struct F32ClSink<'a> {
    epi: Epi<'a>,
    out: SyncPtr<f32>,
    ld: usize,
}

impl TileSink for F32ClSink<'_> {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize) {
        let e = &self.epi;
        let pad = if n0 + ncols == e.cout {
            self.ld - e.cout
        } else {
            0
        };
        for r in 0..rows {
            let m = m0 + r;
            // SAFETY: (m, n0..n0 + ncols + pad) lies inside the m x ld output; tiles write
            // disjoint (m, n), and only the tile of the last channels writes the padding.
            let out = unsafe {
                std::slice::from_raw_parts_mut(self.out.0.add(m * self.ld + n0), ncols + pad)
            };
            let (vals, padding) = out.split_at_mut(ncols);
            e.row(m, n0, &acc[r * ld..r * ld + ncols], vals);
            padding.fill(0.0);
        }
    }
}

struct U8Sink<'a> {
    epi: Epi<'a>,
    out: SyncPtr<u8>,
    cp: usize,
    q: QParams,
}

impl Epi<'_> {
    /// The f32 values of row `m`, columns `n0..n0 + ncols`, into `vals` (branch-free inner loops).
    #[inline(always)]
    fn row(&self, m: usize, n0: usize, acc: &[i32], vals: &mut [f32]) {
        let n = vals.len();
        let (mult, bias) = (&self.mult[n0..n0 + n], &self.bias[n0..n0 + n]);
        for j in 0..n {
            vals[j] = acc[j] as f32 * mult[j] + bias[j];
        }
        apply_act(self.act, vals);
        match self.residual {
            ResView::None => {}
            ResView::F32(r) => {
                let (b, s) = (m / self.spatial, m % self.spatial);
                for (j, v) in vals.iter_mut().enumerate() {
                    *v += r[(b * self.cout + n0 + j) * self.spatial + s];
                }
            }
            ResView::U8(r, cp, q) => {
                let rr = &r[m * cp + n0..m * cp + n0 + n];
                let zp = q.zp as f32;
                for (v, &x) in vals.iter_mut().zip(rr) {
                    *v += q.scale * (x as f32 - zp);
                }
            }
        }
        apply_act(self.post, vals);
    }
}

#[inline(always)]
fn apply_act(a: Act, vals: &mut [f32]) {
    match a {
        Act::None => {}
        Act::Relu => vals.iter_mut().for_each(|v| *v = v.max(0.0)),
        Act::Leaky(s) => vals
            .iter_mut()
            .for_each(|v| *v = if *v >= 0.0 { *v } else { *v * s }),
    }
}

impl TileSink for U8Sink<'_> {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize) {
        let e = &self.epi;
        let inv = 1.0 / self.q.scale;
        let zpf = self.q.zp as f32 + 0.5;
        let mut vals = [0f32; 32];
        let vals = &mut vals[..ncols];
        for r in 0..rows {
            let m = m0 + r;
            e.row(m, n0, &acc[r * ld..r * ld + ncols], vals);
            // SAFETY: (m, n0..n0 + ncols) lies inside the m x cp output; tiles are disjoint.
            let out =
                unsafe { std::slice::from_raw_parts_mut(self.out.0.add(m * self.cp + n0), ncols) };
            for (o, v) in out.iter_mut().zip(vals.iter()) {
                *o = (v * inv + zpf).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

struct ConvCall<'a> {
    conv: &'a QConv,
    input_q: QParams,
    rq: Option<QParams>,
    out: OutKind,
}

impl CustomOp1 for ConvCall<'_> {
    fn name(&self) -> &'static str {
        "gousm-qconv"
    }
    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        fresh(
            self.conv
                .run(self.input_q, st, l, None, self.out, Dest::Fresh)?,
        )
    }
}

impl CustomOp2 for ConvCall<'_> {
    fn name(&self) -> &'static str {
        "gousm-qconv-residual"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let res = res_data(s2, l2)?;
        fresh(self.conv.run(
            self.input_q,
            s1,
            l1,
            Some((res, self.rq)),
            self.out,
            Dest::Fresh,
        )?)
    }
}

/// The residual operand's values (f32 channels-first or u8 channels-last).
fn res_data<'a>(st: &'a CpuStorage, l: &Layout) -> candle_core::Result<ResData<'a>> {
    match st {
        CpuStorage::F32(d) => Ok(ResData::F32(&d[contiguous_range(l, "qconv residual")?])),
        CpuStorage::U8(d) => Ok(ResData::U8(&d[contiguous_range(l, "qconv residual")?])),
        _ => Err(err("qconv residual: f32 or u8")),
    }
}

/// A layer's output (u8, or f32 inside a pass) kept from one call to the next: the next call
/// of the same layer writes into it in place when its dims and type are unchanged, instead of
/// allocating. Only for outputs that are dead by the next call (a graph's activations, never a
/// value returned to a caller).
pub type OutSlot = Option<Tensor>;

/// `run`'s output in the tensor of `slot` when it has `dims` (written in place), else in a
/// fresh tensor, which `slot` then keeps for the next call.
fn output_in(
    slot: Option<&mut OutSlot>,
    dims: &[usize],
    dtype: DType,
    inputs: &[&Tensor],
    run: impl Fn(Dest) -> candle_core::Result<(Option<CpuStorage>, Shape)>,
) -> candle_core::Result<Tensor> {
    // The kept tensor must not be one the conv reads (a slot shared by layers whose values are
    // alive at once): writing it would need the lock its reader holds. A graph bug; in release
    // builds the conv then writes a fresh tensor, correct at the cost of an allocation.
    let reusable = |t: &Tensor| {
        let aliased = inputs.iter().any(|x| x.id() == t.id());
        debug_assert!(!aliased, "qconv: the kept output is also an input");
        t.dims() == dims && t.dtype() == dtype && !aliased
    };
    if let Some(Some(t)) = slot.as_deref()
        && reusable(t)
    {
        match dtype {
            DType::U8 => write_into(t, |d: &mut [u8]| run(Dest::U8(d)).map(|_| ()))?,
            _ => write_into(t, |d: &mut [f32]| run(Dest::F32(d)).map(|_| ()))?,
        }
        return Ok(t.clone());
    }
    let t = match fresh(run(Dest::Fresh)?)? {
        (CpuStorage::F32(v), sh) => Tensor::from_vec(v, sh, &candle_core::Device::Cpu)?,
        (CpuStorage::U8(v), sh) => Tensor::from_vec(v, sh, &candle_core::Device::Cpu)?,
        _ => return Err(err("qconv: unexpected output")),
    };
    if let Some(slot) = slot {
        *slot = Some(t.clone());
    }
    Ok(t)
}

/// Where a conv writes its output: a fresh buffer, or one the caller keeps (of the output's
/// type and length).
pub(super) enum Dest<'a> {
    Fresh,
    U8(&'a mut [u8]),
    F32(&'a mut [f32]),
}

impl<'a> Dest<'a> {
    /// The u8 buffer (`None`: fresh); an f32 one is an error.
    pub(super) fn u8(self) -> candle_core::Result<Option<&'a mut [u8]>> {
        match self {
            Dest::Fresh => Ok(None),
            Dest::U8(d) => Ok(Some(d)),
            Dest::F32(_) => Err(err("qconv: an f32 buffer for a u8 output")),
        }
    }

    /// The f32 buffer (`None`: fresh); a u8 one is an error.
    pub(super) fn f32(self) -> candle_core::Result<Option<&'a mut [f32]>> {
        match self {
            Dest::Fresh => Ok(None),
            Dest::F32(d) => Ok(Some(d)),
            Dest::U8(_) => Err(err("qconv: a u8 buffer for an f32 output")),
        }
    }
}

/// The storage of a conv run into a fresh buffer.
fn fresh((st, shape): (Option<CpuStorage>, Shape)) -> candle_core::Result<(CpuStorage, Shape)> {
    Ok((st.ok_or_else(|| err("qconv: no fresh output"))?, shape))
}

/// The pointer a conv writes its `n` output values through: `dest`'s when given (its length
/// checked), else `fresh`'s, with room reserved for them (the caller sets its length once they
/// are written).
pub(super) fn out_ptr<T>(
    dest: Option<&mut [T]>,
    n: usize,
    fresh: &mut Vec<T>,
) -> candle_core::Result<*mut T> {
    match dest {
        Some(d) => {
            check_len(d, n)?;
            Ok(d.as_mut_ptr())
        }
        None => {
            fresh.reserve_exact(n);
            Ok(fresh.as_mut_ptr())
        }
    }
}

/// `Ok` when an output buffer given by the caller has the conv's `n` values.
fn check_len<T>(d: &[T], n: usize) -> candle_core::Result<()> {
    if d.len() == n {
        Ok(())
    } else {
        Err(err(format!(
            "qconv: output buffer of {} values, want {n}",
            d.len()
        )))
    }
}

/// Runs `write` on the values of `dst` in place (candle's in-place op: a write lock on `dst`'s
/// storage alone, so `write` may read other tensors).
fn write_into<T: Elem>(
    dst: &Tensor,
    write: impl FnOnce(&mut [T]) -> candle_core::Result<()>,
) -> candle_core::Result<()> {
    dst.inplace_op1(&WriteInto(
        std::cell::RefCell::new(Some(write)),
        std::marker::PhantomData,
    ))
}

/// The element types of the tensors [`write_into`] writes (candle's `CpuStorage::as_slice`
/// gives the shared view; it has no mutable one).
pub(crate) trait Elem: candle_core::WithDType {
    fn values(st: &mut CpuStorage) -> Option<&mut [Self]>;
}

macro_rules! elem {
    ($t:ty, $variant:ident) => {
        impl Elem for $t {
            fn values(st: &mut CpuStorage) -> Option<&mut [Self]> {
                match st {
                    CpuStorage::$variant(v) => Some(v),
                    _ => None,
                }
            }
        }
    };
}
elem!(u8, U8);
elem!(f32, F32);

/// `read` on the values of the contiguous CPU tensor `t`, without copying them.
pub(crate) fn with_values<T: Elem, R>(
    t: &Tensor,
    read: impl FnOnce(&[T]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let (st, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(st) = &*st else {
        return Err(err("values: CPU tensors only"));
    };
    let v = st.as_slice::<T>()?;
    let Some((a, b)) = l.contiguous_offsets() else {
        return Err(err("values: not contiguous"));
    };
    read(&v[a..b])
}

struct WriteInto<T, F>(std::cell::RefCell<Option<F>>, std::marker::PhantomData<T>);

impl<T: Elem, F: FnOnce(&mut [T]) -> candle_core::Result<()>> candle_core::InplaceOp1
    for WriteInto<T, F>
{
    fn name(&self) -> &'static str {
        "gousm-write-in-place"
    }
    fn cpu_fwd(&self, st: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let v = T::values(st).ok_or_else(|| err("in place: destination of another dtype"))?;
        let Some((a, b)) = l.contiguous_offsets() else {
            return Err(err("in place: destination not contiguous"));
        };
        let write = self.0.borrow_mut().take();
        write.ok_or_else(|| err("in place: run twice"))?(&mut v[a..b])
    }
}

/// A tensor of `dims` whose values `fill` writes: into the tensor of `slot` in place when it
/// has `dims`, else into a new one that `slot` keeps for the next call (see [`OutSlot`]; no
/// slot: a new tensor, not kept).
pub(crate) fn kept_tensor<T: Elem>(
    slot: Option<&mut OutSlot>,
    dims: &[usize],
    fill: impl FnOnce(&mut [T]) -> candle_core::Result<()>,
) -> candle_core::Result<Tensor> {
    if let Some(Some(t)) = slot.as_deref()
        && t.dims() == dims
        && t.dtype() == T::DTYPE
    {
        write_into(t, fill)?;
        return Ok(t.clone());
    }
    let mut v = vec![T::from_f64(0.0); dims.iter().product()];
    fill(&mut v)?;
    let t = Tensor::from_vec(v, dims, &candle_core::Device::Cpu)?;
    if let Some(slot) = slot {
        *slot = Some(t.clone());
    }
    Ok(t)
}
