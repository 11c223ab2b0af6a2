//! int8 inference for GOUSM: the quantised forward pass of the network of paper Sec 4.2
//! (Tables 4-5). Not in the paper (which runs f32 on a GPU); added for real time on 2 CPU cores.
//!
//! * [`kernel`]: u8 x i8 -> i32 convolution kernels (AVX-512 VNNI, AVX-VNNI, exact AVX2, scalar),
//!   chosen at run time, with implicit im2col (indirection), split over threads.
//! * [`ops`]: the kernels as candle custom ops (quantise, dequantise, conv with fused bias,
//!   activation, f32 residual and requantisation).
//! * [`model`]: post-training quantisation of [`crate::net::Gousm`] ([`QuantGousm`]): BN folding,
//!   calibration, int8 forward with the same signature, save/load of the quantised weights;
//!   [`Precision`] and the [`StereoNet`] trait for the runtime.

pub mod calib;
pub mod kernel;
pub mod model;
pub mod ops;

pub use kernel::{ConvShape, PackedWeights, Path};
pub use model::{LayerTiming, Precision, Profile, QuantGousm, StereoNet};

#[cfg(test)]
mod tests;
