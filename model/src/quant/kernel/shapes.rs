//! The kernels' padded layout of a convolution's buffers ([`ConvShape`] itself is the one
//! geometry, shared with the f32 convolution) and the packing of the i8 weights for the
//! micro-kernels.

use crate::ops::ConvShape;

pub fn round_up4(c: usize) -> usize {
    c.div_ceil(4) * 4
}

/// The layout of the kernels' buffers: channels rounded up to a multiple of 4.
impl ConvShape {
    pub fn cin_pad(&self) -> usize {
        round_up4(self.cin)
    }
    pub fn cout_pad(&self) -> usize {
        round_up4(self.cout)
    }
    /// Length of the u8 input buffer (`N D H W cin_pad`).
    pub fn input_len(&self) -> usize {
        self.batch * self.n_in() * self.cin_pad()
    }
}

/// i8 weights packed for the micro-kernels, with their per-output-channel sums.
#[derive(Clone, Debug)]
pub struct PackedWeights {
    pub cout: usize,
    pub cin: usize,
    pub kernel: [usize; 3],
    /// `[ceil(cout/16)][taps][cin_pad/4][16][4]`.
    pub data: Vec<i8>,
    /// Sum of each output channel's weights (length `ceil(cout/16) * 16`, zero padded).
    pub wsum: Vec<i32>,
    /// Whether some weight is -128: the AVX2 sign kernel cannot negate it, so such weights
    /// take the AVX2 split kernel (see the module doc). Symmetric quantisation gives -127..=127.
    pub has_min: bool,
}

impl PackedWeights {
    /// `Err` when these weights were packed for other channels or another kernel than `shape`.
    pub(super) fn check_fits(&self, shape: &ConvShape) -> Result<(), String> {
        if self.cout != shape.cout || self.cin != shape.cin || self.kernel != shape.kernel {
            return Err(format!(
                "packed weights ({} -> {}, {:?}) do not fit {shape:?}",
                self.cin, self.cout, self.kernel
            ));
        }
        Ok(())
    }

    /// Packs weights given in the PyTorch/candle order `[cout][cin][kd][kh][kw]`.
    pub fn pack(w: &[i8], cout: usize, cin: usize, kernel: [usize; 3]) -> Result<Self, String> {
        let taps: usize = kernel.iter().product();
        if w.len() != cout * cin * taps || cout == 0 || cin == 0 || taps == 0 {
            return Err(format!(
                "weights: {} values for cout {cout} x cin {cin} x kernel {kernel:?}",
                w.len()
            ));
        }
        let cg = round_up4(cin) / 4;
        let nblk = cout.div_ceil(16);
        let mut data = vec![0i8; nblk * taps * cg * 64];
        let mut wsum = vec![0i32; nblk * 16];
        for n in 0..cout {
            let (nb, j) = (n / 16, n % 16);
            for c in 0..cin {
                let (g, q) = (c / 4, c % 4);
                for t in 0..taps {
                    let v = w[(n * cin + c) * taps + t];
                    data[((nb * taps + t) * cg + g) * 64 + j * 4 + q] = v;
                    wsum[n] += v as i32;
                }
            }
        }
        Ok(Self {
            cout,
            cin,
            kernel,
            data,
            wsum,
            has_min: w.contains(&i8::MIN),
        })
    }

    pub fn taps(&self) -> usize {
        self.kernel.iter().product()
    }
    pub(super) fn groups(&self) -> usize {
        round_up4(self.cin) / 4
    }
    pub(super) fn panel(&self) -> usize {
        self.taps() * self.groups() * 64
    }
    pub(super) fn blocks(&self) -> usize {
        self.cout.div_ceil(16)
    }
}
