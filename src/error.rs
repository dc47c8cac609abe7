//! The library's error type. Every variant names the file or value that was wrong and what to do.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system's error is part of the message and not also a `source()`, so that
    /// printing the chain (`{:#}` of anyhow) does not repeat it.
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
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
    /// A message that already starts with `ONNX Runtime: ` (one wrapped twice) gets no second prefix.
    #[error("ONNX Runtime: {}", .0.strip_prefix("ONNX Runtime: ").unwrap_or(.0))]
    Runtime(String),
    /// A device (execution provider) that cannot run here: what is missing and how to install it.
    #[error("device {device}: {msg}")]
    Device { device: String, msg: String },
    #[error("fusion: {0}")]
    Fusion(String),
    #[error("{path}: could not write output: {msg}")]
    Output { path: PathBuf, msg: String },
    /// A depth store that does not fit this run (other settings, a missing or corrupt file); the
    /// message says what differs and what to run.
    #[error("depth store {path}: {msg}")]
    Store { path: PathBuf, msg: String },
    /// An allocation failed (the machine's memory or the process's limit ran out); the message says
    /// what was being allocated and which options reduce the memory a depth map needs.
    #[error("out of memory: {0}; {MEMORY_FIX}")]
    OutOfMemory(String),
    /// Arrays whose shapes do not fit together (a caller or model output of the wrong size).
    #[error("shape mismatch: {0}")]
    Shape(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// What reduces the memory a run needs, for out-of-memory errors.
pub const MEMORY_FIX: &str = "use --lean-memory on, a smaller --max-size or --size, fewer --views or \
fewer --threads, or raise the memory limit";

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), error: source }
    }
    pub fn parse(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        Error::Parse { path: path.into(), line, msg: msg.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_say_things_once() {
        let e = Error::io("/x", std::io::Error::from_raw_os_error(21));
        let chain = format!("{:#}", anyhow::Error::from(e));
        assert_eq!(chain.matches("os error 21").count(), 1, "{chain}");
        assert!(chain.starts_with("/x: "), "{chain}");
        let twice = Error::Runtime(Error::Runtime("/tmp does not exist".into()).to_string());
        assert_eq!(twice.to_string(), "ONNX Runtime: /tmp does not exist");
    }
}
