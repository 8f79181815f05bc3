//! The crate's error type: every failure says what went wrong, where, and what was expected.
//!
//! An error converted from another library's error (I/O, image decoding, JSON, safetensors) keeps
//! that error as its [`std::error::Error::source`]: [`Error::Caused`] wraps one of the other kinds
//! with it, and displays exactly as the wrapped error, whose message already quotes the cause.

use std::fmt;
use std::sync::Arc;

/// An underlying error of another library, shared so that [`Error`] stays `Clone`.
pub type Cause = Arc<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of the library. Each variant carries enough context to act on without a debugger.
///
/// The field named `source` in several variants is the file or buffer the error is about (a path,
/// or a placeholder such as `"<memory>"`), not the underlying error; that one is
/// [`std::error::Error::source`], set for [`Error::Caused`] only.
///
/// Equality compares the kind and every field; a cause compares by its `Display` text (the
/// underlying error types need not implement `PartialEq`).
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum Error {
    /// A weights/features/model file could not be parsed.
    Format {
        /// The file or buffer the error is about (a path, or `"<memory>"`, `"<output>"`, …).
        source: String,
        /// What is wrong, and what was expected.
        message: String,
    },
    /// A tensor is missing from a state dict or features file.
    MissingTensor {
        /// The file or buffer the error is about.
        source: String,
        /// The missing tensor's name, as in the PyTorch state dict.
        key: String,
    },
    /// A tensor has the wrong shape.
    Shape {
        /// The file or buffer the error is about.
        source: String,
        /// The tensor's name.
        key: String,
        /// The expected shape, as text (it may hold symbols, e.g. `"(N, 2)"`).
        expected: String,
        /// The shape found.
        found: Vec<usize>,
    },
    /// Inputs are individually valid but do not fit together (for example descriptor width vs model width).
    Mismatch {
        /// The inputs concerned.
        what: String,
        /// How they disagree.
        message: String,
    },
    /// An input value is invalid (NaN keypoints, zero image size, …).
    InvalidInput {
        /// The input concerned; the error displays as `"invalid {what}: {message}"`.
        what: String,
        /// What is wrong, and what was expected.
        message: String,
    },
    /// Configuration error (unknown attention name, heads not dividing the width, …).
    Config(String),
    /// I/O error (only with file-system features).
    Io {
        /// The file (or image buffer) the error is about.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// One of the other kinds, caused by an error of another library. Displays as `error`.
    Caused {
        /// The error as the crate reports it; never itself `Caused`.
        error: Box<Error>,
        /// The underlying error, returned by [`std::error::Error::source`].
        cause: Cause,
    },
}

impl Error {
    /// [`Error::Format`]: `source` names the file or buffer.
    pub fn format(source: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Format { source: source.into(), message: message.into() }
    }

    /// [`Error::Format`] caused by `cause` (kept as the error's source; quote it in `message`).
    pub fn format_with_source(
        source: impl Into<String>,
        message: impl Into<String>,
        cause: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::format(source, message).caused_by(cause)
    }

    /// [`Error::Io`] caused by `cause` (kept as the error's source; quote it in `message`).
    pub fn io_with_source(
        path: impl Into<String>,
        message: impl Into<String>,
        cause: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::Io { path: path.into(), message: message.into() }.caused_by(cause)
    }

    /// [`Error::InvalidInput`], displayed as `"invalid {what}: {message}"`.
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { what: what.into(), message: message.into() }
    }

    /// [`Error::Mismatch`], displayed as `"{what}: {message}"`.
    pub fn mismatch(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Mismatch { what: what.into(), message: message.into() }
    }

    fn caused_by(self, cause: impl std::error::Error + Send + Sync + 'static) -> Self {
        Error::Caused { error: Box::new(self), cause: Arc::new(cause) }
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
            Error::Caused { error, .. } => fmt::Display::fmt(error, f),
        }
    }
}

impl PartialEq for Error {
    fn eq(&self, other: &Self) -> bool {
        use Error::*;
        match (self, other) {
            (Format { source: s, message: m }, Format { source: s2, message: m2 }) => s == s2 && m == m2,
            (MissingTensor { source: s, key: k }, MissingTensor { source: s2, key: k2 }) => s == s2 && k == k2,
            (
                Shape { source: s, key: k, expected: e, found: f },
                Shape { source: s2, key: k2, expected: e2, found: f2 },
            ) => s == s2 && k == k2 && e == e2 && f == f2,
            (Mismatch { what: w, message: m }, Mismatch { what: w2, message: m2 }) => w == w2 && m == m2,
            (InvalidInput { what: w, message: m }, InvalidInput { what: w2, message: m2 }) => w == w2 && m == m2,
            (Config(m), Config(m2)) => m == m2,
            (Io { path: p, message: m }, Io { path: p2, message: m2 }) => p == p2 && m == m2,
            (Caused { error: e, cause: c }, Caused { error: e2, cause: c2 }) => {
                e == e2 && c.to_string() == c2.to_string()
            }
            _ => false,
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Caused { cause, .. } => Some(cause.as_ref()),
            _ => None,
        }
    }
}

/// `text` as an error message quotes it: in double quotes, with control and other non-printing
/// characters escaped (`\u{1b}`, `\n`, `\u{feff}`), so that a name or a line from a hostile file
/// cannot move the terminal's cursor, clear the screen or fake a line of output; and cut to
/// `max_chars` characters (`…` marks the cut), so that a 10 MB line is not echoed whole.
pub fn quoted(text: &str, max_chars: usize) -> String {
    let mut out = String::with_capacity(text.len().min(max_chars) + 2);
    out.push('"');
    let mut chars = text.chars();
    for c in chars.by_ref().take(max_chars) {
        out.extend(c.escape_debug());
    }
    if chars.next().is_some() {
        out.push('…');
    }
    out.push('"');
    out
}

/// [`quoted`] with the length most messages use for a name (80 characters).
pub fn quoted_name(text: &str) -> String {
    quoted(text, 80)
}

/// `Result` with the crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn quoting_escapes_terminal_controls_and_cuts_long_text() {
        assert_eq!(quoted("plain.weight", 80), "\"plain.weight\"");
        assert_eq!(quoted("\u{1b}[2J\rfake ok\n", 80), "\"\\u{1b}[2J\\rfake ok\\n\"");
        assert_eq!(quoted("\u{feff}x0,y0", 80), "\"\\u{feff}x0,y0\"");
        let long = "a".repeat(10_000_000);
        assert_eq!(quoted(&long, 5), "\"aaaaa…\"");
    }

    #[test]
    fn a_cause_is_the_source_and_leaves_the_text_unchanged() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = Error::io_with_source("a.png", format!("cannot read: {io}"), io);
        assert_eq!(e.to_string(), "a.png: cannot read: no such file");
        assert_eq!(
            e.to_string(),
            Error::Io { path: "a.png".into(), message: "cannot read: no such file".into() }.to_string()
        );
        let source = e.source().expect("the cause is kept");
        assert_eq!(source.downcast_ref::<std::io::Error>().map(|s| s.kind()), Some(std::io::ErrorKind::NotFound));
        assert!(Error::format("f", "m").source().is_none());

        let copy = e.clone();
        assert_eq!(copy, e);
        assert!(copy.source().is_some());
        let other = std::io::Error::other("disk on fire");
        assert_ne!(Error::io_with_source("a.png", "cannot read: no such file", other), e);
        assert_ne!(Error::Io { path: "a.png".into(), message: "cannot read: no such file".into() }, e);
    }
}
