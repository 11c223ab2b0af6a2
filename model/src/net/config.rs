//! Network configuration and presets.

use serde::{Deserialize, Serialize};

/// One refinement stage (paper Table 4 "atrous" rows, Table 5).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefineCfg {
    /// Width of the atrous block (Table 5: 32).
    pub channels: usize,
    /// Dilation of each atrous residual block, in order (Table 5: 1, 2, 4, 8, 1, 1).
    pub dilations: Vec<usize>,
    /// Not in the paper: with `r > 0` the stage also reads the correlation of the left and right
    /// features of its scale at `2r + 1` offsets around the upsampled disparity
    /// ([`crate::ops::warp_correlation`]), so that it can correct matching errors and not only
    /// smooth them. 0 (the paper, and files written before the field existed): none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub corr_radius: usize,
    /// Not in the paper: the stage's convolutions (`conv_in`, the atrous blocks) carry a bias
    /// where the paper has a batch norm, so that the stage computes the same function in
    /// training and at inference, whatever the frame's statistics. With the batch's own
    /// statistics ([`NormStats::Batch`]) a refinement normalises its disparity input by the
    /// frame's spread and draws residuals that are biased on frames unlike the synthetic ones
    /// (`model/weights/README.md`, "A refinement without batch norm"). Weights trained with
    /// the batch norm load into such a stage with their running statistics folded into the
    /// weights and bias (`crate::net::load_weights_grown`). False (the paper, and files
    /// written before the field existed): batch norm.
    #[serde(default, skip_serializing_if = "is_false")]
    pub no_batch_norm: bool,
    /// Not in the paper: the stage's last convolution also gives a gate and 9 logits over the
    /// coarse neighbours of every pixel, so that at a depth edge a pixel can take the coarse
    /// value of its own side instead of the bilinear blend ([`crate::ops::convex_refine`]).
    /// Weights of a stage without it grow into one with it, the new outputs zero: the same
    /// function until trained. False (the paper, and files written before the field
    /// existed): bilinear upsampling plus the residual.
    #[serde(default, skip_serializing_if = "is_false")]
    pub convex_upsample: bool,
}

/// Where each batch norm takes its mean and variance at inference.
///
/// Not in the paper, which uses batch norm as usual (running statistics at inference). Every
/// recipe here trains with one sample per step, so in training each batch norm normalises by the
/// statistics of one stereo pair (both views in the feature extractor). The running statistics
/// are an average over everything trained on, synthetic and real: measured on 3 held-out real
/// pairs (`model/weights/README.md`), they made the real-image figures swing by 24-52 % from
/// epoch to epoch, and a camera's own statistics (`gousm-train adapt-bn`) traded the real
/// figures against the synthetic ones. With the pair's own statistics, as in training, the
/// default weights lowered D1 against the classical matcher on those pairs from 24.1 to 19.6 %
/// and kept synthetic held-out D1 (29.73 -> 29.79 %), with no adaptation to the camera.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NormStats {
    /// The running statistics gathered in training (the paper; weights files written before
    /// the field existed).
    #[default]
    Running,
    /// The statistics of the batch being run, as in training: at batch 1 (the runtime, `infer`,
    /// `validate`) each frame's own, over both views in the feature extractor.
    Batch,
}

impl NormStats {
    fn is_running(&self) -> bool {
        *self == Self::Running
    }
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_false(v: &bool) -> bool {
    !*v
}

impl RefineCfg {
    pub fn new(channels: usize, dilations: &[usize]) -> Self {
        Self {
            channels,
            dilations: dilations.to_vec(),
            corr_radius: 0,
            no_batch_norm: false,
            convex_upsample: false,
        }
    }

    /// The same stage with a conv bias in place of every batch norm (see
    /// [`Self::no_batch_norm`]).
    pub fn without_batch_norm(mut self) -> Self {
        self.no_batch_norm = true;
        self
    }

    /// The same stage reading the local correlation at `2 radius + 1` offsets.
    pub fn with_corr(mut self, radius: usize) -> Self {
        self.corr_radius = radius;
        self
    }

    /// Channels of the local correlation this stage reads (0 without it).
    pub fn corr_channels(&self) -> usize {
        if self.corr_radius == 0 {
            0
        } else {
            2 * self.corr_radius + 1
        }
    }
}

/// Hyper-parameters of the GOUSM network. Serialised beside the weights (JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GousmConfig {
    /// Preset name ("paper", "edge" or a custom label).
    pub name: String,
    /// Largest disparity in full-resolution pixels; the cost volume has `max_disp / 8` levels.
    pub max_disp: usize,
    /// Output channels of conv1, conv2, conv3 (Table 4: 32, 32, 32).
    pub feat_channels: [usize; 3],
    /// Kernel of conv1..conv3 (Table 4: 5).
    pub feat_kernel: usize,
    /// Residual blocks at 1/8 (Table 4: 6), two 3x3 convolutions each.
    pub res_blocks: usize,
    /// Channels of conv4, the features the cost volume correlates (Table 4: 32).
    pub feat_out: usize,
    /// Groups of the group-wise correlation (must divide `feat_out`).
    pub groups: usize,
    /// Output channels of the 3D convolutions before the last one (Table 4: 32, 32, 32, 32);
    /// a final 3D convolution maps to one channel.
    pub agg_channels: Vec<usize>,
    /// Refinement stages at 1/4, 1/2 and full resolution.
    pub refine: [RefineCfg; 3],
    /// Negative slope of every leaky ReLU.
    pub leaky_slope: f32,
    /// Not in the paper: semi-global aggregation of the score volume after the 3-D
    /// convolutions ([`crate::ops::semi_global`]; learned gain and penalties), the long-range
    /// context that two 3-D layers at 1/8 lack. False (the paper, and files written before the
    /// field existed): none.
    #[serde(default, skip_serializing_if = "is_false")]
    pub semi_global: bool,
    /// Batch norm statistics at inference ([`NormStats`]; not in the paper). Every preset
    /// uses the batch's own; files written before the field existed keep the running ones.
    #[serde(default, skip_serializing_if = "NormStats::is_running")]
    pub norm_stats: NormStats,
    /// Not in the paper: the first stage's soft-argmax runs over the levels within this many
    /// of each pixel's best level only ([`crate::ops::soft_argmax_window`]: at a depth edge the
    /// full expectation lands between the two surfaces). An inference choice with no weights
    /// of its own. `None` (every preset but `wide-plain`, and files written before the field
    /// existed): all levels, as the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub soft_argmax_radius: Option<usize>,
}

impl GousmConfig {
    /// Table 4 / Table 5 as written (departures listed in the module doc of [`crate::net`]).
    pub fn paper() -> Self {
        let r = RefineCfg::new(32, &[1, 2, 4, 8, 1, 1]);
        Self {
            name: "paper".into(),
            max_disp: 192,
            feat_channels: [32, 32, 32],
            feat_kernel: 5,
            res_blocks: 6,
            feat_out: 32,
            groups: 32,
            agg_channels: vec![32, 32, 32, 32],
            refine: [r.clone(), r.clone(), r],
            leaky_slope: 0.2,
            semi_global: false,
            norm_stats: NormStats::Batch,
            soft_argmax_radius: None,
        }
    }

    /// The runtime default: the same architecture, light enough for the latency budget
    /// (see the module doc of [`crate::net`] for the choice and its cost).
    pub fn edge() -> Self {
        Self {
            name: "edge".into(),
            max_disp: 192,
            feat_channels: [8, 16, 16],
            feat_kernel: 5,
            res_blocks: 2,
            feat_out: 16,
            groups: 4,
            agg_channels: vec![8],
            refine: [
                RefineCfg::new(8, &[1, 2, 4, 1]),
                RefineCfg::new(8, &[1, 2]),
                RefineCfg::new(4, &[1]),
            ],
            leaky_slope: 0.2,
            semi_global: false,
            norm_stats: NormStats::Batch,
            soft_argmax_radius: None,
        }
    }

    /// `edge` with wider matching features, for accuracy within 2.5x `edge`'s cost (2.97 GMAC at
    /// 1248x384, `edge` 1.32): features 8 / 16 / 32 with 3 residual blocks and 32-channel conv4,
    /// 8 correlation groups of 4 channels, one 16-channel 3-D layer, the 1/4 refinement 16 wide.
    /// The full- and half-resolution stages stay as thin as `edge`'s (most pixels, least context).
    pub fn wide() -> Self {
        let mut c = Self::edge();
        c.name = "wide".into();
        c.feat_channels = [8, 16, 32];
        c.res_blocks = 3;
        c.feat_out = 32;
        c.groups = 8;
        c.agg_channels = vec![16];
        c.refine[0].channels = 16;
        c
    }

    /// `wide` whose refinement stages also see the right view: each reads the correlation of
    /// the left and right features of its scale (conv2's at 1/4, conv1's at 1/2, the images at
    /// full resolution) at 5 offsets around the upsampled disparity. The paper's refinement sees
    /// the left view only, so it can sharpen the 1/8 estimate but not correct a wrong match.
    pub fn wide_corr() -> Self {
        let mut c = Self::wide();
        c.name = "wide-corr".into();
        for r in &mut c.refine {
            r.corr_radius = 2;
        }
        c
    }

    /// `wide` with semi-global aggregation of its score volume ([`crate::ops::semi_global`]):
    /// four SGM paths over the 1/8 volume carry the evidence of the whole row and column into
    /// every pixel (textureless walls, road, occlusions), at about 0.02 GMAC-equivalent.
    pub fn wide_sgm() -> Self {
        let mut c = Self::wide();
        c.name = "wide-sgm".into();
        c.semi_global = true;
        c
    }

    /// `wide-sgm` whose refinement stages carry conv biases and no batch norms
    /// ([`RefineCfg::no_batch_norm`]), the first stage's soft-argmax over a window and convex
    /// upsampling in the first two refinement stages: the default weights' network.
    pub fn wide_plain() -> Self {
        let mut c = Self::wide_sgm();
        c.name = "wide-plain".into();
        c.refine = c.refine.map(RefineCfg::without_batch_norm);
        // The default weights' rule since `wide-win7` (trained with it: the real pairs gained
        // about 1 point over the same run without it, `model/weights/README.md`).
        c.soft_argmax_radius = Some(1);
        // Since `wide-convex6`: trained in all three stages, the full-resolution one's pass cut
        // afterwards (it cost 5.5 ms of int8 forward at 1248x384 for no measurable gain).
        c.refine[0].convex_upsample = true;
        c.refine[1].convex_upsample = true;
        c
    }

    /// A very small configuration for tests. Every field spelled out, as in `paper` and `edge`:
    /// a preset reads as the table of widths it stands for.
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            max_disp: 32,
            feat_channels: [4, 4, 4],
            feat_kernel: 3,
            res_blocks: 1,
            feat_out: 4,
            groups: 2,
            agg_channels: vec![2],
            refine: [
                RefineCfg::new(4, &[1, 2]),
                RefineCfg::new(4, &[1]),
                RefineCfg::new(2, &[1]),
            ],
            leaky_slope: 0.2,
            semi_global: false,
            norm_stats: NormStats::Batch,
            soft_argmax_radius: None,
        }
    }

    /// The names [`Self::preset`] knows, for help texts and errors.
    pub const PRESETS: [&'static str; 7] = [
        "edge",
        "wide",
        "wide-corr",
        "wide-sgm",
        "wide-plain",
        "paper",
        "tiny",
    ];

    /// A preset by name (one of [`Self::PRESETS`]).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "edge" => Some(Self::edge()),
            "wide" => Some(Self::wide()),
            "wide-corr" => Some(Self::wide_corr()),
            "wide-sgm" => Some(Self::wide_sgm()),
            "wide-plain" => Some(Self::wide_plain()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Whether `bigger` is this configuration with a local correlation added to refinement
    /// stages that had none, refinement stages without batch norm ([`RefineCfg::no_batch_norm`])
    /// and/or the semi-global aggregation added (any name, any [`NormStats`]): weights of this
    /// one then initialise it (see `crate::net::load_weights_grown`).
    pub fn grows_into(&self, bigger: &GousmConfig) -> bool {
        let mut c = self.clone();
        c.name.clone_from(&bigger.name);
        c.semi_global |= bigger.semi_global;
        c.norm_stats = bigger.norm_stats;
        c.soft_argmax_radius = bigger.soft_argmax_radius;
        for (a, b) in c.refine.iter_mut().zip(&bigger.refine) {
            if a.corr_radius == 0 {
                a.corr_radius = b.corr_radius;
            }
            // A batch norm folds into a conv bias (`load_weights_grown`).
            a.no_batch_norm |= b.no_batch_norm;
            // The gate and logits grow as zero outputs of conv_out.
            a.convex_upsample |= b.convex_upsample;
        }
        c == *bigger
    }

    /// Disparity levels of the 1/8 cost volume.
    pub fn levels(&self) -> usize {
        self.max_disp.div_ceil(8).max(1)
    }

    /// Checks the values that would make the network ill-formed.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_disp < 8 {
            return Err(format!("max_disp {} < 8", self.max_disp));
        }
        if self.feat_kernel.is_multiple_of(2) {
            return Err(format!("feat_kernel {} must be odd", self.feat_kernel));
        }
        if self.groups == 0 || !self.feat_out.is_multiple_of(self.groups) {
            return Err(format!(
                "groups {} must divide feat_out {}",
                self.groups, self.feat_out
            ));
        }
        if self.feat_channels.contains(&0) || self.feat_out == 0 || self.agg_channels.contains(&0) {
            return Err("zero channel count".into());
        }
        for r in &self.refine {
            if r.channels == 0 || r.dilations.contains(&0) {
                return Err("refinement stage with zero channels or dilation".into());
            }
        }
        if !(self.leaky_slope > 0.0 && self.leaky_slope < 1.0) {
            return Err(format!("leaky_slope {} outside (0, 1)", self.leaky_slope));
        }
        Ok(())
    }
}

impl Default for GousmConfig {
    fn default() -> Self {
        Self::edge()
    }
}
