//! The model behind the forward stage, as a small trait so the pipeline can be tested and
//! benchmarked without the network (a stub), and the network plugged in unchanged.
//!
//! This is the forward stage's port, not a second description of a stereo network: the one
//! network trait is `gousm_model::net::StereoNet` (tensors in, anytime stages out), which
//! [`crate::net_model::NetModel`] adapts to this port. What the port adds is the runtime's
//! contract: planar slices borrowed from the frame slot, the disparity and the confidence written
//! into the slot's preallocated buffers ([`ForwardOut`]), a size check before a stream is
//! accepted, and a stub without candle.

use gousm_model::net::Precision;
use gousm_model::net::WeightsSource;

use crate::error::Result;
use crate::frame::stage_size;

/// What a forward pass reads: both views of one `width x height` frame as planar CHW 8-bit
/// images (`3 * width * height` values each; the network's input is the value / 255), borrowed
/// from the frame slot. [`Self::new`] checks the lengths, so no model indexes past a view.
#[derive(Clone, Copy, Debug)]
pub struct StereoInput<'a> {
    left: &'a [u8],
    right: &'a [u8],
    width: usize,
    height: usize,
}

impl<'a> StereoInput<'a> {
    /// The two views, or the error that names which one is too short for the size.
    pub fn new(left: &'a [u8], right: &'a [u8], width: usize, height: usize) -> Result<Self> {
        let n = 3 * width * height;
        for (view, v) in [("left", left), ("right", right)] {
            if v.len() < n {
                return Err(crate::error::RuntimeError::FrameSize {
                    width,
                    height,
                    reason: format!(
                        "the {view} view has {} values, not 3 x {width} x {height}",
                        v.len()
                    ),
                });
            }
        }
        Ok(Self {
            left: &left[..n],
            right: &right[..n],
            width,
            height,
        })
    }

    /// The left view, `3 * width * height` values.
    pub fn left(&self) -> &'a [u8] {
        self.left
    }

    /// The right view, `3 * width * height` values.
    pub fn right(&self) -> &'a [u8] {
        self.right
    }

    /// `(width, height)` of the frame.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}

/// Where a forward pass writes: buffers of the frame slot, preallocated for `w x h` frames.
pub struct ForwardOut<'a> {
    /// The disparity (full-resolution pixels) of the stage run, at that stage's size
    /// (capacity `w * h`).
    pub disparity: &'a mut [f32],
    /// The network's per-pixel confidence in [0, 1] at full resolution (`w * h`), before the
    /// occlusion term that the post stage applies once it has the mask
    /// (`gousm_model::confidence::network_confidence_into`).
    pub confidence: &'a mut [f32],
}

/// Owned buffers for [`DepthModel::forward`] outside a frame slot (calibration, tests, benches).
#[derive(Clone, Debug, Default)]
pub struct ForwardBuffers {
    pub disparity: Vec<f32>,
    pub confidence: Vec<f32>,
}

impl ForwardBuffers {
    /// Buffers for `w x h` frames.
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            disparity: vec![0.0; w * h],
            confidence: vec![0.0; w * h],
        }
    }

    /// Both buffers as a forward pass's output.
    pub fn out(&mut self) -> ForwardOut<'_> {
        ForwardOut {
            disparity: &mut self.disparity,
            confidence: &mut self.confidence,
        }
    }
}

/// A stereo network with anytime stages.
///
/// `forward` reads one frame ([`StereoInput`]) and writes the disparity of stage `last_stage`
/// and the full-resolution confidence into `out`, returning that stage's size. The model lives in the forward thread (`Send`).
pub trait DepthModel: Send {
    /// Number of anytime stages (the last one is full resolution).
    fn num_stages(&self) -> usize;

    /// The smallest width and height (pixels) the model takes.
    fn min_size(&self) -> usize;

    /// Ok when the model can take `w x h` frames; the error names the size and why not.
    fn check_size(&self, w: usize, h: usize) -> Result<()> {
        let min = self.min_size();
        if w < min || h < min {
            return Err(crate::error::RuntimeError::FrameSize {
                width: w,
                height: h,
                reason: format!("{} needs at least {min}x{min} pixels", self.describe()),
            });
        }
        Ok(())
    }

    fn forward(
        &mut self,
        input: StereoInput<'_>,
        last_stage: usize,
        out: ForwardOut<'_>,
    ) -> Result<(usize, usize)>;

    /// Human-readable name for logs and reports.
    fn describe(&self) -> String;

    /// The worker threads of a pass, where they can change between passes (`None`: fixed, and
    /// the forward stage does not tune them; see [`crate::threads`]).
    fn threads(&self) -> Option<usize> {
        None
    }

    /// Sets the worker threads of the next passes; false where the count is fixed.
    fn set_threads(&mut self, _threads: usize) -> bool {
        false
    }
}

/// A model without a network, for tests and for measuring the pipeline's own overhead.
///
/// Its disparity at every pixel of every stage is `1 + left[0] * 255 / 8` (the red value of the
/// left image's first pixel, scaled), so a source that writes a frame counter into that pixel can
/// check that outputs belong to their frame. Its confidence is a ramp along the row, the same
/// for every frame and stage: [`StubModel::confidence_at`]`(x, w)` = `x / (w - 1)` (0 at the
/// left edge, 1 at the right one), so the published confidence shows whether the post stage's
/// occlusion term and the 8-bit conversion ran. `spin_us[k]`: busy work per forward pass ending
/// at stage `k`, standing in for the network's cost (0 in tests).
#[derive(Clone, Debug, Default)]
pub struct StubModel {
    pub spin_us: [u64; 4],
    pub min_size: usize,
    /// A thread count the pipeline may tune, and a load that sets in (`None`: fixed count).
    pub threads: Option<StubThreads>,
}

/// For the thread tuner's tests: the stub reports `threads` threads and, from pass
/// `load_after` on, spins `slow_at_max` times its `spin_us` with all `max` threads and
/// `slow_below` times with fewer (another process on a core, where one thread is faster).
#[derive(Clone, Debug, Default)]
pub struct StubThreads {
    pub max: usize,
    pub threads: usize,
    pub load_after: u64,
    pub slow_at_max: f64,
    pub slow_below: f64,
    /// Passes so far.
    pub passes: u64,
}

impl StubThreads {
    /// The spin factor of the next pass (and counts it).
    fn next_factor(&mut self) -> f64 {
        self.passes += 1;
        if self.passes <= self.load_after {
            1.0
        } else if self.threads >= self.max {
            self.slow_at_max
        } else {
            self.slow_below
        }
    }
}

impl StubModel {
    /// The disparity the stub outputs for a frame whose first red byte is `r`.
    pub fn disparity_for(r: u8) -> f32 {
        1.0 + r as f32 / 8.0
    }

    /// The confidence the stub outputs in column `x` of a `w`-wide frame.
    pub fn confidence_at(x: usize, w: usize) -> f32 {
        x as f32 / w.saturating_sub(1).max(1) as f32
    }
}

impl DepthModel for StubModel {
    fn num_stages(&self) -> usize {
        4
    }

    fn min_size(&self) -> usize {
        self.min_size.max(8)
    }

    fn forward(
        &mut self,
        input: StereoInput<'_>,
        last_stage: usize,
        out: ForwardOut<'_>,
    ) -> Result<(usize, usize)> {
        let (w, h) = input.size();
        let stage = last_stage.min(3);
        let factor = self.threads.as_mut().map_or(1.0, StubThreads::next_factor);
        let spin = (self.spin_us[stage] as f64 * factor) as u64;
        if spin > 0 {
            let t = std::time::Instant::now();
            while t.elapsed().as_micros() < spin as u128 {
                std::hint::spin_loop();
            }
        }
        let (sw, sh) = stage_size(stage, w, h);
        out.disparity[..sw * sh].fill(Self::disparity_for(input.left()[0]));
        for row in out.confidence[..w * h].chunks_exact_mut(w) {
            for (x, c) in row.iter_mut().enumerate() {
                *c = Self::confidence_at(x, w);
            }
        }
        Ok((sw, sh))
    }

    fn describe(&self) -> String {
        "stub model (constant disparity, confidence ramp, no network)".into()
    }

    fn threads(&self) -> Option<usize> {
        self.threads.as_ref().map(|t| t.threads)
    }

    fn set_threads(&mut self, threads: usize) -> bool {
        match &mut self.threads {
            Some(t) => {
                t.threads = threads;
                true
            }
            None => false,
        }
    }
}

/// Which model `gousm run` / `gousm demo` use, from their flags.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelChoice {
    /// [`StubModel`]: no network (plumbing tests).
    Stub,
    /// The GOUSM network: its weights, the preset used when the weights carry no config
    /// (random weights, a file without `W.json`), and the arithmetic.
    Net {
        weights: WeightsSource,
        preset: String,
        precision: Precision,
    },
}

/// The runtime's default arithmetic: int8, because it is both faster and within 0.3 D1 points of
/// f32 (figures in `gousm_model::quant::model`'s doc and the README: `edge` at 1248x384 forward
/// 14.7 ms int8 vs 69.8 ms f32 on the 2-core AVX-512 Xeon, int8 - f32 D1-all +0.25 points, EPE
/// +0.012 px on 16 held-out synthetic pairs; the `wide` default weights: int8 - f32 +0.30 points
/// on 40 held-out scenes). `--precision f32`
/// restores the f32 network.
pub const DEFAULT_PRECISION: Precision = Precision::Int8;

/// The weights used when no `--weights` is given: the file `$GOUSM_WEIGHTS` when that is set,
/// else the trained default weights compiled into the binary.
pub fn default_weights() -> WeightsSource {
    match std::env::var_os("GOUSM_WEIGHTS") {
        Some(p) if !p.is_empty() => WeightsSource::File(p.into()),
        _ => WeightsSource::Embedded,
    }
}

impl ModelChoice {
    pub fn from_flags(
        weights: Option<std::path::PathBuf>,
        random: bool,
        preset: &str,
        stub: bool,
        precision: Precision,
    ) -> Result<Self> {
        use crate::error::RuntimeError;
        if stub {
            return Ok(Self::Stub);
        }
        let weights = match (weights, random) {
            (Some(_), true) => {
                return Err(RuntimeError::Invalid(
                    "--weights and --random-weights exclude each other".into(),
                ));
            }
            (_, true) => WeightsSource::Random(0),
            (Some(w), false) if !w.is_file() => {
                return Err(RuntimeError::Invalid(format!(
                    "--weights {}: no such file",
                    w.display()
                )));
            }
            (Some(w), false) => WeightsSource::File(w),
            (None, false) => match default_weights() {
                WeightsSource::File(w) if !w.is_file() => {
                    return Err(RuntimeError::Invalid(format!(
                        "$GOUSM_WEIGHTS {}: no such file (unset it to use the embedded default \
                         weights, or pass --weights W.safetensors or --random-weights)",
                        w.display()
                    )));
                }
                w => w,
            },
        };
        Ok(Self::Net {
            weights,
            preset: preset.to_string(),
            precision,
        })
    }

    /// Builds the model (the network loads its weights here; errors name the file).
    pub fn load(&self, format: crate::frame::FrameFormat) -> Result<Box<dyn DepthModel>> {
        match self {
            Self::Stub => Ok(Box::new(StubModel::default())),
            Self::Net {
                weights,
                preset,
                precision,
            } => Ok(Box::new(crate::net_model::NetModel::new(
                weights,
                preset,
                *precision,
                (format.width, format.height),
            )?)),
        }
    }

    /// One line for logs and reports.
    pub fn describe(&self) -> String {
        match self {
            Self::Stub => "stub model".into(),
            Self::Net {
                weights, precision, ..
            } => format!("{} ({precision:?})", weights.describe()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_view_too_short_for_the_frame_is_refused_by_name() {
        let (w, h) = (4, 2);
        let (whole, short) = (vec![7u8; 3 * w * h + 5], vec![7u8; 3 * w * h - 1]);
        let ok = StereoInput::new(&whole, &whole, w, h).unwrap();
        assert_eq!(
            (ok.left().len(), ok.right().len(), ok.size()),
            (24, 24, (4, 2))
        );
        for (l, r, view) in [(&whole, &short, "right"), (&short, &whole, "left")] {
            let e = StereoInput::new(l, r, w, h).unwrap_err().to_string();
            assert_eq!(
                e,
                format!("frame size 4x2: the {view} view has 23 values, not 3 x 4 x 2")
            );
        }
    }
}
