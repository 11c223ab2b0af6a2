//! gousm-model: the GOUSM stereo network (Geometry-based Occlusion-Aware Unsupervised Stereo
//! Matching) and its f32 and int8 inference, on top of the geometric core `gousm-geom` (re-exported
//! here, so that a user of the network needs one crate). Training (losses, GOAT, data) is in
//! `gousm-train`, which the runtime does not link.
//!
//! Where the paper lives (one name, one place):
//! | paper | place |
//! |---|---|
//! | Sec 3.1, Eq 7-8: occlusion and exclusive regions from one disparity map | [`occlusion`] (gousm-geom) |
//! | Alg 2: GOAPP post-processing | [`goapp`] (gousm-geom) |
//! | Sec 4.2, Tables 4-5: network | [`net`] (ops it needs in [`ops`]) |
//! | Sec 4.3, Eq 9-13: unsupervised losses | `gousm_train::loss` |
//! | Alg 1: GOAT training | `gousm_train::goat` |
//! | Sec 5.1: metrics | [`metrics`] (gousm-geom; confidence and its sparsification: [`confidence`]) |
//!
//! Also here: [`quant`] (int8 inference), [`classical`] (a census + semi-global matching
//! baseline without learning, the yardstick for the synthetic world). From the core: [`plane`] (dense 2-D buffers), [`io`]
//! (file formats and dataset readers), [`synth`] (synthetic stereo world with exact ground truth),
//! [`rng`] (deterministic random numbers), [`rectify`] (calibration files and remap tables).

pub mod classical;
pub mod confidence;
pub mod error;
pub mod net;
pub mod ops;
pub mod quant;

pub use error::{ModelError, Result};
pub use gousm_geom::{DisparityMap, GeomError, Mask, Plane};
pub use gousm_geom::{goapp, io, metrics, occlusion, plane, rectify, rng, synth};
