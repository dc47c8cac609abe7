//! The engine's own kernels: AVX-512 direct convolutions and the network layers built on them
//! (feature network, 3D U-Net first layer, body and head, visibility, refinement).

#[macro_use]
pub(crate) mod simd;
mod backend;
pub mod conv;
pub(crate) mod cost_body;
pub mod cost_conv0;
pub mod feature_net;
pub(crate) mod head;
pub mod refine;
pub mod visibility;
pub mod weights;

pub use backend::NativeBackend;
