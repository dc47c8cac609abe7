//! One depth map's result: the refined depth, each stage's depth and confidence, and where the
//! time went.

use ndarray::Array2;

use crate::engine::cascade::BaseRange;
use crate::geometry::camera::Camera;

/// A stage's depth and confidence at the stage's resolution.
#[derive(Debug, Clone)]
pub struct StageOutput {
    pub depth: Array2<f32>,
    pub confidence: Array2<f32>,
}

/// Seconds spent in each part of an estimate.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    pub features: f64,
    pub warp: f64,
    pub visibility: f64,
    pub regularisation: f64,
    pub refine: f64,
    pub total: f64,
}

/// The depth of one reference view.
#[derive(Debug, Clone)]
pub struct DepthEstimate {
    /// Refined depth at the network size `[H, W]` (cropped when padded).
    pub depth: Array2<f32>,
    /// Camera of `depth`.
    pub camera: Camera,
    /// Per-stage outputs, coarse to fine.
    pub stages: Vec<StageOutput>,
    pub range: BaseRange,
    pub reference: usize,
    pub timings: Timings,
}

impl DepthEstimate {
    /// Stage `s` confidence resized (nearest) to the refined depth's grid;
    /// [`crate::Error::OutOfMemory`] when the system refuses it.
    pub fn confidence_full(&self, s: usize) -> crate::Result<Array2<f32>> {
        let (h, w) = self.depth.dim();
        let c = &self.stages[s].confidence;
        let (ch, cw) = c.dim();
        let mut out = crate::limits::try_array(ndarray::Ix2(h, w), 0.0f32, || {
            format!("the stage {} confidence of view {} at {w}x{h}", s + 1, self.reference)
        })?;
        if ch > 0 && cw > 0 {
            out.indexed_iter_mut()
                .for_each(|((y, x), o)| *o = c[[(y * ch / h).min(ch - 1), (x * cw / w).min(cw - 1)]]);
        }
        Ok(out)
    }
}
