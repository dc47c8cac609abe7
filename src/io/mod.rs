//! Files in and out: images, depth maps, PLY clouds, COLMAP dense workspaces, model folders.

pub mod atomic;
pub mod colmap_workspace;
pub mod depth_maps;
pub mod images;
pub mod models;
pub mod outputs;
pub mod ply;
pub mod ply_stream;
