//! Matrix products for the convolutions.
//!
//! Two engines:
//! - [`matmul`]: any strides, f32 or f64, through the `gemm` crate (what candle's CPU matmul uses,
//!   called directly on our buffers so that no tensor is built per product).
//! - [`offset_gemm_f32`]: `C[m][n] = sum_k A[m][k] * src[off[k] + n]`, an AVX-512 micro-kernel over an
//!   offset table. With `off[k] = k * N` it is a plain product with an im2col matrix; with
//!   `off[k]` = the tap's shift in a zero-padded input it is an *implicit* im2col (the convolution
//!   reads the padded input directly and nothing is materialised). Chosen at run time when the CPU has
//!   AVX-512F; otherwise callers fall back to [`matmul`].

use super::conv::Act;
use super::float::{Float, SendPtr};
use rayon::prelude::*;

/// Columns per micro-tile (two 16-lane vectors).
pub(crate) const NR: usize = 32;

pub(crate) fn threads() -> usize {
    rayon::current_num_threads().max(1)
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
    let par = if threads() > 1 && m * n * k > 32 * 1024 {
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

/// `dst (m x n) = A · B` on the calling thread only (callers parallelise around it).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_serial<T: Float>(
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
) {
    assert!(dst.len() >= m * n);
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(a.len() > (m - 1) * a_rs + (k - 1) * a_cs);
    assert!(b.len() > (k - 1) * b_rs + (n - 1) * b_cs);
    // SAFETY: the asserts above keep every access of gemm inside the three slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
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
            gemm::Parallelism::None,
        )
    }
}

/// Whether the AVX-512 path can run here (detected once).
pub fn fast_path_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static FAST: OnceLock<bool> = OnceLock::new();
        *FAST.get_or_init(|| {
            std::env::var_os("GOUSM_NO_AVX512").is_none()
                && std::arch::is_x86_feature_detected!("avx512f")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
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

/// `dst[i][n] = act(bias[i] + sum_k a[i][k] * src[off[k] + n])` for `i < m`, `n < npad`
/// (`npad` a multiple of [`NR`]); `dst` is `m x npad`. `src` must hold `max(off) + npad` values.
/// Returns false (and does nothing) when the AVX-512 path is unavailable.
#[cfg(test)]
pub(crate) fn offset_gemm_f32(
    a: &[f32],
    m: usize,
    k: usize,
    src: &[f32],
    off: &[usize],
    npad: usize,
    dst: &mut [f32],
) -> bool {
    let map = OutMap {
        plane: npad,
        pw: npad,
        ph: 1,
        ow: npad,
        oh: 1,
        nflat: npad,
    };
    offset_conv_f32(a, m, k, src, off, npad, &vec![0.0; m], Act::None, map, dst)
}

/// The convolution form: like [`offset_gemm_f32`], with bias and activation applied in registers
/// and the columns scattered straight into the output through `map` (no intermediate matrix).
#[allow(clippy::too_many_arguments)]
pub(crate) fn offset_conv_f32(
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
    if !fast_path_available() {
        return false;
    }
    assert_eq!(npad % NR, 0);
    assert_eq!(off.len(), k);
    assert!(a.len() >= m * k && bias.len() >= m);
    assert!(out.len() >= m * map.plane);
    assert!((map.nflat.saturating_sub(1) / (map.ph * map.pw) + 1) * map.oh * map.ow <= map.plane);
    assert!(map.ow <= map.pw && map.oh <= map.ph);
    let max_off = off.iter().copied().max().unwrap_or(0);
    assert!(src.len() >= max_off + npad, "offset_gemm: source too short");
    #[cfg(target_arch = "x86_64")]
    {
        // Pack A as tiles of 8 rows: [tile][k][8], zero rows beyond m.
        let tiles = m.div_ceil(8);
        let mut ap = vec![0f32; tiles * k * 8];
        for i in 0..m {
            let (t, r) = (i / 8, i % 8);
            for kk in 0..k {
                ap[(t * k + kk) * 8 + r] = a[i * k + kk];
            }
        }
        let (kind, slope) = match act {
            Act::None => (0u8, 0f32),
            Act::Relu => (1, 0.0),
            Act::Leaky(s) => (2, s),
        };
        // Column chunks per task: enough tasks for the threads, each a few micro-tiles wide.
        let tiles_n = npad / NR;
        let per = (tiles_n / (4 * threads())).clamp(1, 16);
        let optr = SendPtr(out.as_mut_ptr());
        (0..tiles_n.div_ceil(per))
            .into_par_iter()
            .for_each(|chunk| {
                let t0 = chunk * per;
                let t1 = (t0 + per).min(tiles_n);
                let mut runs = [(0usize, 0usize, 0usize); NR];
                for tn in t0..t1 {
                    let n0 = tn * NR;
                    // Runs of kept columns: (offset in the tile, output index, length).
                    let mut nr = 0;
                    let end = (n0 + NR).min(map.nflat);
                    let mut n = n0;
                    while n < end {
                        let (z, rem) = (n / (map.ph * map.pw), n % (map.ph * map.pw));
                        let (y, x) = (rem / map.pw, rem % map.pw);
                        let len = (map.pw - x).min(end - n);
                        if y < map.oh && x < map.ow {
                            runs[nr] = (n - n0, (z * map.oh + y) * map.ow + x, len.min(map.ow - x));
                            nr += 1;
                        }
                        n += len;
                    }
                    if nr == 0 {
                        continue;
                    }
                    for t in 0..tiles {
                        let rows = (m - t * 8).min(8);
                        let at = &ap[t * k * 8..(t + 1) * k * 8];
                        let bt = &bias[t * 8..t * 8 + rows];
                        // SAFETY: fast_path_available checked AVX-512F; the asserts above bound every
                        // read (src up to max_off + npad, a within the packed tile); every kept column
                        // maps to a distinct output index below `plane`, so tasks write disjoint values.
                        unsafe {
                            let o = optr.add(t * 8 * map.plane);
                            let e = avx512::Epi {
                                bias: bt,
                                kind,
                                slope,
                                runs: &runs[..nr],
                                out: o,
                                plane: map.plane,
                            };
                            match rows {
                                8 => avx512::tile::<8>(at, k, src, off, n0, &e),
                                7 => avx512::tile::<7>(at, k, src, off, n0, &e),
                                6 => avx512::tile::<6>(at, k, src, off, n0, &e),
                                5 => avx512::tile::<5>(at, k, src, off, n0, &e),
                                4 => avx512::tile::<4>(at, k, src, off, n0, &e),
                                3 => avx512::tile::<3>(at, k, src, off, n0, &e),
                                2 => avx512::tile::<2>(at, k, src, off, n0, &e),
                                _ => avx512::tile::<1>(at, k, src, off, n0, &e),
                            }
                        }
                    }
                }
            });
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (a, src, out, bias, act, map);
        false
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Epilogue of a micro-tile: bias, activation (0 none, 1 ReLU, 2 leaky with `slope`), and the
    /// runs of kept columns with their output indices.
    pub(super) struct Epi<'a> {
        pub bias: &'a [f32],
        pub kind: u8,
        pub slope: f32,
        pub runs: &'a [(usize, usize, usize)],
        pub out: *mut f32,
        pub plane: usize,
    }

    /// One micro-tile: MR rows (of the 8-wide packed A tile) x 32 columns starting at `n`.
    ///
    /// # Safety
    /// AVX-512F present; `src[off[k] + n .. + 32]` readable for all k; the epilogue's output
    /// indices `r * plane + idx .. + len` writable for r < MR.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tile<const MR: usize>(
        a: &[f32],
        k: usize,
        src: &[f32],
        off: &[usize],
        n: usize,
        e: &Epi,
    ) {
        unsafe {
            let mut acc0 = [_mm512_setzero_ps(); MR];
            let mut acc1 = [_mm512_setzero_ps(); MR];
            let sp = src.as_ptr().add(n);
            let ap = a.as_ptr();
            for kk in 0..k {
                let p = sp.add(*off.get_unchecked(kk));
                let b0 = _mm512_loadu_ps(p);
                let b1 = _mm512_loadu_ps(p.add(16));
                let ak = ap.add(kk * 8);
                for r in 0..MR {
                    let av = _mm512_set1_ps(*ak.add(r));
                    acc0[r] = _mm512_fmadd_ps(av, b0, acc0[r]);
                    acc1[r] = _mm512_fmadd_ps(av, b1, acc1[r]);
                }
            }
            let zero = _mm512_setzero_ps();
            let sl = _mm512_set1_ps(e.slope);
            let mut buf = [0f32; 32];
            for r in 0..MR {
                let b = _mm512_set1_ps(*e.bias.get_unchecked(r));
                let mut v0 = _mm512_add_ps(acc0[r], b);
                let mut v1 = _mm512_add_ps(acc1[r], b);
                match e.kind {
                    1 => {
                        v0 = _mm512_max_ps(v0, zero);
                        v1 = _mm512_max_ps(v1, zero);
                    }
                    2 => {
                        v0 = _mm512_max_ps(v0, _mm512_mul_ps(v0, sl));
                        v1 = _mm512_max_ps(v1, _mm512_mul_ps(v1, sl));
                    }
                    _ => {}
                }
                let row = e.out.add(r * e.plane);
                if e.runs.len() == 1 && e.runs[0].0 == 0 && e.runs[0].2 == 32 {
                    let d = row.add(e.runs[0].1);
                    _mm512_storeu_ps(d, v0);
                    _mm512_storeu_ps(d.add(16), v1);
                    continue;
                }
                _mm512_storeu_ps(buf.as_mut_ptr(), v0);
                _mm512_storeu_ps(buf.as_mut_ptr().add(16), v1);
                for &(s, idx, len) in e.runs {
                    std::ptr::copy_nonoverlapping(buf.as_ptr().add(s), row.add(idx), len);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_gemm_matches_plain_product() {
        let (m, k, n) = (11, 13, 64);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
        // B as an im2col-style matrix k x n (row stride n) plus slack.
        let b: Vec<f32> = (0..k * n + NR)
            .map(|i| ((i * 3) % 7) as f32 * 0.5)
            .collect();
        let off: Vec<usize> = (0..k).map(|kk| kk * n).collect();
        let mut d = vec![0f32; m * n];
        if !offset_gemm_f32(&a, m, k, &b, &off, n, &mut d) {
            return; // no AVX-512 on this machine: nothing to compare
        }
        let mut r = vec![0f32; m * n];
        matmul(m, n, k, &a, k, 1, &b, n, 1, &mut r, false);
        for (x, y) in d.iter().zip(&r) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }
}
