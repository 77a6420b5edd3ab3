//! The library's one error type: an enum a caller can match on (retry, ask for another file, fall back
//! to a coarser scale) whose message still tells a person what to do.
//!
//! Messages read like the rest of LMSC's: context first, cause last, joined by ": " ("reading
//! models/manifest.json: expected value at line 1"). [`Error::context`] adds a prefix and keeps the kind,
//! so a caller matching on `Error::ModelRejected` still sees it after any number of layers.

use std::fmt;
use std::io;

/// Results of the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Why a call failed. New kinds may be added, so a `match` needs a `_` arm.
#[derive(Debug)]
#[non_exhaustive]
pub enum Error {
    /// The data or an argument is not what the call accepts: a malformed scan, cloud, grid or label
    /// file, a value out of range, a size over a cap. Fix the input; retrying will not help.
    InvalidInput(String),
    /// No model where one was asked for: a missing graph file, models directory or scale.
    ModelNotFound(String),
    /// A model is there but refused: unreadable, not the bytes its manifest records, or a graph that
    /// breaks the `lmsc.*` contract. Re-export or restore it.
    ModelRejected(String),
    /// This CPU, graph or build cannot do what was asked (an instruction set, an operator, a layout).
    Unsupported(String),
    /// The ONNX Runtime library could not be found, loaded or trusted, or it failed running a graph.
    OnnxRuntime(String),
    /// Reading or writing a file failed.
    Io {
        /// What was being done, e.g. "cannot read models/lmsc_1_4.onnx" (empty: only the cause).
        message: String,
        source: io::Error,
    },
}

impl Error {
    /// Prefixes the message with what the caller was doing; the kind stays.
    pub fn context(self, context: impl fmt::Display) -> Self {
        let join = |m: String| {
            if m.is_empty() {
                context.to_string()
            } else {
                format!("{context}: {m}")
            }
        };
        match self {
            Error::InvalidInput(m) => Error::InvalidInput(join(m)),
            Error::ModelNotFound(m) => Error::ModelNotFound(join(m)),
            Error::ModelRejected(m) => Error::ModelRejected(join(m)),
            Error::Unsupported(m) => Error::Unsupported(join(m)),
            Error::OnnxRuntime(m) => Error::OnnxRuntime(join(m)),
            Error::Io { message, source } => Error::Io {
                message: join(message),
                source,
            },
        }
    }

    /// The I/O error underneath, for a caller that tells "not found" from "permission denied".
    pub fn io_error(&self) -> Option<&io::Error> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }

    /// The message without the kind: what a person should read.
    pub fn message(&self) -> std::borrow::Cow<'_, str> {
        match self {
            Error::InvalidInput(m)
            | Error::ModelNotFound(m)
            | Error::ModelRejected(m)
            | Error::Unsupported(m)
            | Error::OnnxRuntime(m) => m.as_str().into(),
            Error::Io { message, source } if message.is_empty() => source.to_string().into(),
            Error::Io { message, source } => format!("{message}: {source}").into(),
        }
    }

    /// An I/O error with what was being done.
    pub fn io(message: impl Into<String>, source: io::Error) -> Self {
        Error::Io {
            message: message.into(),
            source,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message())
    }
}

/// The message already carries every cause, so there is no `source()` chain to print twice; an I/O
/// cause stays reachable through [`Error::io_error`].
impl std::error::Error for Error {}

impl From<io::Error> for Error {
    fn from(source: io::Error) -> Self {
        Error::Io {
            message: String::new(),
            source,
        }
    }
}

impl From<ort::Error> for Error {
    fn from(e: ort::Error) -> Self {
        Error::OnnxRuntime(e.to_string())
    }
}

impl From<ndarray::ShapeError> for Error {
    fn from(e: ndarray::ShapeError) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

/// Malformed JSON in a file the caller handed over (a tuning file, a shard's scores).
impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

/// A number in a text file or value the caller handed over (poses, a shard, a header) did not parse.
impl From<std::num::ParseIntError> for Error {
    fn from(e: std::num::ParseIntError) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

impl From<std::num::ParseFloatError> for Error {
    fn from(e: std::num::ParseFloatError) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

/// A size from outside data does not fit this machine's integers.
impl From<std::num::TryFromIntError> for Error {
    fn from(e: std::num::TryFromIntError) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

/// Only graphs are protobuf here: one that does not parse is a rejected model.
impl From<protobuf::Error> for Error {
    fn from(e: protobuf::Error) -> Self {
        Error::ModelRejected(e.to_string())
    }
}

/// Only the graphs' `lmsc.native` weights are base64.
impl From<base64::DecodeError> for Error {
    fn from(e: base64::DecodeError) -> Self {
        Error::ModelRejected(e.to_string())
    }
}

/// `anyhow`-style context for the library's results: `.context("reading X")?` keeps the error's kind.
pub trait Context<T> {
    /// Prefixes an error with `context`.
    fn context(self, context: impl fmt::Display) -> Result<T>;
    /// Prefixes an error with what `f` returns, computed only on failure.
    fn with_context<C: fmt::Display>(self, f: impl FnOnce() -> C) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl fmt::Display) -> Result<T> {
        self.map_err(|e| e.into().context(context))
    }
    fn with_context<C: fmt::Display>(self, f: impl FnOnce() -> C) -> Result<T> {
        self.map_err(|e| e.into().context(f()))
    }
}

/// `Error::InvalidInput(format!(..))`.
macro_rules! invalid {
    ($($t:tt)*) => { $crate::error::Error::InvalidInput(format!($($t)*)) };
}
/// `Error::ModelRejected(format!(..))`.
macro_rules! rejected {
    ($($t:tt)*) => { $crate::error::Error::ModelRejected(format!($($t)*)) };
}
/// `Error::ModelNotFound(format!(..))`.
macro_rules! not_found {
    ($($t:tt)*) => { $crate::error::Error::ModelNotFound(format!($($t)*)) };
}
/// `Error::Unsupported(format!(..))`.
macro_rules! unsupported {
    ($($t:tt)*) => { $crate::error::Error::Unsupported(format!($($t)*)) };
}
/// `Error::OnnxRuntime(format!(..))`.
macro_rules! ort_failed {
    ($($t:tt)*) => { $crate::error::Error::OnnxRuntime(format!($($t)*)) };
}
/// Returns the error unless the condition holds: `ensure!(n > 0, invalid!("empty cloud"))`.
macro_rules! ensure {
    ($cond:expr, $err:expr $(,)?) => {
        if !$cond {
            return Err($err.into());
        }
    };
}
/// Returns the error: `bail!(rejected!("{} is no graph", p))`.
macro_rules! bail {
    ($err:expr $(,)?) => {
        return Err($err.into())
    };
}
pub(crate) use {bail, ensure, invalid, not_found, ort_failed, rejected, unsupported};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_keeps_the_kind_and_reads_outer_to_inner() {
        let e = Error::ModelRejected("bad digest".into())
            .context("graph lmsc_1_4.onnx")
            .context("opening models");
        assert!(matches!(e, Error::ModelRejected(_)));
        assert_eq!(
            e.to_string(),
            "opening models: graph lmsc_1_4.onnx: bad digest"
        );
    }

    #[test]
    fn an_io_error_with_context_names_both_and_keeps_its_cause() {
        let r: std::result::Result<(), io::Error> =
            Err(io::Error::new(io::ErrorKind::NotFound, "no such file"));
        let e = r.context("cannot read a.bin").unwrap_err();
        assert_eq!(e.to_string(), "cannot read a.bin: no such file");
        assert_eq!(
            e.io_error().map(io::Error::kind),
            Some(io::ErrorKind::NotFound)
        );
        let bare = Error::from(io::Error::other("disk full"));
        assert_eq!(bare.to_string(), "disk full");
    }
}
