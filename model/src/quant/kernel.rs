//! int8 convolution kernels: u8 activations (per-tensor zero point) x i8 weights (symmetric, per
//! output channel) -> i32 accumulators, for 2-D and 3-D convolutions with stride, padding and
//! dilation (a GEMM is the 1x1x1 case).
//!
//! # Data layout
//! * Activations: channels-last `N(D)HWC` u8 with the channel count padded to a multiple of 4
//!   (`cin_pad`); the padding channels may hold anything (their weights are zero).
//! * Weights: packed once by [`PackedWeights::pack`] as `[Cout/16][taps][cin_pad/4][16][4]` i8
//!   (K ordered as (tap, channel)), zero padded on both ends, with the per-channel weight sums
//!   `wsum[n]` used for the zero-point correction `acc = sum(a * w) - zp * wsum[n]`.
//!
//! # Implicit im2col (indirect convolution)
//! No im2col matrix is materialised: for a tile of `MR` consecutive output positions the driver
//! writes one pointer per (tap, row) into a small indirection table (`taps x MR` pointers), pointing
//! at the `cin_pad` input bytes of that tap, or at a row filled with the zero point where the tap
//! falls in the padding (so that padding is the real value 0 and the correction above stays
//! uniform). The micro-kernel walks K = taps x cin_pad reading activations straight from the
//! input tensor, which stays in L1/L2 because consecutive tiles touch neighbouring pixels; the
//! packed weights of a 32-channel 3x3x3 conv (27.6 KB) stay in L1. The 3-D cost-volume convs
//! therefore stay compute bound instead of streaming a 155 MB im2col matrix.
//!
//! # Paths (chosen at run time; [`Path::best`] is the last available one)
//! * [`Path::Avx512Rows`] (the default on AVX-512 VNNI): the row kernels below; the shapes they
//!   do not cover (4 or 8 output channels whose pixels do not fit one 64-byte load) fall back to
//!   the [`Path::Avx512Vnni`] tiles.
//! * [`Path::Avx512Vnni`]: `vpdpbusd` on zmm, tile 8 rows x 32 columns (16 accumulators); for at
//!   most 8 output channels the ymm form (AVX-512VL), 8 rows x 8 columns, halving the padding waste.
//! * [`Path::AvxVnni`]: `vpdpbusd` VEX 256-bit, tile 6 rows x 16 columns.
//! * [`Path::Avx2`] (no VNNI: AMD Zen 2/3, older Intel): `vpmaddubsw` (u8 x s8 pairs summed into
//!   i16) saturates when two products add beyond i16: 2 x 255 x 127 does not fit. Two exact
//!   kernels, chosen per layer by its weights:
//!   - the **sign kernel** (weights in -127..=127, which is what the symmetric weight
//!     quantisation of `quant::ops` produces): the activation is moved to the signed range,
//!     `s = a - 128` (one `vpxor` of the top bit), and its sign moved onto the weight:
//!     `vpmaddubsw(|s|, sign(w, s))` (`vpabsb`, `vpsignb`) multiplies `|s| <= 128` by
//!     `|w| <= 127`, so a pair is at most 2 x 128 x 127 = 32512 and never saturates; `vpmaddwd`
//!     by 1 widens to i32. It sums `(a - 128) * w`; the compensation `128 * sum(w)` folds into
//!     the zero-point correction (`zp - 128` instead of `zp` times the weight sums). Per 4-byte
//!     activation broadcast and 16 output channels: 3 + 2 x 4 instructions for 64 MACs, two
//!     multiplies per 32 MACs (the f32 FMA path does one per 8).
//!   - the **split kernel** (a weight is -128, where `vpsignb` cannot negate): the activation
//!     is split into its low 7 bits and its top bit, `a = (a & 0x7f) + (a & 0x80)`; each
//!     half-product pair is at most 127*127*2 = 32258 resp. lies in [-32768, 32512], so neither
//!     saturates, and both are widened with `vpmaddwd` by 1. 2 + 2 x 6 instructions per 64 MACs.
//!
//!   Chosen over exact widening to i16 (`vpmovzxbw` + `vpmaddwd`: 16 MACs per multiply) and
//!   over 7-bit activations (one bit of the activation's precision lost in every layer).
//! * [`Path::Scalar`]: portable, same indirection and packing.
//!
//! Every path yields bit-identical i32 accumulators (tested against a direct definition in
//! [`conv_reference_i32`]: `tests/tests/quant_kernels.rs` for every path, `quant_rows.rs` for the
//! row kernels on wide rows, every packing and tail).
//!
//! # Row kernels ([`Path::Avx512Rows`])
//! The tile kernels above spend, on the `edge` preset's 1-16 channel layers, more time on the
//! per-tile indirection table and the scalar epilogue than on `vpdpbusd`, and waste most of each
//! 16-lane block when there are 4 or 8 output channels. The row kernels instead:
//! * copy the input once into a zero-point-padded channels-last buffer (so that every tap of every
//!   output pixel is in bounds: no indirection, one offset per tap), built on the worker threads,
//!   quantising an f32 input (or assembling several inputs, `RowInput::Parts`) on the way;
//! * walk an output row `x` by `x`: pixel `x` of tap `t` sits at `base + x * stride * cin_pad +
//!   off[t]`, so the pixels of a tile are consecutive in memory;
//! * pack output pixels into the 16 lanes when there are few output channels: lane `p * cb + j`
//!   is output channel `j` of pixel `p`, `cb` = 1, 4, 8 or 16 ([`row_cb`]); the activation vector
//!   for `16 / cb` pixels is one 16/32/64-byte load spread over the lanes by `vpermd` (for one
//!   channel: one load, `vpermt2d` over two, or a gather), the weights replicated over the pixels
//!   at packing time; 8 vectors (8 x 16/cb pixels) per tile;
//! * apply the epilogue on the accumulator vectors (AVX-512: zero-point correction, `* s_in *
//!   s_w[n] + bias`, activation, residual (u8 or f32), second activation, requantisation to u8
//!   or f32 channels-first) with masked stores, instead of a scalar per-element callback; it is
//!   bit-identical to the scalar epilogue of `quant::ops` (tested).
//!
//! # Threads
//! Tile paths: the output positions are split into `threads` contiguous ranges of whole tiles run
//! under `std::thread::scope`; small problems (< 64 tiles) run on the calling thread. Row
//! kernels: the padded fill and then the output rows, in one rayon region, in chunks (about 8
//! per worker) taken from a shared counter, so that a worker slowed by other processes on the
//! machine takes fewer chunks instead of holding up the call.
//!
//! # Measured
//! `cargo bench -p gousm-benches --bench quant -- quick`, 2-core machine (Xeon, AVX-512 VNNI),
//! 2026-12-14 01:58 UTC, the training job paused (machine otherwise idle), medians, GOP/s with
//! 1 MAC = 2 ops; "rows" = [`conv_i32`] by [`Path::Avx512Rows`] (dense i32 output), "QConv" =
//! the whole candle op (u8 in, fused epilogue, u8 out), candle = `Tensor::matmul` f32 on the
//! im2col GEMM shape (im2col not counted), all 2 threads except where marked 1T:
//!
//! | shape | M x K x N | tiles avx512-vnni | rows 1T | rows | QConv | candle f32 matmul | rows/matmul | QConv/matmul |
//! |---|---|---|---|---|---|---|---|---|
//! | paper 3D 3x3x3 32->32 24x48x156 | 179712 x 864 x 32 | 630 | 442 | 815 | 887 | 125 | 6.5x | 7.1x |
//! | paper res 3x3 32->32 @1/8 | 7488 x 288 x 32 | 234 | 423 | 562 | 602 | 58 | 9.7x | 10.4x |
//! | paper conv3 5x5/2 32->32 | 7488 x 800 x 32 | 573 | 481 | 326 | 371 | 68 | 8.4x (tiles) | 5.5x |
//! | paper 3D 3x3x3 32->1 | 179712 x 864 x 1 | 57 | 46 | 76 | 41 | 5 | 14.1x | 7.6x |
//! | paper refine1 atrous d4 32->32 @1/4 | 29952 x 288 x 32 | 365 | 416 | 329 | 543 | 103 | 3.6x | 5.3x |
//! | paper refine3 atrous d2 32->32 @1/1 | 479232 x 288 x 32 | 233 | 182 | 284 | 456 | 92 | 3.1x | 5.0x |
//! | edge conv1 5x5/2 3->8 2x384x1248 | 239616 x 75 x 8 | 64 | 105 | 142 | 171 | 24 | 6.0x | 7.2x |
//! | edge 3D 3x3x3 8->8 | 179712 x 216 x 8 | 153 | 201 | 179 | 180 | 42 | 4.2x | 4.2x |
//! | edge refine3 atrous 4->4 @1/1 | 479232 x 36 x 4 | 31 | 84 | 97 | 69 | 19 | 5.2x | 3.7x |
//!
//! The 3-D aggregation convs of `paper` (4 x 5 GMAC per frame) reach 815-887 GOP/s on
//! 2 threads (target 650) and 6.5-7.1x candle's f32 matmul (target 8x: not met there; met on the
//! small 1/8-resolution convs; the full-resolution refinement convs, 6 x 4.4 GMAC, run at
//! 456 GOP/s, 5.0x). The dense i32 output of `conv_i32` (up to 61 MB for the full
//! resolution 32-channel case) costs memory bandwidth the real op does not pay: "QConv" is the
//! figure the network sees. Small problems (< 0.1 GMAC) are dominated by the fill and the
//! thread hand-off; 2 threads sometimes lose to 1 there. Figures move by +-20 % between runs on
//! this shared machine.
//!
//! ## AVX2 sign kernel vs split kernel
//! `GOUSM_QUANT_PATH=avx2 GOUSM_F32_PATH=avx2 cargo bench -p gousm-benches --bench quant --
//! quick "3D 3x3x3 32->32" "@1/8" "edge 3D"`, 2026-12-16 16:28 UTC, same Xeon, **machine loaded**
//! (load average 8.4-9.0: 2 threads lose to 1 on most rows), GOP/s (1 MAC = 2 ops), medians:
//!
//! | shape | avx2 sign 1T | avx2 sign 2T | avx2 split 2T | candle f32 matmul 2T | sign 2T / matmul |
//! |---|---|---|---|---|---|
//! | paper res 3x3 32->32 @1/8 | 83 | 56 | 55 | 68 | 0.8x |
//! | paper 3D 3x3x3 32->32 | 55 | 47 | 31 | 26 | 1.8x |
//! | edge 3D 3x3x3 4->8 | 24 | 14 | 11 | 6 | 2.3x |
//! | edge 3D 3x3x3 8->8 | 14 | 15 | 13 | 6 | 2.5x |
//!
//! candle's matmul ran on its AVX-512 kernels; on an AVX2-only CPU it has half the lanes. The
//! tile kernels (indirection table, scalar epilogue) rather than the multiplies bound the narrow
//! layers: there the project's f32 AVX2 convolution (`ops`) is faster than this int8 path.

use std::sync::OnceLock;

/// Writes one line to the process's stderr directly, bypassing the test harness's capture, so
/// that a test which skips a kernel path the CPU lacks says so in `cargo test`'s output.
pub fn report_skip(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// Which instruction set a kernel uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Path {
    Scalar,
    Avx2,
    AvxVnni,
    Avx512Vnni,
    /// AVX-512 VNNI row kernels (see the module doc); shapes they do not cover fall back to
    /// the [`Path::Avx512Vnni`] tiles.
    Avx512Rows,
}

impl Path {
    pub const ALL: [Path; 5] = [
        Path::Scalar,
        Path::Avx2,
        Path::AvxVnni,
        Path::Avx512Vnni,
        Path::Avx512Rows,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Path::Scalar => "scalar",
            Path::Avx2 => "avx2",
            Path::AvxVnni => "avx-vnni",
            Path::Avx512Vnni => "avx512-vnni",
            Path::Avx512Rows => "avx512-rows",
        }
    }

    pub fn parse(s: &str) -> Option<Path> {
        Path::ALL.into_iter().find(|p| p.name() == s)
    }

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            Path::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Path::AvxVnni => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("avxvnni")
            }
            #[cfg(target_arch = "x86_64")]
            Path::Avx512Vnni | Path::Avx512Rows => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Paths this CPU can run, slowest first.
    pub fn available() -> Vec<Path> {
        Path::ALL.into_iter().filter(|p| p.is_available()).collect()
    }

    /// The fastest available path; `GOUSM_QUANT_PATH=scalar|avx2|avx-vnni|avx512-vnni` forces one
    /// (ignored when that path is not available).
    pub fn best() -> Path {
        static BEST: OnceLock<Path> = OnceLock::new();
        *BEST.get_or_init(|| {
            if let Some(p) = std::env::var("GOUSM_QUANT_PATH")
                .ok()
                .and_then(|s| Path::parse(&s))
                .filter(|p| p.is_available())
            {
                return p;
            }
            *Path::available().last().unwrap_or(&Path::Scalar)
        })
    }

    /// Rows of the micro-kernel tile.
    fn mr(self) -> usize {
        match self {
            Path::Avx512Vnni | Path::Avx512Rows => 8,
            Path::AvxVnni => 6,
            Path::Avx2 => 4,
            Path::Scalar => 4,
        }
    }

    /// Blocks of 16 output channels per micro-kernel call.
    fn nb(self) -> usize {
        match self {
            Path::Avx512Vnni | Path::Avx512Rows => 2,
            _ => 1,
        }
    }
}

/// Largest `mr() * nb() * 16` over the paths: the accumulator tile size.
const ACC_TILE: usize = MR_MAX * 32;
const ACC_LD: usize = 32;
const MR_MAX: usize = 8;
/// Output channels up to which the AVX-512 path uses its 8-column (ymm) kernel.
const NARROW: usize = 8;

pub fn round_up4(c: usize) -> usize {
    c.div_ceil(4) * 4
}

/// Geometry of one convolution (2-D convs have `d = 1`, `kd = 1`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    /// Input (d, h, w).
    pub input: [usize; 3],
    /// Kernel (kd, kh, kw).
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    pub dilation: [usize; 3],
}

impl ConvShape {
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        batch: usize,
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        dilation: usize,
    ) -> Self {
        Self {
            batch,
            cin,
            cout,
            input: [1, h, w],
            kernel: [1, k, k],
            stride: [1, stride, stride],
            pad: [0, pad, pad],
            dilation: [1, dilation, dilation],
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn conv3d(
        batch: usize,
        cin: usize,
        cout: usize,
        d: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        dilation: usize,
    ) -> Self {
        Self {
            batch,
            cin,
            cout,
            input: [d, h, w],
            kernel: [k, k, k],
            stride: [stride; 3],
            pad: [pad; 3],
            dilation: [dilation; 3],
        }
    }

    /// Checks that every size is positive and the output is not empty.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.batch > 0
            && self.cin > 0
            && self.cout > 0
            && (0..3).all(|i| {
                self.input[i] > 0
                    && self.kernel[i] > 0
                    && self.stride[i] > 0
                    && self.dilation[i] > 0
                    && self.input[i] + 2 * self.pad[i] > self.dilation[i] * (self.kernel[i] - 1)
            });
        if ok {
            Ok(())
        } else {
            Err(format!("invalid or empty convolution {self:?}"))
        }
    }

    /// Output (d, h, w).
    pub fn output(&self) -> [usize; 3] {
        let mut o = [0; 3];
        for (i, oi) in o.iter_mut().enumerate() {
            let span = self.dilation[i] * (self.kernel[i] - 1) + 1;
            *oi = (self.input[i] + 2 * self.pad[i]).saturating_sub(span) / self.stride[i] + 1;
        }
        o
    }

    pub fn taps(&self) -> usize {
        self.kernel.iter().product()
    }
    pub fn cin_pad(&self) -> usize {
        round_up4(self.cin)
    }
    pub fn cout_pad(&self) -> usize {
        round_up4(self.cout)
    }
    /// Output positions (GEMM M).
    pub fn m(&self) -> usize {
        self.batch * self.output().iter().product::<usize>()
    }
    /// Reduction length (GEMM K, unpadded).
    pub fn k(&self) -> usize {
        self.cin * self.taps()
    }
    /// Multiply-accumulates of the convolution.
    pub fn macs(&self) -> usize {
        self.m() * self.k() * self.cout
    }
    /// Length of the u8 input buffer (`N D H W cin_pad`).
    pub fn input_len(&self) -> usize {
        self.batch * self.input.iter().product::<usize>() * self.cin_pad()
    }
}

/// i8 weights packed for the micro-kernels, with their per-output-channel sums.
#[derive(Clone, Debug)]
pub struct PackedWeights {
    pub cout: usize,
    pub cin: usize,
    pub kernel: [usize; 3],
    /// `[ceil(cout/16)][taps][cin_pad/4][16][4]`.
    pub data: Vec<i8>,
    /// Sum of each output channel's weights (length `ceil(cout/16) * 16`, zero padded).
    pub wsum: Vec<i32>,
    /// Whether some weight is -128: the AVX2 sign kernel cannot negate it, so such weights
    /// take the AVX2 split kernel (see the module doc). Symmetric quantisation gives -127..=127.
    pub has_min: bool,
}

impl PackedWeights {
    /// Packs weights given in the PyTorch/candle order `[cout][cin][kd][kh][kw]`.
    pub fn pack(w: &[i8], cout: usize, cin: usize, kernel: [usize; 3]) -> Result<Self, String> {
        let taps: usize = kernel.iter().product();
        if w.len() != cout * cin * taps || cout == 0 || cin == 0 || taps == 0 {
            return Err(format!(
                "weights: {} values for cout {cout} x cin {cin} x kernel {kernel:?}",
                w.len()
            ));
        }
        let cg = round_up4(cin) / 4;
        let nblk = cout.div_ceil(16);
        let mut data = vec![0i8; nblk * taps * cg * 64];
        let mut wsum = vec![0i32; nblk * 16];
        for n in 0..cout {
            let (nb, j) = (n / 16, n % 16);
            for c in 0..cin {
                let (g, q) = (c / 4, c % 4);
                for t in 0..taps {
                    let v = w[(n * cin + c) * taps + t];
                    data[((nb * taps + t) * cg + g) * 64 + j * 4 + q] = v;
                    wsum[n] += v as i32;
                }
            }
        }
        Ok(Self {
            cout,
            cin,
            kernel,
            data,
            wsum,
            has_min: w.contains(&i8::MIN),
        })
    }

    pub fn taps(&self) -> usize {
        self.kernel.iter().product()
    }
    fn groups(&self) -> usize {
        round_up4(self.cin) / 4
    }
    fn panel(&self) -> usize {
        self.taps() * self.groups() * 64
    }
    fn blocks(&self) -> usize {
        self.cout.div_ceil(16)
    }
}

/// Receives corrected i32 accumulators for a tile: rows `m0..m0 + rows` of the output positions,
/// columns `n0..n0 + ncols` of the output channels; `acc[r * ld + j]` is (m0 + r, n0 + j).
pub trait TileSink: Sync {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize);
}

/// Convolution by the given path: calls `sink` for every tile of the output. `input` is the
/// `N D H W cin_pad` u8 tensor with zero point `zp`.
pub fn conv_run(
    path: Path,
    shape: &ConvShape,
    input: &[u8],
    zp: u8,
    w: &PackedWeights,
    threads: usize,
    sink: &dyn TileSink,
) -> Result<(), String> {
    shape.validate()?;
    if !path.is_available() {
        return Err(format!(
            "kernel path {} not available on this CPU",
            path.name()
        ));
    }
    if w.cout != shape.cout || w.cin != shape.cin || w.kernel != shape.kernel {
        return Err(format!(
            "packed weights ({} -> {}, {:?}) do not fit {shape:?}",
            w.cin, w.cout, w.kernel
        ));
    }
    if input.len() != shape.input_len() {
        return Err(format!(
            "input has {} bytes, {shape:?} needs {}",
            input.len(),
            shape.input_len()
        ));
    }
    // The row path's tile fallback.
    let path = if path == Path::Avx512Rows {
        Path::Avx512Vnni
    } else {
        path
    };
    let mr = path.mr();
    let m = shape.m();
    let tiles = m.div_ceil(mr);
    let threads = threads.clamp(1, 16).min(tiles.div_ceil(64)).max(1);
    let ctx = Ctx::new(path, shape, input, zp, w);
    if threads == 1 {
        ctx.run_range(0, m, sink);
        return Ok(());
    }
    let per = tiles.div_ceil(threads);
    std::thread::scope(|s| {
        for i in 1..threads {
            let (b, e) = ((i * per * mr).min(m), ((i + 1) * per * mr).min(m));
            let ctx = &ctx;
            if b < e {
                s.spawn(move || ctx.run_range(b, e, sink));
            }
        }
        ctx.run_range(0, (per * mr).min(m), sink);
    });
    Ok(())
}

struct Ctx<'a> {
    path: Path,
    shape: ConvShape,
    out: [usize; 3],
    input: &'a [u8],
    zp: u8,
    w: &'a PackedWeights,
    zrow: Vec<u8>,
    /// Byte offset of each tap from the tap (0,0,0) position.
    tap_off: Vec<isize>,
}

impl<'a> Ctx<'a> {
    fn new(path: Path, shape: &ConvShape, input: &'a [u8], zp: u8, w: &'a PackedWeights) -> Self {
        let cp = shape.cin_pad();
        let [_, ih, iw] = shape.input;
        let [kd, kh, kw] = shape.kernel;
        let mut tap_off = Vec::with_capacity(kd * kh * kw);
        for td in 0..kd {
            for ty in 0..kh {
                for tx in 0..kw {
                    let dz = td * shape.dilation[0];
                    let dy = ty * shape.dilation[1];
                    let dx = tx * shape.dilation[2];
                    tap_off.push((((dz * ih + dy) * iw + dx) * cp) as isize);
                }
            }
        }
        Self {
            path,
            shape: *shape,
            out: shape.output(),
            input,
            zp,
            w,
            zrow: vec![zp; cp.max(4)],
            tap_off,
        }
    }

    /// Fills `ptrs[r * taps + t]` for rows `m0..m0 + rows` (rows beyond repeat row 0).
    fn fill_ptrs(&self, m0: usize, rows: usize, mr: usize, ptrs: &mut [*const u8]) {
        let s = &self.shape;
        let [od, oh, ow] = self.out;
        let [id, ih, iw] = s.input;
        let [kd, kh, kw] = s.kernel;
        let cp = s.cin_pad();
        let base = self.input.as_ptr();
        let taps = kd * kh * kw;
        // Coordinates of row 0, then advanced row by row (no division per row).
        let (mut x, mut y, mut z, mut b) = (
            m0 % ow,
            (m0 / ow) % oh,
            (m0 / (ow * oh)) % od,
            m0 / (ow * oh * od),
        );
        for r in 0..rows {
            if r > 0 {
                x += 1;
                if x == ow {
                    x = 0;
                    y += 1;
                    if y == oh {
                        y = 0;
                        z += 1;
                        if z == od {
                            z = 0;
                            b += 1;
                        }
                    }
                }
            }
            let z0 = (z * s.stride[0]) as isize - s.pad[0] as isize;
            let y0 = (y * s.stride[1]) as isize - s.pad[1] as isize;
            let x0 = (x * s.stride[2]) as isize - s.pad[2] as isize;
            let span = |i: usize| (s.dilation[i] * (s.kernel[i] - 1)) as isize;
            let interior = z0 >= 0
                && y0 >= 0
                && x0 >= 0
                && z0 + span(0) < id as isize
                && y0 + span(1) < ih as isize
                && x0 + span(2) < iw as isize;
            if interior {
                let off = ((((b * id) as isize + z0) * ih as isize + y0) * iw as isize + x0)
                    * cp as isize;
                // In bounds: interior check above.
                let row = &mut ptrs[r * taps..(r + 1) * taps];
                for (p, &o) in row.iter_mut().zip(&self.tap_off) {
                    *p = base.wrapping_offset(off + o);
                }
            } else {
                let mut t = 0;
                for td in 0..kd {
                    let iz = z0 + (td * s.dilation[0]) as isize;
                    for ty in 0..kh {
                        let iy = y0 + (ty * s.dilation[1]) as isize;
                        for tx in 0..kw {
                            let ix = x0 + (tx * s.dilation[2]) as isize;
                            let inside = iz >= 0
                                && iy >= 0
                                && ix >= 0
                                && iz < id as isize
                                && iy < ih as isize
                                && ix < iw as isize;
                            ptrs[r * taps + t] = if inside {
                                let off = (((b * id) as isize + iz) * ih as isize + iy)
                                    * iw as isize
                                    + ix;
                                base.wrapping_offset(off * cp as isize)
                            } else {
                                self.zrow.as_ptr()
                            };
                            t += 1;
                        }
                    }
                }
            }
        }
        for r in rows..mr {
            ptrs.copy_within(0..taps, r * taps);
        }
    }

    fn run_range(&self, mb: usize, me: usize, sink: &dyn TileSink) {
        let mr = self.path.mr();
        let nbmax = self.path.nb();
        let taps = self.w.taps();
        let cg = self.w.groups();
        let panel = self.w.panel();
        let nblk = self.w.blocks();
        let narrow = self.w.cout <= NARROW;
        let mut ptrs = vec![std::ptr::null::<u8>(); taps * mr];
        let mut acc = [0i32; ACC_TILE];
        // The AVX2 sign kernel sums (a - 128) * w: correct with zp - 128 instead of zp.
        let sign = self.path == Path::Avx2 && !self.w.has_min;
        let zp = self.zp as i32 - if sign { 128 } else { 0 };
        let mut m0 = mb;
        while m0 < me {
            let rows = mr.min(me - m0);
            self.fill_ptrs(m0, rows, mr, &mut ptrs);
            let mut nb0 = 0;
            while nb0 < nblk {
                let nbs = nbmax.min(nblk - nb0);
                let wp = &self.w.data[nb0 * panel..];
                // SAFETY: every pointer in `ptrs` addresses `cin_pad` readable bytes (input or zrow),
                // `wp` holds `nbs` panels, `acc` holds mr x 32 values; the path is available.
                unsafe {
                    micro(
                        self.path, &ptrs, mr, taps, cg, wp, panel, nbs, narrow, sign, &mut acc,
                    );
                }
                let n0 = nb0 * 16;
                let ncols = (nbs * 16).min(self.w.cout - n0);
                for r in 0..rows {
                    for j in 0..ncols {
                        acc[r * ACC_LD + j] -= zp * self.w.wsum[n0 + j];
                    }
                }
                sink.write(m0, rows, n0, ncols, &acc, ACC_LD);
                nb0 += nbs;
            }
            m0 += rows;
        }
    }
}

/// Dispatches one tile to the path's micro-kernel. `sign`: on [`Path::Avx2`], the sign kernel
/// (weights without -128; it sums `(a - 128) * w`), else the split kernel.
///
/// # Safety
/// Pointers in `ptrs` (`mr * taps`, row-major) must each address `4 * cg` readable bytes; `w` must hold
/// `nbs` panels of `panel` bytes; `path` must be available on this CPU.
#[allow(clippy::too_many_arguments)]
unsafe fn micro(
    path: Path,
    ptrs: &[*const u8],
    mr: usize,
    taps: usize,
    cg: usize,
    w: &[i8],
    panel: usize,
    nbs: usize,
    narrow: bool,
    sign: bool,
    acc: &mut [i32; ACC_TILE],
) {
    debug_assert!(mr <= MR_MAX && ptrs.len() >= taps * mr && w.len() >= nbs * panel);
    match path {
        #[cfg(target_arch = "x86_64")]
        Path::Avx512Vnni => unsafe {
            if narrow {
                x86::avx512_n8::<8>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else if nbs == 2 {
                x86::avx512::<8, 2>(ptrs.as_ptr(), taps, cg, w.as_ptr(), panel, acc.as_mut_ptr())
            } else {
                x86::avx512::<8, 1>(ptrs.as_ptr(), taps, cg, w.as_ptr(), panel, acc.as_mut_ptr())
            }
        },
        #[cfg(target_arch = "x86_64")]
        Path::AvxVnni => unsafe {
            x86::avxvnni::<6>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
        },
        #[cfg(target_arch = "x86_64")]
        Path::Avx2 => unsafe {
            if sign && narrow {
                x86::avx2_sign_n8::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else if sign {
                x86::avx2_sign::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else {
                x86::avx2::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            }
        },
        _ => scalar_micro(ptrs, mr, taps, cg, w, panel, nbs, acc),
    }
}

#[allow(clippy::too_many_arguments)]
fn scalar_micro(
    ptrs: &[*const u8],
    mr: usize,
    taps: usize,
    cg: usize,
    w: &[i8],
    panel: usize,
    nbs: usize,
    acc: &mut [i32; ACC_TILE],
) {
    for r in 0..mr {
        for nb in 0..nbs {
            let mut a32 = [0i32; 16];
            for t in 0..taps {
                // SAFETY: the caller guarantees each pointer addresses 4 * cg bytes.
                let a = unsafe { std::slice::from_raw_parts(ptrs[r * taps + t], 4 * cg) };
                let wt = &w[nb * panel + t * cg * 64..][..cg * 64];
                for g in 0..cg {
                    let a4 = &a[g * 4..g * 4 + 4];
                    let w64 = &wt[g * 64..g * 64 + 64];
                    for j in 0..16 {
                        let mut s = 0i32;
                        for q in 0..4 {
                            s += a4[q] as i32 * w64[j * 4 + q] as i32;
                        }
                        a32[j] += s;
                    }
                }
            }
            acc[r * ACC_LD + nb * 16..r * ACC_LD + nb * 16 + 16].copy_from_slice(&a32);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// AVX-512 VNNI: `MR` rows x `NB` blocks of 16 channels, accumulators in zmm registers.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx512f, avx512bw, avx512vnni.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn avx512<const MR: usize, const NB: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        panel: usize,
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); NB]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    let w1 = if NB == 2 {
                        _mm512_loadu_si512(wt.add(panel + g * 64) as *const __m512i)
                    } else {
                        w0
                    };
                    for r in 0..MR {
                        let a = _mm512_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r][0] = _mm512_dpbusd_epi32(acc[r][0], a, w0);
                        if NB == 2 {
                            acc[r][1] = _mm512_dpbusd_epi32(acc[r][1], a, w1);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm512_storeu_si512(acc_out.add(r * 32 + j * 16) as *mut __m512i, *v);
                }
            }
        }
    }

    /// AVX-512 VNNI on ymm (AVX-512VL) for at most 8 output channels: `MR` rows x 8 columns, the
    /// first half of each packed 16-column group.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx512f, avx512vl, avx512vnni.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub unsafe fn avx512_n8<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [_mm256_setzero_si256(); MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r] = _mm256_dpbusd_epi32(acc[r], a, w0);
                    }
                }
            }
            for (r, v) in acc.iter().enumerate() {
                _mm256_storeu_si256(acc_out.add(r * 32) as *mut __m256i, *v);
            }
        }
    }

    /// AVX-VNNI (VEX, 256-bit): `MR` rows x 16 channels (two ymm per row).
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2, avxvnni.
    #[target_feature(enable = "avx2,avxvnni")]
    pub unsafe fn avxvnni<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r][0] = _mm256_dpbusd_avx_epi32(acc[r][0], a, w0);
                        acc[r][1] = _mm256_dpbusd_avx_epi32(acc[r][1], a, w1);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }

    /// AVX2 with `vpmaddubsw` made exact by moving the activation to the signed range and the
    /// sign onto the weights (see the module doc): `vpmaddubsw(|a - 128|, sign(w, a - 128))`,
    /// pairs at most 2 x 128 x 127 = 32512, widened by `vpmaddwd` by 1. Sums `(a - 128) * w`.
    /// `MR` rows x 16 channels.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2; no weight may be -128.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2_sign<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        // a - 128 as i8 (the top bit flipped), and its magnitude 0..=128 as u8.
                        let s = _mm256_xor_si256(a, flip);
                        let u = _mm256_abs_epi8(s);
                        for (h, wv) in [w0, w1].into_iter().enumerate() {
                            let pr = _mm256_maddubs_epi16(u, _mm256_sign_epi8(wv, s));
                            acc[r][h] = _mm256_add_epi32(acc[r][h], _mm256_madd_epi16(pr, ones));
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }

    /// [`avx2_sign`] for at most 8 output channels: `MR` rows x 8 columns (one ymm per row, the
    /// first half of each packed 16-column group), half the work of the 16-column tile there.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2; no weight may be -128.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2_sign_n8<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [_mm256_setzero_si256(); MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        let s = _mm256_xor_si256(a, flip);
                        let pr = _mm256_maddubs_epi16(_mm256_abs_epi8(s), _mm256_sign_epi8(w0, s));
                        acc[r] = _mm256_add_epi32(acc[r], _mm256_madd_epi16(pr, ones));
                    }
                }
            }
            for (r, v) in acc.iter().enumerate() {
                _mm256_storeu_si256(acc_out.add(r * 32) as *mut __m256i, *v);
            }
        }
    }

    /// AVX2 with `vpmaddubsw` made exact by splitting each activation byte into its low 7 bits
    /// and its top bit (see the module doc): `MR` rows x 16 channels.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let lo_mask = _mm256_set1_epi8(0x7f);
            let hi_mask = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        let lo = _mm256_and_si256(a, lo_mask);
                        let hi = _mm256_and_si256(a, hi_mask);
                        for (h, wv) in [w0, w1].into_iter().enumerate() {
                            let pl = _mm256_maddubs_epi16(lo, wv);
                            let ph = _mm256_maddubs_epi16(hi, wv);
                            let s = _mm256_add_epi32(
                                _mm256_madd_epi16(pl, ones),
                                _mm256_madd_epi16(ph, ones),
                            );
                            acc[r][h] = _mm256_add_epi32(acc[r][h], s);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Row kernels ([`Path::Avx512Rows`]): AVX-512 VNNI over a zero-point-padded copy of the input,
// output pixels packed into the 16 lanes when there are fewer than 16 output channels, and a
// vectorised epilogue fused into the kernel.

/// Output lanes per pixel of the row kernels: one 16-lane vector holds `16 / cb` pixels.
pub fn row_cb(cout: usize) -> usize {
    match cout {
        1 => 1,
        2..=4 => 4,
        5..=8 => 8,
        _ => 16,
    }
}

/// Whether [`Path::Avx512Rows`] runs `shape` with its row kernels (else with the tile kernels
/// of [`Path::Avx512Vnni`]).
pub fn rows_supported(shape: &ConvShape) -> bool {
    if shape.validate().is_err() {
        return false;
    }
    let cp = shape.cin_pad();
    let cb = row_cb(shape.cout);
    let step = shape.stride[2] * cp;
    match cb {
        // The P pixels' bytes of one tap must lie in one 64-byte load.
        4 | 8 => (16 / cb - 1) * step + cp <= 64,
        _ => true,
    }
}

/// Residual operand of the fused epilogue.
#[derive(Clone, Copy)]
pub(crate) enum RowRes<'a> {
    None,
    /// u8 channels-last `[m][round_up4(cout)]`, real = scale * (q - zp).
    U8 {
        data: &'a [u8],
        scale: f32,
        zp: u8,
    },
    /// f32 channels-first `[b][cout][s]`.
    F32(&'a [f32]),
}

/// Destination of the fused epilogue.
#[derive(Clone, Copy)]
pub(crate) enum RowOut {
    /// The corrected i32 accumulators, dense `[m][cout]` (tests, benches; no epilogue).
    I32(SyncPtr<i32>),
    /// u8 channels-last `[m][round_up4(cout)]`, q = clamp(v / scale + zp + 0.5) truncated.
    U8 {
        ptr: SyncPtr<u8>,
        scale: f32,
        zp: u8,
    },
    /// f32 channels-first `[b][cout][s]`.
    F32(SyncPtr<f32>),
}

/// The epilogue of the row kernels: `post(act(acc * mult[n] + bias[n]) + residual)`, where an
/// activation is the slope applied to negative values (`Some(0.0)` = ReLU, `None` = identity).
pub(crate) struct RowEpi<'a> {
    pub mult: &'a [f32],
    pub bias: &'a [f32],
    pub act: Option<f32>,
    pub post: Option<f32>,
    pub residual: RowRes<'a>,
    pub out: RowOut,
    /// Output positions per batch item (`od * oh * ow`).
    pub spatial: usize,
}

/// Input of [`conv_rows`].
#[derive(Clone, Copy)]
pub(crate) enum RowInput<'a> {
    /// u8 channels-last `N D H W cin_pad`.
    U8(&'a [u8]),
    /// f32 channels-first `N C D H W`, quantised (scale, the call's zero point) while padding.
    F32 { data: &'a [f32], scale: f32 },
    /// Assembled from parts (batch items / channel ranges) while quantising and padding: no
    /// concatenated tensor is made. Every (batch item, channel) must be covered once.
    Parts(&'a [Src<'a>]),
}

/// Values of one [`Src`].
#[derive(Clone, Copy)]
pub(crate) enum SrcData<'a> {
    /// f32 channels-first `(c, D, H, W)` of one batch item.
    F32(&'a [f32]),
    /// u8 channels-last `(D, H, W, cp)` of one batch item, value = q - zp.
    U8 { data: &'a [u8], cp: usize, zp: u8 },
    /// The group-wise correlation volume of left / right f32 features `(C, H, W)` of one batch
    /// item, computed here (as `crate::ops::gwc_volume`): channel `g`, depth `d`:
    /// `mean over the channels c of group g of left[c, y, x] * right[c, y, x - d]`, 0 for
    /// `x < d`. The conv's depth is the number of levels.
    Gwc {
        left: &'a [f32],
        right: &'a [f32],
        channels: usize,
    },
}

/// Channels `c0..c0 + c` of batch item `b` of a conv input: `q = clamp(x * mul + add)`
/// truncated, `x` the f32 value (or u8 minus its zero point); `mul`, `add` include the target
/// quantisation (`add` its zero point + 0.5).
#[derive(Clone, Copy)]
pub(crate) struct Src<'a> {
    pub b: usize,
    pub c0: usize,
    pub c: usize,
    pub data: SrcData<'a>,
    pub mul: f32,
    pub add: f32,
}

/// Zero-point-padded channels-last copy of the input (`(D + 2pd) (H + 2ph) (W + 2pw)`), with
/// slack at the end for the over-reads of the last tile.
struct Padded {
    data: Vec<u8>,
}

/// Bytes a tile may read past the last row (128 pixels of the widest step, plus a vector).
fn pad_slack(shape: &ConvShape) -> usize {
    128 * shape.stride[2] * shape.cin_pad() + 256
}

thread_local! {
    /// The buffer of the last [`Padded`] dropped on this thread.
    static PAD_CACHE: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl Drop for Padded {
    fn drop(&mut self) {
        let data = std::mem::take(&mut self.data);
        PAD_CACHE.with(|c| {
            let mut c = c.borrow_mut();
            if data.capacity() > c.capacity() {
                *c = data;
            }
        });
    }
}

/// Runs `f(begin, end)` over `0..n` in chunks claimed by `threads` workers (the caller and
/// rayon's pool) from a shared counter, so that a worker slowed down by other processes on
/// the machine takes fewer chunks instead of delaying the whole call (about 8 chunks per
/// worker).
fn par_chunks(n: usize, threads: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let threads = threads.clamp(1, 16).min(n).max(1);
    if threads == 1 {
        f(0, n);
        return;
    }
    let chunk = n.div_ceil(threads * 8).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let work = || {
        loop {
            let b = next.fetch_add(chunk, std::sync::atomic::Ordering::Relaxed);
            if b >= n {
                break;
            }
            f(b, (b + chunk).min(n));
        }
    };
    let work = &work;
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(move |_| work());
        }
        work();
    });
}

/// [`par_chunks`] over `0..na` with `fa`, then over `0..nb` with `fb`, in one parallel region
/// (a worker passes to `fb` once every `fa` chunk is done).
fn par_two(
    na: usize,
    fa: &(dyn Fn(usize, usize) + Sync),
    nb: usize,
    fb: &(dyn Fn(usize, usize) + Sync),
    threads: usize,
) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = threads.clamp(1, 16).min(na.max(nb)).max(1);
    if threads == 1 {
        fa(0, na);
        fb(0, nb);
        return;
    }
    let ca = na.div_ceil(threads * 8).max(1);
    let cb = nb.div_ceil(threads * 8).max(1);
    let (next_a, done_a, next_b) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicUsize::new(0),
    );
    let work = || {
        loop {
            let b = next_a.fetch_add(ca, Ordering::Relaxed);
            if b >= na {
                break;
            }
            let e = (b + ca).min(na);
            fa(b, e);
            done_a.fetch_add(e - b, Ordering::Release);
        }
        let mut spins = 0u32;
        while done_a.load(Ordering::Acquire) < na {
            spins += 1;
            if spins < 2000 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        loop {
            let b = next_b.fetch_add(cb, Ordering::Relaxed);
            if b >= nb {
                break;
            }
            fb(b, (b + cb).min(nb));
        }
    };
    let work = &work;
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(move |_| work());
        }
        work();
    });
}

/// Where the padded input lives, for the second phase of [`padded_rows`].
#[derive(Clone, Copy)]
struct PadGeom {
    base: SyncPtr<u8>,
    hp: usize,
    wp: usize,
    dp: usize,
}

/// A second parallel phase after the padded fill: (rows, `f(geom, begin, end)`).
type Then<'a> = Option<(usize, &'a (dyn Fn(PadGeom, usize, usize) + Sync))>;

/// Fills one input row: `(b, z, y, row)`.
type RowFill<'a> = dyn Fn(usize, usize, usize, &mut [u8]) + Sync + 'a;

/// A padded buffer filled with the zero point, and `f(b, z, y, row)` run for every input row
/// (its `W x cin_pad` bytes inside the padding), the rows split over `threads`.
fn padded_rows(shape: &ConvShape, zp: u8, threads: usize, f: &RowFill, then: Then) -> Padded {
    let [id, ih, iw] = shape.input;
    let [pd, ph, pw] = shape.pad;
    let cp = shape.cin_pad();
    let (dp, hp, wp) = (id + 2 * pd, ih + 2 * ph, iw + 2 * pw);
    let len = shape.batch * dp * hp * wp * cp;
    // Reuse the last padded buffer of this thread (fresh large allocations cost page faults).
    let mut data = PAD_CACHE.with(|c| std::mem::take(&mut *c.borrow_mut()));
    // Only the padding is set here (the rows are all written by `f`): no memset of the whole
    // buffer when it is reused.
    let total = len + pad_slack(shape);
    if data.len() < total {
        data.resize(total, zp);
    } else {
        data.truncate(total);
    }
    data[len..].fill(zp);
    let (plane, prow) = (hp * wp * cp, wp * cp);
    for b in 0..shape.batch {
        for z in 0..dp {
            let p0 = (b * dp + z) * plane;
            if z < pd || z >= pd + id {
                data[p0..p0 + plane].fill(zp);
                continue;
            }
            for y in (0..ph).chain(ph + ih..hp) {
                data[p0 + y * prow..p0 + (y + 1) * prow].fill(zp);
            }
        }
    }
    let n = shape.batch * id * ih;
    let ptr = SyncPtr(data.as_mut_ptr());
    let geom = PadGeom {
        base: SyncPtr(data.as_mut_ptr()),
        hp,
        wp,
        dp,
    };
    let run = move |r0: usize, r1: usize| {
        let ptr = ptr;
        for r in r0..r1 {
            let (y, z, b) = (r % ih, (r / ih) % id, r / (ih * id));
            let start = ((b * dp + z + pd) * hp + y + ph) * wp * cp;
            // SAFETY: each padded row is a disjoint range inside `data`, which outlives the
            // threads.
            let full = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(start), wp * cp) };
            let (left, rest) = full.split_at_mut(pw * cp);
            let (row, right) = rest.split_at_mut(iw * cp);
            left.fill(zp);
            right.fill(zp);
            f(b, z, y, row);
        }
    };
    match then {
        None => par_chunks(n, threads, &run),
        Some((nb, conv)) => {
            let conv = move |b: usize, e: usize| conv(geom, b, e);
            par_two(n, &run, nb, &conv, threads);
        }
    }
    Padded { data }
}

/// The padded u8 input of [`conv_rows`] from parts (see [`RowInput::Parts`]).
fn fill_padded(
    shape: &ConvShape,
    srcs: &[Src],
    zp: u8,
    threads: usize,
    then: Then,
) -> Result<Padded, String> {
    let [id, ih, iw] = shape.input;
    let cp = shape.cin_pad();
    let plane = id * ih * iw;
    let mut covered = vec![0u8; shape.batch * shape.cin];
    for s in srcs {
        let len_ok = match s.data {
            SrcData::F32(d) => d.len() == s.c * plane,
            SrcData::U8 { data, cp: scp, .. } => scp >= s.c && data.len() == plane * scp,
            SrcData::Gwc {
                left,
                right,
                channels,
            } => {
                let hw = ih * iw;
                s.c > 0
                    && channels % s.c == 0
                    && left.len() == channels * hw
                    && right.len() == channels * hw
            }
        };
        if s.b >= shape.batch || s.c0 + s.c > shape.cin || !len_ok {
            return Err("conv input part does not fit the convolution".into());
        }
        for ci in s.c0..s.c0 + s.c {
            covered[s.b * shape.cin + ci] += 1;
        }
    }
    if covered.iter().any(|&n| n != 1) {
        return Err("conv input parts do not cover every channel once".into());
    }
    #[cfg(target_arch = "x86_64")]
    let simd = Path::Avx512Rows.is_available();
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| {
        // One input row of every channel, as u8, then interleaved into `row`.
        let mut tmp = vec![0u8; cp * iw];
        let off = (z * ih + y) * iw;
        for s in srcs.iter().filter(|s| s.b == b) {
            for k in 0..s.c {
                let dst = &mut tmp[(s.c0 + k) * iw..(s.c0 + k + 1) * iw];
                match s.data {
                    SrcData::F32(d) => {
                        let src = &d[k * plane + off..][..iw];
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; equal lengths.
                            unsafe { x86rows::quantize_plain(dst, src, s.mul, s.add) };
                            continue;
                        }
                        for (q, v) in dst.iter_mut().zip(src) {
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
                    }
                    SrcData::U8 {
                        data: u,
                        cp: scp,
                        zp: szp,
                    } => {
                        let src = &u[off * scp..(off + iw) * scp];
                        let z0 = szp as f32;
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; src holds iw pixels of scp bytes.
                            unsafe {
                                x86rows::requantize_channel(dst, src, scp, k, z0, s.mul, s.add)
                            };
                            continue;
                        }
                        for (q, px) in dst.iter_mut().zip(src.chunks_exact(scp)) {
                            let v = px[k] as f32 - z0;
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
                    }
                    SrcData::Gwc {
                        left,
                        right,
                        channels,
                    } => {
                        // Level d = z, group k; same order of operations as ops::gwc_volume.
                        let cg = channels / s.c;
                        let inv = 1.0 / cg as f32;
                        let (d, hw) = (z, ih * iw);
                        let mut acc = vec![0f32; iw];
                        if d < iw {
                            for cc in k * cg..(k + 1) * cg {
                                let lr = &left[cc * hw + y * iw + d..cc * hw + (y + 1) * iw];
                                let rr = &right[cc * hw + y * iw..cc * hw + (y + 1) * iw - d];
                                for ((o, l), r) in acc[d..].iter_mut().zip(lr).zip(rr) {
                                    *o += *l * *r;
                                }
                            }
                        }
                        for v in acc.iter_mut() {
                            *v *= inv;
                        }
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; equal lengths.
                            unsafe { x86rows::quantize_plain(dst, &acc, s.mul, s.add) };
                            continue;
                        }
                        for (q, v) in dst.iter_mut().zip(&acc) {
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if simd {
            // SAFETY: AVX-512 available; tmp is cp x iw, row iw x cp.
            unsafe { x86rows::interleave(row, &tmp, cp, iw) };
            return;
        }
        for ci in 0..cp {
            for px in 0..iw {
                row[px * cp + ci] = tmp[ci * iw + px];
            }
        }
    };
    Ok(padded_rows(shape, zp, threads, &fill, then))
}

/// Quantises f32 channels-first `N C D H W` into the padded u8 channels-last layout of
/// [`pad_input`] in one pass: `q = clamp(v / scale + zp + 0.5)` truncated, as
/// `QParams::quantize`; the padding channels hold 0.
fn quantize_padded(
    shape: &ConvShape,
    x: &[f32],
    scale: f32,
    zp: u8,
    threads: usize,
    then: Then,
) -> Padded {
    let [id, ih, iw] = shape.input;
    let (c, cp) = (shape.cin, shape.cin_pad());
    let inv = 1.0 / scale;
    let zpf = zp as f32 + 0.5;
    let plane = id * ih * iw;
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| {
        let src = |ci: usize| &x[(b * c + ci) * plane + (z * ih + y) * iw..][..iw];
        #[cfg(target_arch = "x86_64")]
        if Path::Avx512Rows.is_available() {
            // SAFETY: AVX-512 available; `row` holds iw * cp bytes.
            unsafe { x86rows::quantize_row(row, cp, c, &src, inv, zpf) };
            return;
        }
        for ci in 0..cp {
            if ci >= c {
                for px in 0..iw {
                    row[px * cp + ci] = 0;
                }
                continue;
            }
            for (px, v) in src(ci).iter().enumerate() {
                row[px * cp + ci] = (v * inv + zpf).clamp(0.0, 255.0) as u8;
            }
        }
    };
    padded_rows(shape, zp, threads, &fill, then)
}

fn pad_input(shape: &ConvShape, input: &[u8], zp: u8, threads: usize, then: Then) -> Padded {
    let [id, ih, iw] = shape.input;
    let row = iw * shape.cin_pad();
    let fill = |b: usize, z: usize, y: usize, dst: &mut [u8]| {
        let src = ((b * id + z) * ih + y) * row;
        dst.copy_from_slice(&input[src..src + row]);
    };
    padded_rows(shape, zp, threads, &fill, then)
}

/// Weights of the row kernels: for `cout <= 8`, `[taps][cin_pad/4][16 lanes][4]` with lane
/// `p * cb + j` holding output channel `j` (replicated over the packed pixels `p`); for more
/// channels the tile packing itself.
fn row_weights(w: &PackedWeights) -> Vec<i8> {
    let cb = row_cb(w.cout);
    if cb == 16 {
        return Vec::new();
    }
    let (taps, cg) = (w.taps(), w.groups());
    let mut r = vec![0i8; taps * cg * 64];
    for tg in 0..taps * cg {
        for lane in 0..16 {
            let j = lane % cb;
            r[tg * 64 + lane * 4..tg * 64 + lane * 4 + 4]
                .copy_from_slice(&w.data[tg * 64 + j * 4..tg * 64 + j * 4 + 4]);
        }
    }
    r
}

/// The row-kernel convolution of a u8 channels-last input (unpadded; `N D H W cin_pad`):
/// runs the fused epilogue `epi` on every output vector. Needs [`Path::Avx512Rows`] available
/// and [`rows_supported`].
pub(crate) fn conv_rows(
    shape: &ConvShape,
    input: RowInput,
    zp: u8,
    w: &PackedWeights,
    threads: usize,
    epi: &RowEpi,
) -> Result<(), String> {
    shape.validate()?;
    if !Path::Avx512Rows.is_available() {
        return Err("kernel path avx512-rows not available on this CPU".into());
    }
    if !rows_supported(shape) {
        return Err(format!("row kernels do not support {shape:?}"));
    }
    if w.cout != shape.cout || w.cin != shape.cin || w.kernel != shape.kernel {
        return Err(format!(
            "packed weights ({} -> {}, {:?}) do not fit {shape:?}",
            w.cin, w.cout, w.kernel
        ));
    }
    let m = shape.m();
    let cout = shape.cout;
    let cp_out = round_up4(cout);
    match epi.residual {
        RowRes::U8 { data, .. } if data.len() != m * cp_out => {
            return Err("residual size differs from output".into());
        }
        RowRes::F32(d) if d.len() != m * cout => {
            return Err("residual size differs from output".into());
        }
        _ => {}
    }
    if !matches!(epi.out, RowOut::I32(_)) && (epi.mult.len() != cout || epi.bias.len() != cout) {
        return Err("epilogue: mult/bias length differs from cout".into());
    }
    if epi.spatial * shape.batch != m {
        return Err("epilogue: spatial size differs from the output".into());
    }
    let rw = row_weights(w);
    let o = shape.output();
    let rows = shape.batch * o[0] * o[1];
    #[cfg(target_arch = "x86_64")]
    let conv = |g: PadGeom, r0: usize, r1: usize| {
        // SAFETY: the path is available (checked above); the padded buffer is filled (first
        // phase) and has the slack the tiles over-read; outputs are written at disjoint
        // positions per row.
        unsafe { x86rows::run_rows(shape, g, zp, w, &rw, epi, r0, r1) }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let conv = |_: PadGeom, _: usize, _: usize| {};
    let then: Then = Some((rows, &conv));
    let _padded = match input {
        RowInput::U8(input) => {
            if input.len() != shape.input_len() {
                return Err(format!(
                    "input has {} bytes, {shape:?} needs {}",
                    input.len(),
                    shape.input_len()
                ));
            }
            pad_input(shape, input, zp, threads, then)
        }
        RowInput::F32 { data, scale } => {
            if data.len() * shape.cin_pad() != shape.input_len() * shape.cin {
                return Err(format!(
                    "input has {} values, {shape:?} needs {}",
                    data.len(),
                    shape.input_len() / shape.cin_pad() * shape.cin
                ));
            }
            quantize_padded(shape, data, scale, zp, threads, then)
        }
        RowInput::Parts(srcs) => fill_padded(shape, srcs, zp, threads, then)?,
    };
    #[cfg(target_arch = "x86_64")]
    {
        Ok(())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (padded, rw, threads, epi);
        Err("row kernels need x86-64".into())
    }
}

#[cfg(target_arch = "x86_64")]
mod x86rows {
    use super::*;
    use std::arch::x86_64::*;

    /// Lane-replicated per-block epilogue constants.
    struct Lanes {
        zpw: Vec<[i32; 16]>,
        mult: Vec<[f32; 16]>,
        bias: Vec<[f32; 16]>,
        /// Lanes whose channel is < cout (per block).
        chmask: Vec<u16>,
        /// Lanes whose channel is < round_up4(cout) (per block).
        cpmask: Vec<u16>,
        /// Lane (p, j) -> (n0 + j) * S + p (channels-first f32 operands), per block.
        cf_idx: Vec<[i32; 16]>,
        /// Lane (p, j) -> p * cout + j (dense i32 output).
        i32_idx: [i32; 16],
        /// Lane p -> p * round_up4(cout) (one-channel u8 operands).
        u8_idx: [i32; 16],
        /// u8 output: 1 / scale and zp + 0.5.
        inv_out: f32,
        zpf_out: f32,
    }

    fn lanes(w: &PackedWeights, zp: u8, epi: &RowEpi) -> Lanes {
        let cb = row_cb(w.cout);
        let nblk = w.cout.div_ceil(16);
        let cp = round_up4(w.cout);
        let mut l = Lanes {
            zpw: vec![[0; 16]; nblk],
            mult: vec![[0.0; 16]; nblk],
            bias: vec![[0.0; 16]; nblk],
            chmask: vec![0; nblk],
            cpmask: vec![0; nblk],
            cf_idx: (0..nblk)
                .map(|b| {
                    std::array::from_fn(|lane| {
                        ((b * 16 + lane % cb) * epi.spatial + lane / cb) as i32
                    })
                })
                .collect(),
            i32_idx: std::array::from_fn(|lane| ((lane / cb) * w.cout + lane % cb) as i32),
            u8_idx: std::array::from_fn(|lane| (lane * cp) as i32),
            inv_out: 1.0,
            zpf_out: 0.5,
        };
        if let RowOut::U8 { scale, zp, .. } = epi.out {
            l.inv_out = 1.0 / scale;
            l.zpf_out = zp as f32 + 0.5;
        }
        let has_epi = !matches!(epi.out, RowOut::I32(_));
        for b in 0..nblk {
            for lane in 0..16 {
                let n = b * 16 + lane % cb;
                if n < w.cout {
                    l.zpw[b][lane] = zp as i32 * w.wsum[n];
                    if has_epi {
                        l.mult[b][lane] = epi.mult[n];
                        l.bias[b][lane] = epi.bias[n];
                    }
                    l.chmask[b] |= 1 << lane;
                }
                if n < cp {
                    l.cpmask[b] |= 1 << lane;
                }
            }
        }
        l
    }

    /// One row of [`super::quantize_padded`]: 16 pixels at a time, 4 channels packed into
    /// each dword, stored with a dword scatter (`cp` bytes per pixel).
    ///
    /// # Safety
    /// AVX-512 F/BW available; `row.len() == src(0).len() * cp`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn quantize_row<'s>(
        row: &mut [u8],
        cp: usize,
        c: usize,
        src: &dyn Fn(usize) -> &'s [f32],
        inv: f32,
        zpf: f32,
    ) {
        let w = row.len() / cp;
        let srcs: Vec<&[f32]> = (0..c).map(src).collect();
        unsafe {
            let vinv = _mm512_set1_ps(inv);
            let vzp = _mm512_set1_ps(zpf);
            let zero = _mm512_setzero_ps();
            let top = _mm512_set1_ps(255.0);
            let idx: [i32; 16] = std::array::from_fn(|l| (l * cp / 4) as i32);
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const __m512i);
            let mut x0 = 0;
            while x0 < w {
                let n = (w - x0).min(16);
                let k: u16 = if n == 16 {
                    0xffff
                } else {
                    ((1u32 << n) - 1) as u16
                };
                for g in 0..cp / 4 {
                    let mut d = _mm512_setzero_si512();
                    for q in 0..4 {
                        let ci = g * 4 + q;
                        if ci >= c {
                            break;
                        }
                        let v = _mm512_maskz_loadu_ps(k, srcs[ci].as_ptr().add(x0));
                        let t = _mm512_add_ps(_mm512_mul_ps(v, vinv), vzp);
                        let t = _mm512_min_ps(_mm512_max_ps(t, zero), top);
                        let qv = _mm512_cvttps_epi32(t);
                        // 0..=255: the four bytes do not overlap.
                        d = _mm512_or_si512(
                            d,
                            _mm512_sll_epi32(qv, _mm_cvtsi32_si128(q as i32 * 8)),
                        );
                    }
                    let base = row.as_mut_ptr().add(x0 * cp + g * 4);
                    if cp == 4 {
                        _mm512_mask_storeu_epi32(base as *mut i32, k, d);
                    } else {
                        _mm512_mask_i32scatter_epi32::<4>(base as *mut i32, k, idx, d);
                    }
                }
                x0 += 16;
            }
        }
    }

    /// `dst[i] = clamp(src[i] * mul + add, 0, 255)` truncated.
    ///
    /// # Safety
    /// AVX-512 F/BW available; `dst.len() == src.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn quantize_plain(dst: &mut [u8], src: &[f32], mul: f32, add: f32) {
        unsafe {
            let (vm, va) = (_mm512_set1_ps(mul), _mm512_set1_ps(add));
            let (zero, top) = (_mm512_setzero_ps(), _mm512_set1_ps(255.0));
            let n = dst.len().min(src.len());
            let mut i = 0;
            while i < n {
                let c = (n - i).min(16);
                let k: u16 = if c == 16 {
                    0xffff
                } else {
                    ((1u32 << c) - 1) as u16
                };
                let v = _mm512_maskz_loadu_ps(k, src.as_ptr().add(i));
                let t = _mm512_add_ps(_mm512_mul_ps(v, vm), va);
                let t = _mm512_min_ps(_mm512_max_ps(t, zero), top);
                let q = _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(t));
                _mm_mask_storeu_epi8(dst.as_mut_ptr().add(i) as *mut i8, k, q);
                i += 16;
            }
        }
    }

    /// `dst[px] = clamp((src[px * scp + k] - z0) * mul + add)` truncated, 16 pixels at a time
    /// (a dword gather, the byte shifted out).
    ///
    /// # Safety
    /// AVX-512 F/BW available; `src.len() == dst.len() * scp`, `k < scp`, `scp % 4 == 0`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn requantize_channel(
        dst: &mut [u8],
        src: &[u8],
        scp: usize,
        k: usize,
        z0: f32,
        mul: f32,
        add: f32,
    ) {
        unsafe {
            let idx: [i32; 16] = std::array::from_fn(|l| (l * scp + (k & !3)) as i32);
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const __m512i);
            let sh = _mm_cvtsi32_si128(8 * (k & 3) as i32);
            let ff = _mm512_set1_epi32(0xff);
            let (vz, vm, va) = (_mm512_set1_ps(z0), _mm512_set1_ps(mul), _mm512_set1_ps(add));
            let (zero, top) = (_mm512_setzero_ps(), _mm512_set1_ps(255.0));
            let n = dst.len();
            let mut i = 0;
            while i < n {
                let c = (n - i).min(16);
                let km: u16 = if c == 16 {
                    0xffff
                } else {
                    ((1u32 << c) - 1) as u16
                };
                let g = _mm512_mask_i32gather_epi32::<1>(
                    _mm512_setzero_si512(),
                    km,
                    idx,
                    src.as_ptr().add(i * scp) as *const i32,
                );
                let b = _mm512_and_si512(_mm512_srl_epi32(g, sh), ff);
                let v = _mm512_sub_ps(_mm512_cvtepi32_ps(b), vz);
                let t = _mm512_add_ps(_mm512_mul_ps(v, vm), va);
                let t = _mm512_min_ps(_mm512_max_ps(t, zero), top);
                let q = _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(t));
                _mm_mask_storeu_epi8(dst.as_mut_ptr().add(i) as *mut i8, km, q);
                i += 16;
            }
        }
    }

    /// `row[px * cp + ci] = tmp[ci * w + px]`, 16 pixels and 4 channels (a dword) at a time.
    ///
    /// # Safety
    /// AVX-512 F/BW available; `row.len() == tmp.len() == cp * w`, `cp % 4 == 0`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn interleave(row: &mut [u8], tmp: &[u8], cp: usize, w: usize) {
        debug_assert!(row.len() == cp * w && tmp.len() == cp * w);
        unsafe {
            let idx: [i32; 16] = std::array::from_fn(|l| (l * cp / 4) as i32);
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const __m512i);
            let mut x0 = 0;
            while x0 < w {
                let n = (w - x0).min(16);
                let k: u16 = if n == 16 {
                    0xffff
                } else {
                    ((1u32 << n) - 1) as u16
                };
                for g in 0..cp / 4 {
                    let mut d = _mm512_setzero_si512();
                    for q in 0..4 {
                        let b = _mm_maskz_loadu_epi8(
                            k,
                            tmp.as_ptr().add((g * 4 + q) * w + x0) as *const i8,
                        );
                        let v = _mm512_cvtepu8_epi32(b);
                        d = _mm512_or_si512(
                            d,
                            _mm512_sll_epi32(v, _mm_cvtsi32_si128(q as i32 * 8)),
                        );
                    }
                    let base = row.as_mut_ptr().add(x0 * cp + g * 4);
                    if cp == 4 {
                        _mm512_mask_storeu_epi32(base as *mut i32, k, d);
                    } else {
                        _mm512_mask_i32scatter_epi32::<4>(base as *mut i32, k, idx, d);
                    }
                }
                x0 += 16;
            }
        }
    }

    /// # Safety
    /// AVX-512 F/BW/VL/VNNI available; `padded` made by `pad_input` for `shape`; rows
    /// `r0..r1` of the output (row = (b, z, y)).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub(super) unsafe fn run_rows(
        shape: &ConvShape,
        p: PadGeom,
        zp: u8,
        w: &PackedWeights,
        rw: &[i8],
        epi: &RowEpi,
        r0: usize,
        r1: usize,
    ) {
        let [od, oh, ow] = shape.output();
        let cp = shape.cin_pad();
        let cb = row_cb(shape.cout);
        let np = 16 / cb;
        let step = shape.stride[2] * cp;
        let cg = cp / 4;
        let [kd, kh, kw] = shape.kernel;
        let mut tap_off = Vec::with_capacity(kd * kh * kw);
        for td in 0..kd {
            for ty in 0..kh {
                for tx in 0..kw {
                    let o = ((td * shape.dilation[0] * p.hp + ty * shape.dilation[1]) * p.wp
                        + tx * shape.dilation[2])
                        * cp;
                    tap_off.push(o as isize);
                }
            }
        }
        let lanes = lanes(w, zp, epi);
        let e = Epi {
            epi,
            l: &lanes,
            cout: shape.cout,
            cb,
        };
        let nblk = shape.cout.div_ceil(16);
        let panel = w.panel();
        let base = p.base.0 as *const u8;
        // Gather / permute indices.
        let lane_px: [i32; 16] = std::array::from_fn(|l| ((l / cb) * step / 4) as i32);
        let idx = unsafe { _mm512_loadu_si512(lane_px.as_ptr() as *const __m512i) };
        let gidx: [i32; 16] = std::array::from_fn(|l| (l * step) as i32);
        let gidx = unsafe { _mm512_loadu_si512(gidx.as_ptr() as *const __m512i) };
        // Bytes of one tap that the P pixels of a vector read (pixel-packed kernels).
        let span = (np - 1) * step + cp;
        let mode1 = if cg == 1 && step == 4 {
            0
        } else if step == 8 && cg <= 2 {
            1
        } else {
            2
        };
        for r in r0..r1 {
            let y = r % oh;
            let z = (r / oh) % od;
            let b = r / (oh * od);
            let row_off =
                (((b * p.dp + z * shape.stride[0]) * p.hp + y * shape.stride[1]) * p.wp) * cp;
            let m_row = r * ow;
            let mut x0 = 0;
            const T: usize = 8;
            while x0 < ow {
                let big = x0 + T * np <= ow;
                // SAFETY (all tiles): reads stay inside the padded buffer thanks to the slack.
                let a = unsafe { base.add(row_off + x0 * step) };
                unsafe {
                    match cb {
                        16 => {
                            let mut nb0 = 0;
                            while nb0 < nblk {
                                let wp = w.data.as_ptr().add(nb0 * panel);
                                if nblk - nb0 >= 2 {
                                    if big {
                                        let acc = tile16::<T, 2>(a, &tap_off, cg, step, wp, panel);
                                        e.store16::<T, 2>(&acc, m_row + x0, nb0, ow - x0);
                                    } else {
                                        let acc = tile16::<1, 2>(a, &tap_off, cg, step, wp, panel);
                                        e.store16::<1, 2>(&acc, m_row + x0, nb0, 1);
                                    }
                                    nb0 += 2;
                                } else {
                                    if big {
                                        let acc = tile16::<T, 1>(a, &tap_off, cg, step, wp, panel);
                                        e.store16::<T, 1>(&acc, m_row + x0, nb0, ow - x0);
                                    } else {
                                        let acc = tile16::<1, 1>(a, &tap_off, cg, step, wp, panel);
                                        e.store16::<1, 1>(&acc, m_row + x0, nb0, 1);
                                    }
                                    nb0 += 1;
                                }
                            }
                        }
                        1 => {
                            let wv = rw.as_ptr();
                            if big {
                                let acc = match mode1 {
                                    0 => tile1::<T, 0>(a, &tap_off, cg, step, wv, gidx),
                                    1 => tile1::<T, 1>(a, &tap_off, cg, step, wv, gidx),
                                    _ => tile1::<T, 2>(a, &tap_off, cg, step, wv, gidx),
                                };
                                e.store_packed::<T>(&acc, m_row + x0, ow - x0);
                            } else {
                                let acc = match mode1 {
                                    0 => tile1::<1, 0>(a, &tap_off, cg, step, wv, gidx),
                                    1 => tile1::<1, 1>(a, &tap_off, cg, step, wv, gidx),
                                    _ => tile1::<1, 2>(a, &tap_off, cg, step, wv, gidx),
                                };
                                e.store_packed::<1>(&acc, m_row + x0, ow - x0);
                            }
                        }
                        _ => {
                            let wv = rw.as_ptr();
                            let vs = step * np;
                            macro_rules! perm {
                                ($t:expr, $w:expr) => {
                                    tile_perm::<$t, $w>(a, &tap_off, cg, vs, wv, idx)
                                };
                            }
                            if big {
                                let acc = match span {
                                    0..=16 => perm!(T, 16),
                                    17..=32 => perm!(T, 32),
                                    _ => perm!(T, 64),
                                };
                                e.store_packed::<T>(&acc, m_row + x0, ow - x0);
                            } else {
                                let acc = match span {
                                    0..=16 => perm!(1, 16),
                                    17..=32 => perm!(1, 32),
                                    _ => perm!(1, 64),
                                };
                                e.store_packed::<1>(&acc, m_row + x0, ow - x0);
                            }
                        }
                    }
                }
                x0 += if big { T * np } else { np };
            }
        }
    }

    /// 16 output channels per vector (`NB` blocks), one pixel per accumulator row: `T`
    /// consecutive pixels `step` bytes apart, activations broadcast 4 bytes at a time.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile16<const T: usize, const NB: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        step: usize,
        w: *const i8,
        panel: usize,
    ) -> [[__m512i; NB]; T] {
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); NB]; T];
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    let w1 = if NB == 2 {
                        _mm512_loadu_si512(wt.add(panel + g * 64) as *const __m512i)
                    } else {
                        w0
                    };
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        let v = (at.add(i * step + g * 4) as *const i32).read_unaligned();
                        let av = _mm512_set1_epi32(v);
                        acc_i[0] = _mm512_dpbusd_epi32(acc_i[0], av, w0);
                        if NB == 2 {
                            acc_i[1] = _mm512_dpbusd_epi32(acc_i[1], av, w1);
                        }
                    }
                }
            }
            acc
        }
    }

    /// 4 or 8 output channels: `16 / cb` pixels per vector, their bytes loaded at once and
    /// spread over the lanes by `vpermd` (`idx`: lane -> dword of its pixel's group 0).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile_perm<const T: usize, const W: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        vstep: usize,
        w: *const i8,
        idx: __m512i,
    ) -> [__m512i; T] {
        unsafe {
            let mut acc = [_mm512_setzero_si512(); T];
            let one = _mm512_set1_epi32(1);
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wt = w.add(t * cg * 64);
                let mut ig = idx;
                for g in 0..cg {
                    let wv = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        // Only the first W bytes are indexed: a narrower load splits fewer lines.
                        let p = at.add(i * vstep);
                        let v = match W {
                            16 => _mm512_zextsi128_si512(_mm_loadu_si128(p as *const __m128i)),
                            32 => _mm512_zextsi256_si512(_mm256_loadu_si256(p as *const __m256i)),
                            _ => _mm512_loadu_si512(p as *const __m512i),
                        };
                        let av = _mm512_permutexvar_epi32(ig, v);
                        *acc_i = _mm512_dpbusd_epi32(*acc_i, av, wv);
                    }
                    ig = _mm512_add_epi32(ig, one);
                }
            }
            acc
        }
    }

    /// One output channel: 16 pixels per vector, lane = pixel. MODE 0: 4-byte pixels (one
    /// load); 1: 8-byte steps (two loads and `vpermt2d`); 2: gather.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile1<const T: usize, const MODE: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        step: usize,
        w: *const i8,
        gidx: __m512i,
    ) -> [__m512i; T] {
        unsafe {
            let mut acc = [_mm512_setzero_si512(); T];
            let even: [i32; 16] = std::array::from_fn(|l| 2 * l as i32);
            let even = _mm512_loadu_si512(even.as_ptr() as *const __m512i);
            let one = _mm512_set1_epi32(1);
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wt = w.add(t * cg * 64);
                let mut ig = even;
                for g in 0..cg {
                    let wv = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        let ai = at.add(i * 16 * step);
                        let av = match MODE {
                            0 => _mm512_loadu_si512(ai as *const __m512i),
                            1 => {
                                let lo = _mm512_loadu_si512(ai as *const __m512i);
                                let hi = _mm512_loadu_si512(ai.add(64) as *const __m512i);
                                _mm512_permutex2var_epi32(lo, ig, hi)
                            }
                            _ => _mm512_i32gather_epi32::<1>(gidx, ai.add(g * 4) as *const i32),
                        };
                        *acc_i = _mm512_dpbusd_epi32(*acc_i, av, wv);
                    }
                    ig = _mm512_add_epi32(ig, one);
                }
            }
            acc
        }
    }

    struct Epi<'a> {
        epi: &'a RowEpi<'a>,
        l: &'a Lanes,
        cout: usize,
        cb: usize,
    }

    impl Epi<'_> {
        /// Stores `T` vectors of 16 channels (pixels m0.., blocks nb0..nb0 + NB); `avail`
        /// pixels remain in the row (at least T).
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn store16<const T: usize, const NB: usize>(
            &self,
            acc: &[[__m512i; NB]; T],
            m0: usize,
            nb0: usize,
            avail: usize,
        ) {
            debug_assert!(avail >= T);
            for (i, row) in acc.iter().enumerate() {
                for (k, v) in row.iter().enumerate() {
                    unsafe { self.vec(*v, m0 + i, nb0 + k, 1) };
                }
            }
        }

        /// Stores `T` vectors of `16 / cb` pixels each (pixels m0..), `avail` pixels left in
        /// the row.
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn store_packed<const T: usize>(&self, acc: &[__m512i; T], m0: usize, avail: usize) {
            let np = 16 / self.cb;
            for (i, v) in acc.iter().enumerate() {
                let px = i * np;
                if px >= avail {
                    break;
                }
                unsafe { self.vec(*v, m0 + px, 0, np.min(avail - px)) };
            }
        }

        /// The epilogue of one vector: pixels `m..m + nv` (lane `p * cb + j`), block `blk`.
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn vec(&self, acc: __m512i, m: usize, blk: usize, nv: usize) {
            unsafe {
                let l = self.l;
                let cb = self.cb;
                let pix: u16 = if nv * cb >= 16 {
                    0xffff
                } else {
                    ((1u32 << (nv * cb)) - 1) as u16
                };
                let zpw = _mm512_loadu_si512(l.zpw.get_unchecked(blk).as_ptr() as *const __m512i);
                let c = _mm512_sub_epi32(acc, zpw);
                let n0 = blk * 16;
                let e = self.epi;
                let cp = round_up4(self.cout);
                if let RowOut::I32(out) = e.out {
                    let k = pix & l.chmask[blk];
                    let dst = out.0.add(m * self.cout + n0);
                    if cb == 16 || cb == self.cout {
                        // Lane = offset: (p, j) -> p * cout + j with cout = cb, or j alone.
                        _mm512_mask_storeu_epi32(dst, k, c);
                    } else {
                        let idx = _mm512_loadu_si512(l.i32_idx.as_ptr() as *const __m512i);
                        _mm512_mask_i32scatter_epi32::<4>(dst as *mut _, k, idx, c);
                    }
                    return;
                }
                let mut v = _mm512_cvtepi32_ps(c);
                v = _mm512_mul_ps(v, _mm512_loadu_ps(l.mult.get_unchecked(blk).as_ptr()));
                v = _mm512_add_ps(v, _mm512_loadu_ps(l.bias.get_unchecked(blk).as_ptr()));
                let zero = _mm512_setzero_ps();
                if let Some(sl) = e.act {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero);
                    v = _mm512_mask_mul_ps(v, neg, v, _mm512_set1_ps(sl));
                }
                match e.residual {
                    RowRes::None => {}
                    RowRes::U8 { data, scale, zp } => {
                        let r = if cb == 1 {
                            let idx = _mm512_loadu_si512(l.u8_idx.as_ptr() as *const __m512i);
                            let g = _mm512_mask_i32gather_epi32::<1>(
                                _mm512_setzero_si512(),
                                pix,
                                idx,
                                data.as_ptr().add(m * cp) as *const i32,
                            );
                            _mm512_and_si512(g, _mm512_set1_epi32(0xff))
                        } else {
                            let k = if cb == 16 { l.cpmask[blk] } else { pix };
                            let bytes = _mm_maskz_loadu_epi8(
                                k,
                                data.as_ptr().add(m * cp + n0) as *const i8,
                            );
                            _mm512_cvtepu8_epi32(bytes)
                        };
                        let rf = _mm512_sub_ps(_mm512_cvtepi32_ps(r), _mm512_set1_ps(zp as f32));
                        v = _mm512_add_ps(v, _mm512_mul_ps(_mm512_set1_ps(scale), rf));
                    }
                    RowRes::F32(data) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let ptr = data.as_ptr().add(b * self.cout * e.spatial + s);
                        let r = if cb == 1 {
                            _mm512_maskz_loadu_ps(pix, ptr)
                        } else {
                            let idx = _mm512_loadu_si512(l.cf_idx[blk].as_ptr() as *const __m512i);
                            // The block offset n0 is in the index.
                            _mm512_mask_i32gather_ps::<4>(zero, pix & l.chmask[blk], idx, ptr)
                        };
                        v = _mm512_add_ps(v, r);
                    }
                }
                if let Some(sl) = e.post {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero);
                    v = _mm512_mask_mul_ps(v, neg, v, _mm512_set1_ps(sl));
                }
                match e.out {
                    RowOut::U8 { ptr, .. } => {
                        let t = _mm512_add_ps(
                            _mm512_mul_ps(v, _mm512_set1_ps(l.inv_out)),
                            _mm512_set1_ps(l.zpf_out),
                        );
                        let t = _mm512_min_ps(_mm512_max_ps(t, zero), _mm512_set1_ps(255.0));
                        let q = _mm512_cvttps_epi32(t);
                        if cb == 1 {
                            let idx = _mm512_loadu_si512(l.u8_idx.as_ptr() as *const __m512i);
                            // Read-modify-write of the dword holding each pixel's byte 0.
                            let base = ptr.0.add(m * cp) as *mut i32;
                            let old = _mm512_mask_i32gather_epi32::<1>(
                                _mm512_setzero_si512(),
                                pix,
                                idx,
                                base as *const i32,
                            );
                            let new = _mm512_or_si512(
                                _mm512_andnot_si512(_mm512_set1_epi32(0xff), old),
                                q,
                            );
                            _mm512_mask_i32scatter_epi32::<1>(base, pix, idx, new);
                        } else {
                            let k = if cb == 16 { l.cpmask[blk] } else { pix };
                            let bytes = _mm512_cvtepi32_epi8(q);
                            _mm_mask_storeu_epi8(ptr.0.add(m * cp + n0) as *mut i8, k, bytes);
                        }
                    }
                    RowOut::F32(ptr) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let base = ptr.0.add(b * self.cout * e.spatial + s);
                        if cb == 1 {
                            _mm512_mask_storeu_ps(base, pix, v);
                        } else {
                            let idx = _mm512_loadu_si512(l.cf_idx[blk].as_ptr() as *const __m512i);
                            _mm512_mask_i32scatter_ps::<4>(
                                base as *mut _,
                                pix & l.chmask[blk],
                                idx,
                                v,
                            );
                        }
                    }
                    RowOut::I32(_) => {}
                }
            }
        }
    }
}

/// Collects corrected accumulators into a dense `[m][cout]` i32 buffer (tests, benches).
struct I32Sink {
    out: SyncPtr<i32>,
    cout: usize,
}

#[derive(Clone, Copy)]
pub(crate) struct SyncPtr<T>(pub *mut T);
// SAFETY: tiles write disjoint output positions; the pointer outlives the scoped threads.
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}

impl TileSink for I32Sink {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize) {
        for r in 0..rows {
            for j in 0..ncols {
                // SAFETY: (m0 + r, n0 + j) lies inside the m x cout buffer; tiles are disjoint.
                unsafe {
                    *self.out.0.add((m0 + r) * self.cout + n0 + j) = acc[r * ld + j];
                }
            }
        }
    }
}

/// Corrected i32 accumulators `sum((a - zp) * w)` as a `[m][cout]` buffer, by the given path.
pub fn conv_i32(
    path: Path,
    shape: &ConvShape,
    input: &[u8],
    zp: u8,
    w: &PackedWeights,
    threads: usize,
) -> Result<Vec<i32>, String> {
    let mut out = vec![0i32; shape.m() * shape.cout];
    if path == Path::Avx512Rows && rows_supported(shape) {
        let epi = RowEpi {
            mult: &[],
            bias: &[],
            act: None,
            post: None,
            residual: RowRes::None,
            out: RowOut::I32(SyncPtr(out.as_mut_ptr())),
            spatial: shape.output().iter().product(),
        };
        conv_rows(shape, RowInput::U8(input), zp, w, threads, &epi)?;
        return Ok(out);
    }
    let sink = I32Sink {
        out: SyncPtr(out.as_mut_ptr()),
        cout: shape.cout,
    };
    conv_run(path, shape, input, zp, w, threads, &sink)?;
    Ok(out)
}

/// Direct definition of the quantised convolution (no packing, no indirection): the reference
/// every path is tested against. `w` in `[cout][cin][kd][kh][kw]` order; padding is the value
/// `zp` (real zero). Returns `[m][cout]`.
pub fn conv_reference_i32(shape: &ConvShape, input: &[u8], zp: u8, w: &[i8]) -> Vec<i32> {
    let [od, oh, ow] = shape.output();
    let [id, ih, iw] = shape.input;
    let [kd, kh, kw] = shape.kernel;
    let cp = shape.cin_pad();
    let mut out = vec![0i32; shape.m() * shape.cout];
    let mut m = 0;
    for b in 0..shape.batch {
        for z in 0..od {
            for y in 0..oh {
                for x in 0..ow {
                    for n in 0..shape.cout {
                        let mut s = 0i32;
                        for c in 0..shape.cin {
                            for td in 0..kd {
                                for ty in 0..kh {
                                    for tx in 0..kw {
                                        let iz = (z * shape.stride[0] + td * shape.dilation[0])
                                            as isize
                                            - shape.pad[0] as isize;
                                        let iy = (y * shape.stride[1] + ty * shape.dilation[1])
                                            as isize
                                            - shape.pad[1] as isize;
                                        let ix = (x * shape.stride[2] + tx * shape.dilation[2])
                                            as isize
                                            - shape.pad[2] as isize;
                                        let a = if iz < 0
                                            || iy < 0
                                            || ix < 0
                                            || iz >= id as isize
                                            || iy >= ih as isize
                                            || ix >= iw as isize
                                        {
                                            zp
                                        } else {
                                            let p = (((b * id + iz as usize) * ih + iy as usize)
                                                * iw
                                                + ix as usize)
                                                * cp
                                                + c;
                                            input[p]
                                        };
                                        let wv = w
                                            [(((n * shape.cin + c) * kd + td) * kh + ty) * kw + tx];
                                        s += (a as i32 - zp as i32) * wv as i32;
                                    }
                                }
                            }
                        }
                        out[m * shape.cout + n] = s;
                    }
                    m += 1;
                }
            }
        }
    }
    out
}
