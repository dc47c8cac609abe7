//! ONNX Runtime: finding and loading the library, sessions over the exported graphs.

mod backend;
pub mod device;
pub mod graph_path;
pub mod library_check;
pub mod locate;
pub mod runtime;

pub use backend::OnnxBackend;
pub use device::Device;
