//! gousm-model: the GOUSM method (Geometry-based Occlusion-Aware Unsupervised Stereo Matching).
//!
//! Where the paper lives (one name, one place):
//! | paper | module |
//! |---|---|
//! | Sec 3.1, Eq 7-8: occlusion and exclusive regions from one disparity map | [`occlusion`] |
//! | Alg 2: GOAPP post-processing | [`goapp`] |
//! | Sec 4.2, Tables 4-5: network | [`net`] (ops it needs in [`ops`]) |
//! | Sec 4.3, Eq 9-13: unsupervised losses | [`loss`] |
//! | Alg 1: GOAT training | [`train`] |
//! | Sec 5.1: metrics | [`metrics`] (confidence and its sparsification: [`confidence`]) |
//!
//! Supporting modules: [`plane`] (dense 2-D buffers), [`io`] (file formats and dataset readers),
//! [`synth`] (synthetic stereo world with exact ground truth), [`quant`] (int8 inference),
//! [`rng`] (deterministic random numbers), [`rectify`] (calibration files and remap tables for
//! cameras that are not rectified yet).

pub mod confidence;
pub mod error;
pub mod goapp;
pub mod io;
pub mod loss;
pub mod metrics;
pub mod net;
pub mod occlusion;
pub mod ops;
pub mod plane;
pub mod quant;
pub mod rectify;
pub mod rng;
pub mod synth;
pub mod train;

pub use error::{ModelError, Result};
pub use plane::{DisparityMap, Mask, Plane};
