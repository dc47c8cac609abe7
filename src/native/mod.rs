//! The engine's own kernels: AVX-512 (fp32 or bf16) or AVX2 direct convolutions and the network layers built on them
//! (feature network, 3D U-Net first layer, body and head, visibility, refinement).

#[macro_use]
pub(crate) mod simd;
pub mod algorithm;
mod backend;
pub mod conv;
pub(crate) mod cost_body;
pub mod cost_conv0;
pub mod feature_net;
pub(crate) mod head;
pub(crate) mod isa;
pub mod precision;
pub mod refine;
#[cfg(target_arch = "x86_64")]
pub(crate) mod vector;
pub mod visibility;
pub mod weights;
pub(crate) mod winograd3d;

pub use algorithm::ConvAlgorithm;
pub use backend::NativeBackend;
pub use isa::{Bf16, CpuLevel, Isa};
pub use precision::Precision;
