//! Gipuma fusion in bounded memory: views are loaded on demand through a [`ViewSource`] into an
//! LRU cache under a byte budget, each reference view is checked against its own short list of
//! neighbours, and the points of each tile go to a sink as soon as they are made.
//!
//! The result is exactly that of [`super::fuse_gipuma`] with the same source lists, point for
//! point and in the same order: the passes, tiles and checks are the same code; only where the
//! views live differs. Memory: the cached views (about 15 bytes a pixel: filtered depth,
//! colours and the packed texels; 12 more with the normal check), plus one byte a pixel for the
//! used-marks of views still waiting for their pass. The marks of a view are only read during
//! its own pass (see [`super::gipuma`]), so they are allocated when first written and freed when
//! its pass ends; marks aimed at views already passed are written to a scratch sink.

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use super::gipuma::{fuse_tile, pack_texels, used_marks, Link, Params, PartPass, Scratch};
use super::options::GipumaOptions;
use super::{prepare_view, resolve_others, tiles, FusionSummary, FusionView, PreparedView, ViewSummary};
use crate::error::{Error, Result};

/// Where [`fuse_gipuma_streaming`] gets its views from (a depth store, or memory in tests).
pub trait ViewSource: Sync {
    /// Number of views.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// View `i`, loaded now; it is dropped again when the cache needs the room.
    fn load(&self, i: usize) -> Result<FusionView>;
}

/// Views already in memory (for tests and small scenes).
impl ViewSource for Vec<FusionView> {
    fn len(&self) -> usize {
        Vec::len(self)
    }
    fn load(&self, i: usize) -> Result<FusionView> {
        self.get(i).cloned().ok_or_else(|| Error::Fusion(format!("view {i} does not exist")))
    }
}

/// What a streaming run did besides making points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamStats {
    /// View loads (a view evicted and needed again is loaded again).
    pub loads: usize,
    /// Largest number of bytes of cached views at once.
    pub peak_cache_bytes: usize,
    /// Largest number of bytes of used-marks at once.
    pub peak_mark_bytes: usize,
    /// A part only: owned kept candidates whose used-mark could not be decided (the run stops at
    /// the end of the first reference view that has any; see [`super::parts`]).
    pub unresolved: usize,
    /// A part only: reference views fused (the others cannot hold a point of the part).
    pub reference_views: usize,
}

/// Points of one tile, handed to the sink.
pub struct PointsOut<'a> {
    pub points: &'a [[f32; 3]],
    pub normals: &'a [[f32; 3]],
    pub colors: &'a [[u8; 3]],
    /// The reference view and pixel of each point.
    pub origins: &'a [super::PointOrigin],
    /// With [`fuse_gipuma_streaming_with_tracks`]: each point's track length, and the elements of
    /// all tracks one after another (see [`super::Tracks`]); empty otherwise.
    pub track_lens: &'a [u32],
    pub track_elements: &'a [super::TrackElement],
}

struct Loaded {
    name: String,
    prep: PreparedView<'static>,
    texels: Vec<u64>,
    bytes: usize,
}

/// The view as the cache holds it: its colours live in the texels alone (fusion reads them there).
fn into_static(p: PreparedView<'_>) -> PreparedView<'static> {
    PreparedView {
        geom: p.geom,
        width: p.width,
        height: p.height,
        depth: std::borrow::Cow::Owned(p.depth.into_owned()),
        normals: p.normals.map(|n| std::borrow::Cow::Owned(n.into_owned())),
        colors: std::borrow::Cow::Owned(Vec::new()),
    }
}

struct Cache {
    entries: HashMap<usize, (Arc<Loaded>, u64)>,
    bytes: usize,
    clock: u64,
    largest: usize,
}

impl Cache {
    /// Evict least recently used views outside `keep` until `extra` more bytes fit `budget`.
    fn make_room(&mut self, keep: &[usize], extra: usize, budget: usize) {
        while self.bytes + extra > budget {
            let victim = self
                .entries
                .iter()
                .filter(|(i, _)| !keep.contains(i))
                .min_by_key(|(i, (_, t))| (*t, **i))
                .map(|(i, _)| *i);
            let Some(v) = victim else { break };
            if let Some((e, _)) = self.entries.remove(&v) {
                self.bytes -= e.bytes;
            }
        }
    }
}

/// Gipuma fusion of the views of `source`, reference `r` checked against `others[r]` (validated as
/// [`super::fuse`] validates source lists), with at most about `max_memory` bytes of cached views
/// (one reference view and its list are always loaded, even past the budget). `sink` receives
/// the points tile by tile, in the order [`super::fuse_gipuma`] would return them.
pub fn fuse_gipuma_streaming(
    source: &dyn ViewSource,
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    max_memory: usize,
    sink: impl FnMut(PointsOut<'_>) -> Result<()>,
) -> Result<(FusionSummary, StreamStats)> {
    streaming_impl(source, others, opts, max_memory, false, None, sink)
}

/// [`fuse_gipuma_streaming`], handing the sink each point's track as well
/// ([`PointsOut::track_lens`]); the points are the same.
pub fn fuse_gipuma_streaming_with_tracks(
    source: &dyn ViewSource,
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    max_memory: usize,
    sink: impl FnMut(PointsOut<'_>) -> Result<()>,
) -> Result<(FusionSummary, StreamStats)> {
    streaming_impl(source, others, opts, max_memory, true, None, sink)
}

/// The slab of space one part of the cloud fuses (see [`super::parts`] and [`PartPass`]).
#[derive(Debug, Clone)]
pub(super) struct PartScope {
    pub axis: usize,
    /// Candidates fused: `X[axis]` in `[lo, hi]`.
    pub lo: f64,
    pub hi: f64,
    /// Candidates output: `X[axis]` in `[own_lo, own_hi)`.
    pub own_lo: f64,
    pub own_hi: f64,
    /// Views that can hold a candidate in `[lo, hi]` (the others are not reference views here).
    pub refs: Vec<bool>,
    /// Per view: the smallest `f * b` of the views whose lists hold it ([`PartPass::fb_min`]).
    pub fb_min: Vec<f64>,
}

/// A part's streamed fusion: [`fuse_gipuma_streaming_with_tracks`] restricted to `scope` (a part
/// file keeps each point's track, for the merge's visibility file and sparse model).
pub(super) fn fuse_part_streaming(
    source: &dyn ViewSource,
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    max_memory: usize,
    scope: &PartScope,
    sink: impl FnMut(PointsOut<'_>) -> Result<()>,
) -> Result<(FusionSummary, StreamStats)> {
    streaming_impl(source, others, opts, max_memory, true, Some(scope), sink)
}

fn streaming_impl(
    source: &dyn ViewSource,
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    max_memory: usize,
    record_tracks: bool,
    scope: Option<&PartScope>,
    mut sink: impl FnMut(PointsOut<'_>) -> Result<()>,
) -> Result<(FusionSummary, StreamStats)> {
    opts.validate()?;
    let start = Instant::now();
    let n = source.len();
    if n == 0 {
        return Err(Error::Fusion("no views to fuse".into()));
    }
    let others = resolve_others(n, Some(others))?;
    // A point needs `num_consistent` agreeing neighbours: with fewer, the cloud would be empty.
    let max_others = others.iter().map(Vec::len).max().unwrap_or(0);
    if opts.num_consistent > max_others {
        return Err(Error::InvalidOption {
            name: "--num-consistent",
            value: opts.num_consistent.to_string(),
            msg: format!(
                "each view is checked against at most {max_others} other views (--neighbours, or the views \
                 there are), so no point could reach {} agreeing views and the cloud would be empty; lower \
                 --num-consistent or raise --neighbours",
                opts.num_consistent
            ),
        });
    }
    let params = Params::new(opts, record_tracks);
    let precompute_normals = opts.normal_thresh_deg.is_some();
    let mut cache = Cache { entries: HashMap::new(), bytes: 0, clock: 0, largest: 0 };
    let mut stats = StreamStats::default();
    let mut marks: Vec<Option<Vec<AtomicBool>>> = (0..n).map(|_| None).collect();
    // A part's unsure marks, allocated and freed with the used marks.
    let mut unsure: Vec<Option<Vec<AtomicBool>>> = (0..n).map(|_| None).collect();
    let mut mark_bytes = 0usize;
    let mut sink_marks: Vec<AtomicBool> = Vec::new();
    let mut sink_unsure: Vec<AtomicBool> = Vec::new();
    let is_ref = |i: usize| scope.is_none_or(|s| s.refs.get(i).copied().unwrap_or(false));
    if let Some(s) = scope {
        if s.refs.len() != n || s.fb_min.len() != n {
            return Err(Error::Fusion(format!(
                "a part's scope covers {} views, the source has {n}",
                s.refs.len()
            )));
        }
    }
    let mut warned = false;
    let mut summaries = Vec::with_capacity(n);
    let mut num_points = 0usize;
    // A view as the cache holds it (its texels pack depth and colour).
    let load = |i: usize| -> Result<(usize, Loaded)> {
        let view = source.load(i)?;
        let prep = prepare_view(i, &view, &opts.prob_thresholds, precompute_normals)?;
        let texels = pack_texels(&prep)?;
        let prep = into_static(prep);
        let px = prep.width * prep.height;
        let bytes = px * (4 + 8) + prep.normals.as_ref().map_or(0, |n| n.len() * 4);
        Ok((i, Loaded { name: view.name.clone(), prep, texels, bytes }))
    };
    // The views of the next reference view not cached yet, loaded while this one is fused (the
    // loads of one view are serial, so the other threads would wait).
    let mut prefetched: Vec<Result<(usize, Loaded)>> = Vec::new();

    for r in 0..n {
        if !is_ref(r) {
            summaries.push(ViewSummary { name: String::new(), valid_pixels: 0, skipped_used: 0, kept: 0 });
            continue;
        }
        stats.reference_views += 1;
        let t0 = Instant::now();
        let mut needed = vec![r];
        needed.extend(&others[r]);
        let mut insert = |cache: &mut Cache, l: Result<(usize, Loaded)>| -> Result<()> {
            let (i, l) = l?;
            stats.loads += 1;
            cache.bytes += l.bytes;
            cache.largest = cache.largest.max(l.bytes);
            cache.entries.insert(i, (Arc::new(l), 0));
            Ok(())
        };
        for l in std::mem::take(&mut prefetched) {
            insert(&mut cache, l)?;
        }
        let missing: Vec<usize> = needed.iter().copied().filter(|i| !cache.entries.contains_key(i)).collect();
        cache.make_room(&needed, missing.len() * cache.largest, max_memory);
        let loaded: Vec<Result<(usize, Loaded)>> = missing.par_iter().map(|&i| load(i)).collect();
        for l in loaded {
            insert(&mut cache, l)?;
        }
        let next_missing: Vec<usize> = match (r + 1..n).find(|&q| is_ref(q)) {
            Some(q) => {
                let mut m: Vec<usize> = std::iter::once(q)
                    .chain(others[q].iter().copied())
                    .filter(|i| !cache.entries.contains_key(i))
                    .collect();
                m.sort_unstable();
                m.dedup();
                let mut keep = needed.clone();
                keep.extend(std::iter::once(q).chain(others[q].iter().copied()));
                cache.make_room(&keep, m.len() * cache.largest, max_memory);
                m
            }
            None => Vec::new(),
        };
        cache.clock += 1;
        for i in &needed {
            if let Some(e) = cache.entries.get_mut(i) {
                e.1 = cache.clock;
            }
        }
        stats.peak_cache_bytes = stats.peak_cache_bytes.max(cache.bytes);
        if cache.bytes > max_memory && !warned {
            warned = true;
            tracing::warn!(
                needed_mb = cache.bytes >> 20,
                budget_mb = max_memory >> 20,
                "a reference view and its neighbours need more than the memory budget; going over it"
            );
        }
        let view = |i: usize| -> Result<Arc<Loaded>> {
            cache
                .entries
                .get(&i)
                .map(|e| e.0.clone())
                .ok_or_else(|| Error::Fusion(format!("view {i} not loaded")))
        };
        let refv = view(r)?;
        let linked: Vec<Arc<Loaded>> = others[r].iter().map(|&j| view(j)).collect::<Result<_>>()?;
        // Marks: the reference's own (read) and those of later views (written).
        for &i in &needed {
            if i >= r && marks[i].is_none() && is_ref(i) {
                let px = if i == r {
                    refv.prep.width * refv.prep.height
                } else {
                    let l = &linked[others[r].iter().position(|&j| j == i).unwrap_or(0)];
                    l.prep.width * l.prep.height
                };
                marks[i] = Some(used_marks(px, i)?);
                mark_bytes += px;
                if scope.is_some() {
                    unsure[i] = Some(used_marks(px, i)?);
                    mark_bytes += px;
                }
            }
        }
        stats.peak_mark_bytes = stats.peak_mark_bytes.max(mark_bytes);
        let sink_px = others[r]
            .iter()
            .zip(&linked)
            .filter(|(&j, _)| j < r || !is_ref(j))
            .map(|(_, l)| l.prep.width * l.prep.height)
            .max()
            .unwrap_or(0);
        if sink_marks.len() < sink_px {
            sink_marks = used_marks(sink_px, r)?;
            if scope.is_some() {
                sink_unsure = used_marks(sink_px, r)?;
            }
        }
        let parts = {
            let links: Vec<Link<'_>> = others[r]
                .iter()
                .zip(&linked)
                .map(|(&j, l)| Link {
                    view: j as u32,
                    other: &l.prep,
                    texels: &l.texels,
                    used: match &marks[j] {
                        Some(m) if j > r => m,
                        _ => &sink_marks[..l.prep.width * l.prep.height],
                    },
                    unsure: scope.map(|_| match &unsure[j] {
                        Some(m) if j > r => &m[..],
                        _ => &sink_unsure[..l.prep.width * l.prep.height],
                    }),
                    fb: refv.prep.geom.fx * refv.prep.geom.baseline(&l.prep.geom),
                })
                .collect();
            let used_r = marks[r].as_deref().ok_or_else(|| Error::Fusion("marks missing".into()))?;
            let pass = match scope {
                Some(sc) => Some(PartPass {
                    axis: sc.axis,
                    lo: sc.lo,
                    hi: sc.hi,
                    own_lo: sc.own_lo,
                    own_hi: sc.own_hi,
                    unsure_r: unsure[r].as_deref().ok_or_else(|| Error::Fusion("marks missing".into()))?,
                    fb_min: sc.fb_min[r],
                    t: opts.disp_thresh as f64,
                    lateral: {
                        let row = refv.prep.geom.ray_row(sc.axis);
                        0.5 * (row[0].abs() + row[1].abs())
                    },
                    center: refv.prep.geom.center[sc.axis],
                }),
                None => None,
            };
            let fuse_tiles = || {
                tiles(refv.prep.width, refv.prep.height)
                    .into_par_iter()
                    .map_init(
                        || Scratch::new(links.len()),
                        |scratch, tile| {
                            fuse_tile(
                                r,
                                &refv.prep,
                                &refv.texels,
                                used_r,
                                &links,
                                tile,
                                &params,
                                pass.as_ref(),
                                scratch,
                            )
                        },
                    )
                    .collect::<Vec<_>>()
            };
            let (parts, next) =
                rayon::join(fuse_tiles, || next_missing.par_iter().map(|&i| load(i)).collect::<Vec<_>>());
            prefetched = next;
            parts
        };
        if let Some(m) = marks[r].take() {
            mark_bytes -= m.len();
        }
        if let Some(m) = unsure[r].take() {
            mark_bytes -= m.len();
        }
        let mut summary = ViewSummary { name: refv.name.clone(), valid_pixels: 0, skipped_used: 0, kept: 0 };
        for part in parts {
            summary.valid_pixels += part.valid;
            summary.skipped_used += part.skipped_used;
            summary.kept += part.points.len();
            stats.unresolved += part.unresolved;
            sink(PointsOut {
                points: &part.points,
                normals: &part.normals,
                colors: &part.colors,
                origins: &part.origins,
                track_lens: &part.track_lens,
                track_elements: &part.track_elements,
            })?;
        }
        num_points += summary.kept;
        tracing::debug!(
            view = r,
            valid = summary.valid_pixels,
            kept = summary.kept,
            cache_mb = cache.bytes >> 20,
            seconds = t0.elapsed().as_secs_f64(),
            "gipuma (streaming): reference view fused"
        );
        summaries.push(summary);
        if stats.unresolved > 0 {
            // The part cannot be exact with this margin; its caller widens it and starts again.
            break;
        }
    }
    let summary = FusionSummary { method: "gipuma", num_points, views: summaries, elapsed: start.elapsed() };
    tracing::info!(
        points = num_points,
        loads = stats.loads,
        seconds = summary.elapsed.as_secs_f64(),
        "streaming gipuma fusion done"
    );
    Ok((summary, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::fuse_gipuma;
    use crate::fusion::synthetic::dtu_like_cap;

    /// The `k` views nearest each view by camera centre, nearest first.
    fn nearest(views: &[FusionView], k: usize) -> Vec<Vec<usize>> {
        let c: Vec<_> = views.iter().map(|v| v.camera.center()).collect();
        (0..views.len())
            .map(|r| {
                let mut o: Vec<usize> = (0..views.len()).filter(|&j| j != r).collect();
                o.sort_by(|&a, &b| (c[a] - c[r]).norm().total_cmp(&(c[b] - c[r]).norm()).then(a.cmp(&b)));
                o.truncate(k);
                o
            })
            .collect()
    }

    #[test]
    fn streaming_equals_in_memory_fusion_under_any_budget() {
        let mut views = dtu_like_cap(160, 120);
        // Some invalid pixels, so the filter and the used marks both matter.
        for (i, v) in views.iter_mut().enumerate() {
            for x in 0..40 {
                v.depth[[(i * 7) % 120, x]] = 0.0;
            }
        }
        for (k, normal) in [(4, None), (48, Some(30.0))] {
            let pairs = nearest(&views, k);
            let opts = GipumaOptions { normal_thresh_deg: normal, ..Default::default() };
            let want = fuse_gipuma(&views, Some(&pairs), &opts).unwrap();
            assert!(want.len() > 1000, "{} points", want.len());
            for budget in [0usize, 1 << 20, 1 << 30] {
                let (mut p, mut n, mut c) = (Vec::new(), Vec::new(), Vec::new());
                let (summary, stats) = fuse_gipuma_streaming(&views, &pairs, &opts, budget, |o| {
                    p.extend_from_slice(o.points);
                    n.extend_from_slice(o.normals);
                    c.extend_from_slice(o.colors);
                    Ok(())
                })
                .unwrap();
                assert_eq!(p, want.points, "k {k}, budget {budget}");
                assert_eq!(n, want.normals);
                assert_eq!(c, want.colors);
                assert_eq!(summary.views, want.summary.views);
                if budget == 1 << 30 {
                    assert_eq!(stats.loads, views.len(), "a large budget loads each view once");
                } else if k == 4 {
                    assert!(stats.loads > views.len(), "a small budget evicts and reloads");
                }
            }
        }
    }

    /// Fewer neighbours than `num_consistent` can keep no point: refused, not an empty cloud.
    #[test]
    fn neighbours_below_num_consistent_are_refused() {
        let views = dtu_like_cap(80, 60);
        let opts = GipumaOptions { num_consistent: 3, ..Default::default() };
        let mut points = 0;
        let e = fuse_gipuma_streaming(&views, &nearest(&views, 2), &opts, 1 << 30, |o| {
            points += o.points.len();
            Ok(())
        })
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("--num-consistent") && e.contains("--neighbours") && e.contains("at most 2"),
            "{e}"
        );
        assert_eq!(points, 0);
        fuse_gipuma_streaming(&views, &nearest(&views, 3), &opts, 1 << 30, |_| Ok(())).unwrap();
    }
}
