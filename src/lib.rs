//! # cdsmvs
//!
//! CDS-MVSNet multi-view stereo: calibrated photographs to depth maps to a fused point cloud.
//!
//! The modules follow the data path:
//! - [`scene`]: MVSNet, COLMAP and Middlebury readers, view selection;
//! - [`geometry`]: cameras, epipoles, normals;
//! - [`engine`]: the depth estimator, one reference view at a time: the problem, the cascade
//!   schedule, warping and cost accumulation, depth and confidence, refinement, over a
//!   [`engine::Backend`] that computes the network's parts;
//! - [`native`] and [`onnx`]: the two backends, the engine's own kernels (AVX-512 or AVX2+FMA) and the exported
//!   graphs through ONNX Runtime;
//! - [`fusion`]: Gipuma-style and consistency fusion into one cloud;
//! - [`io`]: images, depth maps, PLY, COLMAP dense workspaces, model folders;
//! - [`pipeline`]: the glue the binary uses (scene -> depth files -> fusion input).
//!
//! The pieces, COLMAP-style: [`Scene`] (views, cameras, source lists) goes into an [`engine::Engine`]
//! built from a checked [`io::models::ModelSet`] and self-validating [`engine::EngineOptions`]; each
//! reference view becomes an [`engine::DepthProblem`] and then an [`engine::DepthEstimate`];
//! [`fusion::fuse`] turns the estimates into one [`fusion::FusedCloud`], written by
//! [`io::ply::write_ply`]. The library never prints, exits or reads the environment; every failure
//! is an [`Error`] that names the file or value.
//!
//! ```
//! use cdsmvs::engine::{Engine, EngineOptions, Resolution};
//! use cdsmvs::fusion::{fuse, FusionMethod, GipumaOptions};
//! use cdsmvs::io::models::ModelSet;
//! use cdsmvs::onnx::runtime::{find_onnxruntime, OrtSearch};
//! use cdsmvs::pipeline::fusion_view;
//! use cdsmvs::Scene;
//!
//! # fn main() -> cdsmvs::Result<()> {
//! let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
//! let scene = Scene::open_mvsnet(root.join("examples/synthetic"))?;
//! // The library loads the ONNX Runtime it is given (else it looks in the system's folders only):
//! // here the project's `.venv` (`make venv-runtime`), searched as an installed program does.
//! let search = OrtSearch { exe: None, cwd: Some(root) };
//! let ort_library = Some(find_onnxruntime(None, &search)?);
//! let options =
//!     EngineOptions { views: 3, resolution: Resolution::Exact(320, 256), ort_library, ..Default::default() };
//! let engine = Engine::new(ModelSet::open(root.join("models"))?, options)?;
//!
//! let mut views = Vec::new();
//! for reference in 0..3 {
//!     let problem = engine.problem(&scene, reference)?;
//!     let estimate = engine.estimate(&problem)?;
//!     assert_eq!(estimate.depth.dim(), (256, 320));
//!     views.push(fusion_view(&scene, &problem, &estimate)?);
//! }
//! let options = GipumaOptions { num_consistent: 1, ..Default::default() };
//! let cloud = fuse(&views, None, &FusionMethod::Gipuma(options))?;
//! println!("{} points", cloud.len());
//! # Ok(())
//! # }
//! ```

#[macro_use]
pub mod native;
pub mod checkpoint;
pub mod engine;
pub mod error;
pub mod fetch;
pub mod fusion;
pub mod geometry;
pub mod io;
pub mod limits;
pub mod onnx;
pub mod pipeline;
pub mod published;
pub mod report;
pub mod reweight;
pub mod scene;
pub mod store;
pub mod view;

pub use error::{Error, Result};
pub use geometry::camera::{Camera, DepthRange};
pub use scene::{Scene, View};
