//! The geometry of one convolution, one description for the f32 convolution of [`super`] (its
//! im2col, micro-kernel and backward passes) and for the int8 kernels of
//! [`crate::quant::kernel`] (which add the layout of their padded buffers): sizes, output size,
//! taps and the validity check, written once.

/// Geometry of one convolution: input (batch, cin, d, h, w), weight (cout, cin, kd, kh, kw).
/// A 2-D convolution has `d = 1` and a depth axis that is the identity (`kd = 1`, stride 1,
/// padding 0, dilation 1).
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
    /// The kernel position (d, h, w) of tap `t`, the taps in row-major order.
    #[inline]
    pub fn tap(&self, t: usize) -> [usize; 3] {
        let [_, kh, kw] = self.kernel;
        [t / (kh * kw), (t / kw) % kh, t % kw]
    }
    /// Input positions of one channel of one batch item (d * h * w).
    pub fn n_in(&self) -> usize {
        self.input.iter().product()
    }
    /// Output positions of one channel of one batch item.
    pub fn n_out(&self) -> usize {
        self.output().iter().product()
    }
    /// Output positions of the batch (GEMM M).
    pub fn m(&self) -> usize {
        self.batch * self.n_out()
    }
    /// Reduction length (GEMM K, unpadded): the rows of the im2col matrix, cin * taps.
    pub fn k(&self) -> usize {
        self.cin * self.taps()
    }
    /// Multiply-accumulates of the convolution.
    pub fn macs(&self) -> usize {
        self.m() * self.k() * self.cout
    }
}
