//! The crate's one public error type.
//!
//! Every variant says *what* was wrong with *which* input, so a caller (Rust, C through
//! [`Error::status_code`], or a log reader) can act on it without reading our source.

use std::path::PathBuf;

/// Result alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `opengs-slam`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An argument or configuration value is out of its valid range.
    #[error("invalid {what}: {reason}")]
    InvalidInput {
        /// The argument or field that was wrong (e.g. `"intrinsics.fx"`).
        what: String,
        /// Why it was rejected.
        reason: String,
    },

    /// Two inputs that must agree in size do not.
    #[error("size mismatch for {what}: expected {expected}, got {actual}")]
    SizeMismatch {
        /// What was being compared.
        what: String,
        /// The expected size (as text, e.g. `"1226x370"`).
        expected: String,
        /// The size found.
        actual: String,
    },

    /// A numerical problem is degenerate (too few points, collinear points, singular matrix).
    #[error("degenerate {what}: {reason}")]
    Degenerate {
        /// The computation that could not proceed (e.g. `"umeyama alignment"`).
        what: String,
        /// Why.
        reason: String,
    },

    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A file's content could not be parsed; `line` is 1-based, 0 when not line-oriented.
    #[error("parse error in {path}:{line}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number (0 when the format is not line-based).
        line: usize,
        /// What was wrong.
        reason: String,
    },

    /// An image could not be decoded or encoded.
    #[error("image error on {path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },

    /// A map or buffer would exceed its configured memory budget.
    #[error("budget exceeded for {what}: {requested} > {limit}")]
    BudgetExceeded {
        /// What budget (e.g. `"gaussians"`, `"bytes"`).
        what: String,
        /// What was requested.
        requested: u64,
        /// The limit.
        limit: u64,
    },

    /// The requested operation is not supported by this backend or build.
    #[error("unsupported: {0}")]
    Unsupported(String),

    /// A GPU (wgpu) error.
    #[error("gpu: {0}")]
    Gpu(String),

    /// An ONNX Runtime error.
    #[error("onnx runtime: {0}")]
    Onnx(String),

    /// An IPC (iceoryx2) error.
    #[error("ipc: {0}")]
    Ipc(String),

    /// The pipeline is in a state where the call cannot be honoured (e.g. no map yet).
    #[error("invalid state: {0}")]
    InvalidState(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidInput`].
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidInput {
            what: what.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::Degenerate`].
    pub fn degenerate(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Degenerate {
            what: what.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::Parse`].
    pub fn parse(path: impl Into<PathBuf>, line: usize, reason: impl Into<String>) -> Self {
        Error::Parse {
            path: path.into(),
            line,
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// Shorthand for [`Error::SizeMismatch`].
    pub fn size_mismatch(
        what: impl Into<String>,
        expected: impl std::fmt::Display,
        actual: impl std::fmt::Display,
    ) -> Self {
        Error::SizeMismatch {
            what: what.into(),
            expected: expected.to_string(),
            actual: actual.to_string(),
        }
    }

    /// The stable integer code the C API returns for this error (0 is success, never used here).
    pub fn status_code(&self) -> i32 {
        match self {
            Error::InvalidInput { .. } => -1,
            Error::SizeMismatch { .. } => -2,
            Error::Degenerate { .. } => -3,
            Error::Io { .. } => -4,
            Error::Parse { .. } => -5,
            Error::Image { .. } => -6,
            Error::BudgetExceeded { .. } => -7,
            Error::Unsupported(_) => -8,
            Error::Gpu(_) => -9,
            Error::Onnx(_) => -10,
            Error::Ipc(_) => -11,
            Error::InvalidState(_) => -12,
        }
    }
}
