//! The library's error type: every failure names the file or the parameter and the problem.

use std::path::PathBuf;

/// Errors of guided-stereo. Bad input never panics: it comes back as one of these.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file exists but its content is not what was expected.
    #[error("{path}: {message}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A weight file does not fit the model (wrong key, shape, missing or extra tensors).
    #[error("weights {path}: {message}")]
    Weights {
        /// The weight file.
        path: PathBuf,
        /// Which keys or shapes are wrong.
        message: String,
    },
    /// An argument or configuration value is invalid.
    #[error("invalid {what}: {message}")]
    Invalid {
        /// The parameter or input that is wrong.
        what: String,
        /// Why.
        message: String,
    },
}

impl Error {
    /// Shorthand for [`Error::BadFile`].
    pub fn bad_file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::BadFile {
            path: path.into(),
            message: message.into(),
        }
    }

    /// Shorthand for [`Error::Invalid`].
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            what: what.into(),
            message: message.into(),
        }
    }

    /// [`Error::Invalid`] for two inputs that must have the same size: "`a` is WxH but `b`
    /// is WxH".
    pub fn sizes(what: &str, a: (&str, usize, usize), b: (&str, usize, usize)) -> Self {
        Self::invalid(
            what,
            format!("{} is {}x{} but {} is {}x{}", a.0, a.1, a.2, b.0, b.1, b.2),
        )
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What a numeric setting must be besides finite ([`check_number`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Bound {
    /// Any finite value.
    Finite,
    /// Finite and >= 0.
    NonNegative,
    /// Finite and > 0.
    Positive,
}

/// The one check of a numeric setting: `v` finite and within `bound`, else an
/// [`Error::Invalid`] naming `what`, the value and what it must be ("3 (must be finite and
/// > 0)").
pub(crate) fn check_number(what: &str, v: f64, bound: Bound) -> Result<()> {
    let (within, must) = match bound {
        Bound::Finite => (true, ""),
        Bound::NonNegative => (v >= 0.0, " and >= 0"),
        Bound::Positive => (v > 0.0, " and > 0"),
    };
    if v.is_finite() && within {
        return Ok(());
    }
    Err(Error::invalid(what, format!("{v} (must be finite{must})")))
}
