//! ONNX Runtime: finding and loading the library, sessions over the exported graphs.

mod backend;
pub mod runtime;

pub use backend::OnnxBackend;
