//! The library's error type. Every variant names the file or value that was wrong and what to do.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {msg}")]
    Parse { path: PathBuf, line: usize, msg: String },
    #[error("{path}: {msg}")]
    Image { path: PathBuf, msg: String },
    /// A binary file that does not decode (truncated, wrong kind of file, impossible values).
    #[error("{path}: at byte {offset}: {msg}")]
    Corrupt { path: PathBuf, offset: usize, msg: String },
    #[error("invalid option {name} = {value}: {msg}")]
    InvalidOption { name: &'static str, value: String, msg: String },
    #[error("{0}")]
    Scene(String),
    #[error("{0}")]
    Model(String),
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// A device (execution provider) that cannot run here: what is missing and how to install it.
    #[error("device {device}: {msg}")]
    Device { device: String, msg: String },
    #[error("fusion: {0}")]
    Fusion(String),
    #[error("{path}: could not write output: {msg}")]
    Output { path: PathBuf, msg: String },
    /// Arrays whose shapes do not fit together (a caller or model output of the wrong size).
    #[error("shape mismatch: {0}")]
    Shape(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub fn parse(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        Error::Parse { path: path.into(), line, msg: msg.into() }
    }
}
