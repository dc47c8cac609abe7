//! The report of a run (`--report FILE.html` on the one-shot run and on `fuse`): one
//! self-contained HTML page, its pictures inline as data URIs and its styles inline, so it can be
//! mailed or archived alone. [`RunReport`] gathers what the run did; [`html::render`] writes it.

use ndarray::ArrayView2;

use crate::error::Result;
use crate::view::thumbs;

pub mod html;

/// Longest side of a view's thumbnails in the report.
pub const REPORT_THUMB_SIDE: usize = 200;
/// Bins of the confidence histogram over `[0, 1]`.
pub const CONFIDENCE_BINS: usize = 20;

/// Everything a report shows.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// The command, as run.
    pub command: String,
    /// The scene: its folder, kind and number of views.
    pub scene: Vec<(String, String)>,
    /// The options that shaped the run, by flag.
    pub options: Vec<(String, String)>,
    /// The models: folder, checkpoint, backend.
    pub models: Vec<(String, String)>,
    pub views: Vec<ViewReport>,
    /// Last-stage confidence of the valid pixels of every view, in [`CONFIDENCE_BINS`] bins.
    pub confidence: Vec<u64>,
    /// Points by the number of other views that agreed with them (index = views); `None` where
    /// the fusion did not count them.
    pub agreeing: Option<Vec<u64>>,
    /// Seconds per part of the run (depth maps, fusion, writing).
    pub parts: Vec<(String, f64)>,
    /// Every warning the run logged.
    pub warnings: Vec<String>,
    /// Points of the fused cloud and where it was written.
    pub points: usize,
    pub output: String,
}

/// One view in the report.
#[derive(Debug, Clone, Default)]
pub struct ViewReport {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub valid_pixels: usize,
    /// Points kept with this view as the reference (after fusion).
    pub points_kept: Option<usize>,
    /// Seconds its depth map took, and per part (features, warp, visibility, regularisation,
    /// refinement), when it was estimated in this run.
    pub seconds: Option<f64>,
    pub parts: Vec<(&'static str, f64)>,
    /// PNG thumbnails.
    pub depth_png: Vec<u8>,
    pub confidence_png: Option<Vec<u8>>,
}

impl RunReport {
    /// An empty report of `command`.
    pub fn new(command: String) -> Self {
        Self { command, confidence: vec![0; CONFIDENCE_BINS], ..Self::default() }
    }

    /// Adds a view from its depth and last-stage confidence (any resolution; read by nearest
    /// pixel), counting its valid pixels' confidences into the histogram.
    pub fn add_view(
        &mut self,
        name: &str,
        depth: ArrayView2<f32>,
        confidence: Option<ArrayView2<f32>>,
    ) -> Result<()> {
        let (h, w) = depth.dim();
        let valid = |d: f32| d.is_finite() && d > 0.0;
        let valid_pixels = depth.iter().filter(|&&d| valid(d)).count();
        if let Some(c) = &confidence {
            let (ch, cw) = c.dim();
            for ((y, x), &d) in depth.indexed_iter() {
                if valid(d) && ch > 0 && cw > 0 {
                    let v = c[[(y * ch / h).min(ch - 1), (x * cw / w).min(cw - 1)]];
                    if v.is_finite() {
                        let bin =
                            ((v.clamp(0.0, 1.0) * CONFIDENCE_BINS as f32) as usize).min(CONFIDENCE_BINS - 1);
                        self.confidence[bin] += 1;
                    }
                }
            }
        }
        self.views.push(ViewReport {
            name: name.to_string(),
            width: w,
            height: h,
            valid_pixels,
            depth_png: thumbs::depth_png(depth, REPORT_THUMB_SIDE)?,
            confidence_png: confidence.map(|c| thumbs::confidence_png(c, REPORT_THUMB_SIDE)).transpose()?,
            ..ViewReport::default()
        });
        Ok(())
    }

    /// Counts points by the other views that agreed with each (`counts` one per point).
    pub fn count_agreeing(&mut self, counts: impl IntoIterator<Item = u32>) {
        let h = self.agreeing.get_or_insert_with(Vec::new);
        for c in counts {
            let c = c as usize;
            if h.len() <= c {
                h.resize(c + 1, 0);
            }
            h[c] += 1;
        }
    }

    /// Writes the report to `path` atomically.
    pub fn write(&self, path: &std::path::Path) -> Result<()> {
        crate::io::atomic::write_bytes_atomic(path, html::render(self).as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    #[test]
    fn views_fill_the_histograms() {
        let mut r = RunReport::new("cdsmvs-run x".into());
        let mut depth = Array2::from_elem((4, 4), 2.0f32);
        depth[[0, 0]] = 0.0;
        let conf = Array2::from_shape_fn((2, 2), |(y, _)| if y == 0 { 0.01 } else { 1.0 });
        r.add_view("a", depth.view(), Some(conf.view())).unwrap();
        assert_eq!(r.views[0].valid_pixels, 15);
        assert_eq!((r.confidence[0], r.confidence[CONFIDENCE_BINS - 1]), (7, 8));
        r.count_agreeing([2, 2, 5]);
        assert_eq!(r.agreeing, Some(vec![0, 0, 2, 0, 0, 1]));
    }
}
