//! Typed errors of the geometric core. Every variant names the file or value at fault.

use std::path::PathBuf;

pub type Result<T, E = GeomError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum GeomError {
    /// The OS error is part of the message, not a `source()`: a reporter that prints the chain
    /// (anyhow's `{:#}`) would otherwise print it twice.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{}: not a readable image ({msg})", path.display())]
    Image { path: PathBuf, msg: String },
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    #[error("size mismatch: {0}")]
    Shape(String),
    #[error("invalid value: {0}")]
    Invalid(String),
}

impl GeomError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            err: source,
        }
    }
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Self::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
}
