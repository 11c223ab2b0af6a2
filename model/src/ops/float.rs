//! The element types the custom ops run on (f32 for the network, f64 for gradient checks), and
//! access to candle's CPU storage as typed slices.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::ops::{Add, AddAssign, Mul, MulAssign, Range, Sub, SubAssign};

/// f32 or f64.
pub(crate) trait Float:
    candle_core::WithDType
    + Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn of(v: f64) -> Self;
    fn slice_mut(s: &mut CpuStorage) -> Option<&mut [Self]>;
    fn storage(v: Vec<Self>) -> CpuStorage;
}

/// [`Float`] for `$t`, held by candle's `CpuStorage::$variant`.
macro_rules! float {
    ($t:ty, $variant:ident) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            fn of(v: f64) -> Self {
                v as $t
            }
            fn slice_mut(s: &mut CpuStorage) -> Option<&mut [Self]> {
                match s {
                    CpuStorage::$variant(v) => Some(v),
                    _ => None,
                }
            }
            fn storage(v: Vec<Self>) -> CpuStorage {
                CpuStorage::$variant(v)
            }
        }
    };
}
float!(f32, F32);
float!(f64, F64);

/// The range of its storage's values that `l` points at, or an error naming `op` when the
/// layout is not contiguous. Every custom op's input access goes through it.
pub(crate) fn contiguous_range(l: &Layout, op: &str) -> Result<Range<usize>> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(a..b),
        None => candle_core::bail!("{op}: input is not contiguous"),
    }
}

/// The contiguous part of a storage a layout points at, writable (in-place ops).
pub(crate) fn contiguous_mut<'a, T: Float>(
    s: &'a mut CpuStorage,
    l: &Layout,
    op: &'static str,
) -> Result<&'a mut [T]> {
    let v = T::slice_mut(s).ok_or_else(|| {
        candle_core::Error::Msg(format!("{op}: unsupported dtype (f32, f64 only)"))
    })?;
    Ok(&mut v[contiguous_range(l, op)?])
}

/// The one input of a custom op as the contiguous `T` values its layout points at, or an error
/// naming `op` and the element type it expects. The custom ops of this crate (f32/f64 and
/// int8) and of the training loss read their inputs through it.
pub fn op_input<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
) -> Result<&'a [T]> {
    let v = s
        .as_slice::<T>()
        .map_err(|_| candle_core::Error::Msg(format!("{op}: expected {}", T::DTYPE.as_str())))?;
    Ok(&v[contiguous_range(l, op)?])
}

/// The gradients of a two-input op with respect to its inputs.
pub(crate) type Grads2 = Result<(Option<Tensor>, Option<Tensor>)>;

/// The gradients `dl`, `dr` of a two-input op as tensors shaped like its inputs `l`, `r`.
pub(crate) fn grads_like<T: Float>((l, r): (&Tensor, &Tensor), dl: Vec<T>, dr: Vec<T>) -> Grads2 {
    let dev = l.device();
    Ok((
        Some(Tensor::from_vec(dl, l.shape(), dev)?),
        Some(Tensor::from_vec(dr, r.shape(), dev)?),
    ))
}

/// A linear map from (B, C, H, W) tensors of one spatial size to another, on f32 or f64 planes
/// (the bilinear resize, the replicate padding), with its adjoint. [`Linear`] makes it candle's
/// `CustomOp1` whose backward is the adjoint, so each map writes only its two loops.
pub(crate) trait PlaneMap: Copy + Send + Sync + 'static {
    /// candle's name of the op.
    const NAME: &'static str;
    /// What errors call the op.
    const SHORT: &'static str;
    /// (H, W) of the map's input and of its output.
    fn sizes(&self) -> ((usize, usize), (usize, usize));
    /// The map on `planes` contiguous planes of the input size.
    fn forward<T: Float>(&self, x: &[T], planes: usize) -> Vec<T>;
    /// Its adjoint on `planes` planes of the output size.
    fn adjoint<T: Float>(&self, g: &[T], planes: usize) -> Vec<T>;
}

/// The loop of every [`PlaneMap`]: `planes` output planes of `out_len` values, each written by
/// `f(out_plane, src_plane)` from the matching plane of `src` (`in_len` values), the planes in
/// parallel.
pub(crate) fn map_planes<T: Float>(
    src: &[T],
    planes: usize,
    (in_len, out_len): (usize, usize),
    f: impl Fn(&mut [T], &[T]) + Send + Sync,
) -> Vec<T> {
    let mut out = vec![T::ZERO; planes * out_len];
    out.par_chunks_mut(out_len)
        .zip(src.par_chunks(in_len))
        .for_each(|(o, s)| f(o, s));
    out
}

/// A [`PlaneMap`] (`adjoint` false) or its adjoint as candle's `CustomOp1`; the backward of
/// each is the other.
#[derive(Clone, Copy)]
pub(crate) struct Linear<M> {
    pub map: M,
    pub adjoint: bool,
}

impl<M: PlaneMap> Linear<M> {
    /// `map` on `x` (B, C, H, W) as a differentiable op, or `x` itself where the map keeps the
    /// size.
    pub(crate) fn apply(x: &Tensor, map: M) -> Result<Tensor> {
        let (input, output) = map.sizes();
        if input == output {
            return Ok(x.clone());
        }
        x.contiguous()?.apply_op1(Self {
            map,
            adjoint: false,
        })
    }

    fn typed<T: Float>(&self, s: &CpuStorage, l: &Layout, planes: usize) -> Result<CpuStorage> {
        let x = op_input::<T>(s, l, M::SHORT)?;
        Ok(T::storage(if self.adjoint {
            self.map.adjoint(x, planes)
        } else {
            self.map.forward(x, planes)
        }))
    }
}

impl<M: PlaneMap> CustomOp1 for Linear<M> {
    fn name(&self) -> &'static str {
        M::NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = l.shape().dims4()?;
        let (input, output) = self.map.sizes();
        let (from, to) = if self.adjoint {
            (output, input)
        } else {
            (input, output)
        };
        if (h, w) != from {
            candle_core::bail!(
                "{}: input {h}x{w}, expected {}x{}",
                M::SHORT,
                from.0,
                from.1
            );
        }
        let st = match s {
            CpuStorage::F32(_) => self.typed::<f32>(s, l, b * c)?,
            CpuStorage::F64(_) => self.typed::<f64>(s, l, b * c)?,
            _ => candle_core::bail!("{}: unsupported dtype", M::SHORT),
        };
        Ok((st, Shape::from((b, c, to.0, to.1))))
    }

    fn bwd(&self, _x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let op = Self {
            adjoint: !self.adjoint,
            ..*self
        };
        Ok(Some(g.contiguous()?.apply_op1(op)?))
    }
}

/// A two-input custom op of this crate on f32 or f64: the output shape from the checked input
/// layouts, the forward pass on contiguous typed slices and the backward pass. [`Op2`] makes it
/// candle's `CustomOp2`, so the storage plumbing is written once for all of them.
pub(crate) trait FloatOp2: Send + Sync {
    /// candle's name of the op.
    const NAME: &'static str;
    /// What the forward pass's errors call the op.
    const SHORT: &'static str;
    /// What the forward pass needs of the input shape.
    type Dims: Copy;
    fn shape(&self, l1: &Layout, l2: &Layout) -> Result<(Self::Dims, Shape)>;
    fn forward<T: Float>(&self, a: &[T], b: &[T], dims: Self::Dims) -> Vec<T>;
    /// The backward pass in `T`, the dtype of the output gradient `g` ([`Op2`] dispatches).
    fn backward<T: Float>(&self, inputs: (&Tensor, &Tensor), y: &Tensor, g: &Tensor) -> Grads2;
}

/// A [`FloatOp2`] as candle's `CustomOp2`.
pub(crate) struct Op2<O>(pub O);

impl<O: FloatOp2> Op2<O> {
    fn typed<T: Float>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        dims: O::Dims,
    ) -> Result<CpuStorage> {
        let a = op_input::<T>(s1, l1, O::SHORT)?;
        let b = op_input::<T>(s2, l2, O::SHORT)?;
        Ok(T::storage(self.0.forward(a, b, dims)))
    }
}

impl<O: FloatOp2> CustomOp2 for Op2<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (dims, shape) = self.0.shape(l1, l2)?;
        let st = match s1 {
            CpuStorage::F32(_) => self.typed::<f32>(s1, l1, s2, l2, dims)?,
            CpuStorage::F64(_) => self.typed::<f64>(s1, l1, s2, l2, dims)?,
            _ => candle_core::bail!("{}: unsupported dtype", O::SHORT),
        };
        Ok((st, shape))
    }

    fn bwd(&self, a: &Tensor, b: &Tensor, y: &Tensor, g: &Tensor) -> Grads2 {
        match g.dtype() {
            candle_core::DType::F32 => self.0.backward::<f32>((a, b), y, g),
            candle_core::DType::F64 => self.0.backward::<f64>((a, b), y, g),
            d => candle_core::bail!("{} backward: unsupported dtype {d:?}", O::SHORT),
        }
    }
}

/// A three-input custom op of this crate on f32 or f64 (the convolution, the training batch
/// norm): its output shape, its forward pass on the inputs' storages and its backward pass in the
/// output gradient's dtype. [`Op3`] makes it candle's `CustomOp3`, the dtype dispatch written once.
pub(crate) trait FloatOp3: Send + Sync {
    /// candle's name of the op.
    const NAME: &'static str;
    /// What errors call the op.
    const SHORT: &'static str;
    fn out_shape(&self, first: &Layout) -> Shape;
    fn forward<T: Float>(&self, inputs: [(&CpuStorage, &Layout); 3]) -> Result<CpuStorage>;
    /// The gradients of the three inputs.
    fn backward<T: Float>(
        &self,
        inputs: [&Tensor; 3],
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<[Tensor; 3]>;
}

/// A [`FloatOp3`] as candle's `CustomOp3`.
pub(crate) struct Op3<O>(pub O);

impl<O: FloatOp3> candle_core::CustomOp3 for Op3<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let inputs = [(s1, l1), (s2, l2), (s3, l3)];
        let st = match s1 {
            CpuStorage::F32(_) => self.0.forward::<f32>(inputs)?,
            CpuStorage::F64(_) => self.0.forward::<f64>(inputs)?,
            _ => candle_core::bail!("{}: unsupported dtype (f32, f64 only)", O::SHORT),
        };
        Ok((st, self.0.out_shape(l1)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [ga, gb, gc] = match gy.dtype() {
            candle_core::DType::F32 => self.0.backward::<f32>([a, b, c], y, gy)?,
            candle_core::DType::F64 => self.0.backward::<f64>([a, b, c], y, gy)?,
            d => candle_core::bail!("{} backward: unsupported dtype {d:?}", O::SHORT),
        };
        Ok((Some(ga), Some(gb), Some(gc)))
    }
}

/// `(b, c, h, w)` of a 4-D tensor.
pub(crate) type Dims4 = (usize, usize, usize, usize);

/// A two-input op on a left and a right feature map of one `(B, C, H, W)` shape: [`Pair`]
/// makes it a [`FloatOp2`], with the check that the two shapes agree written once.
pub(crate) trait PairOp: Send + Sync {
    /// candle's name of the op.
    const NAME: &'static str;
    /// What the forward pass's errors call the op.
    const SHORT: &'static str;
    /// The output shape for features of `dims`, or why the op cannot run on them.
    fn out_shape(&self, dims: Dims4) -> Result<Shape>;
    fn fwd<T: Float>(&self, l: &[T], r: &[T], dims: Dims4) -> Vec<T>;
    /// The gradients with respect to `l` and `r` of the output gradient `gy`, in `T`.
    fn bwd_t<T: Float>(&self, l: &Tensor, r: &Tensor, gy: &Tensor) -> Grads2;
}

/// A [`PairOp`] as a [`FloatOp2`] (and, in [`Op2`], candle's `CustomOp2`).
pub(crate) struct Pair<O>(pub O);

impl<O: PairOp> FloatOp2 for Pair<O> {
    const NAME: &'static str = O::NAME;
    const SHORT: &'static str = O::SHORT;
    type Dims = Dims4;

    fn shape(&self, l1: &Layout, l2: &Layout) -> Result<(Dims4, Shape)> {
        let dims = l1.shape().dims4()?;
        if l2.shape().dims() != l1.shape().dims() {
            candle_core::bail!(
                "{}: left {:?} and right {:?} differ",
                O::SHORT,
                l1.shape(),
                l2.shape()
            );
        }
        Ok((dims, self.0.out_shape(dims)?))
    }

    fn forward<T: Float>(&self, l: &[T], r: &[T], dims: Dims4) -> Vec<T> {
        self.0.fwd(l, r, dims)
    }

    fn backward<T: Float>(&self, (l, r): (&Tensor, &Tensor), _y: &Tensor, g: &Tensor) -> Grads2 {
        self.0.bwd_t::<T>(l, r, g)
    }
}

/// A tensor's values as a contiguous vector of `T` (a copy; used in backward passes).
pub(crate) fn to_vec<T: Float>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
}

/// Wrapper that lets disjoint writes through one pointer cross rayon's thread boundary.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T>(pub *mut T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}
impl<T> SendPtr<T> {
    /// # Safety
    /// Callers write disjoint ranges only.
    pub unsafe fn add(self, i: usize) -> *mut T {
        unsafe { self.0.add(i) }
    }
}

/// `s` as `&[f32]` when `T` is f32.
pub(crate) fn as_f32<T: Float>(s: &[T]) -> Option<&[f32]> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: T is f32 (same type, same layout).
        Some(unsafe { std::slice::from_raw_parts(s.as_ptr() as *const f32, s.len()) })
    } else {
        None
    }
}

/// `s` as `&mut [f32]` when `T` is f32.
pub(crate) fn as_f32_mut<T: Float>(s: &mut [T]) -> Option<&mut [f32]> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: T is f32 (same type, same layout).
        Some(unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr() as *mut f32, s.len()) })
    } else {
        None
    }
}

/// `exp(-x)` for `x >= 0` (and saturating to 0 beyond `x > 87`), vectorisable.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    // 2^t with t = -x * log2(e), split into integer n and fraction f in [-0.5, 0.5).
    let t = (-x * std::f32::consts::LOG2_E).max(-126.0);
    // round to nearest by the 1.5 * 2^23 trick (no libm call, vectorises without SSE4.1)
    const MAGIC: f32 = 12_582_912.0;
    let n = (t + MAGIC) - MAGIC;
    // 2^n from the bits of t + MAGIC, which are MAGIC's plus n (its ulp is 1): integer lanes,
    // where `n as i32`'s saturating conversion compiles to scalar code and branches.
    let n_int = (t + MAGIC).to_bits().wrapping_sub(MAGIC.to_bits());
    let bits = n_int.wrapping_add(127) << 23;
    f32::from_bits(bits) * exp2_fraction(t - n)
}

/// 2^f on [-0.5, 0.5): Taylor polynomial of degree 6 (truncation error < 2e-7).
#[inline(always)]
fn exp2_fraction(f: f32) -> f32 {
    1.0 + f
        * (std::f32::consts::LN_2
            + f * (0.240_226_5
                + f * (0.055_504_11
                    + f * (0.009_618_129 + f * (0.001_333_355_8 + f * 0.000_154_035_3)))))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `exp_neg` as first written: 2^n by a float-to-int conversion of the rounded exponent.
    fn exp_neg_by_conversion(x: f32) -> f32 {
        let t = (-x * std::f32::consts::LOG2_E).max(-126.0);
        const MAGIC: f32 = 12_582_912.0;
        let n = (t + MAGIC) - MAGIC;
        f32::from_bits((((n as i32) + 127) as u32) << 23) * exp2_fraction(t - n)
    }

    #[test]
    fn exp_neg_takes_its_exponent_from_the_bits_as_the_conversion_would() {
        let sweep = (0..480_000).map(|i| i as f32 * 2.5e-4);
        let edges = [
            0.0,
            f32::MIN_POSITIVE,
            87.0,
            87.5,
            88.0,
            1e3,
            1e30,
            f32::MAX,
        ];
        for x in sweep.chain(edges) {
            assert_eq!(
                exp_neg(x).to_bits(),
                exp_neg_by_conversion(x).to_bits(),
                "x {x}"
            );
        }
    }

    #[test]
    fn exp_neg_matches_std() {
        for i in 0..20000 {
            let x = i as f32 * 0.005;
            let (a, b) = (exp_neg(x), (-x).exp());
            assert!((a - b).abs() <= 1e-5 * b + 1e-37, "{x} {a} {b}");
        }
        assert_eq!(exp_neg(1000.0), exp_neg(1000.0).max(0.0));
        assert!(exp_neg(1000.0) < 1e-37);
    }
}
