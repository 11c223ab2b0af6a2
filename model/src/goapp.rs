//! GOAPP: geometry-based occlusion-aware post-processing (paper Alg 2).
//!
//! For every row, occluded and left-exclusive pixels (mask from [`crate::occlusion`]) get new
//! disparities from their visible neighbours:
//! - the *leading run* (the occluded pixels before the row's first visible pixel: the
//!   left-exclusive band, which has no background to its left) is filled right to left, each pixel
//!   with the mean of the `N` pixels to its right;
//! - every other occluded pixel is filled left to right with the mean of the `N` pixels to its left,
//!   the background side of an occlusion (the occluder is always to the right, Eq 7).
//! Filled values feed the next ones in both directions, as in the paper.
//!
//! # How the garbled pseudo-code is read
//! Alg 2 writes `D_{i,j} <- 1/N sum_{m=N+1}^{1} M(i, j+m)` and `sum_{m=-N-1}^{-1}`: it sums the mask
//! `M` where the disparity `D` is meant, and its bounds are off by one. We read them as
//! `mean(D[i, j+1 ..= j+N])` and `mean(D[i, j-N ..= j-1])`. The first loop's `k` is the last index of
//! the leading occluded run (`M[i, 0..=k] = 1`, `M[i, k+1] = 0`); the paper's second loop runs over
//! every column after `k` and we change only the occluded ones there, leaving visible pixels intact.
//! Near the row ends fewer than `N` neighbours exist: the mean is over those that do. The left
//! window of an interior hole stops at the first visible pixel: the leading run is not background.
//! A row with no visible pixel is left unchanged (there is nothing to fill from).
//!
//! Departure: the paper fills the leading run first; we fill it last, so that its right-hand
//! window (which can reach past the first visible pixel into an occluded pixel) reads filled values
//! instead of the unreliable predictions GOAPP exists to replace. The two orders differ only when an
//! occluded pixel lies within `N` of the row's first visible pixel.
//!
//! # Fixed latency
//! Each row costs the same whatever its content: the window sums are running sums (one add and one
//! subtract per pixel), the leading run plus the rest always cover the row exactly once, and the
//! choice between keeping and filling a pixel is a select, not a data-dependent loop. The only
//! content-dependent quantity, `k`, moves work between the two passes without changing its total.

use crate::plane::{DisparityMap, Mask};

/// Default neighbourhood size `N` (paper: 10).
pub const DEFAULT_NEIGHBOURS: usize = 10;

/// GOAPP with its scratch row preallocated; build once per width, apply to every frame.
#[derive(Clone, Debug)]
pub struct Goapp {
    neighbours: usize,
    /// Copy of the row being filled, so the windows read filled values in filling order.
    row: Vec<f32>,
}

impl Goapp {
    pub fn new(width: usize, neighbours: usize) -> Self {
        Self {
            neighbours: neighbours.max(1),
            row: vec![0.0; width],
        }
    }

    pub fn neighbours(&self) -> usize {
        self.neighbours
    }

    /// Fills the occluded pixels of `disp` in place. `mask` must have the same size; a mask of
    /// another size is a caller bug and leaves `disp` unchanged (returns `false`).
    pub fn apply(&mut self, disp: &mut DisparityMap, mask: &Mask) -> bool {
        if !disp.same_size(mask) {
            return false;
        }
        let w = disp.width;
        for y in 0..disp.height {
            let (d, m) = (&mut disp.data[y * w..(y + 1) * w], mask.row(y));
            self.apply_row(d, m);
        }
        true
    }

    /// One row, in place. `disp.len() == mask.len()`, at most the width given to [`Goapp::new`].
    pub fn apply_row(&mut self, disp: &mut [f32], mask: &[u8]) {
        let w = disp.len().min(mask.len());
        if self.row.len() < w {
            self.row.resize(w, 0.0);
        }
        let n = self.neighbours;
        let row = &mut self.row[..w];
        row.copy_from_slice(&disp[..w]);
        // First visible pixel; w when none (row left unchanged).
        let first_visible = mask[..w].iter().position(|&m| m == 0).unwrap_or(w);
        if first_visible == w {
            return;
        }
        // The rest, left to right: window = row[max(j-n, first_visible) ..= j-1].
        // The window never reaches back into the leading run: it is not background.
        let mut sum = 0f64;
        let mut count = 0usize;
        for j in first_visible..w {
            let fill = (sum / count.max(1) as f64) as f32;
            let v = if mask[j] != 0 && count > 0 {
                fill
            } else {
                row[j]
            };
            row[j] = v;
            sum += v as f64;
            count += 1;
            if count > n {
                sum -= row[j - n] as f64;
                count = n;
            }
        }
        // Leading run, right to left: window = row[j+1 ..= j+n] clipped to the row.
        let end = (first_visible + n).min(w);
        let mut sum: f64 = row[first_visible..end].iter().map(|&v| v as f64).sum();
        let mut count = end - first_visible;
        for j in (0..first_visible).rev() {
            let v = (sum / count as f64) as f32;
            row[j] = v;
            sum += v as f64;
            count += 1;
            if count > n {
                sum -= row[j + n] as f64;
                count = n;
            }
        }
        disp[..w].copy_from_slice(row);
    }
}

/// Convenience for offline use (allocates); the runtime keeps a [`Goapp`].
pub fn goapp(disp: &mut DisparityMap, mask: &Mask, neighbours: usize) -> bool {
    Goapp::new(disp.width, neighbours).apply(disp, mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Straight reading of Alg 2 (in our order: interior holes, then the leading run) with
    /// explicit window loops (O(W*N)).
    fn reference_row(d: &mut [f32], m: &[u8], n: usize) {
        let w = d.len();
        let Some(k1) = m.iter().position(|&v| v == 0) else {
            return;
        };
        for j in k1..w {
            if m[j] != 0 {
                let lo = j.saturating_sub(n).max(k1);
                let vals: Vec<f32> = (lo..j).map(|i| d[i]).collect();
                d[j] = (vals.iter().map(|&v| v as f64).sum::<f64>() / vals.len() as f64) as f32;
            }
        }
        for j in (0..k1).rev() {
            let hi = (j + n).min(w - 1);
            let vals: Vec<f32> = (j + 1..=hi).map(|i| d[i]).collect();
            d[j] = (vals.iter().map(|&v| v as f64).sum::<f64>() / vals.len() as f64) as f32;
        }
    }

    fn random_case(rng: &mut Rng, w: usize) -> (Vec<f32>, Vec<u8>) {
        let d: Vec<f32> = (0..w).map(|_| rng.range(0.0, 50.0)).collect();
        let mut m = vec![0u8; w];
        let lead = rng.below(w.min(12) + 1);
        m[..lead].fill(1);
        let mut j = lead;
        while j < w {
            if rng.bool(0.1) {
                let len = 1 + rng.below(15);
                for v in m.iter_mut().skip(j).take(len) {
                    *v = 1;
                }
                j += len;
            }
            j += 1;
        }
        (d, m)
    }

    #[test]
    fn equals_reference_on_random_rows() {
        let mut rng = Rng::new(11);
        for trial in 0..500 {
            let w = 1 + rng.below(60);
            let n = 1 + trial % 12;
            let (d, m) = random_case(&mut rng, w);
            let mut fast = d.clone();
            Goapp::new(w, n).apply_row(&mut fast, &m);
            let mut slow = d.clone();
            reference_row(&mut slow, &m, n);
            for (a, b) in fast.iter().zip(&slow) {
                assert!(
                    (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                    "trial {trial}: {fast:?} vs {slow:?}"
                );
            }
        }
    }

    #[test]
    fn visible_untouched_occluded_filled_finite() {
        let mut rng = Rng::new(5);
        let (w, h) = (80, 20);
        let mut disp = DisparityMap::new(w, h);
        let mut mask = Mask::new(w, h);
        for y in 0..h {
            let (d, m) = random_case(&mut rng, w);
            disp.row_mut(y).copy_from_slice(&d);
            mask.row_mut(y).copy_from_slice(&m);
        }
        // Mark occluded pixels with a sentinel that no mean of visible values can produce.
        let original = disp.clone();
        for (d, &m) in disp.data.iter_mut().zip(&mask.data) {
            if m != 0 {
                *d = -1000.0;
            }
        }
        let mut g = Goapp::new(w, DEFAULT_NEIGHBOURS);
        assert!(g.apply(&mut disp, &mask));
        for i in 0..w * h {
            assert!(disp.data[i].is_finite());
            if mask.data[i] == 0 {
                assert_eq!(disp.data[i], original.data[i]);
            } else {
                assert!((0.0..=50.0).contains(&disp.data[i]), "{}", disp.data[i]);
            }
        }
    }

    #[test]
    fn hand_computed_row() {
        // N = 2: leading run [0, 1] from the right, an interior hole at 4 from the left.
        let mut d = vec![0.0, 0.0, 4.0, 8.0, 99.0, 2.0];
        let m = [1, 1, 0, 0, 1, 0];
        Goapp::new(6, 2).apply_row(&mut d, &m);
        // j=1: mean(4, 8) = 6; j=0: mean(6, 4) = 5; j=4: mean(4, 8) = 6.
        assert_eq!(d, vec![5.0, 6.0, 4.0, 8.0, 6.0, 2.0]);
    }

    #[test]
    fn fully_occluded_row_and_wrong_mask_size_unchanged() {
        let mut d = vec![1.0, 2.0, 3.0];
        Goapp::new(3, 10).apply_row(&mut d, &[1, 1, 1]);
        assert_eq!(d, vec![1.0, 2.0, 3.0]);
        let mut disp = DisparityMap::filled(3, 2, 1.0);
        assert!(!goapp(&mut disp, &Mask::new(2, 2), 10));
    }
}
