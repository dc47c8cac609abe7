//! Camera maths: pinhole cameras and projections, epipoles, normals from depth.

pub mod camera;
pub mod epipole;
pub mod normals;
