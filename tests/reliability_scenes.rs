//! Issue 34, items 3, 4 and 9: scenes that are refused when they open (degenerate cameras, one
//! image registered twice), view names made unique, the sparse model of a distorted camera, and
//! the images users have (TIFF: 8 and 16 bit, uncompressed, LZW and Deflate, striped and tiled;
//! images in subfolders).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use cdsmvs::scene::colmap::{
    CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint3D, Point2D, TrackElement,
};
use cdsmvs::scene::{unique_view_names, Scene, SceneOptions};
use nalgebra::{Rotation3, UnitQuaternion};

/// The binary built with these tests; `CDSMVS_RUN` runs them against another build (an older
/// one, to see which cases it fails).
fn bin() -> Command {
    Command::new(std::env::var_os("CDSMVS_RUN").unwrap_or_else(|| env!("CARGO_BIN_EXE_cdsmvs-run").into()))
}

fn example() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

const QUICK: [&str; 6] = ["--size", "320x256", "--views", "3", "--threads", "1"];

/// The example's first three views as a COLMAP project (`root/images/NAME`, `root/sparse/0`),
/// image `i` saved as `names[i]` (its extension picks the format), PINHOLE cameras from the cam
/// files and sparse points along view 0's rays over its depth range, tracked by every view that
/// sees them.
fn colmap_project(root: &Path, names: &[&str]) -> ColmapModel {
    let scene = Scene::open_mvsnet(example()).unwrap();
    let mut m = ColmapModel::default();
    for (i, name) in names.iter().enumerate() {
        let v = &scene.views[i];
        let img = image::open(&v.image_path).unwrap();
        let path = root.join("images").join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        // A name without an image extension (`x_0.png_2`) holds a PNG: images are read by content.
        img.save_with_format(&path, image::ImageFormat::from_path(&path).unwrap_or(image::ImageFormat::Png))
            .unwrap();
        let k = v.camera.k;
        let id = i as u32 + 1;
        m.cameras.insert(
            id,
            ColmapCamera {
                id,
                model: CameraModel::Pinhole,
                width: v.width.into(),
                height: v.height.into(),
                params: vec![k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]],
            },
        );
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(v.camera.rotation()));
        let t = v.camera.translation();
        m.images.insert(
            id,
            ColmapImage {
                id,
                qvec: [q.w, q.i, q.j, q.k],
                tvec: [t.x, t.y, t.z],
                camera_id: id,
                name: name.to_string(),
                points2d: Vec::new(),
            },
        );
    }
    let v0 = &scene.views[0];
    let d = v0.depth.unwrap();
    let far = d.max.unwrap_or(d.min + 192.0 * d.interval);
    let mut pid = 1u64;
    for gy in 1..8 {
        for gx in 1..8 {
            for s in 0..5 {
                let depth = d.min + (far - d.min) * f64::from(s) / 4.0;
                let (x, y) =
                    (f64::from(v0.width) * f64::from(gx) / 8.0, f64::from(v0.height) * f64::from(gy) / 8.0);
                let p = v0.camera.back_project(x, y, depth);
                let mut track = Vec::new();
                for (i, v) in scene.views.iter().take(names.len()).enumerate() {
                    let (u, w, z) = v.camera.project(&p);
                    if z > 0.0
                        && (0.0..f64::from(v.width)).contains(&u)
                        && (0.0..f64::from(v.height)).contains(&w)
                    {
                        let im = m.images.get_mut(&(i as u32 + 1)).unwrap();
                        track.push(TrackElement { image_id: im.id, point2d_idx: im.points2d.len() as u32 });
                        im.points2d.push(Point2D { xy: [u, w], point3d_id: Some(pid) });
                    }
                }
                m.points.insert(
                    pid,
                    ColmapPoint3D { id: pid, xyz: [p.x, p.y, p.z], rgb: [128; 3], error: 0.5, track },
                );
                pid += 1;
            }
        }
    }
    m.write_binary(&root.join("sparse/0")).unwrap();
    m
}

fn fails(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.code().is_some_and(|c| c != 0), "expected a failure:\n{err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

#[test]
fn degenerate_cameras_are_refused_when_the_scene_opens_by_every_command() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    let model = colmap_project(&root, &["a.png", "b.png", "c.png"]);
    Scene::open(&root, &SceneOptions::default()).unwrap();
    type Change<'a> = &'a dyn Fn(&mut ColmapModel);
    let cases: [(&str, Change, &str); 4] = [
        ("focal 1e300", &|m| m.cameras.get_mut(&2).unwrap().params[0] = 1e300, "focal length fx"),
        ("tiny focal", &|m| m.cameras.get_mut(&2).unwrap().params[1] = 1e-9, "focal length fy"),
        ("far camera", &|m| m.images.get_mut(&2).unwrap().tvec[0] = 1e300, "from the origin"),
        ("principal point", &|m| m.cameras.get_mut(&2).unwrap().params[2] = 1e12, "principal point"),
    ];
    for (what, change, says) in cases {
        let mut m = model.clone();
        change(&mut m);
        m.write_binary(&root.join("sparse/0")).unwrap();
        let e = Scene::open(&root, &SceneOptions::default()).unwrap_err().to_string();
        assert!(e.contains(says) && e.contains("b.png"), "{what}: {e}");
        let out = tmp.path().join("o.ply");
        let work = tmp.path().join("w");
        for cmd in [
            bin().arg(&root).args(QUICK).arg("--out").arg(&out),
            bin().arg("estimate").arg(&root).args(QUICK).arg("--work").arg(&work),
        ] {
            let err = fails(cmd);
            assert!(err.contains(says), "{what}: {err}");
        }
        assert!(!out.exists() && !work.join("depth").exists(), "{what}: nothing estimated");
    }
    // A camera of no size: refused when the scene opens.
    let mut m = model.clone();
    let c = m.cameras.get_mut(&2).unwrap();
    (c.width, c.height) = (0, 0);
    m.write_binary(&root.join("sparse/0")).unwrap();
    let e = Scene::open(&root, &SceneOptions::default()).unwrap_err().to_string();
    assert!(e.contains("b.png"), "{e}");
}

#[test]
fn one_image_registered_twice_is_refused_naming_both_ids() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    let mut m = colmap_project(&root, &["a.png", "b.png", "c.png"]);
    m.images.get_mut(&3).unwrap().name = "b.png".into();
    m.write_binary(&root.join("sparse/0")).unwrap();
    let e = Scene::open(&root, &SceneOptions::default()).unwrap_err().to_string();
    assert!(e.contains("images 2 and 3") && e.contains("\"b.png\""), "{e}");
}

#[test]
fn view_names_are_unique_whatever_the_image_names() {
    // `a.png_2` is itself a name here: the second `a.png` may not take it.
    let names = unique_view_names(["a.png", "a.png", "a.png_2"]);
    let mut sorted = names.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 3, "{names:?}");
    // Seeded random names from a small alphabet with folders, dots and underscores.
    let mut state = 12345u64;
    let mut next = |n: u64| {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 33) % n
    };
    let parts = ["a", "A", "b", "_", ".", "/", "2", ".png", "_2"];
    for _ in 0..2000 {
        let n = 2 + next(6) as usize;
        let raw: Vec<String> = (0..n)
            .map(|_| (0..1 + next(4)).map(|_| parts[next(parts.len() as u64) as usize]).collect::<String>())
            .collect();
        let names = unique_view_names(raw.iter().map(String::as_str));
        // Unique letter case aside: one file per name on a case-insensitive file system too.
        let mut sorted: Vec<String> = names.iter().map(|n| n.to_lowercase()).collect();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len(), "{raw:?} -> {names:?}");
    }
    assert_eq!(unique_view_names(["A.jpg", "a.jpg", "a_2.jpg"]), ["A", "a_3", "a_2"]);
}

/// Names of the files under `dir` (not recursive), lower-cased, sorted.
/// The one-shot run of `root` (quiet, with `extra`) into a cloud, depth maps and a COLMAP workspace;
/// it must succeed.
fn run_to_workspace(root: &Path, extra: &[&str], out: &Path, depth: &Path, ws: &Path) {
    let o = bin()
        .arg(root)
        .args(QUICK)
        .arg("-q")
        .args(extra)
        .arg("--out")
        .arg(out)
        .arg("--depth-dir")
        .arg(depth)
        .arg("--colmap-workspace")
        .arg(ws)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn folded_names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_lowercase())
        .collect();
    v.sort();
    v
}

#[test]
fn images_whose_names_differ_only_in_case_get_outputs_named_apart() {
    // `A.png` and `a.png`: on a case-insensitive file system (macOS, Windows) their depth maps,
    // workspace images and store files were one file each, the second view's replacing the first's.
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    colmap_project(&root, &["A.png", "a.png", "b.png"]);
    let (out, depth, ws, work) =
        (tmp.path().join("o.ply"), tmp.path().join("depth"), tmp.path().join("ws"), tmp.path().join("work"));
    run_to_workspace(&root, &["--refs", "0,1,2"], &out, &depth, &ws);
    let pfms: Vec<String> =
        folded_names(&depth).into_iter().filter(|n| n.ends_with(".pfm") && !n.contains("_conf")).collect();
    let mut unique = pfms.clone();
    unique.dedup();
    assert_eq!((pfms.len(), unique.len()), (3, 3), "{pfms:?}");
    let images = folded_names(&ws.join("images"));
    let mut unique = images.clone();
    unique.dedup();
    assert_eq!((images.len(), unique.len()), (3, 3), "{images:?}");
    let o = bin().arg("estimate").arg(&root).arg("--work").arg(&work).args(QUICK).arg("-q").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records = folded_names(&work.join("records"));
    let mut unique = records.clone();
    unique.dedup();
    assert_eq!((records.len(), unique.len()), (3, 3), "{records:?}");
}

#[test]
fn store_stems_whose_files_collide_are_refused_before_any_work() {
    // View `a`'s stage-1 confidence is `depth/a_conf1.pfm`, the depth map of view `a_conf1`: the
    // store kept whichever was written last and read it back as the other.
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    colmap_project(&root, &["a.png", "a_conf1.png", "b.png"]);
    let work = tmp.path().join("work");
    let err = fails(bin().arg("estimate").arg(&root).arg("--work").arg(&work).args(QUICK));
    assert!(err.contains("--work") && err.contains("a_conf1.pfm would be written twice"), "{err}");
    assert!(!work.join("depth").exists(), "the store was written to");
}

#[test]
fn a_sparse_model_of_a_distorted_camera_keeps_the_files_lens() {
    use cdsmvs::io::colmap_sparse::{write_sparse_model, SparseImage, SparseModelOptions};
    use cdsmvs::scene::colmap::distortion::Distortion;
    use cdsmvs::scene::colmap::undistort::LensCamera;
    let views = cdsmvs::fusion::synthetic::dtu_like_cap(96, 64);
    let method = cdsmvs::fusion::FusionMethod::Gipuma(Default::default());
    let cloud = cdsmvs::fusion::fuse_with_tracks(&views, None, &method).unwrap();
    assert!(!cloud.is_empty());
    let images = |lens: bool| -> Vec<SparseImage> {
        views
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let k = v.camera.k;
                SparseImage {
                    name: format!("{i}.png"),
                    camera: v.camera.clone(),
                    width: 96,
                    height: 64,
                    track_camera: v.camera.clone(),
                    lens: lens.then(|| LensCamera {
                        width: 96,
                        height: 64,
                        fx: k[(0, 0)],
                        fy: k[(0, 0)],
                        cx: k[(0, 2)],
                        cy: k[(1, 2)],
                        distortion: Distortion { model: CameraModel::SimpleRadial, params: vec![-0.08] },
                    }),
                }
            })
            .collect()
    };
    let tmp = tempfile::tempdir().unwrap();
    let opts = SparseModelOptions::default();
    write_sparse_model(tmp.path().join("pinhole"), &images(false), &cloud, &opts).unwrap();
    write_sparse_model(tmp.path().join("lens"), &images(true), &cloud, &opts).unwrap();
    let pinhole = ColmapModel::read(&tmp.path().join("pinhole")).unwrap();
    let lens = ColmapModel::read(&tmp.path().join("lens")).unwrap();
    let mut compared = 0;
    for (id, cam) in &lens.cameras {
        assert_eq!(cam.model, CameraModel::SimpleRadial, "the file's own model");
        assert_eq!((cam.width, cam.height), (96, 64));
        assert_eq!(cam.params.len(), 4);
        assert_eq!(cam.params[3], -0.08);
        let k = views[*id as usize - 1].camera.k;
        let lc = LensCamera::from_colmap(cam).unwrap();
        let (a, b) = (&lens.images[id].points2d, &pinhole.images[id].points2d);
        assert_eq!(a.len(), b.len());
        for (d, p) in a.iter().zip(b) {
            // The distorted pixel, undistorted by the lens, is the pinhole pixel (the lens works in
            // COLMAP's coordinates, the pixel index plus 0.5).
            let (u, v) = lc.image_to_world(d.xy[0] + 0.5, d.xy[1] + 0.5).unwrap();
            let (x, y) = (k[(0, 0)] * u + k[(0, 2)] - 0.5, k[(1, 1)] * v + k[(1, 2)] - 0.5);
            assert!((x - p.xy[0]).abs() < 1e-6 && (y - p.xy[1]).abs() < 1e-6, "{d:?} vs {p:?}");
            compared += 1;
        }
        let moved = a.iter().zip(b).filter(|(d, p)| (d.xy[0] - p.xy[0]).abs() > 1e-3).count();
        assert!(moved > 0, "the lens moves pixels");
    }
    assert!(compared > 100, "{compared}");
}

// ---- TIFF ------------------------------------------------------------------------------------

/// A 37x23 RGB test pattern.
fn pattern() -> image::RgbImage {
    image::RgbImage::from_fn(37, 23, |x, y| {
        image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x * y) % 256) as u8])
    })
}

/// A tiled TIFF of `img` (8-bit RGB, 16x16 tiles), uncompressed or Deflate, written by hand (the
/// `tiff` crate writes strips only).
fn tiled_tiff(img: &image::RgbImage, deflate: bool) -> Vec<u8> {
    let (w, h, t) = (img.width(), img.height(), 16u32);
    let (across, down) = (w.div_ceil(t), h.div_ceil(t));
    let mut tiles = Vec::new();
    for ty in 0..down {
        for tx in 0..across {
            let mut raw = Vec::with_capacity((t * t * 3) as usize);
            for y in ty * t..(ty + 1) * t {
                for x in tx * t..(tx + 1) * t {
                    let px = if x < w && y < h { img.get_pixel(x, y).0 } else { [0; 3] };
                    raw.extend_from_slice(&px);
                }
            }
            if deflate {
                let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                e.write_all(&raw).unwrap();
                raw = e.finish().unwrap();
            }
            tiles.push(raw);
        }
    }
    let n = tiles.len() as u32;
    let entries: u16 = 11;
    let ifd_at = 8u32;
    let ifd_len = 2 + 12 * u32::from(entries) + 4;
    let bits_at = ifd_at + ifd_len;
    let offsets_at = bits_at + 6;
    let counts_at = offsets_at + 4 * n;
    let mut data_at = counts_at + 4 * n;
    let mut out = b"II*\0".to_vec();
    out.extend(ifd_at.to_le_bytes());
    out.extend(entries.to_le_bytes());
    let mut entry = |tag: u16, kind: u16, count: u32, value: u32| {
        out.extend(tag.to_le_bytes());
        out.extend(kind.to_le_bytes());
        out.extend(count.to_le_bytes());
        out.extend(value.to_le_bytes());
    };
    let (short, long) = (3u16, 4u16);
    entry(256, long, 1, w);
    entry(257, long, 1, h);
    entry(258, short, 3, bits_at);
    entry(259, short, 1, if deflate { 8 } else { 1 });
    entry(262, short, 1, 2);
    entry(277, short, 1, 3);
    entry(284, short, 1, 1);
    entry(322, long, 1, t);
    entry(323, long, 1, t);
    entry(324, long, n, offsets_at);
    entry(325, long, n, counts_at);
    out.extend(0u32.to_le_bytes());
    for _ in 0..3 {
        out.extend(8u16.to_le_bytes());
    }
    for tile in &tiles {
        out.extend(data_at.to_le_bytes());
        data_at += tile.len() as u32;
    }
    for tile in &tiles {
        out.extend((tile.len() as u32).to_le_bytes());
    }
    for tile in &tiles {
        out.extend(tile);
    }
    out
}

#[test]
fn tiff_images_decode_to_the_pixels_they_hold() {
    use tiff::encoder::{colortype, compression::DeflateLevel, Compression, TiffEncoder};
    let tmp = tempfile::tempdir().unwrap();
    let img = pattern();
    let want = img.clone().into_raw();
    let (w, h) = (img.width(), img.height());
    let wide: Vec<u16> = want.iter().map(|&v| u16::from(v) * 257).collect();
    let grey: Vec<u8> = img.pixels().map(|p| p.0[0]).collect();
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    for (cname, c) in [
        ("none", Compression::Uncompressed),
        ("lzw", Compression::Lzw),
        ("deflate", Compression::Deflate(DeflateLevel::Balanced)),
    ] {
        let mut b8 = std::io::Cursor::new(Vec::new());
        let mut enc = TiffEncoder::new(&mut b8).unwrap().with_compression(c);
        enc.write_image::<colortype::RGB8>(w, h, &want).unwrap();
        files.push((format!("rgb8_{cname}.tif"), b8.into_inner()));
        let mut b16 = std::io::Cursor::new(Vec::new());
        let mut enc = TiffEncoder::new(&mut b16).unwrap().with_compression(c);
        enc.write_image::<colortype::RGB16>(w, h, &wide).unwrap();
        files.push((format!("rgb16_{cname}.tiff"), b16.into_inner()));
        let mut g = std::io::Cursor::new(Vec::new());
        let mut enc = TiffEncoder::new(&mut g).unwrap().with_compression(c);
        enc.write_image::<colortype::Gray8>(w, h, &grey).unwrap();
        files.push((format!("grey8_{cname}.tif"), g.into_inner()));
    }
    files.push(("tiled_none.tif".into(), tiled_tiff(&img, false)));
    files.push(("tiled_deflate.tif".into(), tiled_tiff(&img, true)));
    for (name, bytes) in &files {
        let path = tmp.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        assert_eq!(cdsmvs::io::images::image_size(&path).unwrap(), (w, h), "{name}");
        let rgb = cdsmvs::io::images::load_rgb8(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(rgb.dim(), (h as usize, w as usize, 3), "{name}");
        let got: Vec<u8> = rgb.iter().copied().collect();
        if name.starts_with("grey") {
            let g: Vec<u8> = got.chunks(3).map(|p| p[0]).collect();
            assert_eq!(g, grey, "{name}");
        } else {
            assert_eq!(got, want, "{name}");
        }
    }
    // A truncated TIFF is a named image error.
    let cut = tmp.path().join("cut.tif");
    std::fs::write(&cut, &files[1].1[..files[1].1.len() / 2]).unwrap();
    let e = cdsmvs::io::images::load_rgb8(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.tif"), "{e}");
}

#[test]
fn tiff_images_in_subfolders_run_with_outputs_named_apart() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    // Two cameras' folders with the same file names, and a flat name equal to one of them flattened.
    let names = ["cam1/0001.tif", "cam2/0001.tif", "cam1_0001.tif"];
    colmap_project(&root, &names);
    let scene = Scene::open(&root, &SceneOptions::default()).unwrap();
    let view_names: Vec<&str> = scene.views.iter().map(|v| v.name.as_str()).collect();
    let mut sorted = view_names.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 3, "{view_names:?}");
    let out = tmp.path().join("fused.ply");
    let depth = tmp.path().join("depth");
    let ws = tmp.path().join("ws");
    run_to_workspace(&root, &[], &out, &depth, &ws);
    let pfms: Vec<String> = std::fs::read_dir(&depth)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".pfm") && !n.contains("_conf"))
        .collect();
    assert_eq!(pfms.len(), 3, "one depth map per view: {pfms:?}");
    assert_eq!(std::fs::read_dir(ws.join("images")).unwrap().count(), 3, "one workspace image per view");
    assert!(out.is_file());
}

#[test]
fn image_names_whose_unique_names_would_collide_run_to_the_end() {
    // `x/0.png` and `x_0.png` both flatten to `x_0.png`; the second became `x_0.png_2`, the name of
    // the third: two views of one name, and fusion failed after every depth map.
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("p");
    colmap_project(&root, &["x/0.png", "x_0.png", "x_0.png_2"]);
    let out = tmp.path().join("fused.ply");
    let o = bin().arg(&root).args(QUICK).arg("-q").arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.is_file());
}

#[test]
fn an_mvsnet_folder_of_tiff_images_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("tif");
    for sub in ["images", "cams"] {
        std::fs::create_dir_all(s.join(sub)).unwrap();
    }
    for i in 0..3 {
        let n = format!("{i:08}");
        let img = image::open(example().join(format!("images/{n}.jpg"))).unwrap();
        img.save(s.join(format!("images/{n}.tif"))).unwrap();
        std::fs::copy(example().join(format!("cams/{n}_cam.txt")), s.join(format!("cams/{n}_cam.txt")))
            .unwrap();
    }
    let out = tmp.path().join("fused.ply");
    let o = bin().arg(&s).args(QUICK).arg("-q").arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.is_file());
}
