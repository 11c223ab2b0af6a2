//! Matrix products for the convolutions.
//!
//! Two engines:
//! - [`matmul`]: any strides, f32 or f64, through the `gemm` crate (what candle's CPU matmul uses,
//!   called directly on our buffers so that no tensor is built per product).
//! - [`offset_conv_f32`]: `C[m][n] = act(bias[m] + sum_k A[m][k] * src[off[k] + n])`, a
//!   micro-kernel over an offset table. With `off[k] = k * N` it is a plain product with an
//!   im2col matrix; with `off[k]` = the tap's shift in a zero-padded input it is an *implicit*
//!   im2col (the convolution reads the padded input directly and nothing is materialised).
//!
//! # One kernel source, one instance per instruction set
//! The micro-kernel ([`tile_body`]) is written once over a small [`Lanes`] trait (W lanes of f32:
//! zero, splat, load, store, fused multiply-add, add, mul, max) and instantiated by thin
//! `#[target_feature]` wrappers: AVX-512F (16 lanes, tiles of up to 8 rows x 32 columns: 16
//! accumulators of 32 registers), AVX2 + FMA (8 lanes, up to 6 x 16: 12 accumulators of 16
//! registers, the classic AVX2 sgemm tile) and a portable one on plain arrays. A tile holds
//! `MR` output channels (rows of A) x 2 vectors of flat output positions; row tiles are balanced
//! (8 channels on the 6-row AVX2 kernel are 4 + 4), so 4-, 8- and 16-channel layers waste no
//! broadcast on empty rows. The path is chosen once per process ([`F32Path::selected`]):
//! `GOUSM_F32_PATH=avx512|avx2|portable|im2col` forces one the CPU can run (so an AVX-512
//! machine measures its AVX2 path), else AVX-512, else AVX2 + FMA, else [`F32Path::Im2col`]
//! (explicit im2col + `gemm`, whose own kernels cover SSE and NEON).
//!
//! # Measured
//! `cargo bench -p gousm-benches --bench ops`, once with `GOUSM_F32_PATH=avx512` and once with
//! `GOUSM_F32_PATH=avx2`, 2026-12-16 16:21-16:25 UTC, 2-core Intel Xeon (AVX-512 VNNI, KVM),
//! **machine loaded** (load average 8.6-9.1 from other builds and a training run: absolute
//! figures are low and noisy, compare within a row). Criterion medians in GFLOP/s (2 x MACs);
//! candle's matmul is `Tensor::matmul` on the im2col GEMM shape, im2col not counted, on its own
//! AVX-512 kernels in both runs (it cannot be forced to AVX2), so "avx2 / matmul" understates
//! the AVX2 path against an AVX2 candle. Forward + backward counts 3 x the forward's FLOPs.
//!
//! | shape | ours avx512 | matmul (avx512 run) | ours avx2 | matmul (avx2 run) | avx2 / matmul | fwd+bwd avx512 | fwd+bwd avx2 | candle conv2d fwd+bwd |
//! |---|---|---|---|---|---|---|---|---|
//! | 3x3 32->32 156x48 | 94.4 | 68.0 | 38.5 | 41.3 | 93 % | 19.9 | 18.2 | 4.1 |
//! | 3x3 16->16 156x48 | 54.2 | 42.7 | 42.0 | 59.1 | 71 % | 12.7 | 14.2 | 2.0 |
//! | 5x5/2 3->8 1248x384 | 33.7 | 8.3 | 21.8 | 15.0 | 145 % | 2.7 | 3.5 | 1.0 |
//! | 3x3 4->4 1248x384 | 24.0 | 4.2 | 26.2 | 5.5 | 476 % | 4.5 | 5.8 | 0.4 |
//! | 3x3x3 8->8 24x48x156 | 47.0 | 7.6 | 32.3 | 9.8 | 329 % | 16.0 | 16.8 | - |
//! | 3x3x3 32->32 24x48x156 | 42.8 | 28.0 | 36.2 | 31.1 | 116 % | - | - | - |
//!
//! Whole edge network, f32, 1248x384, trained weights (`GOUSM_WEIGHTS=<edge.safetensors>
//! cargo bench -p gousm-benches --bench quant -- forward edge`, p50 of each run, the two paths
//! alternated three times, 2026-12-16 16:29-16:30 UTC, same Xeon, load average 7.1-7.9):
//! `GOUSM_F32_PATH=avx512` 100.1 / 242.3 / 130.5 ms (median 130.5), `GOUSM_F32_PATH=avx2`
//! 300.4 / 174.1 / 159.0 ms (median 174.1): the AVX2 kernel at about 0.75x the AVX-512 one on
//! the same machine. Machine-wide load moved single runs by 2-3x; compare on an idle machine.
//!
//! An earlier run of the same pair (16:08-16:11 UTC, load 9-10) gave avx2 / matmul 89-615 %
//! (3x3 16->16: 89 %). Tuned for 4-32 output channels (balanced row tiles) and any input
//! channel count; nothing in the kernel assumes a channel count. The fwd+bwd figures of the
//! 1248x384 shapes are bound by the bench's own `sum_all` backward (a broadcast gradient that
//! candle copies element by element) more than by the kernels.

use super::conv::Act;
use super::float::{Float, SendPtr};
use rayon::prelude::*;
use std::sync::OnceLock;

/// Column granularity of the micro-kernel (`npad` is a multiple of it): the widest tile, two
/// 16-lane vectors; the 8-lane tiles take two steps per granule.
pub(crate) const NR: usize = 32;

pub(crate) fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// Where a [`matmul`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Threading {
    /// On rayon's pool, for products large enough to pay for it.
    Pool,
    /// On the calling thread only (callers parallelise around it).
    Caller,
}

/// `dst (m x n, row-major, contiguous) (+)= A · B` with A and B given by element strides.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    a_rs: usize,
    a_cs: usize,
    b: &[T],
    b_rs: usize,
    b_cs: usize,
    dst: &mut [T],
    accumulate: bool,
    threading: Threading,
) {
    assert!(dst.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(T::ZERO);
        }
        return;
    }
    // Bounds: the largest element each operand touches.
    assert!(a.len() > (m - 1) * a_rs + (k - 1) * a_cs);
    assert!(b.len() > (k - 1) * b_rs + (n - 1) * b_cs);
    let par = if threading == Threading::Pool && threads() > 1 && m * n * k > 32 * 1024 {
        gemm::Parallelism::Rayon(threads())
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above keep every access of gemm inside the three slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            par,
        )
    }
}

/// The engine behind the f32 convolutions, chosen once per process ([`F32Path::selected`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum F32Path {
    /// Explicit im2col + the `gemm` crate (any CPU; `gemm` picks its own SIMD). The fallback.
    Im2col,
    /// The offset-table micro-kernel on plain 8-lane arrays (any CPU; the compiler vectorises
    /// what the target allows). Slower than [`F32Path::Im2col`]; kept as the portable reference
    /// of the kernel source and for tests, never chosen by default.
    Portable,
    /// The offset-table micro-kernel on 8-lane AVX2 + FMA registers, tiles of up to 6 x 16.
    Avx2,
    /// The offset-table micro-kernel on 16-lane AVX-512F registers, tiles of up to 8 x 32.
    Avx512,
}

impl F32Path {
    pub const ALL: [F32Path; 4] = [
        F32Path::Im2col,
        F32Path::Portable,
        F32Path::Avx2,
        F32Path::Avx512,
    ];

    pub fn name(self) -> &'static str {
        match self {
            F32Path::Im2col => "im2col",
            F32Path::Portable => "portable",
            F32Path::Avx2 => "avx2",
            F32Path::Avx512 => "avx512",
        }
    }

    pub fn parse(s: &str) -> Option<F32Path> {
        F32Path::ALL.into_iter().find(|p| p.name() == s)
    }

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            F32Path::Im2col | F32Path::Portable => true,
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Paths this CPU can run, in [`F32Path::ALL`] order.
    pub fn available() -> Vec<F32Path> {
        F32Path::ALL
            .into_iter()
            .filter(|p| p.is_available())
            .collect()
    }

    /// [`F32Path::available`], printing one line per path this CPU lacks (`f32 path avx512
    /// skipped: ...`) to stderr: what tests that run every path use, so that a skip is visible.
    pub fn available_noting_skips() -> Vec<F32Path> {
        for p in F32Path::ALL {
            if let Some(why) = p.missing() {
                // Written directly (not eprintln!): the test harness would capture it.
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "f32 path {} skipped: {why}", p.name());
            }
        }
        F32Path::available()
    }

    /// Why the path cannot run here (`None` when it can): for test and bench output.
    pub fn missing(self) -> Option<&'static str> {
        if self.is_available() {
            return None;
        }
        Some(match self {
            F32Path::Avx2 => "the CPU lacks AVX2 or FMA",
            F32Path::Avx512 => "the CPU lacks AVX-512F",
            F32Path::Im2col | F32Path::Portable => "unreachable",
        })
    }

    /// The path the convolutions use: `GOUSM_F32_PATH=avx512|avx2|portable|im2col` when set to
    /// a path this CPU can run, else the widest micro-kernel available (AVX-512, AVX2 + FMA),
    /// else [`F32Path::Im2col`]. Read once per process.
    pub fn selected() -> F32Path {
        static SEL: OnceLock<F32Path> = OnceLock::new();
        *SEL.get_or_init(|| {
            if let Some(p) = std::env::var("GOUSM_F32_PATH")
                .ok()
                .and_then(|s| F32Path::parse(s.trim()))
                .filter(|p| p.is_available())
            {
                return p;
            }
            [F32Path::Avx512, F32Path::Avx2]
                .into_iter()
                .find(|p| p.is_available())
                .unwrap_or(F32Path::Im2col)
        })
    }

    /// Whether the path runs the offset-table micro-kernel (all but [`F32Path::Im2col`]).
    pub fn has_kernel(self) -> bool {
        self != F32Path::Im2col
    }
}

/// Where the micro-kernel's flat columns land in the output: flat column `n` is
/// `(z, y, x) = (n / (ph * pw), n / pw % ph, n % pw)`; it is kept when `y < oh` and `x < ow` and
/// written to `out[row * plane + (z * oh + y) * ow + x]`. A plain matrix is `ph = oh = 1`,
/// `pw = ow = plane = n`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct OutMap {
    pub plane: usize,
    pub pw: usize,
    pub ph: usize,
    pub ow: usize,
    pub oh: usize,
    /// Flat columns at or beyond this are discarded.
    pub nflat: usize,
}

impl OutMap {
    /// The map of a plain `rows x n` matrix.
    pub fn matrix(n: usize) -> Self {
        OutMap {
            plane: n,
            pw: n,
            ph: 1,
            ow: n,
            oh: 1,
            nflat: n,
        }
    }
}

/// `out[i][..] = act(bias[i] + sum_k a[i][k] * src[off[k] + n])` for `i < m`, `n < npad`
/// (`npad` a multiple of [`NR`]; `src` must hold `max(off) + npad` values): bias and activation
/// applied in registers and the columns scattered straight into the output through `map` (no
/// intermediate matrix). Returns false (and does nothing) when `path` has no micro-kernel or
/// cannot run here.
#[allow(clippy::too_many_arguments)]
pub(crate) fn offset_conv_f32(
    path: F32Path,
    a: &[f32],
    m: usize,
    k: usize,
    src: &[f32],
    off: &[usize],
    npad: usize,
    bias: &[f32],
    act: Act,
    map: OutMap,
    out: &mut [f32],
) -> bool {
    let Some(kern) = Kern::of(path) else {
        return false;
    };
    assert_eq!(npad % NR, 0);
    assert_eq!(off.len(), k);
    assert!(a.len() >= m * k && bias.len() >= m);
    assert!(out.len() >= m * map.plane);
    assert!((map.nflat.saturating_sub(1) / (map.ph * map.pw) + 1) * map.oh * map.ow <= map.plane);
    assert!(map.ow <= map.pw && map.oh <= map.ph);
    let max_off = off.iter().copied().max().unwrap_or(0);
    assert!(src.len() >= max_off + npad, "offset_gemm: source too short");
    if m == 0 || npad == 0 {
        return true;
    }
    // Row tiles of at most `mr` rows, balanced (8 rows on a 6-row kernel: 4 + 4, not 6 + 2).
    let tiles = m.div_ceil(kern.mr);
    let (base, extra) = (m / tiles, m % tiles);
    let tile_rows = |t: usize| base + usize::from(t < extra);
    let tile_start = |t: usize| t * base + t.min(extra);
    // Pack A tile by tile as [k][rows]: the rows of one k are adjacent (one broadcast each).
    let mut ap = vec![0f32; m * k];
    for t in 0..tiles {
        let (r0, rows) = (tile_start(t), tile_rows(t));
        let at = &mut ap[r0 * k..(r0 + rows) * k];
        for r in 0..rows {
            for kk in 0..k {
                at[kk * rows + r] = a[(r0 + r) * k + kk];
            }
        }
    }
    let (kind, slope) = match act {
        Act::None => (0u8, 0f32),
        Act::Relu => (1, 0.0),
        Act::Leaky(s) => (2, s),
    };
    let nr = kern.nr;
    // Column chunks per task: enough tasks for the threads, each a few micro-tiles wide.
    let tiles_n = npad / nr;
    let per = (tiles_n / (4 * threads())).clamp(1, 16);
    let optr = SendPtr(out.as_mut_ptr());
    (0..tiles_n.div_ceil(per))
        .into_par_iter()
        .for_each(|chunk| {
            let t0 = chunk * per;
            let t1 = (t0 + per).min(tiles_n);
            let mut runs = [(0usize, 0usize, 0usize); NR];
            for tn in t0..t1 {
                let n0 = tn * nr;
                // Runs of kept columns: (offset in the tile, output index, length).
                let mut nruns = 0;
                let end = (n0 + nr).min(map.nflat);
                let mut n = n0;
                while n < end {
                    let (z, rem) = (n / (map.ph * map.pw), n % (map.ph * map.pw));
                    let (y, x) = (rem / map.pw, rem % map.pw);
                    let len = (map.pw - x).min(end - n);
                    if y < map.oh && x < map.ow {
                        runs[nruns] = (n - n0, (z * map.oh + y) * map.ow + x, len.min(map.ow - x));
                        nruns += 1;
                    }
                    n += len;
                }
                if nruns == 0 {
                    continue;
                }
                for t in 0..tiles {
                    let (r0, rows) = (tile_start(t), tile_rows(t));
                    let e = Epi {
                        bias: &bias[r0..r0 + rows],
                        kind,
                        slope,
                        runs: &runs[..nruns],
                        // SAFETY: r0 < m and out holds m * plane values (asserted above).
                        out: unsafe { optr.add(r0 * map.plane) },
                        plane: map.plane,
                        full: nr,
                    };
                    // SAFETY: Kern::of checked the CPU features of the path; the asserts above
                    // bound every read (src up to max_off + npad, the packed tile rows * k);
                    // every kept column maps to a distinct output index below `plane`, so the
                    // tasks write disjoint values.
                    unsafe {
                        (kern.tile[rows - 1])(&ap[r0 * k..(r0 + rows) * k], k, src, off, n0, &e)
                    };
                }
            }
        });
    true
}

/// The weight-gradient form of the same product: `dw[i][kk] = sum_{n < npad} g[i * npad + n] *
/// src[off[kk] + n]` for `i < m`, `kk < k` (`dw` is `m x k`, overwritten). With `g` the output
/// gradient laid out on the forward's flat columns (zero where the forward discards) and `src`,
/// `off` the forward's padded input and offsets, it is the exact adjoint of [`offset_conv_f32`]
/// in its weights: no im2col matrix. The long reduction over `n` is split over the threads in
/// contiguous ranges (partial `m x k` sums added at the end) and walked in blocks of
/// [`DW_BLOCK`] columns so that the block's input stays in cache while every `(i, kk)` tile
/// reads it. Returns false (and does nothing) when `path` has no micro-kernel or cannot run here.
pub(crate) fn offset_dw_f32(
    path: F32Path,
    g: &[f32],
    m: usize,
    npad: usize,
    src: &[f32],
    off: &[usize],
    dw: &mut [f32],
) -> bool {
    let Some(kern) = DwKern::of(path, m) else {
        return false;
    };
    let k = off.len();
    assert_eq!(npad % NR, 0);
    assert!(g.len() >= m * npad && dw.len() >= m * k);
    let max_off = off.iter().copied().max().unwrap_or(0);
    assert!(src.len() >= max_off + npad, "offset_dw: source too short");
    dw[..m * k].fill(0.0);
    if m == 0 || k == 0 || npad == 0 {
        return true;
    }
    let (mr, nj) = (kern.mr, kern.nj);
    let (mp, kp) = (m.div_ceil(mr) * mr, k.div_ceil(nj) * nj);
    // Offsets padded to whole column tiles (repeats of a valid one; their sums are dropped).
    let mut offp = off.to_vec();
    offp.resize(kp, off[k - 1]);
    let blocks = npad.div_ceil(DW_BLOCK);
    let parts = threads().min(blocks).max(1);
    let per = blocks.div_ceil(parts);
    let partial: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|p| {
            let mut acc = vec![0f32; mp * kp];
            for blk in p * per..((p + 1) * per).min(blocks) {
                let n0 = blk * DW_BLOCK;
                let len = DW_BLOCK.min(npad - n0);
                for i0 in (0..mp).step_by(mr) {
                    // Rows beyond m repeat the last one; their sums are dropped.
                    let mut rows = [std::ptr::null::<f32>(); DW_MR_MAX];
                    for (r, row) in rows.iter_mut().enumerate().take(mr) {
                        // SAFETY: (i0 + r).min(m - 1) * npad + n0 < m * npad <= g.len().
                        *row = unsafe { g.as_ptr().add((i0 + r).min(m - 1) * npad + n0) };
                    }
                    for j0 in (0..kp).step_by(nj) {
                        // SAFETY: Kern::of checked the CPU; rows[r][0..len] lie in g (n0 + len
                        // <= npad); src[offp[j] + n0 .. + len] lies within max_off + npad;
                        // acc[i0 + r][j0 + j] within mp x kp.
                        unsafe {
                            (kern.tile)(
                                &rows,
                                src.as_ptr().add(n0),
                                offp.as_ptr().add(j0),
                                len,
                                acc.as_mut_ptr().add(i0 * kp + j0),
                                kp,
                            )
                        };
                    }
                }
            }
            acc
        })
        .collect();
    for part in partial {
        for i in 0..m {
            for kk in 0..k {
                dw[i * k + kk] += part[i * kp + kk];
            }
        }
    }
    true
}

/// Columns per block of the weight-gradient reduction (a multiple of every tile width).
pub(crate) const DW_BLOCK: usize = 512;
const DW_MR_MAX: usize = 4;

/// One weight-gradient tile: `(row pointers, src at the block, offsets, len, out, out stride)`:
/// `out[r * ld + j] += sum_{n < len} rows[r][n] * src[offs[j] + n]`.
type DwFn = unsafe fn(&[*const f32; DW_MR_MAX], *const f32, *const usize, usize, *mut f32, usize);

/// A path's weight-gradient tile for `m` rows: `mr` rows x `nj` offsets.
struct DwKern {
    mr: usize,
    nj: usize,
    tile: DwFn,
}

impl DwKern {
    /// Few rows, more offsets per tile: the accumulators stay within the registers
    /// (AVX2: 4 x 2, 2 x 4, 1 x 8 of 16; AVX-512 twice the offsets of 32).
    fn of(path: F32Path, m: usize) -> Option<DwKern> {
        if !path.is_available() {
            return None;
        }
        macro_rules! pick {
            ($f:ident, $a:literal, $b:literal, $c:literal) => {
                Some(match m {
                    1 => DwKern {
                        mr: 1,
                        nj: $a,
                        tile: $f::<1, $a>,
                    },
                    2 => DwKern {
                        mr: 2,
                        nj: $b,
                        tile: $f::<2, $b>,
                    },
                    _ => DwKern {
                        mr: 4,
                        nj: $c,
                        tile: $f::<4, $c>,
                    },
                })
            };
        }
        match path {
            F32Path::Im2col => None,
            F32Path::Portable => pick!(dw_portable, 4, 4, 2),
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx2 => pick!(dw_avx2, 8, 4, 2),
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx512 => pick!(dw_avx512, 8, 8, 4),
            #[cfg(not(target_arch = "x86_64"))]
            _ => None,
        }
    }
}

/// The weight-gradient kernel source: `MR` rows x `NJ` offsets, `len` (a multiple of `W`)
/// columns, horizontal sums added into `out`.
///
/// # Safety
/// The CPU has `L`'s instruction set; `rows[r][0..len]` for `r < MR` and
/// `src[offs[j] .. + len]` for `j < NJ` readable; `out[r * ld + j]` writable.
#[inline(always)]
unsafe fn dw_body<L: Lanes, const MR: usize, const NJ: usize>(
    rows: &[*const f32; DW_MR_MAX],
    src: *const f32,
    offs: *const usize,
    len: usize,
    out: *mut f32,
    ld: usize,
) {
    unsafe {
        let mut acc = [[L::zero(); NJ]; MR];
        let mut bp = [src; NJ];
        for (j, p) in bp.iter_mut().enumerate() {
            *p = src.add(*offs.add(j));
        }
        let mut n = 0;
        while n < len {
            let mut gv = [L::zero(); MR];
            for r in 0..MR {
                gv[r] = L::load(rows[r].add(n));
            }
            for j in 0..NJ {
                let b = L::load(bp[j].add(n));
                for r in 0..MR {
                    acc[r][j] = L::fmadd(gv[r], b, acc[r][j]);
                }
            }
            n += L::W;
        }
        let mut lanes = [0f32; 16];
        for (r, row) in acc.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                L::store(lanes.as_mut_ptr(), *v);
                *out.add(r * ld + j) += lanes[..L::W].iter().sum::<f32>();
            }
        }
    }
}

/// The instances of a kernel body that [`F32Path`]'s kernels run: `$portable` on [`Portable`],
/// and the `#[target_feature]` wrappers `$avx2` (AVX2 + FMA) and `$avx512` (AVX-512F), into
/// which the `#[inline(always)]` body is inlined and compiled for that instruction set.
macro_rules! instances {
    (
        $body:ident<$($c:ident),+> as $portable:ident, $avx2:ident, $avx512:ident;
        ($($arg:ident: $ty:ty),+ $(,)?)
    ) => {
        #[doc = concat!("# Safety\nAs [`", stringify!($body), "`].")]
        unsafe fn $portable<$(const $c: usize),+>($($arg: $ty),+) {
            unsafe { $body::<Portable, $($c),+>($($arg),+) }
        }

        #[doc = concat!("# Safety\nAs [`", stringify!($body), "`], on a CPU with AVX2 and FMA.")]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx2<$(const $c: usize),+>($($arg: $ty),+) {
            unsafe { $body::<x86::Avx2, $($c),+>($($arg),+) }
        }

        #[doc = concat!("# Safety\nAs [`", stringify!($body), "`], on a CPU with AVX-512F.")]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $avx512<$(const $c: usize),+>($($arg: $ty),+) {
            unsafe { $body::<x86::Avx512, $($c),+>($($arg),+) }
        }
    };
}

instances!(
    dw_body<MR, NJ> as dw_portable, dw_avx2, dw_avx512;
    (rows: &[*const f32; DW_MR_MAX], src: *const f32, offs: *const usize, len: usize,
     out: *mut f32, ld: usize)
);

/// Epilogue of a micro-tile: bias, activation (0 none, 1 ReLU, 2 leaky with `slope`), and the
/// runs of kept columns with their output indices.
struct Epi<'a> {
    bias: &'a [f32],
    kind: u8,
    slope: f32,
    runs: &'a [(usize, usize, usize)],
    out: *mut f32,
    plane: usize,
    /// Columns of the tile (2 vectors).
    full: usize,
}

/// One micro-tile of `MR` rows: `(packed A rows, k, src, offsets, first column, epilogue)`.
type TileFn = unsafe fn(&[f32], usize, &[f32], &[usize], usize, &Epi);

/// A path's micro-kernel: tile width, largest tile height and one instance per height.
struct Kern {
    nr: usize,
    mr: usize,
    tile: [TileFn; 8],
}

macro_rules! tiles {
    ($f:ident) => {
        [
            $f::<1>, $f::<2>, $f::<3>, $f::<4>, $f::<5>, $f::<6>, $f::<7>, $f::<8>,
        ]
    };
}

impl Kern {
    fn of(path: F32Path) -> Option<Kern> {
        if !path.is_available() {
            return None;
        }
        match path {
            F32Path::Im2col => None,
            F32Path::Portable => Some(Kern {
                nr: 2 * Portable::W,
                mr: 4,
                tile: tiles!(tile_portable),
            }),
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx2 => Some(Kern {
                nr: 2 * x86::Avx2::W,
                mr: 6,
                tile: tiles!(tile_avx2),
            }),
            #[cfg(target_arch = "x86_64")]
            F32Path::Avx512 => Some(Kern {
                nr: 2 * x86::Avx512::W,
                mr: 8,
                tile: tiles!(tile_avx512),
            }),
            #[cfg(not(target_arch = "x86_64"))]
            _ => None,
        }
    }
}

/// What the micro-kernel needs from a vector unit: `W` f32 lanes and five operations. One
/// implementation per instruction set; the kernel source ([`tile_body`]) is shared.
trait Lanes {
    const W: usize;
    type V: Copy;
    /// # Safety
    /// The CPU has the implementing instruction set (true of every method below).
    unsafe fn zero() -> Self::V;
    unsafe fn splat(v: f32) -> Self::V;
    /// # Safety
    /// `p .. p + W` readable.
    unsafe fn load(p: *const f32) -> Self::V;
    /// # Safety
    /// `p .. p + W` writable.
    unsafe fn store(p: *mut f32, v: Self::V);
    /// `a * b + c`.
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
}

/// The kernel source: `MR` rows (packed `[k][MR]`) x `2 W` columns starting at flat column `n`,
/// accumulated over the `k` offsets, then bias, activation and the scattered store of the kept
/// columns. Inlined into each instruction set's `#[target_feature]` wrapper.
///
/// # Safety
/// The CPU has `L`'s instruction set; `src[off[kk] + n .. + 2 W]` readable for every `kk < k`;
/// `a` holds `k * MR` values; for every run `(s, idx, len)` and row `r < MR`,
/// `out[r * plane + idx .. + len]` writable.
#[inline(always)]
unsafe fn tile_body<L: Lanes, const MR: usize>(
    a: &[f32],
    k: usize,
    src: &[f32],
    off: &[usize],
    n: usize,
    e: &Epi,
) {
    unsafe {
        let mut acc0 = [L::zero(); MR];
        let mut acc1 = [L::zero(); MR];
        let sp = src.as_ptr().add(n);
        let ap = a.as_ptr();
        for kk in 0..k {
            let p = sp.add(*off.get_unchecked(kk));
            let b0 = L::load(p);
            let b1 = L::load(p.add(L::W));
            let ak = ap.add(kk * MR);
            for r in 0..MR {
                let av = L::splat(*ak.add(r));
                acc0[r] = L::fmadd(av, b0, acc0[r]);
                acc1[r] = L::fmadd(av, b1, acc1[r]);
            }
        }
        let zero = L::zero();
        let sl = L::splat(e.slope);
        let mut buf = [0f32; NR];
        let whole = e.runs.len() == 1 && e.runs[0].0 == 0 && e.runs[0].2 == e.full;
        for r in 0..MR {
            let b = L::splat(*e.bias.get_unchecked(r));
            let mut v0 = L::add(acc0[r], b);
            let mut v1 = L::add(acc1[r], b);
            match e.kind {
                1 => {
                    v0 = L::max(v0, zero);
                    v1 = L::max(v1, zero);
                }
                2 => {
                    v0 = L::max(v0, L::mul(v0, sl));
                    v1 = L::max(v1, L::mul(v1, sl));
                }
                _ => {}
            }
            let row = e.out.add(r * e.plane);
            if whole {
                let d = row.add(e.runs[0].1);
                L::store(d, v0);
                L::store(d.add(L::W), v1);
                continue;
            }
            L::store(buf.as_mut_ptr(), v0);
            L::store(buf.as_mut_ptr().add(L::W), v1);
            for &(s, idx, len) in e.runs {
                std::ptr::copy_nonoverlapping(buf.as_ptr().add(s), row.add(idx), len);
            }
        }
    }
}

/// Plain arrays of 8 lanes (separate multiply and add: `f32::mul_add` without an FMA unit is
/// a library call).
struct Portable;

impl Lanes for Portable {
    const W: usize = 8;
    type V = [f32; 8];
    #[inline(always)]
    unsafe fn zero() -> Self::V {
        [0.0; 8]
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self::V {
        [v; 8]
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self::V {
        unsafe { std::ptr::read_unaligned(p as *const [f32; 8]) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self::V) {
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 8], v) }
    }
    #[inline(always)]
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] + b[i])
    }
    #[inline(always)]
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] * b[i])
    }
    #[inline(always)]
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] > b[i] { a[i] } else { b[i] })
    }
}

instances!(
    tile_body<MR> as tile_portable, tile_avx2, tile_avx512;
    (a: &[f32], k: usize, src: &[f32], off: &[usize], n: usize, e: &Epi)
);

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Lanes;
    use std::arch::x86_64::*;

    /// [`Lanes`] for `$name`: `$w` lanes of `$v`, each method the one intrinsic named.
    macro_rules! lanes {
        (
            $(#[$doc:meta])* $name:ident, $w:literal, $v:ty,
            $zero:ident, $splat:ident, $load:ident, $store:ident,
            $fmadd:ident, $add:ident, $mul:ident, $max:ident
        ) => {
            $(#[$doc])*
            pub(super) struct $name;

            impl Lanes for $name {
                const W: usize = $w;
                type V = $v;
                #[inline(always)]
                unsafe fn zero() -> $v {
                    unsafe { $zero() }
                }
                #[inline(always)]
                unsafe fn splat(v: f32) -> $v {
                    unsafe { $splat(v) }
                }
                #[inline(always)]
                unsafe fn load(p: *const f32) -> $v {
                    unsafe { $load(p) }
                }
                #[inline(always)]
                unsafe fn store(p: *mut f32, v: $v) {
                    unsafe { $store(p, v) }
                }
                #[inline(always)]
                unsafe fn fmadd(a: $v, b: $v, c: $v) -> $v {
                    unsafe { $fmadd(a, b, c) }
                }
                #[inline(always)]
                unsafe fn add(a: $v, b: $v) -> $v {
                    unsafe { $add(a, b) }
                }
                #[inline(always)]
                unsafe fn mul(a: $v, b: $v) -> $v {
                    unsafe { $mul(a, b) }
                }
                #[inline(always)]
                unsafe fn max(a: $v, b: $v) -> $v {
                    unsafe { $max(a, b) }
                }
            }
        };
    }

    lanes!(
        /// 8 lanes in a ymm register (AVX + FMA).
        Avx2, 8, __m256,
        _mm256_setzero_ps, _mm256_set1_ps, _mm256_loadu_ps, _mm256_storeu_ps,
        _mm256_fmadd_ps, _mm256_add_ps, _mm256_mul_ps, _mm256_max_ps
    );
    lanes!(
        /// 16 lanes in a zmm register (AVX-512F).
        Avx512, 16, __m512,
        _mm512_setzero_ps, _mm512_set1_ps, _mm512_loadu_ps, _mm512_storeu_ps,
        _mm512_fmadd_ps, _mm512_add_ps, _mm512_mul_ps, _mm512_max_ps
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The micro-kernel paths this CPU runs; the others are named as skipped.
    fn kernel_paths() -> Vec<F32Path> {
        F32Path::available_noting_skips()
            .into_iter()
            .filter(|p| p.has_kernel())
            .collect()
    }

    #[test]
    fn offset_gemm_matches_plain_product_on_every_path() {
        let paths = kernel_paths();
        assert!(paths.contains(&F32Path::Portable));
        // Row counts around every path's tile height (balanced tiles, partial tiles).
        for (m, k, n) in [
            (1, 3, 32),
            (5, 13, 64),
            (8, 7, 96),
            (11, 13, 64),
            (33, 20, 160),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
            // B as an im2col-style matrix k x n (row stride n) plus slack.
            let b: Vec<f32> = (0..k * n + NR)
                .map(|i| ((i * 3) % 7) as f32 * 0.5)
                .collect();
            let mut r = vec![0f32; m * n];
            matmul(m, n, k, &a, k, 1, &b, n, 1, &mut r, false, Threading::Pool);
            for &path in &paths {
                let d = offset_product(path, &a, &b, [m, k, n]).expect("a path with a kernel");
                for (i, (x, y)) in d.iter().zip(&r).enumerate() {
                    // Small integers and halves: every path is exact.
                    assert_eq!(x, y, "{} m {m} k {k} n {n} at {i}", path.name());
                }
            }
        }
    }

    /// `a` (m x k) times `b` (k x n, row stride n, `NR` values of slack) by `path`'s offset
    /// micro-kernel, the offsets those of the rows of `b`; `None` when the path has no kernel.
    fn offset_product(path: F32Path, a: &[f32], b: &[f32], mkn: [usize; 3]) -> Option<Vec<f32>> {
        let [m, k, n] = mkn;
        let off: Vec<usize> = (0..k).map(|kk| kk * n).collect();
        let mut d = vec![f32::NAN; m * n];
        let bias = vec![0.0; m];
        offset_conv_f32(
            path,
            a,
            m,
            k,
            b,
            &off,
            n,
            &bias,
            Act::None,
            OutMap::matrix(n),
            &mut d,
        )
        .then_some(d)
    }

    #[test]
    fn offset_dw_matches_direct_sums_on_every_path() {
        let paths = kernel_paths();
        // Row counts of every tile height (1, 2, 4 and padded 3, 5), odd offset counts, a
        // reduction over several blocks and a partial last block.
        for (m, k, npad) in [
            (1, 5, 64),
            (2, 9, 96),
            (3, 7, 32),
            (5, 11, 1088),
            (8, 3, 2 * DW_BLOCK),
        ] {
            let g: Vec<f32> = (0..m * npad).map(|i| ((i * 5) % 7) as f32 - 3.0).collect();
            let off: Vec<usize> = (0..k).map(|kk| (kk * 37) % 101).collect();
            let src: Vec<f32> = (0..101 + npad)
                .map(|i| ((i * 3) % 11) as f32 * 0.25)
                .collect();
            let want: Vec<f32> = (0..m * k)
                .map(|ik| {
                    let (i, kk) = (ik / k, ik % k);
                    (0..npad).map(|n| g[i * npad + n] * src[off[kk] + n]).sum()
                })
                .collect();
            for &path in &paths {
                let mut dw = vec![f32::NAN; m * k];
                assert!(offset_dw_f32(path, &g, m, npad, &src, &off, &mut dw));
                // Integers and quarters, sums far below 2^24: exact in any order.
                assert_eq!(dw, want, "{} m {m} k {k} npad {npad}", path.name());
            }
        }
    }

    #[test]
    fn im2col_path_has_no_kernel() {
        assert!(offset_product(F32Path::Im2col, &[1.0], &[0.0; 64], [1, 1, 32]).is_none());
        assert!(F32Path::Im2col.is_available() && F32Path::Portable.is_available());
        for p in F32Path::ALL {
            assert_eq!(F32Path::parse(p.name()), Some(p));
        }
    }
}
