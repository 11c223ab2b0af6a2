//! Element-wise sums for the residual connections, `a + b` and `relu(a + b)`, on rayon's pool.
//!
//! Why not candle's `+`: candle 0.11 runs large element-wise ops on its own spin-waiting thread
//! pool; next to the convolutions (rayon) that is a second set of busy threads on the same two
//! cores, and profiles of the forward pass showed a sixth of the time spent spinning in it.

use super::float::{Float, FloatOp2, Grads2, Op2, to_vec};
use candle_core::{Layout, Result, Shape, Tensor};
use rayon::prelude::*;

const CHUNK: usize = 16 * 1024;

#[derive(Clone, Copy)]
struct Add {
    relu: bool,
}

impl FloatOp2 for Add {
    const NAME: &'static str = "gousm-add";
    const SHORT: &'static str = "add";
    type Dims = ();

    fn shape(&self, l1: &Layout, l2: &Layout) -> Result<((), Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("add: shapes {:?} and {:?} differ", l1.shape(), l2.shape());
        }
        Ok(((), l1.shape().clone()))
    }

    fn forward<T: Float>(&self, a: &[T], b: &[T], _: ()) -> Vec<T> {
        let mut out = vec![T::ZERO; a.len()];
        let relu = self.relu;
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (x, y))| {
                for ((o, x), y) in o.iter_mut().zip(x).zip(y) {
                    let v = *x + *y;
                    *o = if relu && v <= T::ZERO { T::ZERO } else { v };
                }
            });
        out
    }

    fn backward<T: Float>(&self, _: (&Tensor, &Tensor), y: &Tensor, g: &Tensor) -> Grads2 {
        let g = if self.relu {
            mask::<T>(y, g)?
        } else {
            g.clone()
        };
        Ok((Some(g.clone()), Some(g)))
    }
}

fn mask<T: Float>(y: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (yv, mut gv) = (to_vec::<T>(y)?, to_vec::<T>(g)?);
    gv.par_iter_mut().zip(yv.par_iter()).for_each(|(g, y)| {
        if *y <= T::ZERO {
            *g = T::ZERO
        }
    });
    Tensor::from_vec(gv, g.shape(), g.device())
}

/// `a + b` (same shape). Differentiable.
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?
        .apply_op2(&b.contiguous()?, Op2(Add { relu: false }))
}

/// `relu(a + b)` (same shape). Differentiable.
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?
        .apply_op2(&b.contiguous()?, Op2(Add { relu: true }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor};
    use candle_core::DType;

    #[test]
    fn add_matches_candle_and_has_gradients() {
        let a = rand_tensor(&[2, 3, 40, 700], 1, DType::F64);
        let b = rand_tensor(&[2, 3, 40, 700], 2, DType::F64);
        let want: Vec<f64> = (&a + &b)
            .unwrap()
            .relu()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got: Vec<f64> = add_relu(&a, &b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_close(&got, &want, 0.0, "add_relu");
        let a = rand_tensor(&[1, 2, 3, 4], 3, DType::F64);
        let b = rand_tensor(&[1, 2, 3, 4], 4, DType::F64);
        fd_check(&[a.clone(), b.clone()], |t| add(&t[0], &t[1]), 1e-8, "add");
        fd_check(&[a, b], |t| add_relu(&t[0], &t[1]), 1e-8, "add_relu");
    }
}
