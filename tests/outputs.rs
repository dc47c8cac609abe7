//! Outputs for the next tool: fusion tracks, COLMAP's `fused.ply.vis`, workspace image names and
//! the sparse model (`--sparse-out`), checked on the synthetic DTU-like cap (exact geometry).

use std::fs;
use std::path::Path;

use cdsmvs::fusion::streaming::fuse_gipuma_streaming_with_tracks;
use cdsmvs::fusion::synthetic::dtu_like_cap;
use cdsmvs::fusion::{
    fuse, fuse_with_tracks, ConsistencyOptions, FusedCloud, FusionMethod, FusionView, GipumaOptions,
    TrackElement,
};
use cdsmvs::io::colmap_sparse::{write_sparse_model, SparseImage, SparseModelOptions};
use cdsmvs::io::colmap_workspace::{
    read_visibility, write_colmap_workspace, write_fused_with_visibility, ColmapWorkspaceOptions,
};
use cdsmvs::io::ply::{read_ply, write_ply, PlyFormat};
use cdsmvs::Camera;
use nalgebra::Vector3;

/// Nine views of the cap (a 3 x 3 block of neighbours), 160 x 120.
fn views() -> Vec<FusionView> {
    let all = dtu_like_cap(160, 120);
    [8usize, 9, 10, 15, 16, 17, 22, 23, 24].iter().map(|&i| all[i].clone()).collect()
}

fn methods() -> Vec<FusionMethod> {
    vec![
        FusionMethod::Gipuma(GipumaOptions::default()),
        FusionMethod::Gipuma(GipumaOptions { normal_thresh_deg: Some(30.0), ..Default::default() }),
        FusionMethod::Consistency(ConsistencyOptions::default()),
    ]
}

fn depth_in(camera: &Camera, p: &Vector3<f64>) -> f64 {
    (camera.rotation() * p + camera.translation()).z
}

/// Every track: reference pixel first, the point's count of agreeing views plus one long, distinct
/// views; returns the largest relative difference between a track pixel's depth and the point's
/// depth in that view.
fn check_tracks(views: &[FusionView], cloud: &FusedCloud) -> f64 {
    let mut worst = 0.0f64;
    let tracks = cloud.tracks.as_ref().expect("tracks recorded");
    assert_eq!(tracks.len(), cloud.len());
    for i in 0..cloud.len() {
        let t = tracks.get(i);
        let o = cloud.origins[i];
        assert_eq!(t[0], TrackElement { view: o.view, x: o.x, y: o.y }, "point {i}");
        assert_eq!(t.len(), o.num_consistent as usize + 1, "point {i}");
        let mut seen: Vec<u32> = t.iter().map(|e| e.view).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), t.len(), "point {i}: a view twice in its track");
        let p = cloud.points[i];
        let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        for e in t {
            let v = &views[e.view as usize];
            let d = v.depth[[e.y as usize, e.x as usize]] as f64;
            let dp = depth_in(&v.camera, &p);
            worst = worst.max((d - dp).abs() / dp);
        }
    }
    worst
}

#[test]
fn tracks_leave_the_cloud_unchanged_and_name_the_confirming_pixels() {
    let views = views();
    for method in methods() {
        let plain = fuse(&views, None, &method).unwrap();
        let tracked = fuse_with_tracks(&views, None, &method).unwrap();
        assert!(plain.len() > 5000, "{}: {} points", method.name(), plain.len());
        assert!(plain.tracks.is_none());
        assert_eq!(tracked.points, plain.points, "{}", method.name());
        assert_eq!(tracked.normals, plain.normals);
        assert_eq!(tracked.colors, plain.colors);
        assert_eq!(tracked.origins, plain.origins);
        // Gipuma: within a 0.1 px disparity of each other (well under 1 %); consistency: each pixel
        // within `rel_depth` (1 %) of the reference, so within 2 % of the mean.
        let bound = if method.name() == "gipuma" { 0.01 } else { 0.02 };
        let worst = check_tracks(&views, &tracked);
        assert!(worst < bound, "{}: a track pixel's depth is {worst} off its point's", method.name());
        // The PLY of a tracked cloud is byte for byte that of the plain one.
        let dir = tempfile::tempdir().unwrap();
        write_ply(dir.path().join("a.ply"), &plain, PlyFormat::BinaryLittleEndian).unwrap();
        write_ply(dir.path().join("b.ply"), &tracked, PlyFormat::BinaryLittleEndian).unwrap();
        assert_eq!(fs::read(dir.path().join("a.ply")).unwrap(), fs::read(dir.path().join("b.ply")).unwrap());
    }
}

#[test]
fn streaming_tracks_equal_in_memory_tracks() {
    let views = views();
    let n = views.len();
    let pairs: Vec<Vec<usize>> = (0..n).map(|r| (0..n).filter(|&j| j != r).collect()).collect();
    let opts = GipumaOptions::default();
    let want = fuse_with_tracks(&views, Some(&pairs), &FusionMethod::Gipuma(opts.clone())).unwrap();
    for budget in [0usize, 1 << 30] {
        let (mut points, mut lens, mut elems) = (Vec::new(), Vec::new(), Vec::new());
        fuse_gipuma_streaming_with_tracks(&views, &pairs, &opts, budget, |o| {
            points.extend_from_slice(o.points);
            lens.extend_from_slice(o.track_lens);
            elems.extend_from_slice(o.track_elements);
            Ok(())
        })
        .unwrap();
        let t = want.tracks.as_ref().unwrap();
        assert_eq!(points, want.points);
        assert_eq!(elems, t.elements, "budget {budget}");
        let want_lens: Vec<u32> = (0..t.len()).map(|i| t.get(i).len() as u32).collect();
        assert_eq!(lens, want_lens);
    }
}

#[test]
fn fused_ply_vis_is_colmaps_layout() {
    let views = views();
    let cloud = fuse_with_tracks(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (ply, vis) =
        write_fused_with_visibility(dir.path(), &cloud, views.len(), PlyFormat::BinaryLittleEndian).unwrap();
    assert_eq!(ply, dir.path().join("fused.ply"));
    assert_eq!(read_ply(&ply).unwrap().points, cloud.points);
    let bytes = fs::read(&vis).unwrap();
    // uint64 count, then per point uint32 n and n uint32 image indices.
    assert_eq!(u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize, cloud.len());
    let t = cloud.tracks.as_ref().unwrap();
    let want_len: usize = 8 + (0..t.len()).map(|i| 4 + 4 * t.get(i).len()).sum::<usize>();
    assert_eq!(bytes.len(), want_len);
    let first = t.get(0);
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, first.len());
    assert_eq!(u32::from_le_bytes(bytes[12..16].try_into().unwrap()), first[0].view);
    let read = read_visibility(&vis).unwrap();
    assert_eq!(read.len(), cloud.len());
    for (i, v) in read.iter().enumerate() {
        assert_eq!(*v, t.get(i).iter().map(|e| e.view).collect::<Vec<_>>());
    }
    // Without tracks, or with a view the workspace lacks: named errors, nothing written.
    let other = tempfile::tempdir().unwrap();
    let plain = fuse(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    let e = write_fused_with_visibility(other.path(), &plain, views.len(), PlyFormat::BinaryLittleEndian)
        .unwrap_err();
    assert!(e.to_string().contains("fuse_with_tracks"), "{e}");
    let e = write_fused_with_visibility(other.path(), &cloud, 3, PlyFormat::BinaryLittleEndian).unwrap_err();
    assert!(e.to_string().contains("3-image workspace"), "{e}");
    assert_eq!(fs::read_dir(other.path()).unwrap().count(), 0);
}

#[test]
fn workspace_keeps_the_images_own_names() {
    let views = views();
    let names: Vec<String> = (0..views.len()).map(|i| format!("{i:08}.jpg")).collect();
    let dir = tempfile::tempdir().unwrap();
    let opts = ColmapWorkspaceOptions {
        image_names: Some(names.clone()),
        sparse_points_per_view: 50,
        ..Default::default()
    };
    let ws = write_colmap_workspace(dir.path(), &views, &opts).unwrap();
    assert_eq!(ws.image_names, names);
    for n in &names {
        let img = fs::read(dir.path().join("images").join(n)).unwrap();
        assert_eq!(&img[..2], &[0xFF, 0xD8], "{n} is a JPEG");
        assert!(dir.path().join(format!("stereo/depth_maps/{n}.geometric.bin")).is_file());
        assert!(dir.path().join(format!("stereo/normal_maps/{n}.geometric.bin")).is_file());
    }
    let images_bin = fs::read(dir.path().join("sparse/images.bin")).unwrap();
    assert!(images_bin.windows(13).any(|w| w == b"00000004.jpg\0"));
    let cfg = fs::read_to_string(dir.path().join("stereo/fusion.cfg")).unwrap();
    assert_eq!(cfg.lines().collect::<Vec<_>>(), names.iter().map(String::as_str).collect::<Vec<_>>());
    // PNG for other names; bad names are named errors.
    let png_names: Vec<String> = (0..views.len()).map(|i| format!("sub/v{i}.png")).collect();
    let dir2 = tempfile::tempdir().unwrap();
    let opts2 = ColmapWorkspaceOptions { image_names: Some(png_names), ..opts.clone() };
    write_colmap_workspace(dir2.path(), &views, &opts2).unwrap();
    assert_eq!(&fs::read(dir2.path().join("images/sub/v0.png")).unwrap()[..4], b"\x89PNG");
    for bad in [
        vec!["a.jpg".to_string(); views.len()],
        names[..3].to_vec(),
        std::iter::once("../x.jpg".to_string()).chain(names[1..].iter().cloned()).collect(),
    ] {
        let d = tempfile::tempdir().unwrap();
        let o = ColmapWorkspaceOptions { image_names: Some(bad.clone()), ..opts.clone() };
        assert!(write_colmap_workspace(d.path(), &views, &o).is_err(), "{bad:?}");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 0, "{bad:?}: nothing written");
    }
}

// ---- A reader of COLMAP's binary sparse model, for the checks below ----

struct Reader<'a>(&'a [u8], usize);
impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let b = self.0[self.1..self.1 + N].try_into().unwrap();
        self.1 += N;
        b
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
}

struct Img {
    name: String,
    points2d: Vec<(f64, f64, u64)>,
}

fn read_images(path: &Path) -> Vec<Img> {
    let bytes = fs::read(path).unwrap();
    let mut r = Reader(&bytes, 0);
    let n = r.u64();
    let mut out = Vec::new();
    for _ in 0..n {
        let _id = r.u32();
        for _ in 0..7 {
            r.f64();
        }
        let _cam = r.u32();
        let end = bytes[r.1..].iter().position(|&b| b == 0).unwrap();
        let name = String::from_utf8(bytes[r.1..r.1 + end].to_vec()).unwrap();
        r.1 += end + 1;
        let m = r.u64();
        let points2d = (0..m).map(|_| (r.f64(), r.f64(), r.u64())).collect();
        out.push(Img { name, points2d });
    }
    assert_eq!(r.1, bytes.len());
    out
}

/// Per point: id, xyz, track of (image id, point2D index).
#[allow(clippy::type_complexity)]
fn read_points(path: &Path) -> Vec<(u64, [f64; 3], Vec<(u32, u32)>)> {
    let bytes = fs::read(path).unwrap();
    let mut r = Reader(&bytes, 0);
    let n = r.u64();
    let mut out = Vec::new();
    for _ in 0..n {
        let id = r.u64();
        let xyz = [r.f64(), r.f64(), r.f64()];
        let _rgb: [u8; 3] = r.take();
        let _err = r.f64();
        let len = r.u64();
        out.push((id, xyz, (0..len).map(|_| (r.u32(), r.u32())).collect()));
    }
    assert_eq!(r.1, bytes.len());
    out
}

/// The images at twice the depth maps' resolution (the cameras scaled by 2).
fn sparse_images(views: &[FusionView]) -> Vec<SparseImage> {
    views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let mut camera = v.camera.clone();
            for c in 0..3 {
                camera.k[(0, c)] *= 2.0;
                camera.k[(1, c)] *= 2.0;
            }
            SparseImage {
                name: format!("{i:08}.jpg"),
                camera,
                width: 320,
                height: 240,
                track_camera: v.camera.clone(),
                lens: None,
            }
        })
        .collect()
}

#[test]
fn sparse_model_tracks_point_at_the_confirming_pixels() {
    let views = views();
    let cloud = fuse_with_tracks(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    let images = sparse_images(&views);
    let dir = tempfile::tempdir().unwrap();
    let model = write_sparse_model(dir.path(), &images, &cloud, &SparseModelOptions::default()).unwrap();
    assert_eq!(model.num_points, cloud.len());
    let imgs = read_images(&dir.path().join("images.bin"));
    let pts = read_points(&dir.path().join("points3D.bin"));
    assert_eq!(pts.len(), cloud.len());
    assert_eq!(
        imgs.iter().map(|i| i.name.clone()).collect::<Vec<_>>(),
        images.iter().map(|i| i.name.clone()).collect::<Vec<_>>()
    );
    let obs: usize = imgs.iter().map(|i| i.points2d.len()).sum();
    assert_eq!(obs, model.num_observations);
    assert_eq!(obs, cloud.tracks.as_ref().unwrap().elements.len());
    for (n, (id, xyz, track)) in pts.iter().enumerate() {
        assert_eq!(*id, n as u64 + 1);
        let p = Vector3::new(xyz[0], xyz[1], xyz[2]);
        for &(image_id, idx) in track {
            let j = image_id as usize - 1;
            let (x, y, pid) = imgs[j].points2d[idx as usize];
            assert_eq!(pid, *id, "points2D back-reference");
            // The pixel at full resolution maps to the half-resolution depth pixel that confirmed it.
            let (dx, dy) = ((x / 2.0).round() as usize, (y / 2.0).round() as usize);
            let d = views[j].depth[[dy, dx]] as f64;
            let dp = depth_in(&views[j].camera, &p);
            assert!((d - dp).abs() / dp < 0.01, "point {id} image {j}: {d} vs {dp}");
            // And the point projects there (within the fusion's averaging).
            let c = images[j].camera.rotation() * p + images[j].camera.translation();
            let u = images[j].camera.k * c;
            assert!((u.x / u.z - x).abs() < 3.0 && (u.y / u.z - y).abs() < 3.0, "point {id} image {j}");
        }
    }
    let ply = read_ply(dir.path().join("points3D.ply")).unwrap();
    assert_eq!(ply.points, cloud.points);
    assert_eq!(ply.normals.unwrap(), cloud.normals);
    assert_eq!(ply.colors.unwrap(), cloud.colors);

    // A budget keeps exactly that many points, the same ones every time.
    let b1 = tempfile::tempdir().unwrap();
    let b2 = tempfile::tempdir().unwrap();
    let opts = SparseModelOptions { max_points: Some(1000) };
    assert_eq!(write_sparse_model(b1.path(), &images, &cloud, &opts).unwrap().num_points, 1000);
    write_sparse_model(b2.path(), &images, &cloud, &opts).unwrap();
    for f in ["cameras.bin", "images.bin", "points3D.bin", "points3D.ply"] {
        assert_eq!(fs::read(b1.path().join(f)).unwrap(), fs::read(b2.path().join(f)).unwrap(), "{f}");
    }
    assert_eq!(read_points(&b1.path().join("points3D.bin")).len(), 1000);
}

#[test]
fn sparse_model_bad_inputs_are_named_errors() {
    let views = views();
    let cloud = fuse_with_tracks(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    let plain = fuse(&views, None, &FusionMethod::Gipuma(GipumaOptions::default())).unwrap();
    let images = sparse_images(&views);
    let opts = SparseModelOptions::default();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sparse");
    let check = |r: cdsmvs::Result<_>, want: &str| {
        let e = r.err().unwrap_or_else(|| panic!("expected an error about {want}"));
        assert!(e.to_string().contains(want), "{e}");
        assert!(!out.exists(), "nothing written on error ({want})");
    };
    check(write_sparse_model(&out, &images, &plain, &opts), "fuse_with_tracks");
    check(
        write_sparse_model(&out, &images, &cloud, &SparseModelOptions { max_points: Some(0) }),
        "--sparse-max-points",
    );
    check(write_sparse_model(&out, &images[..4], &cloud, &opts), "there are 4 images");
    let mut dup = images.clone();
    dup[1].name = dup[0].name.clone();
    check(write_sparse_model(&out, &dup, &cloud, &opts), "unique");
    let mut moved = images.clone();
    moved[2].track_camera.extrinsic[(0, 3)] += 1.0;
    check(write_sparse_model(&out, &moved, &cloud, &opts), "another pose");
    let mut skew = images.clone();
    skew[0].camera.k[(0, 1)] = 5.0;
    check(write_sparse_model(&out, &skew, &cloud, &opts), "PINHOLE");
    check(write_sparse_model(&out, &[], &cloud, &opts), "no images");
}
