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

/// `FromStr` (error: `String`) for a small enum of named choices: the names (patterns, so
/// aliases as `"a" | "b"`), the value each names, and the message for any other string, which
/// may use the string through the identifier given as `|s|`. The command-line enums of the
/// workspace all parse this way.
#[macro_export]
macro_rules! from_str_by_name {
    ($ty:ty, |$s:ident| $err:expr, { $($name:pat => $value:expr),+ $(,)? }) => {
        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str($s: &str) -> std::result::Result<Self, String> {
                match $s {
                    $($name => Ok($value),)+
                    _ => Err($err),
                }
            }
        }
    };
}
