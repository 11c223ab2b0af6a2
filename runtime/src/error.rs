//! Typed errors of the runtime library. Every variant names the value or service at fault.

pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A frame whose size the model (or the preallocated pipeline) cannot take.
    #[error("frame size {width}x{height}: {reason}")]
    FrameSize {
        width: usize,
        height: usize,
        reason: String,
    },
    /// No frame arrived within the watchdog period.
    #[error("no camera: no frame on {source_name} for {seconds:.1} s (watchdog)")]
    NoCamera { source_name: String, seconds: f64 },
    /// The network failed.
    #[error("model: {0}")]
    Model(String),
    /// A frame source or sink failed (IPC, file, process).
    #[error("{what}: {msg}")]
    Io { what: String, msg: String },
    /// A configuration value outside its range.
    #[error("invalid value: {0}")]
    Invalid(String),
    /// A pipeline thread panicked or could not be started.
    #[error("pipeline thread {0} failed")]
    Thread(String),
}

impl RuntimeError {
    pub fn io(what: impl Into<String>, msg: impl std::fmt::Display) -> Self {
        Self::Io {
            what: what.into(),
            msg: msg.to_string(),
        }
    }
}

impl From<candle_core::Error> for RuntimeError {
    fn from(e: candle_core::Error) -> Self {
        Self::Model(e.to_string())
    }
}

impl From<gousm_model::ModelError> for RuntimeError {
    fn from(e: gousm_model::ModelError) -> Self {
        Self::Model(e.to_string())
    }
}
