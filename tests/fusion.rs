//! Fusion on synthetic depth maps: accuracy on known surfaces, thresholds, exact `num_consistent`
//! counting, determinism across thread counts, PLY output and the COLMAP workspace layout.

use cdsmvs::fusion::synthetic::{
    cap_cameras, distance_to_surfaces, intrinsics, render_view, RenderOptions, Surface,
};
use cdsmvs::fusion::{
    fuse, fuse_consistency, fuse_gipuma, ConsistencyOptions, FusedCloud, FusionMethod, FusionView,
    GipumaOptions,
};
use cdsmvs::io::colmap_workspace::{read_colmap_array, write_colmap_workspace, ColmapWorkspaceOptions};
use cdsmvs::io::ply::{read_ply, write_ply, PlyFormat};
use cdsmvs::Camera;
use nalgebra::{Matrix3, Matrix4, Vector3};
use ndarray::{Array2, Array3};

/// Depth interval of the synthetic scenes (DTU's interval relative to its depth: 2.65 mm at 600 mm).
const INTERVAL: f64 = 0.02;

fn plane() -> Surface {
    Surface::Plane { point: Vector3::zeros(), normal: Vector3::new(0.0, 0.0, 1.0) }
}

fn sphere() -> Surface {
    Surface::Sphere { center: Vector3::new(0.0, 0.0, 0.0), radius: 1.0 }
}

/// Five cameras 5 units from the origin, 10 degrees apart, 20 degrees off the vertical.
fn five_views(
    surfaces: &[Surface],
    w: usize,
    h: usize,
    noise: f64,
    analytic_normals: bool,
) -> Vec<FusionView> {
    let k = intrinsics(200.0 * w as f64 / 160.0, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let cams = cap_cameras(k, Vector3::zeros(), 5.0, 20.0, &[70.0], 5);
    let opts = RenderOptions { depth_noise: noise, seed: 7, analytic_normals };
    cams.iter()
        .enumerate()
        .map(|(i, c)| render_view(&format!("{i:08}"), i as u64, c, w, h, surfaces, &opts))
        .collect()
}

fn assert_on_surfaces(cloud: &FusedCloud, surfaces: &[Surface], tol: f64) {
    let mut worst = 0.0f64;
    for p in &cloud.points {
        let d = distance_to_surfaces(surfaces, &Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        worst = worst.max(d);
    }
    assert!(worst <= tol, "a fused point lies {worst} from the surface (tolerance {tol})");
}

fn total_valid(cloud: &FusedCloud) -> usize {
    cloud.summary.views.iter().map(|v| v.valid_pixels).sum()
}

#[test]
fn gipuma_plane_points_on_surface() {
    let surfaces = [plane()];
    let views = five_views(&surfaces, 160, 120, 0.25 * INTERVAL, false);
    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    eprintln!("{}", cloud.summary);
    assert!(cloud.len() > 10_000, "too few points: {}", cloud.len());
    assert_on_surfaces(&cloud, &surfaces, 0.5 * INTERVAL);
    // The first reference view sees the plane everywhere; most of it must be kept.
    assert!(cloud.per_view_kept[0] > 0.7, "{:?}", cloud.per_view_kept);
    assert!(cloud.origins.iter().all(|o| o.num_consistent >= 2));
    assert_eq!(cloud.summary.num_points, cloud.len());
    assert_eq!(cloud.per_view_kept.len(), 5);
}

#[test]
fn gipuma_sphere_points_on_surface_with_normals() {
    let surfaces = [sphere()];
    let views = five_views(&surfaces, 160, 120, 0.25 * INTERVAL, false);
    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    eprintln!("{}", cloud.summary);
    assert!(cloud.len() > 3_000, "too few points: {}", cloud.len());
    assert_on_surfaces(&cloud, &surfaces, 0.5 * INTERVAL);

    // Noise-free: the normals estimated from depth point outwards along the radius.
    let views = five_views(&surfaces, 160, 120, 0.0, false);
    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    assert_on_surfaces(&cloud, &surfaces, 0.05 * INTERVAL);
    let mut bad = 0;
    for (p, n) in cloud.points.iter().zip(&cloud.normals) {
        let radial = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64).normalize();
        let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        if radial.dot(&n) < 5f64.to_radians().cos() {
            bad += 1;
        }
    }
    // Only silhouette pixels (one-sided neighbours on a grazing surface) may be off.
    assert!(bad * 50 < cloud.len(), "{bad} of {} normals more than 5 degrees off", cloud.len());
}

#[test]
fn gipuma_plane_and_sphere_with_normal_check() {
    let surfaces = [plane(), sphere()];
    let views = five_views(&surfaces, 160, 120, 0.0, true);
    let opts = GipumaOptions { normal_thresh_deg: Some(10.0), ..Default::default() };
    let cloud = fuse_gipuma(&views, None, &opts).unwrap();
    assert!(cloud.len() > 10_000);
    assert_on_surfaces(&cloud, &surfaces, 0.05 * INTERVAL);
}

#[test]
fn consistency_points_on_surface() {
    for surfaces in [vec![plane()], vec![sphere()], vec![plane(), sphere()]] {
        let views = five_views(&surfaces, 160, 120, 0.25 * INTERVAL, false);
        let cloud = fuse_consistency(&views, None, &ConsistencyOptions::default()).unwrap();
        eprintln!("{}", cloud.summary);
        assert!(cloud.len() as f64 > 0.3 * total_valid(&cloud) as f64, "{}", cloud.summary);
        assert_on_surfaces(&cloud, &surfaces, 0.5 * INTERVAL);
        assert!(cloud.origins.iter().all(|o| o.num_consistent >= 3));
    }
}

// ---------------------------------------------------------------------------------------------
// Three fronto-parallel cameras over the plane z = 5: centres (0, 0, 0), (0.5, 0, 0), (1, 0, 0),
// f = 100, so a pixel of view r is seen 10 px to the left per 0.5 of baseline to the right:
// view j pixel = x + 20 * (c_r - c_j) where c is the centre's x.

const W: usize = 64;
const H: usize = 8;

fn fronto_camera(cx_world: f64) -> Camera {
    let mut e = Matrix4::identity();
    e[(0, 3)] = -cx_world;
    Camera::new(Matrix3::new(100.0, 0.0, 31.5, 0.0, 100.0, 3.5, 0.0, 0.0, 1.0), e)
}

fn fronto_view(i: usize, depth: f32) -> FusionView {
    let mut normals = Array3::zeros((H, W, 3));
    normals.slice_mut(ndarray::s![.., .., 2]).fill(-1.0f32);
    FusionView {
        camera: fronto_camera(0.5 * i as f64),
        depth: Array2::from_elem((H, W), depth),
        confidence: Vec::new(),
        colors: Array3::from_elem((H, W, 3), 100u8),
        normals: Some(normals),
        name: format!("fronto{i}"),
    }
}

/// View 2's depth is off by the amount that makes its disparity error 0.15 px against view 0
/// (baseline 1) and 0.075 px against view 1 (baseline 0.5).
fn corrupted_triplet() -> Vec<FusionView> {
    let d2 = (100.0f64 / (20.0 - 0.15)) as f32;
    vec![fronto_view(0, 5.0), fronto_view(1, 5.0), fronto_view(2, d2)]
}

fn kept_per_view(cloud: &FusedCloud) -> Vec<usize> {
    cloud.summary.views.iter().map(|v| v.kept).collect()
}

#[test]
fn corrupted_view_rejected_as_thresholds_say() {
    let views = corrupted_triplet();

    // disp 0.1, num_consistent 2: view 0 cannot agree with view 2 (0.15 >= 0.1); view 1 agrees with
    // both (0.075 < 0.1) where both are in view, x in [10, 54); view 2 agrees only with view 1.
    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    assert_eq!(kept_per_view(&cloud), vec![0, 44 * H, 0]);
    assert!(cloud.origins.iter().all(|o| o.view == 1 && (10..54).contains(&o.x) && o.num_consistent == 2));

    // num_consistent 1: view 0 keeps x in [10, 64) (view 1 agrees) and marks view 1's [0, 54);
    // view 1 keeps the rest, [54, 64), agreeing with view 2 and marking view 2's [44, 54); view 2
    // keeps its unmarked pixels that view 1 sees, [0, 44).
    let opts = GipumaOptions { num_consistent: 1, ..Default::default() };
    let cloud = fuse_gipuma(&views, None, &opts).unwrap();
    assert_eq!(kept_per_view(&cloud), vec![54 * H, 10 * H, 44 * H]);
    assert_eq!(cloud.summary.views[1].skipped_used, 54 * H);
    assert_eq!(cloud.summary.views[2].skipped_used, 10 * H);
    assert!(cloud.origins.iter().all(|o| o.num_consistent == 1));

    // disp 0.2: view 2 now agrees with view 0, view 0 keeps x in [20, 64) with 2 agreeing views and
    // marks everything the later views could still keep.
    let opts = GipumaOptions { disp_thresh: 0.2, ..Default::default() };
    let cloud = fuse_gipuma(&views, None, &opts).unwrap();
    assert_eq!(kept_per_view(&cloud), vec![44 * H, 0, 0]);

    // Restricting view 0 to view 1 and view 2 to view 1 (pairs) with num_consistent 2: only view 1,
    // which checks both others, keeps points.
    let pairs = vec![vec![1], vec![0, 2], vec![1]];
    let cloud =
        fuse_gipuma(&views, Some(&pairs), &GipumaOptions { disp_thresh: 0.2, ..Default::default() }).unwrap();
    assert_eq!(kept_per_view(&cloud), vec![0, 44 * H, 0]);
}

#[test]
fn normal_threshold_rejects_tilted_normals() {
    let mut views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0), fronto_view(2, 5.0)];
    let tilt = 30f32.to_radians();
    let normals = views[2].normals.as_mut().unwrap();
    normals.slice_mut(ndarray::s![.., .., 0]).fill(tilt.sin());
    normals.slice_mut(ndarray::s![.., .., 2]).fill(-tilt.cos());

    let off = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    assert_eq!(kept_per_view(&off), vec![44 * H, 0, 0]);
    let loose =
        fuse_gipuma(&views, None, &GipumaOptions { normal_thresh_deg: Some(45.0), ..Default::default() })
            .unwrap();
    assert_eq!(kept_per_view(&loose), vec![44 * H, 0, 0]);
    // 10 degrees: view 2 never agrees, so nobody reaches 2 agreeing views.
    let strict =
        fuse_gipuma(&views, None, &GipumaOptions { normal_thresh_deg: Some(10.0), ..Default::default() })
            .unwrap();
    assert_eq!(kept_per_view(&strict), vec![0, 0, 0]);
    // With num_consistent 1, view 0 keeps all it shares with view 1 (marking view 1's [0, 54));
    // view 1's rest sees only view 2, which agrees with nobody.
    let opts = GipumaOptions { normal_thresh_deg: Some(10.0), num_consistent: 1, ..Default::default() };
    let one = fuse_gipuma(&views, None, &opts).unwrap();
    assert_eq!(kept_per_view(&one), vec![54 * H, 0, 0]);
}

#[test]
fn probability_filter_per_stage() {
    let mut views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0), fronto_view(2, 5.0)];
    let mut low = Array2::from_elem((H, W), 0.9f32);
    low.slice_mut(ndarray::s![.., ..32]).fill(0.3);
    views[1].confidence = vec![Array2::from_elem((H, W), 0.9f32), low];
    let opts = GipumaOptions { prob_thresholds: vec![0.5, 0.5], ..Default::default() };
    let cloud = fuse_gipuma(&views, None, &opts).unwrap();
    assert_eq!(cloud.summary.views[1].valid_pixels, 32 * H);
    assert_eq!(cloud.summary.views[0].valid_pixels, W * H, "a view without confidence maps is not filtered");
    // A single threshold applies to every stage; threshold 0.2 keeps everything.
    let cloud =
        fuse_gipuma(&views, None, &GipumaOptions { prob_thresholds: vec![0.2], ..Default::default() })
            .unwrap();
    assert_eq!(cloud.summary.views[1].valid_pixels, W * H);
    // Three thresholds for two maps is an error naming the view.
    let err = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap_err().to_string();
    assert!(err.contains("fronto1") && err.contains("3 probability thresholds"), "{err}");
}

/// The 3-view case worked by hand.
///
/// Views 6 x 1 pixels, f = 10, cx = 2.5, centres x = 0, 1, 2, plane at depth 10: pixel x of view r
/// lands on pixel x + r - j of view j, at the same depth, and `f*b/d` is 1 per unit of baseline.
/// Depths (0 = none):
///
/// ```text
///            x:  0    1    2      3   4   5
///   view 0      10   10   10     10  10  10
///   view 1      10    0   10.01  10  10  10
///   view 2      10   10   12     10  10  10
/// ```
///
/// View 2's pixel 2 is off by a disparity of |2 - 20/12| = 0.33 against view 0 and |1 - 10/12| = 0.17
/// against view 1; view 1's pixel 2 is off by |1 - 1/1.001| = 0.001 (agrees).
///
/// num_consistent 1, reference view 0 (checks view 1 at x-1 and view 2 at x-2):
/// x=0: nothing in view (0, rejected); x=1: view 1 px 0 (1, kept); x=2: view 1 px 1 has no depth,
/// view 2 px 0 (1, kept); x=3: view 1 px 2 and view 2 px 1 (2, kept); x=4: view 1 px 3, view 2 px 2
/// is off (1, kept); x=5: view 1 px 4, view 2 px 3 (2, kept). Marked: view 1 {0, 2, 3, 4},
/// view 2 {0, 1, 3}.
/// Reference view 1 (view 0 at x+1, view 2 at x-1): x=0, 2, 3, 4 used, x=1 no depth; x=5: view 0
/// outside, view 2 px 4 (1, kept), marks view 2 px 4.
/// Reference view 2 (view 0 at x+2, view 1 at x+1): x=0, 1, 3, 4 used; x=2 (depth 12) lands on
/// view 0 px 4 and view 1 px 3 and is off for both (0); x=5: both outside (0). 6 points.
///
/// num_consistent 2: only view 0's x=3 and x=5 are kept (marking view 1 {2, 4}, view 2 {1, 3});
/// view 1: x=0 (view 0 only), x=3 (view 2 px 2 off), x=5 (view 2 only) fail; view 2: x=0 (view 1
/// px 1 has no depth), x=2 (off), x=4 (view 1 only), x=5 fail. 2 points.
#[test]
fn num_consistent_three_views_by_hand() {
    let cam = |c: f64| {
        let mut e = Matrix4::identity();
        e[(0, 3)] = -c;
        Camera::new(Matrix3::new(10.0, 0.0, 2.5, 0.0, 10.0, 0.0, 0.0, 0.0, 1.0), e)
    };
    let depths = [
        [10.0f32, 10.0, 10.0, 10.0, 10.0, 10.0],
        [10.0, 0.0, 10.01, 10.0, 10.0, 10.0],
        [10.0, 10.0, 12.0, 10.0, 10.0, 10.0],
    ];
    let views: Vec<FusionView> = (0..3)
        .map(|j| FusionView {
            camera: cam(j as f64),
            depth: Array2::from_shape_vec((1, 6), depths[j].to_vec()).unwrap(),
            confidence: Vec::new(),
            colors: Array3::from_shape_fn((1, 6, 3), |(_, x, c)| {
                [10 * j as u8 + x as u8, 100 + x as u8, 200][c]
            }),
            normals: None,
            name: format!("hand{j}"),
        })
        .collect();

    let opts = GipumaOptions { num_consistent: 1, ..Default::default() };
    let cloud = fuse_gipuma(&views, None, &opts).unwrap();
    let got: Vec<(u32, u32, u32)> = cloud.origins.iter().map(|o| (o.view, o.x, o.num_consistent)).collect();
    assert_eq!(got, vec![(0, 1, 1), (0, 2, 1), (0, 3, 2), (0, 4, 1), (0, 5, 2), (1, 5, 1)]);
    let xs: Vec<f32> = cloud.points.iter().map(|p| p[0]).collect();
    let expect_x = [-1.5f32, -0.5, (0.5 + (1.0 - 0.5 * 1.001) + 0.5) / 3.0, 1.5, 2.5, 3.5];
    for (a, b) in xs.iter().zip(expect_x) {
        assert!((a - b).abs() < 1e-5, "{xs:?} vs {expect_x:?}");
    }
    assert!((cloud.points[2][2] - (10.0 + 10.01 + 10.0) / 3.0).abs() < 1e-5);
    assert!(cloud
        .points
        .iter()
        .enumerate()
        .all(|(i, p)| p[1] == 0.0 && (i == 2 || (p[2] - 10.0).abs() < 1e-5)));
    // Colours: the rounded means of the agreeing pixels.
    assert_eq!(cloud.colors[0], [6, 101, 200]); // (1 + 10) / 2, (101 + 100) / 2 rounded up
    assert_eq!(cloud.colors[1], [11, 101, 200]); // (2 + 20) / 2, (102 + 100) / 2
    assert_eq!(cloud.colors[2], [12, 102, 200]); // (3 + 12 + 21) / 3, (103 + 102 + 101) / 3
    let s = &cloud.summary.views;
    assert_eq!((s[1].valid_pixels, s[1].skipped_used, s[1].kept), (5, 4, 1));
    assert_eq!((s[2].valid_pixels, s[2].skipped_used, s[2].kept), (6, 4, 0));

    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    let got: Vec<(u32, u32, u32)> = cloud.origins.iter().map(|o| (o.view, o.x, o.num_consistent)).collect();
    assert_eq!(got, vec![(0, 3, 2), (0, 5, 2)]);
    assert_eq!(cloud.summary.views[1].skipped_used, 2);
    assert_eq!(cloud.summary.views[2].skipped_used, 2);
}

#[test]
fn consistency_rejects_corrupted_view() {
    // View 2 is 2 % too far: outside rel_depth 1 %.
    let views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0), fronto_view(2, 5.1)];
    let opts = ConsistencyOptions { min_views: 2, ..Default::default() };
    let cloud = fuse_consistency(&views, None, &opts).unwrap();
    assert_eq!(kept_per_view(&cloud), vec![0, 0, 0]);
    let opts = ConsistencyOptions { min_views: 2, rel_depth: 0.05, reproj_px: 2.0, ..Default::default() };
    let cloud = fuse_consistency(&views, None, &opts).unwrap();
    // View 1 sees view 0 at x+10 and view 2 at about x-10: both in view for x in [10, 54).
    assert_eq!(cloud.summary.views[1].kept, 44 * H);
    let opts = ConsistencyOptions { min_views: 1, ..Default::default() };
    let cloud = fuse_consistency(&views, None, &opts).unwrap();
    // No marking: view 0 and view 1 each keep what they share with each other.
    assert_eq!(kept_per_view(&cloud), vec![54 * H, 54 * H, 0]);
}

fn run_in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
}

#[test]
fn identical_ply_bytes_with_one_and_two_threads() {
    let surfaces = [plane(), sphere()];
    let views = five_views(&surfaces, 200, 150, 0.25 * INTERVAL, false);
    let dir = tempfile::tempdir().unwrap();
    for method in [
        FusionMethod::Gipuma(GipumaOptions::default()),
        FusionMethod::Gipuma(GipumaOptions {
            normal_thresh_deg: Some(30.0),
            num_consistent: 1,
            ..Default::default()
        }),
        FusionMethod::Consistency(ConsistencyOptions::default()),
    ] {
        let mut bytes = Vec::new();
        for threads in [1, 2] {
            let cloud = run_in_pool(threads, || fuse(&views, None, &method).unwrap());
            assert!(cloud.len() > 1000);
            let path = dir.path().join(format!("{}-{threads}.ply", method.name()));
            write_ply(&path, &cloud, PlyFormat::BinaryLittleEndian).unwrap();
            bytes.push(std::fs::read(&path).unwrap());
        }
        assert_eq!(bytes[0], bytes[1], "{} output depends on the thread count", method.name());
    }
}

#[test]
fn ply_round_trip_binary_and_ascii() {
    let views = five_views(&[sphere()], 80, 60, 0.25 * INTERVAL, false);
    let cloud = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    assert!(!cloud.is_empty());
    let dir = tempfile::tempdir().unwrap();
    for (format, name) in [(PlyFormat::BinaryLittleEndian, "b.ply"), (PlyFormat::Ascii, "a.ply")] {
        let path = dir.path().join(name);
        write_ply(&path, &cloud, format).unwrap();
        // Overwriting is atomic too.
        write_ply(&path, &cloud, format).unwrap();
        let back = read_ply(&path).unwrap();
        assert_eq!(back.points, cloud.points);
        assert_eq!(back.normals.as_ref(), Some(&cloud.normals));
        assert_eq!(back.colors.as_ref(), Some(&cloud.colors));
        let bytes = std::fs::read(&path).unwrap();
        let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let header = String::from_utf8_lossy(&bytes[..header_end]);
        assert!(header.contains(&format!("element vertex {}", cloud.len())));
        assert!(header.contains("property float nx") && header.contains("property uchar blue"));
        if format == PlyFormat::BinaryLittleEndian {
            assert!(header.contains("format binary_little_endian 1.0"));
            assert_eq!(bytes.len() - header_end, 27 * cloud.len());
            assert_eq!(&bytes[header_end..header_end + 4], &cloud.points[0][0].to_le_bytes());
        } else {
            assert!(header.contains("format ascii 1.0"));
        }
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers.len(), 2, "temporary files left: {leftovers:?}");
    // A folder that does not exist is an error naming the path.
    let bad = dir.path().join("missing").join("x.ply");
    let err = write_ply(&bad, &cloud, PlyFormat::Ascii).unwrap_err().to_string();
    assert!(err.contains("missing"), "{err}");
}

#[test]
fn invalid_inputs_are_errors() {
    assert!(fuse_gipuma(&[], None, &GipumaOptions::default()).is_err());
    let mut views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0)];
    views[1].colors = Array3::zeros((H, W - 1, 3));
    let err = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap_err().to_string();
    assert!(err.contains("fronto1") && err.contains("colours"), "{err}");
    let mut views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0)];
    views[0].camera.k = Matrix3::zeros();
    assert!(fuse_consistency(&views, None, &ConsistencyOptions::default()).is_err());
    let views = vec![fronto_view(0, 5.0), fronto_view(1, 5.0)];
    let err =
        fuse_gipuma(&views, None, &GipumaOptions { disp_thresh: 0.0, ..Default::default() }).unwrap_err();
    assert!(err.to_string().contains("--disp-thresh"));
    assert!(fuse_gipuma(&views, Some(&[vec![1]]), &GipumaOptions::default()).is_err());
}

#[test]
fn colmap_workspace_layout() {
    let views = five_views(&[sphere()], 80, 60, 0.0, false);
    let dir = tempfile::tempdir().unwrap();
    let ws = write_colmap_workspace(dir.path(), &views, &ColmapWorkspaceOptions::default()).unwrap();
    assert_eq!(ws.image_names[0], "00000000.png");
    assert!(ws.num_sparse_points > 100);
    let root = dir.path();
    for f in [
        "sparse/cameras.bin",
        "sparse/images.bin",
        "sparse/points3D.bin",
        "stereo/fusion.cfg",
        "stereo/patch-match.cfg",
    ] {
        assert!(root.join(f).is_file(), "{f} missing");
    }
    let fusion_cfg = std::fs::read_to_string(root.join("stereo/fusion.cfg")).unwrap();
    assert_eq!(fusion_cfg.lines().collect::<Vec<_>>(), ws.image_names);
    let pm = std::fs::read_to_string(root.join("stereo/patch-match.cfg")).unwrap();
    let pm: Vec<&str> = pm.lines().collect();
    assert_eq!(pm[0], "00000000.png");
    assert_eq!(pm[1], "00000001.png, 00000002.png, 00000003.png, 00000004.png");

    for (i, v) in views.iter().enumerate() {
        let name = &ws.image_names[i];
        assert!(root.join("images").join(name).is_file());
        let d = read_colmap_array(root.join(format!("stereo/depth_maps/{name}.geometric.bin"))).unwrap();
        assert_eq!((d.width, d.height, d.channels), (80, 60, 1));
        let n = read_colmap_array(root.join(format!("stereo/normal_maps/{name}.geometric.bin"))).unwrap();
        assert_eq!((n.width, n.height, n.channels), (80, 60, 3));
        let r = v.camera.rotation();
        for (y, x) in [(30, 40), (20, 35), (38, 44)] {
            assert_eq!(d.get(y, x, 0), v.depth[[y, x]]);
            // Camera-frame normal of a sphere seen from outside faces the camera: negative z.
            let nc = Vector3::new(n.get(y, x, 0) as f64, n.get(y, x, 1) as f64, n.get(y, x, 2) as f64);
            assert!((nc.norm() - 1.0).abs() < 1e-4 && nc.z < 0.0, "{nc:?}");
            let p = v.camera.back_project(x as f64, y as f64, v.depth[[y, x]] as f64);
            let radial_cam = r * p.normalize();
            assert!(radial_cam.dot(&nc) > 0.99, "{radial_cam:?} vs {nc:?}");
        }
    }

    // cameras.bin: count, then id 1, PINHOLE (1), width, height, fx fy cx cy.
    let cams = std::fs::read(root.join("sparse/cameras.bin")).unwrap();
    assert_eq!(u64::from_le_bytes(cams[0..8].try_into().unwrap()), 5);
    assert_eq!(u32::from_le_bytes(cams[8..12].try_into().unwrap()), 1);
    assert_eq!(i32::from_le_bytes(cams[12..16].try_into().unwrap()), 1);
    assert_eq!(u64::from_le_bytes(cams[16..24].try_into().unwrap()), 80);
    assert_eq!(u64::from_le_bytes(cams[24..32].try_into().unwrap()), 60);
    assert_eq!(f64::from_le_bytes(cams[32..40].try_into().unwrap()), views[0].camera.k[(0, 0)]);
    assert_eq!(cams.len(), 8 + 5 * (4 + 4 + 8 + 8 + 32));
}

/// The same depth map given twice would agree with itself and double its points: refused,
/// naming the view, by both methods.
#[test]
fn the_same_view_twice_is_refused() {
    let mut views = five_views(&[plane()], 64, 48, 0.0, false);
    views.truncate(3);
    let once = fuse(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    assert!(!once.points.is_empty());
    let mut twice = views.clone();
    twice.push(views[1].clone());
    for method in [
        FusionMethod::Gipuma(GipumaOptions::default()),
        FusionMethod::Consistency(ConsistencyOptions::default()),
    ] {
        let e = fuse(&twice, None, &method).unwrap_err().to_string();
        assert!(e.contains(&views[1].name) && e.contains("twice"), "{e}");
    }
}
