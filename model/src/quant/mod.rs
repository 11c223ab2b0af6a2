//! int8 inference for GOUSM: the quantised forward pass of the network of paper Sec 4.2
//! (Tables 4-5). Not in the paper (which runs f32 on a GPU); added for real time on 2 CPU cores.
//!
//! * [`kernel`]: u8 x i8 -> i32 convolution kernels (AVX-512 VNNI row kernels with output
//!   pixels packed into the lanes and a fused vectorised epilogue, AVX-512 VNNI / AVX-VNNI / exact
//!   AVX2 / scalar tiles with implicit im2col), chosen at run time, split over threads.
//! * [`ops`]: the kernels as candle custom ops (quantise, dequantise, conv with fused bias,
//!   activation, f32 residual and requantisation; a conv reading several inputs without
//!   concatenating them).
//! * [`model`]: post-training quantisation of [`crate::net::Gousm`] ([`QuantGousm`]): BN folding,
//!   calibration, int8 forward with the same signature, save/load of the quantised weights;
//!   [`Precision`] and the [`StereoNet`] trait for the runtime.

pub mod calib;
pub mod kernel;
pub mod model;
mod norm;
pub mod ops;

pub use kernel::{ConvShape, PackedWeights, Path};
pub use model::{LayerTiming, Precision, Profile, QuantGousm, StereoNet};

/// Keeps freed memory in the process instead of returning it to the kernel (glibc `mallopt`:
/// mmap threshold 128 MiB, trim threshold 512 MiB), so that the multi-megabyte activations a
/// forward pass allocates and frees are not page-faulted in again on every frame. Measured on
/// the 2-core machine (see [`model`]'s doc): both the f32 and the int8 forward get faster.
/// And one malloc arena for all threads (`M_ARENA_MAX` 1): with a heap that is never trimmed,
/// every thread's own arena keeps its own peak, and the runtime's stage and worker threads
/// each held one (`gousm run`, 1248x384, runtime bench on a 2-core AMD EPYC Zen 5,
/// 2026-12-24: 295 MB resident with the default arenas, 188 MB with one, 239 MB with two;
/// the forward's p50 no slower).
/// Process-wide: for the runtime binary to call once at start-up; the library never calls it.
/// Returns whether the allocator accepted the settings (false off glibc).
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        const M_ARENA_MAX: i32 = -8;
        // SAFETY: mallopt only changes allocator tunables; valid parameters and values.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 128 << 20) == 1
                && mallopt(M_TRIM_THRESHOLD, 512 << 20) == 1
                && mallopt(M_ARENA_MAX, 1) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests;
