//! The model behind the forward stage, as a small trait so the pipeline can be tested and
//! benchmarked without the network (a stub), and the network plugged in unchanged.

use crate::error::Result;
use crate::frame::stage_size;

/// A stereo network with anytime stages.
///
/// `forward` reads planar CHW f32 images in [0, 1] (`3 * w * h` each) and writes the disparity
/// (full-resolution pixels) of stage `last_stage` into `out` (capacity `w * h`), returning that
/// stage's size. The model lives in the forward thread (`Send`).
pub trait DepthModel: Send {
    /// Number of anytime stages (the last one is full resolution).
    fn num_stages(&self) -> usize;

    /// Ok when the model can take `w x h` frames; the error names the size and why not.
    fn check_size(&self, w: usize, h: usize) -> Result<()>;

    fn forward(
        &mut self,
        left: &[f32],
        right: &[f32],
        w: usize,
        h: usize,
        last_stage: usize,
        out: &mut [f32],
    ) -> Result<(usize, usize)>;

    /// Human-readable name for logs and reports.
    fn describe(&self) -> String;
}

/// A model without a network, for tests and for measuring the pipeline's own overhead.
///
/// Its disparity at every pixel of every stage is `1 + left[0] * 255 / 8` (the red value of the
/// left image's first pixel, scaled), so a source that writes a frame counter into that pixel can
/// check that outputs belong to their frame. `spin_us[k]`: busy work per forward pass ending at
/// stage `k`, standing in for the network's cost (0 in tests).
#[derive(Clone, Debug, Default)]
pub struct StubModel {
    pub spin_us: [u64; 4],
    pub min_size: usize,
}

impl StubModel {
    /// The disparity the stub outputs for a frame whose first red byte is `r`.
    pub fn disparity_for(r: u8) -> f32 {
        1.0 + r as f32 / 8.0
    }
}

impl DepthModel for StubModel {
    fn num_stages(&self) -> usize {
        4
    }

    fn check_size(&self, w: usize, h: usize) -> Result<()> {
        let min = self.min_size.max(8);
        if w < min || h < min {
            return Err(crate::error::RuntimeError::FrameSize {
                width: w,
                height: h,
                reason: format!("smaller than {min}x{min}"),
            });
        }
        Ok(())
    }

    fn forward(
        &mut self,
        left: &[f32],
        _right: &[f32],
        w: usize,
        h: usize,
        last_stage: usize,
        out: &mut [f32],
    ) -> Result<(usize, usize)> {
        let stage = last_stage.min(3);
        let spin = self.spin_us[stage];
        if spin > 0 {
            let t = std::time::Instant::now();
            while t.elapsed().as_micros() < spin as u128 {
                std::hint::spin_loop();
            }
        }
        let (sw, sh) = stage_size(stage, w, h);
        let r = (left[0] * 255.0).round().clamp(0.0, 255.0) as u8;
        out[..sw * sh].fill(Self::disparity_for(r));
        Ok((sw, sh))
    }

    fn describe(&self) -> String {
        "stub model (constant disparity, no network)".into()
    }
}

/// Which model `gousm run` / `gousm demo` use, from their flags.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelChoice {
    /// [`StubModel`]: no network (plumbing tests).
    Stub,
    /// Trained weights (safetensors), with the config beside them.
    Weights(std::path::PathBuf),
    /// Random, untrained weights of a preset (timing only).
    Random { preset: String },
}

/// Where the project's trained default weights live: `$GOUSM_WEIGHTS`, else
/// `model/weights/edge.safetensors` in the source tree this binary was built from.
pub fn default_weights_path() -> std::path::PathBuf {
    match std::env::var_os("GOUSM_WEIGHTS") {
        Some(p) => p.into(),
        None => std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../model/weights/edge.safetensors"),
    }
}

impl ModelChoice {
    pub fn from_flags(
        weights: Option<std::path::PathBuf>,
        random: bool,
        preset: &str,
        stub: bool,
    ) -> Result<Self> {
        use crate::error::RuntimeError;
        if stub {
            return Ok(Self::Stub);
        }
        if random {
            return Ok(Self::Random {
                preset: preset.to_string(),
            });
        }
        let (path, given) = match weights {
            Some(w) => (w, true),
            None => (default_weights_path(), false),
        };
        if !path.is_file() {
            return Err(RuntimeError::Invalid(if given {
                format!("--weights {}: no such file", path.display())
            } else {
                format!(
                    "no trained default weights at {} (none have been trained yet): pass \
                     --weights W.safetensors, or --random-weights to run untrained random \
                     weights (timing and plumbing only; the disparity is noise)",
                    path.display()
                )
            }));
        }
        Ok(Self::Weights(path))
    }

    /// Builds the model (the network loads its weights here; errors name the file).
    pub fn load(&self, _format: crate::frame::FrameFormat) -> Result<Box<dyn DepthModel>> {
        match self {
            Self::Stub => Ok(Box::new(StubModel::default())),
            Self::Weights(p) => Ok(Box::new(crate::net_model::NetModel::from_weights(p)?)),
            Self::Random { preset } => Ok(Box::new(crate::net_model::NetModel::random(preset, 0)?)),
        }
    }
}
