//! Test helpers: deterministic random tensors, closeness, finite-difference gradient checks.

use crate::rng::Rng;
use candle_core::{DType, Device, Result, Tensor, Var};

pub(crate) fn rand_tensor(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    let mut r = Rng::new(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| r.range(-1.0, 1.0) as f64).collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

pub(crate) fn assert_close(got: &[f64], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert!(
            (a - b).abs() <= tol * (1.0 + b.abs()),
            "{what}: element {i}: {a} vs {b}"
        );
    }
}

/// Checks the analytic gradient of `sum(f(inputs) * r)` (r fixed random) against central
/// differences for up to 40 elements of every input (f64 inputs).
pub(crate) fn fd_check(
    inputs: &[Tensor],
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
    tol: f64,
    what: &str,
) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&ts).unwrap();
    let r = rand_tensor(y.dims(), 999, y.dtype());
    let loss = |t: &[Tensor]| -> f64 {
        f(t).unwrap()
            .mul(&r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let grads = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
    let eps = 1e-5;
    for (i, v) in vars.iter().enumerate() {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient for input {i}"));
        let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let base: Vec<f64> = inputs[i].flatten_all().unwrap().to_vec1().unwrap();
        let n = base.len();
        let step = (n / 40).max(1);
        for e in (0..n).step_by(step) {
            let probe = |d: f64| {
                let mut b = base.clone();
                b[e] += d;
                let mut t = ts.clone();
                t[i] = Tensor::from_vec(b, inputs[i].dims(), &Device::Cpu).unwrap();
                loss(&t)
            };
            let num = (probe(eps) - probe(-eps)) / (2.0 * eps);
            assert!(
                (num - g[e]).abs() <= tol.max(1e-6) * 10.0 + 1e-4 * num.abs(),
                "{what}: input {i} element {e}: analytic {} vs numeric {num}",
                g[e]
            );
        }
    }
}

/// The largest absolute value of a tensor.
pub(crate) fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_scalar()
        .unwrap()
}

/// Every value of `t`, as f64.
pub(crate) fn values_f64(t: &Tensor) -> Vec<f64> {
    let v = || t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>();
    v().unwrap()
}

/// The reference for the batch norms of this crate: candle_nn's `BatchNorm` in training mode
/// (eps 1e-5, momentum 0.1, starting from running mean 0 and variance 1) with `gamma` and `beta`,
/// then the activation. Returns the output, the batch norm (its running statistics now updated)
/// and the variables holding `bn.weight` and `bn.bias`.
pub(crate) fn candle_bn_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    act: super::Act,
) -> (Tensor, candle_nn::BatchNorm, [Var; 2]) {
    use candle_nn::{BatchNormConfig, ModuleT, VarBuilder, VarMap};
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, x.dtype(), &Device::Cpu);
    let cfg = BatchNormConfig {
        eps: 1e-5,
        remove_mean: true,
        affine: true,
        momentum: 0.1,
    };
    let bn = candle_nn::batch_norm(x.dim(1).unwrap(), cfg, vb.pp("bn")).unwrap();
    let vars = ["bn.weight", "bn.bias"].map(|name| vm.data().lock().unwrap()[name].clone());
    vars[0].set(gamma).unwrap();
    vars[1].set(beta).unwrap();
    let y = bn.forward_t(x, true).unwrap();
    let y = match act {
        super::Act::None => y,
        super::Act::Relu => y.relu().unwrap(),
        super::Act::Leaky(s) => candle_nn::ops::leaky_relu(&y, s as f64).unwrap(),
    };
    (y, bn, vars)
}

/// The shapes and activations the batch norms are checked against [`candle_bn_train`] on: 2-D
/// and 3-D activations, every kind of activation.
pub(crate) fn bn_cases() -> [(Vec<usize>, super::Act); 3] {
    [
        (vec![2, 3, 5, 7], super::Act::Leaky(0.2)),
        (vec![1, 4, 3, 2, 6], super::Act::None),
        (vec![3, 2, 9, 4], super::Act::Relu),
    ]
}

/// Batch norm inputs for an f64 activation of `shape` (B, C, ...): `[x, gamma, beta]`, x
/// uniform in [-2.3, 3.7] and gamma, beta per channel in [-1, 1], from the seeds `seed`,
/// `seed + 1` and `seed + 2`.
pub(crate) fn bn_inputs(shape: &[usize], seed: u64) -> [Tensor; 3] {
    let c = shape[1];
    [
        ((rand_tensor(shape, seed, DType::F64) * 3.0).unwrap() + 0.7).unwrap(),
        rand_tensor(&[c], seed + 1, DType::F64),
        rand_tensor(&[c], seed + 2, DType::F64),
    ]
}
