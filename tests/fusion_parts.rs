//! A cloud fused in parts (`fusion::parts`) is the cloud of one streamed fusion: every point once,
//! bit for bit, with the same track, in the same order once merged by origin.

use cdsmvs::fusion::parts::{footprint, fuse_part, PartEvent, PartIndex, PartPlan};
use cdsmvs::fusion::streaming::{fuse_gipuma_streaming_with_tracks, PointsOut};
use cdsmvs::fusion::synthetic::{
    cap_cameras, intrinsics, render_view, survey_cameras, survey_surfaces, RenderOptions, Surface,
};
use cdsmvs::fusion::{FusionView, GipumaOptions, PointOrigin, TrackElement};
use nalgebra::Vector3;

type Point = ([f32; 3], [f32; 3], [u8; 3], PointOrigin, Vec<TrackElement>);

/// The points of a tile with their tracks.
fn points_of(p: &PointsOut<'_>, out: &mut Vec<Point>) {
    assert_eq!(p.track_lens.len(), p.points.len(), "a point without its track");
    let mut at = 0;
    for i in 0..p.points.len() {
        let n = p.track_lens[i] as usize;
        let track = p.track_elements[at..at + n].to_vec();
        at += n;
        assert_eq!(track[0], TrackElement { view: p.origins[i].view, x: p.origins[i].x, y: p.origins[i].y });
        out.push((p.points[i], p.normals[i], p.colors[i], p.origins[i], track));
    }
    assert_eq!(at, p.track_elements.len());
}

/// The fusion order of a point: reference view, tile row, tile column, pixel row, pixel column.
fn order(o: &PointOrigin) -> (u32, u32, u32, u32, u32) {
    (o.view, o.y / 16, o.x / 16, o.y, o.x)
}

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

fn whole(views: &Vec<FusionView>, others: &[Vec<usize>], opts: &GipumaOptions) -> Vec<Point> {
    let mut out = Vec::new();
    fuse_gipuma_streaming_with_tracks(views, others, opts, 1 << 30, |p| {
        points_of(&p, &mut out);
        Ok(())
    })
    .unwrap();
    out
}

/// Fuses every part of `n`, checks each part's points are in fusion order, and merges them.
fn in_parts(
    views: &Vec<FusionView>,
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    n: usize,
    margin: Option<f64>,
) -> (Vec<Point>, usize) {
    let cameras: Vec<_> = views.iter().map(|v| v.camera.clone()).collect();
    let fps: Vec<_> = views.iter().map(|v| footprint(&v.camera, &v.depth)).collect();
    let mut plan = PartPlan::new(&fps, n).unwrap();
    if let Some(m) = margin {
        plan.margin = m;
    }
    let mut merged = Vec::new();
    let mut attempts = 0;
    for k in 0..n {
        let mut part: Vec<Point> = Vec::new();
        let report = fuse_part(
            views,
            &cameras,
            &fps,
            others,
            opts,
            1 << 30,
            &plan,
            PartIndex { index: k, count: n },
            |e| {
                match e {
                    PartEvent::Points(p) => points_of(&p, &mut part),
                    PartEvent::Restart { .. } => part.clear(),
                }
                Ok(())
            },
        )
        .unwrap();
        attempts += report.attempts;
        assert!(part.windows(2).all(|w| order(&w[0].3) < order(&w[1].3)), "part {k}/{n} out of order");
        merged.extend(part);
    }
    merged.sort_by_key(|p| order(&p.3));
    (merged, attempts)
}

fn noisy(
    views: Vec<(String, cdsmvs::geometry::camera::Camera)>,
    w: usize,
    h: usize,
    surfaces: &[Surface],
) -> Vec<FusionView> {
    let opts = RenderOptions { depth_noise: 0.004, seed: 5, analytic_normals: false };
    views.iter().enumerate().map(|(i, (n, c))| render_view(n, i as u64, c, w, h, surfaces, &opts)).collect()
}

#[test]
fn parts_of_an_object_scene_merge_to_the_whole_cloud() {
    let surfaces = [
        Surface::Plane { point: Vector3::zeros(), normal: Vector3::new(0.0, 0.0, 1.0) },
        Surface::Sphere { center: Vector3::new(0.0, 0.0, 0.3), radius: 1.0 },
    ];
    let (w, h) = (120, 96);
    let k = intrinsics(2892.0 * w as f64 / 1600.0, w as f64 / 2.0, h as f64 / 2.0);
    let cams = cap_cameras(k, Vector3::zeros(), 6.0, 30.0, &[45.0, 55.0, 65.0, 75.0], 5);
    let views =
        noisy(cams.into_iter().enumerate().map(|(i, c)| (format!("{i:03}"), c)).collect(), w, h, &surfaces);
    for (k, normal) in [(6, None), (19, Some(30.0))] {
        let others = nearest(&views, k);
        let opts = GipumaOptions { normal_thresh_deg: normal, ..Default::default() };
        let want = whole(&views, &others, &opts);
        assert!(want.len() > 5000, "{} points", want.len());
        // A margin too narrow for any part: each starts again, wider, until it is exact.
        let (got, attempts) = in_parts(&views, &others, &opts, 3, Some(1e-4));
        assert!(attempts > 3, "{attempts} attempts");
        assert!(got == want, "k {k}, a margin widened: the merged parts differ from one fusion");
        for n in [1, 2, 3, 5] {
            let (got, attempts) = in_parts(&views, &others, &opts, n, None);
            eprintln!("object: k {k}, {n} parts, {attempts} attempts");
            assert_eq!(got.len(), want.len(), "k {k}, {n} parts ({attempts} attempts)");
            assert!(got == want, "k {k}, {n} parts: the merged parts differ from one fusion");
        }
    }
}

#[test]
fn parts_of_a_survey_merge_to_the_whole_cloud_and_read_fewer_views() {
    let (w, h) = (96, 72);
    let cams = survey_cameras(36, w, h);
    let views = noisy(
        cams.into_iter().enumerate().map(|(i, c)| (format!("{i:03}"), c)).collect(),
        w,
        h,
        &survey_surfaces(),
    );
    let others = nearest(&views, 8);
    let opts = GipumaOptions::default();
    let want = whole(&views, &others, &opts);
    assert!(want.len() > 5000, "{} points", want.len());
    for n in [2, 4, 6] {
        let (got, attempts) = in_parts(&views, &others, &opts, n, None);
        eprintln!("survey: {n} parts, {attempts} attempts");
        assert_eq!(got.len(), want.len(), "{n} parts");
        assert!(got == want, "{n} parts: the merged parts differ from one fusion");
    }
    // A part of a survey reads only the views near its slab.
    let cameras: Vec<_> = views.iter().map(|v| v.camera.clone()).collect();
    let fps: Vec<_> = views.iter().map(|v| footprint(&v.camera, &v.depth)).collect();
    let plan = PartPlan::new(&fps, 6).unwrap();
    let report = fuse_part(
        &views,
        &cameras,
        &fps,
        &others,
        &opts,
        1 << 30,
        &plan,
        PartIndex { index: 0, count: 6 },
        |_| Ok(()),
    )
    .unwrap();
    assert!(report.reference_views <= views.len() / 2, "{} of {} views", report.reference_views, views.len());
}
