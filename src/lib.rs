//! # cdsmvs
//!
//! CDS-MVSNet multi-view stereo on ONNX Runtime: calibrated photographs to depth maps to a fused
//! point cloud. The network runs stage by stage as exported ONNX graphs; everything between the
//! calls (camera maths, epipoles, homography warping, the cascade schedule, filtering, fusion) is
//! done here in Rust.

pub mod camera;
pub mod cascade;
pub mod colmap_workspace;
pub mod depth_io;
pub mod engine;
pub mod epipole;
pub mod error;
pub mod fusion;
pub mod image_io;
pub mod models;
pub mod normals;
pub mod pipeline;
pub mod ply;
pub mod runtime;
pub mod scene;
pub mod warp;

pub use camera::{Camera, DepthRange};
pub use error::{Error, Result};
pub use scene::{Scene, View};
