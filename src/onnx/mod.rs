//! ONNX Runtime: finding and loading the library, sessions over the exported graphs.

pub mod runtime;
