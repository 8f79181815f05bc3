//! The crate's error type: every failure says what went wrong, where, and what was expected.

use std::fmt;

/// Errors of the library. Each variant carries enough context to act on without a debugger.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A weights/features/model file could not be parsed. `source` names the file (or "<memory>").
    Format { source: String, message: String },
    /// A tensor is missing from a state dict or features file.
    MissingTensor { source: String, key: String },
    /// A tensor has the wrong shape.
    Shape { source: String, key: String, expected: String, found: Vec<usize> },
    /// Inputs are individually valid but do not fit together (for example descriptor width vs model width).
    Mismatch { what: String, message: String },
    /// An input value is invalid (NaN keypoints, zero image size, …).
    InvalidInput { what: String, message: String },
    /// Configuration error (unknown attention name, heads not dividing the width, …).
    Config(String),
    /// I/O error (only with file-system features).
    Io { path: String, message: String },
}

impl Error {
    pub fn format(source: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Format { source: source.into(), message: message.into() }
    }
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { what: what.into(), message: message.into() }
    }
    pub fn mismatch(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Mismatch { what: what.into(), message: message.into() }
    }
    /// Replace the generic source name (e.g. "<memory>") by a file path.
    pub fn with_source(self, path: &str) -> Self {
        match self {
            Error::Format { message, .. } => Error::Format { source: path.into(), message },
            Error::MissingTensor { key, .. } => Error::MissingTensor { source: path.into(), key },
            Error::Shape { key, expected, found, .. } => Error::Shape { source: path.into(), key, expected, found },
            other => other,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Format { source, message } => write!(f, "{source}: {message}"),
            Error::MissingTensor { source, key } => {
                write!(f, "{source}: tensor '{key}' is missing")
            }
            Error::Shape { source, key, expected, found } => {
                write!(f, "{source}: tensor '{key}' has shape {found:?}, expected {expected}")
            }
            Error::Mismatch { what, message } => write!(f, "{what}: {message}"),
            Error::InvalidInput { what, message } => write!(f, "invalid {what}: {message}"),
            Error::Config(m) => write!(f, "configuration: {m}"),
            Error::Io { path, message } => write!(f, "{path}: {message}"),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;
