//! int8 convolution kernels: u8 activations (per-tensor zero point) x i8 weights (symmetric, per
//! output channel) -> i32 accumulators, for 2-D and 3-D convolutions with stride, padding and
//! dilation (a GEMM is the 1x1x1 case).
//!
//! # Modules
//! `shapes` (the padded buffer layout of [`ConvShape`], weight packing), `tiles` (indirection tiles, their per-ISA
//! micro-kernels and threads), `rows` (the AVX-512 row kernels and the row epilogue),
//! `rows_avx2` (the AVX2 row micro-kernels), `padding`
//! (the padded input of the row kernels), `threads` (the row kernels' work sharing),
//! `reference` (the scalar definition every path is tested against).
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
//! * [`Path::Avx2Rows`] (the default on AVX2 without AVX-512 VNNI): the row kernels below on
//!   AVX2, with the sign kernel's multiply (module `rows_avx2`); shapes they do not cover, and
//!   layers with a -128 weight, run on the [`Path::Avx2`] tiles.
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
//! * for one output channel of 16, 32 or 64 input channels at stride 1 (the 3-D output layer,
//!   the refinement's `conv_out`), put the input channels in the lanes instead: a plain 64-byte
//!   load holds `64 / cin_pad` whole pixels, `vpdpbusd` with the tap's weights repeated per
//!   pixel leaves a pixel's sum over `cin_pad / 4` lanes, and pairwise lane sums after the taps
//!   bring it to one lane a pixel (`channels_in_lanes`; the AVX2 rows do the same with 32-byte
//!   loads for 16 or 32 channels). It replaces a gather per channel group and tap, which made
//!   the 16->1 3-D layer slower in int8 than in f32;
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
//!
//! ## AVX2 row kernels
//! Whole `edge` network, int8, 1248x384, trained weights, p50 (`GOUSM_QUANT_PATH=P
//! GOUSM_F32_PATH=F GOUSM_WEIGHTS=model/weights/edge.safetensors cargo bench -p gousm-benches
//! --bench quant -- forward edge`), 2-core AMD EPYC (Zen 4, family 25 model 17: AVX-512 F/BW/VL/
//! VNNI, no AVX-VNNI; the AVX2 paths forced), 2026-12-20 19:06-19:08 UTC, otherwise idle, the
//! three paths alternated three times, median of the three p50s:
//!
//! | int8 path | forward | stage 0 only |
//! |---|---|---|
//! | `avx2` (tiles) | 209.1 ms | 90.7 ms |
//! | `avx2-rows` | 73.5 ms | 33.4 ms |
//! | `avx512-rows` | 34.4 ms | 14.7 ms |
//!
//! Again at 20:24-20:26 UTC, after the activation form became a const generic (no jump table or
//! spilled accumulators in the hot loop), the host faster than at 19:06 (the same AVX-512 rows:
//! 20.7 instead of 34.4 ms), same command and alternation: `avx2` 180.4 ms, `avx2-rows` 52.4 ms,
//! `avx512-rows` 20.7 ms (stage 0 only: 78.4 / 21.7 / 10.8 ms).
//!
//! The AVX2 rows are 2.8-3.4x the AVX2 tiles and 0.40-0.47x the AVX-512 VNNI rows on the same cores: the
//! sign kernel spends 6 instructions (xor, abs, sign, multiply-add, widen, add) where `vpdpbusd`
//! spends one, and the remaining gap is that. Not measured on an AVX2-only CPU (none was at hand
//! that day); a Zen 3 runs AVX2 at the same width, so expect the `avx2-rows` row there.

use std::sync::OnceLock;

mod padding;
mod reference;
mod rows;
#[cfg(target_arch = "x86_64")]
mod rows_avx2;
mod shapes;
mod threads;
mod tiles;

use padding::*;
use threads::*;

pub use crate::ops::ConvShape;
pub use reference::conv_reference_i32;
pub(crate) use rows::{RowEpi, RowInput, RowOut, RowRes, Src, SrcData, cl_stride, conv_rows};
pub use rows::{row_cb, rows_supported, uses_rows};
pub use shapes::{PackedWeights, round_up4};
pub use tiles::conv_run;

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
    /// AVX2 row kernels (`rows_avx2`): the row kernels with the sign kernel's multiply; shapes
    /// they do not cover, and weights holding -128, fall back to the [`Path::Avx2`] tiles.
    Avx2Rows,
    /// AVX-512 VNNI row kernels (see the module doc); shapes they do not cover fall back to
    /// the [`Path::Avx512Vnni`] tiles.
    Avx512Rows,
}

impl Path {
    /// Every path, slowest first (as measured where each could be measured; the AVX-VNNI tiles
    /// against the AVX2 rows were not: no CPU with AVX-VNNI and without AVX-512 was at hand).
    pub const ALL: [Path; 6] = [
        Path::Scalar,
        Path::Avx2,
        Path::AvxVnni,
        Path::Avx2Rows,
        Path::Avx512Vnni,
        Path::Avx512Rows,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Path::Scalar => "scalar",
            Path::Avx2 => "avx2",
            Path::Avx2Rows => "avx2-rows",
            Path::AvxVnni => "avx-vnni",
            Path::Avx512Vnni => "avx512-vnni",
            Path::Avx512Rows => "avx512-rows",
        }
    }

    pub fn parse(s: &str) -> Option<Path> {
        Path::ALL.into_iter().find(|p| p.name() == s)
    }

    /// `Err` naming the path when this CPU cannot run it.
    fn check_available(self) -> Result<(), String> {
        if self.is_available() {
            Ok(())
        } else {
            Err(format!(
                "kernel path {} not available on this CPU",
                self.name()
            ))
        }
    }

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            Path::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Path::Avx2Rows => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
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

    /// The fastest available path; `GOUSM_QUANT_PATH=scalar|avx2|avx-vnni|avx2-rows|avx512-vnni|
    /// avx512-rows` forces one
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
            Path::Avx2 | Path::Avx2Rows => 4,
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

/// Receives corrected i32 accumulators for a tile: rows `m0..m0 + rows` of the output positions,
/// columns `n0..n0 + ncols` of the output channels; `acc[r * ld + j]` is (m0 + r, n0 + j).
pub trait TileSink: Sync {
    fn write(&self, m0: usize, rows: usize, n0: usize, ncols: usize, acc: &[i32], ld: usize);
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

impl<T> SyncPtr<T> {
    /// The pointer (a method, so that a closure captures the whole `Sync` wrapper).
    pub(crate) fn get(&self) -> *mut T {
        self.0
    }
}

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
    if uses_rows(path, shape, w) {
        let epi = RowEpi {
            mult: &[],
            bias: &[],
            act: None,
            post: None,
            residual: RowRes::None,
            out: RowOut::I32(SyncPtr(out.as_mut_ptr())),
            spatial: shape.output().iter().product(),
        };
        conv_rows(path, shape, RowInput::U8(input), zp, w, threads, &epi)?;
        return Ok(out);
    }
    let sink = I32Sink {
        out: SyncPtr(out.as_mut_ptr()),
        cout: shape.cout,
    };
    conv_run(path, shape, input, zp, w, threads, &sink)?;
    Ok(out)
}
