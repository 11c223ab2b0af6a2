//! gousm-geom: the geometric core of GOUSM (Geometry-based Occlusion-Aware Unsupervised Stereo
//! Matching), with no neural-network code in it: what a consumer of disparity maps, a camera process
//! or an evaluation needs, on `glam` and `image` only.
//!
//! | paper | module |
//! |---|---|
//! | Sec 3.1, Eq 7-8: occlusion and exclusive regions from one disparity map | [`occlusion`] |
//! | Alg 2: GOAPP post-processing | [`goapp`] |
//! | Sec 5.1: metrics | [`metrics`] |
//!
//! Supporting modules: [`plane`] (dense 2-D buffers), [`io`] (file formats, colour maps, point
//! clouds, dataset readers), [`synth`] (synthetic stereo world with exact ground truth),
//! [`rectify`] (calibration files and remap tables for cameras that are not rectified yet),
//! [`rng`] (deterministic random numbers).

pub mod error;
pub mod goapp;
pub mod io;
pub mod metrics;
pub mod occlusion;
pub mod plane;
pub mod rectify;
pub mod rng;
pub mod synth;

pub use error::{GeomError, Result};
pub use plane::{DisparityMap, Mask, Plane};
