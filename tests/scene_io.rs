//! Scene input: cam files, pair files, MVSNet folders (synthetic and the real DTU scan 24), and
//! image loading.

use std::path::{Path, PathBuf};

mod common;

use cdsmvs::geometry::camera::{Camera, DepthRange};
use cdsmvs::io::images::{load_rgb, load_rgb8};
use cdsmvs::scene::cam_file::{read_cam_file, write_cam_file};
use cdsmvs::scene::mvsnet::geometric_pairs;
use cdsmvs::scene::pair::read_pair_file;
use cdsmvs::Scene;
use common::shared_file;
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

const CAM: &str = "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n100 0 32\n0 100 24\n0 0 1\n\n";

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn cam_file_depth_line_variants() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, Option<DepthRange>); 5] = [
        ("425 2.5", Some(DepthRange { min: 425.0, interval: 2.5, max: None, num: None })),
        ("425 2.5 192", Some(DepthRange { min: 425.0, interval: 2.5, max: Some(905.0), num: Some(192) })),
        (
            "425 2.5 192 933.8",
            Some(DepthRange { min: 425.0, interval: 2.5, max: Some(933.8), num: Some(192) }),
        ),
        (
            "   425\t 2.5   192.0  ",
            Some(DepthRange { min: 425.0, interval: 2.5, max: Some(905.0), num: Some(192) }),
        ),
        ("", None),
    ];
    for (i, (line, want)) in cases.iter().enumerate() {
        let p = write(dir.path(), &format!("{i}_cam.txt"), &format!("{CAM}{line}\n"));
        let (cam, depth) = read_cam_file(&p).unwrap();
        assert_eq!(&depth, want, "{line}");
        assert_eq!(cam.k[(0, 2)], 32.0);
    }
}

#[test]
fn cam_file_blank_lines_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let spaced = format!("\n\n{}\n\n425 2.5\n\n\n", CAM.replace('\n', "\n  \n"));
    let p = write(dir.path(), "spaced_cam.txt", &spaced);
    let (cam, depth) = read_cam_file(&p).unwrap();
    assert_eq!(cam.extrinsic, Matrix4::identity());
    assert_eq!(depth.unwrap().min, 425.0);

    // A bad number names the file and its 1-based line.
    let bad = CAM.replace("0 100 24", "0 1O0 24");
    let p = write(dir.path(), "bad_cam.txt", &bad);
    let e = read_cam_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad_cam.txt:9:") && e.contains("1O0"), "{e}");
    // A depth line with 5 fields.
    let p = write(dir.path(), "five_cam.txt", &format!("{CAM}1 2 3 4 5\n"));
    let e = read_cam_file(&p).unwrap_err().to_string();
    assert!(e.contains("five_cam.txt:12:"), "{e}");
    // A missing file names the file.
    let e = read_cam_file(&dir.path().join("none_cam.txt")).unwrap_err().to_string();
    assert!(e.contains("none_cam.txt"), "{e}");
}

#[test]
fn cam_file_writer_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let r = Rotation3::from_euler_angles(0.1, 0.2, 0.3).into_inner();
    let mut e = Matrix4::identity();
    e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    e[(0, 3)] = -191.019608;
    let cam = Camera::new(Matrix3::new(2892.33057, 0.1, 823.2, 0.0, 2883.17554, 619.07, 0.0, 0.0, 1.0), e);
    let d = DepthRange { min: 425.0, interval: 2.5, max: Some(905.0), num: Some(192) };
    let p = dir.path().join("x_cam.txt");
    write_cam_file(&p, &cam, Some(&d)).unwrap();
    assert_eq!(read_cam_file(&p).unwrap(), (cam, Some(d)));
}

#[test]
fn pair_file_variants() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "pair.txt", "3\n\n0\n2 1 0.9 2 0.5\n1\n3 1 2 0\n  2  \n0\n\n");
    let l = read_pair_file(&p).unwrap();
    assert_eq!(l.entries[0].sources, vec![(1, 0.9), (2, 0.5)]);
    assert_eq!(l.entries[1].sources.iter().map(|s| s.0).collect::<Vec<_>>(), vec![2, 0]);
    assert!(l.entries[2].sources.is_empty());
    let p = write(dir.path(), "bad.txt", "2\n0\n1 1 0.9\n1\n2 0 zz 2 0.1\n");
    let e = read_pair_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.txt:5:") && e.contains("zz"), "{e}");
    let p = write(dir.path(), "short.txt", "3\n0\n1 1 0.9\n");
    let e = read_pair_file(&p).unwrap_err().to_string();
    assert!(e.contains("short.txt:") && e.contains("declares 3"), "{e}");
}

/// A camera at `centre` looking at the origin.
fn look_at(centre: Vector3<f64>) -> Camera {
    let z = (-centre).normalize();
    let x = Vector3::new(0.0, 1.0, 0.0).cross(&z).normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let mut e = Matrix4::identity();
    e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    e.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r * centre)));
    Camera::new(Matrix3::new(60.0, 0.0, 32.0, 0.0, 60.0, 24.0, 0.0, 0.0, 1.0), e)
}

fn save_png(p: &Path, w: u32, h: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    img.save(p).unwrap();
}

/// A scene of `n` cameras on an arc around the origin, with images of two sizes.
fn synthetic_scene(dir: &Path, stems: &[&str], pair: Option<&str>) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("cams")).unwrap();
    for (i, stem) in stems.iter().enumerate() {
        let a = (i as f64 - 2.0) * 0.15;
        let cam = look_at(Vector3::new(10.0 * a.sin(), 0.0, -10.0 * a.cos()));
        let d = DepthRange { min: 5.0, interval: 0.05, max: None, num: None };
        write_cam_file(&dir.join("cams").join(format!("{stem}_cam.txt")), &cam, Some(&d)).unwrap();
        let (w, h) = if i % 2 == 0 { (64, 48) } else { (80, 48) };
        save_png(&dir.join("images").join(format!("{stem}.png")), w, h);
    }
    if let Some(p) = pair {
        write(dir, "pair.txt", p);
    }
}

#[test]
fn synthetic_mvsnet_scene() {
    let dir = tempfile::tempdir().unwrap();
    let stems = ["00000000", "00000001", "00000002", "00000003", "00000004"];
    // View 9 does not exist, view 1 lists itself: both dropped.
    let pair = "5\n0\n2 1 0.9 9 0.8\n1\n3 1 0.5 0 0.4 2 0.3\n2\n1 3 0.2\n3\n0\n4\n1 3 0.1\n";
    synthetic_scene(dir.path(), &stems, Some(pair));
    let scene = Scene::open_mvsnet(dir.path()).unwrap();
    assert_eq!(scene.views.len(), 5);
    assert_eq!(scene.views[1].name, "1");
    assert_eq!((scene.views[0].width, scene.views[1].width), (64, 80));
    assert_eq!(scene.views[3].height, 48);
    assert_eq!(scene.pairs[0], vec![(1, 0.9)]);
    assert_eq!(scene.pairs[1], vec![(0, 0.4), (2, 0.3)]);
    assert!(scene.pairs[3].is_empty());

    // Without pair.txt the sources come from the geometry: the neighbours on the arc first.
    std::fs::remove_file(dir.path().join("pair.txt")).unwrap();
    let scene = Scene::open_mvsnet(dir.path()).unwrap();
    for (i, srcs) in scene.pairs.iter().enumerate() {
        assert_eq!(srcs.len(), 4);
        let best = srcs[0].0;
        assert_eq!((best as i64 - i as i64).abs(), 1, "view {i}: {srcs:?}");
        assert!(srcs.windows(2).all(|w| w[0].1 >= w[1].1));
    }
}

#[test]
fn non_numeric_stems_and_missing_files() {
    let dir = tempfile::tempdir().unwrap();
    synthetic_scene(dir.path(), &["left", "mid", "right"], Some("3\n0\n1 1 1.0\n1\n1 2 1.0\n2\n1 0 1.0\n"));
    let scene = Scene::open_mvsnet(dir.path()).unwrap();
    let names: Vec<&str> = scene.views.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(names, ["left", "mid", "right"]);
    assert_eq!(scene.pairs[1], vec![(2, 1.0)]);

    // An image without a camera file.
    save_png(&dir.path().join("images/extra.png"), 8, 8);
    let e = Scene::open_mvsnet(dir.path()).unwrap_err().to_string();
    assert!(e.contains("extra.png") && e.contains("no camera file"), "{e}");
    std::fs::remove_file(dir.path().join("images/extra.png")).unwrap();

    // A camera file without an image.
    std::fs::remove_file(dir.path().join("images/mid.png")).unwrap();
    let e = Scene::open_mvsnet(dir.path()).unwrap_err().to_string();
    assert!(e.contains("mid_cam.txt") && e.contains("no image"), "{e}");

    // Not a scene at all.
    let e = Scene::open_mvsnet(dir.path().join("nope")).unwrap_err().to_string();
    assert!(e.contains("nope"), "{e}");
}

#[test]
fn numeric_stems_match_across_padding() {
    let dir = tempfile::tempdir().unwrap();
    synthetic_scene(dir.path(), &["00000000", "00000001"], None);
    std::fs::rename(dir.path().join("images/00000001.png"), dir.path().join("images/1.png")).unwrap();
    let scene = Scene::open_mvsnet(dir.path()).unwrap();
    assert!(scene.views[1].image_path.ends_with("images/1.png"));
    assert_eq!(scene.pairs[0][0].0, 1);
}

#[test]
fn dtu_scan24() {
    let Some(root) = shared_file("data/dtu_scan24") else {
        return;
    };
    let scene = Scene::open_mvsnet(&root).unwrap();
    assert_eq!(scene.views.len(), 49);
    for (i, v) in scene.views.iter().enumerate() {
        assert_eq!(v.index, i);
        assert_eq!(v.name, i.to_string());
        assert_eq!((v.width, v.height), (1600, 1200));
        assert_eq!(v.depth, Some(DepthRange { min: 425.0, interval: 2.5, max: None, num: None }));
        assert!(v.image_path.ends_with(format!("images/{i:08}.jpg")));
        assert_eq!(scene.pairs[i].len(), 10);
        assert!(scene.pairs[i].iter().all(|&(j, _)| j != i));
    }
    let v0 = &scene.views[0];
    assert_eq!(v0.camera.k[(0, 0)], 2892.33057);
    assert_eq!(v0.camera.extrinsic[(0, 3)], -191.019608);
    assert_eq!(scene.pairs[0][0], (1, 0.7733));
    assert_eq!(scene.pairs[0][1], (10, 0.7323));

    // The geometric ranking agrees broadly with the view selection DTU ships.
    let geo = geometric_pairs(&scene.views, 10);
    let mut hits = 0;
    let mut total = 0;
    for (g, p) in geo.iter().zip(&scene.pairs) {
        let shipped: Vec<usize> = p.iter().map(|s| s.0).collect();
        hits += g.iter().take(5).filter(|s| shipped.contains(&s.0)).count();
        total += 5;
    }
    assert!(hits * 10 >= total * 7, "only {hits} of {total} geometric top-5 sources are in pair.txt");
}

#[test]
fn image_loading_conversions() {
    let dir = tempfile::tempdir().unwrap();
    // 16-bit RGB: round(v / 257).
    let p16 = dir.path().join("a16.png");
    let vals = [0u16, 128, 129, 65535, 1000, 30000];
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_raw(2, 1, vals.to_vec())
        .unwrap()
        .save(&p16)
        .unwrap();
    let a = load_rgb8(&p16).unwrap();
    let want: Vec<u8> = vals.iter().map(|&v| (v as f64 / 257.0).round() as u8).collect();
    assert_eq!(a.iter().copied().collect::<Vec<_>>(), want);
    // Grey replicated, alpha dropped.
    let pg = dir.path().join("g.png");
    image::GrayImage::from_raw(2, 1, vec![10, 200]).unwrap().save(&pg).unwrap();
    let g = load_rgb(&pg).unwrap();
    assert_eq!(g.dim(), (3, 1, 2));
    assert_eq!(g[[2, 0, 1]], 200.0 / 255.0);
    let pa = dir.path().join("rgba.png");
    image::RgbaImage::from_raw(1, 1, vec![1, 2, 3, 0]).unwrap().save(&pa).unwrap();
    assert_eq!(load_rgb8(&pa).unwrap().iter().copied().collect::<Vec<_>>(), vec![1, 2, 3]);
    // Errors name the file.
    let bad = write(dir.path(), "bad.jpg", "not an image");
    let e = load_rgb(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.jpg"), "{e}");
}
