//! Typed errors of the network crate. Errors of files and formats are the geometric core's
//! [`GeomError`] (one definition of "this file is unreadable / malformed"), passed through unchanged;
//! what is the network's own is a size mismatch, an invalid value, or candle.

use std::path::PathBuf;

use gousm_geom::GeomError;

pub type Result<T, E = ModelError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Geom(#[from] GeomError),
    #[error("size mismatch: {0}")]
    Shape(String),
    #[error("invalid value: {0}")]
    Invalid(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// An OS error on `path` (see [`GeomError::io`]).
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Geom(GeomError::io(path, source))
    }
    /// A malformed file (see [`GeomError::format`]).
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Self::Geom(GeomError::format(path, msg))
    }
}
