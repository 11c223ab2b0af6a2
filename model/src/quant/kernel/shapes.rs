//! Convolution geometry and the packing of the i8 weights for the micro-kernels.

pub fn round_up4(c: usize) -> usize {
    c.div_ceil(4) * 4
}

/// Geometry of one convolution (2-D convs have `d = 1`, `kd = 1`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    /// Input (d, h, w).
    pub input: [usize; 3],
    /// Kernel (kd, kh, kw).
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    pub dilation: [usize; 3],
}

impl ConvShape {
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        batch: usize,
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        dilation: usize,
    ) -> Self {
        // A 3-D shape of depth 1 whose depth axis is the identity.
        let mut s = Self::conv3d(batch, cin, cout, 1, h, w, k, stride, pad, dilation);
        (s.kernel[0], s.stride[0], s.pad[0], s.dilation[0]) = (1, 1, 0, 1);
        s
    }

    #[allow(clippy::too_many_arguments)]
    pub fn conv3d(
        batch: usize,
        cin: usize,
        cout: usize,
        d: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        dilation: usize,
    ) -> Self {
        Self {
            batch,
            cin,
            cout,
            input: [d, h, w],
            kernel: [k, k, k],
            stride: [stride; 3],
            pad: [pad; 3],
            dilation: [dilation; 3],
        }
    }

    /// Checks that every size is positive and the output is not empty.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.batch > 0
            && self.cin > 0
            && self.cout > 0
            && (0..3).all(|i| {
                self.input[i] > 0
                    && self.kernel[i] > 0
                    && self.stride[i] > 0
                    && self.dilation[i] > 0
                    && self.input[i] + 2 * self.pad[i] > self.dilation[i] * (self.kernel[i] - 1)
            });
        if ok {
            Ok(())
        } else {
            Err(format!("invalid or empty convolution {self:?}"))
        }
    }

    /// Output (d, h, w).
    pub fn output(&self) -> [usize; 3] {
        let mut o = [0; 3];
        for (i, oi) in o.iter_mut().enumerate() {
            let span = self.dilation[i] * (self.kernel[i] - 1) + 1;
            *oi = (self.input[i] + 2 * self.pad[i]).saturating_sub(span) / self.stride[i] + 1;
        }
        o
    }

    pub fn taps(&self) -> usize {
        self.kernel.iter().product()
    }
    pub fn cin_pad(&self) -> usize {
        round_up4(self.cin)
    }
    pub fn cout_pad(&self) -> usize {
        round_up4(self.cout)
    }
    /// Output positions (GEMM M).
    pub fn m(&self) -> usize {
        self.batch * self.output().iter().product::<usize>()
    }
    /// Reduction length (GEMM K, unpadded).
    pub fn k(&self) -> usize {
        self.cin * self.taps()
    }
    /// Multiply-accumulates of the convolution.
    pub fn macs(&self) -> usize {
        self.m() * self.k() * self.cout
    }
    /// Length of the u8 input buffer (`N D H W cin_pad`).
    pub fn input_len(&self) -> usize {
        self.batch * self.input.iter().product::<usize>() * self.cin_pad()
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
