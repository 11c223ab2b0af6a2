//! int8 inference for GOUSM (the quantised forward pass of the network of paper Sec 4.2,
//! Tables 4-5); not part of the paper, which runs in f32 on a GPU.
//!
//! * [`kernel`]: u8 x i8 -> i32 convolution kernels (AVX-512 VNNI, AVX-VNNI, AVX2, scalar), chosen
//!   at run time, with implicit im2col.

pub mod kernel;
pub mod ops;

pub use kernel::{ConvShape, PackedWeights, Path};
