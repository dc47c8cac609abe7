//! COLMAP models as scenes: the text and binary readers and writers, layout detection, depth
//! ranges and view selection, and the errors bad models end with. Models are synthetic (a ring of
//! PINHOLE cameras around random points) unless said otherwise; where `colmap` is on PATH, COLMAP
//! itself re-exports them so the readers are checked against files COLMAP wrote.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use cdsmvs::scene::colmap::{
    read_images_bin, CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint3D, ModelFormat,
    Point2D, TrackElement,
};
use cdsmvs::scene::view_selection::{pairs_from_cameras, range_from_depths, SelectionParams};
use cdsmvs::scene::{detect, unique_view_names, Scene, SceneKind, SceneOptions};
use cdsmvs::{Camera, Error};
use common::shared_file;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

const W: u32 = 64;
const H: u32 = 48;
const F: f64 = 60.0;

/// A deterministic pseudo-random generator (64-bit LCG), values in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// World-to-camera rotation of a camera at `c` looking at the origin (y roughly down).
fn look_at(c: Vector3<f64>) -> Matrix3<f64> {
    let z = (-c).normalize();
    let x = Vector3::new(0.0, 0.0, 1.0).cross(&z).normalize();
    let y = z.cross(&x);
    Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()])
}

/// `n` cameras on an arc of radius 5 (`step` degrees apart) looking at 300 points in [-1, 1]^3;
/// every point is observed by each camera it projects into.
fn synthetic_model(n: usize, step_deg: f64) -> ColmapModel {
    let mut m = ColmapModel::default();
    m.cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: CameraModel::Pinhole,
            width: W.into(),
            height: H.into(),
            params: vec![F, F, 32.0, 24.0],
        },
    );
    let mut rng = Lcg(7);
    let pts: Vec<Vector3<f64>> = (0..300)
        .map(|_| Vector3::new(rng.next() * 2.0 - 1.0, rng.next() * 2.0 - 1.0, rng.next() * 2.0 - 1.0))
        .collect();
    for i in 0..n {
        let a = (i as f64 * step_deg).to_radians();
        let c = Vector3::new(5.0 * a.cos(), 5.0 * a.sin(), 1.0);
        let r = look_at(c);
        let t = -r * c;
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let id = 10 + i as u32;
        m.images.insert(
            id,
            ColmapImage {
                id,
                qvec: [q.w, q.i, q.j, q.k],
                tvec: [t.x, t.y, t.z],
                camera_id: 1,
                name: format!("img_{i:02}.png"),
                points2d: Vec::new(),
            },
        );
    }
    for (pi, p) in pts.iter().enumerate() {
        let pid = 100 + pi as u64;
        let mut track = Vec::new();
        for im in m.images.values_mut() {
            let e = im.extrinsic();
            let pc = e.fixed_view::<3, 3>(0, 0) * p + e.fixed_view::<3, 1>(0, 3);
            let (u, v) = (F * pc.x / pc.z + 32.0, F * pc.y / pc.z + 24.0);
            if pc.z > 0.0 && (0.0..f64::from(W)).contains(&u) && (0.0..f64::from(H)).contains(&v) {
                track.push(TrackElement { image_id: im.id, point2d_idx: im.points2d.len() as u32 });
                im.points2d.push(Point2D { xy: [u, v], point3d_id: Some(pid) });
            }
        }
        // A keypoint without a 3D point, as COLMAP has many.
        if let Some(im) = m.images.values_mut().next() {
            im.points2d.push(Point2D { xy: [1.5, 2.5], point3d_id: None });
        }
        m.points.insert(
            pid,
            ColmapPoint3D { id: pid, xyz: [p.x, p.y, p.z], rgb: [200, 100, 50], error: 0.5, track },
        );
    }
    m
}

/// Writes small textured PNGs for every image of `m` into `dir`.
fn write_images(m: &ColmapModel, dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let mut rng = Lcg(3);
    for im in m.images.values() {
        let img = image::RgbImage::from_fn(W, H, |_, _| {
            let v = (rng.next() * 255.0) as u8;
            image::Rgb([v, v / 2, 255 - v])
        });
        img.save(dir.join(&im.name)).unwrap();
    }
}

/// A project folder `root/images` + `root/sparse/0` holding `m` (binary).
fn project(m: &ColmapModel) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    write_images(m, &root.join("images"));
    m.write_binary(&root.join("sparse/0")).unwrap();
    (dir, root)
}

fn open_err(path: &Path) -> String {
    match Scene::open(path, &SceneOptions::default()) {
        Ok(_) => panic!("{} opened, expected an error", path.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_same_scene(a: &Scene, b: &Scene) {
    assert_eq!(a.views.len(), b.views.len());
    for (x, y) in a.views.iter().zip(&b.views) {
        let file = |p: &Path| p.file_name().unwrap().to_owned();
        assert_eq!(
            (&x.name, file(&x.image_path), x.width, x.height),
            (&y.name, file(&y.image_path), y.width, y.height)
        );
        assert_eq!(x.camera, y.camera, "view {}", x.name);
        assert_eq!(x.depth, y.depth, "view {}", x.name);
    }
    assert_eq!(a.pairs, b.pairs);
}

#[test]
fn text_and_binary_round_trip_exactly() {
    let m = synthetic_model(8, 12.0);
    let dir = tempfile::tempdir().unwrap();
    let (bin, txt) = (dir.path().join("bin"), dir.path().join("txt"));
    m.write_binary(&bin).unwrap();
    m.write_text(&txt).unwrap();
    let rb = ColmapModel::read_format(&bin, ModelFormat::Binary).unwrap();
    let rt = ColmapModel::read_format(&txt, ModelFormat::Text).unwrap();
    assert_eq!(rb, m);
    assert_eq!(rt, m);
    write_images(&m, &dir.path().join("images"));
    let a = Scene::open(&bin, &SceneOptions::default()).unwrap();
    let b = Scene::open(&txt, &SceneOptions::default()).unwrap();
    assert_same_scene(&a, &b);
    // Views in name order, named by stem, cameras as written.
    assert_eq!(a.views[0].name, "img_00");
    let im = &m.images[&10];
    assert_eq!(a.views[0].camera.extrinsic, im.extrinsic());
    assert_eq!(a.views[0].camera.k, Matrix3::new(F, 0.0, 32.0, 0.0, F, 24.0, 0.0, 0.0, 1.0));
}

#[test]
fn models_rewritten_by_colmap_read_identically() {
    if Command::new("colmap").arg("help").output().is_err() {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("`colmap` is not on PATH (CI=true requires it)");
        }
        eprintln!("skipping: `colmap` is not on PATH");
        return;
    }
    let m = synthetic_model(8, 12.0);
    let (_tmp, root) = project(&m);
    let reference = Scene::open(&root, &SceneOptions::default()).unwrap();
    let mut scenes = Vec::new();
    for kind in ["TXT", "BIN"] {
        let out = root.join(format!("colmap_{kind}"));
        std::fs::create_dir_all(&out).unwrap();
        let o = Command::new("colmap")
            .args(["model_converter", "--input_path"])
            .arg(root.join("sparse/0"))
            .arg("--output_path")
            .arg(&out)
            .args(["--output_type", kind])
            .env("QT_QPA_PLATFORM", "offscreen")
            .output()
            .unwrap();
        assert!(o.status.success(), "colmap model_converter: {}", String::from_utf8_lossy(&o.stderr));
        // COLMAP's own files read back to the model we wrote.
        let read = ColmapModel::read(&out).unwrap();
        assert_eq!(read.cameras, m.cameras);
        assert_eq!(read.points, m.points);
        for (a, b) in read.images.values().zip(m.images.values()) {
            assert_eq!((a.id, a.camera_id, &a.name, &a.points2d), (b.id, b.camera_id, &b.name, &b.points2d));
            for k in 0..4 {
                assert!((a.qvec[k] - b.qvec[k]).abs() < 1e-15, "{:?} {:?}", a.qvec, b.qvec);
            }
            assert_eq!(a.tvec, b.tvec);
        }
        scenes.push(
            Scene::open(&out, &SceneOptions { image_dir: Some(root.join("images")), ..Default::default() })
                .unwrap(),
        );
    }
    assert_same_scene(&scenes[0], &scenes[1]);
    for (x, y) in scenes[0].views.iter().zip(&reference.views) {
        assert!((x.camera.extrinsic - y.camera.extrinsic).abs().max() < 1e-14);
    }
}

#[test]
fn layouts_are_detected() {
    let m = synthetic_model(6, 12.0);
    // Mapper project: images/ + sparse/0/.
    let (_t1, root) = project(&m);
    assert_eq!(detect(&root).unwrap(), SceneKind::Colmap);
    let a = Scene::open(&root, &SceneOptions::default()).unwrap();
    // The model folder itself (images two levels up), and one of its files.
    let b = Scene::open(root.join("sparse/0"), &SceneOptions::default()).unwrap();
    assert_same_scene(&a, &b);
    let c = Scene::open(root.join("sparse/0/cameras.bin"), &SceneOptions::default()).unwrap();
    assert_same_scene(&a, &c);
    // Undistorted dense workspace: images/ + sparse/{cameras,images,points3D}.bin.
    let ws = tempfile::tempdir().unwrap();
    write_images(&m, &ws.path().join("images"));
    m.write_binary(&ws.path().join("sparse")).unwrap();
    assert_same_scene(&a, &Scene::open(ws.path(), &SceneOptions::default()).unwrap());
    // automatic_reconstructor: dense/0/ (undistorted) is preferred over sparse/0/.
    let ar = tempfile::tempdir().unwrap();
    write_images(&m, &ar.path().join("dense/0/images"));
    m.write_text(&ar.path().join("dense/0/sparse")).unwrap();
    let mut distorted = m.clone();
    distorted.cameras.get_mut(&1).unwrap().model = CameraModel::SimpleRadial;
    distorted.cameras.get_mut(&1).unwrap().params = vec![F, 32.0, 24.0, 0.1];
    distorted.write_binary(&ar.path().join("sparse/0")).unwrap();
    let d = Scene::open(ar.path(), &SceneOptions::default()).unwrap();
    assert!(d.views[0].image_path.starts_with(ar.path().join("dense/0/images")));
    // The MVSNet layout stays the default.
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic");
    assert_eq!(detect(&ex).unwrap(), SceneKind::Mvsnet);
    let e = Scene::open(&ex, &SceneOptions::default()).unwrap();
    let o = Scene::open_mvsnet(&ex).unwrap();
    assert_eq!(e.pairs, o.pairs);
    assert_eq!(
        e.views.iter().map(|v| &v.camera).collect::<Vec<_>>(),
        o.views.iter().map(|v| &v.camera).collect::<Vec<_>>()
    );
    // Nothing recognisable.
    let empty = tempfile::tempdir().unwrap();
    std::fs::create_dir(empty.path().join("images")).unwrap();
    let msg = detect(empty.path()).unwrap_err().to_string();
    assert!(msg.contains("no scene found") && msg.contains("automatic_reconstructor"), "{msg}");
    let msg = detect(&empty.path().join("nope")).unwrap_err().to_string();
    assert!(msg.contains("does not exist"), "{msg}");
}

#[test]
fn depth_ranges_bracket_the_points_and_sources_are_neighbours() {
    let m = synthetic_model(8, 12.0);
    let (_t, root) = project(&m);
    let opts = SceneOptions { numdepth: 96, ..Default::default() };
    let s = Scene::open(&root, &opts).unwrap();
    for v in &s.views {
        let r = v.depth.unwrap();
        let (max, num) = (r.max.unwrap(), r.num.unwrap());
        assert_eq!(num, 96);
        assert!((r.interval - (max - r.min) / 96.0).abs() < 1e-12);
        // Points lie within ~sqrt(3) of the origin, cameras ~5.1 away.
        assert!(r.min > 0.75 * 3.0 && r.min < 4.0 && max > 6.0 && max < 1.25 * 7.2, "{r:?}");
    }
    // On an arc, the sources of a middle view are its neighbours, best at about 5 to 15 degrees.
    let p = &s.pairs[4];
    let top: Vec<usize> = p.iter().take(2).map(|&(j, _)| j).collect();
    assert!(top.iter().all(|j| [3, 5].contains(j)), "{p:?}");
    assert!(p.windows(2).all(|w| w[0].1 >= w[1].1));
    assert!(p.len() <= opts.max_sources);
}

#[test]
fn depth_range_percentiles_and_margin() {
    let depths: Vec<f64> = (1..=1000).map(f64::from).collect();
    let r = range_from_depths(depths, &SceneOptions::default()).unwrap();
    // 1st and 99th percentile: ranks floor(999 * 0.01) = 9 and ceil(999 * 0.99) = 990 (0-based).
    assert!((r.min - 10.0 * 0.75).abs() < 1e-9, "{r:?}");
    assert!((r.max.unwrap() - 991.0 * 1.25).abs() < 1e-9, "{r:?}");
    assert!(range_from_depths(vec![-1.0, f64::NAN], &SceneOptions::default()).is_none());
    let one =
        range_from_depths(vec![4.0], &SceneOptions { depth_margin: 0.0, ..Default::default() }).unwrap();
    assert!(one.max.unwrap() > one.min && one.min == 4.0);
}

#[test]
fn model_without_points_falls_back_to_camera_geometry() {
    let mut m = synthetic_model(8, 12.0);
    m.points.clear();
    for im in m.images.values_mut() {
        for p in &mut im.points2d {
            p.point3d_id = None;
        }
    }
    let (_t, root) = project(&m);
    std::fs::remove_file(root.join("sparse/0/points3D.bin")).unwrap();
    let s = Scene::open(&root, &SceneOptions::default()).unwrap();
    for (v, p) in s.views.iter().zip(&s.pairs) {
        let r = v.depth.unwrap();
        // The cameras look at the origin from ~5.1.
        assert!(r.min < 5.1 && r.max.unwrap() > 5.1, "view {}: {r:?}", v.name);
        assert!(!p.is_empty(), "view {} has no sources", v.name);
    }
    let top: Vec<usize> = s.pairs[4].iter().take(2).map(|&(j, _)| j).collect();
    assert!(top.iter().all(|j| [3, 5].contains(j)), "{:?}", s.pairs[4]);
}

#[test]
fn bad_models_end_with_clear_errors() {
    // A missing image named in images.txt.
    let m = synthetic_model(4, 12.0);
    let (_t, root) = project(&m);
    std::fs::remove_file(root.join("images/img_02.png")).unwrap();
    let msg = open_err(&root);
    assert!(msg.contains("img_02.png") && msg.contains("missing") && msg.contains("images.bin"), "{msg}");

    // A distorted camera model is undistorted on load: a pinhole view of COLMAP's size rule.
    let mut d = m.clone();
    d.cameras.get_mut(&1).unwrap().model = CameraModel::OpenCv;
    d.cameras.get_mut(&1).unwrap().params = vec![F, F, 32.0, 24.0, 0.1, 0.0, 0.0, 0.0];
    let (_t, root) = project(&d);
    let s = Scene::open(&root, &SceneOptions::default()).unwrap();
    assert!(s.views.iter().all(|v| v.undistortion.is_some()));
    // Pincushion: the view shrinks.
    assert!(s.views[0].width < 64 && s.views[0].height < 48, "{}x{}", s.views[0].width, s.views[0].height);
    // ... a distortion model with all-zero distortion is a pinhole camera.
    d.cameras.get_mut(&1).unwrap().params = vec![F, F, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0];
    let (_t, root) = project(&d);
    let s = Scene::open(&root, &SceneOptions::default()).unwrap();
    assert!(s.views.iter().all(|v| v.undistortion.is_none()));
    // Fisheye models are never pinhole: undistorted even with zero parameters.
    d.cameras.get_mut(&1).unwrap().model = CameraModel::OpenCvFisheye;
    let (_t, root) = project(&d);
    assert!(Scene::open(&root, &SceneOptions::default()).unwrap().views[0].undistortion.is_some());
    // Bad distortion parameters are named errors.
    d.cameras.get_mut(&1).unwrap().params = vec![F, F, 32.0, 24.0, f64::NAN, 0.0, 0.0, 0.0];
    let (_t, root) = project(&d);
    let msg = open_err(&root);
    assert!(
        msg.contains("OPENCV_FISHEYE") && msg.contains("not a finite number") && msg.contains("camera 1"),
        "{msg}"
    );
    d.cameras.get_mut(&1).unwrap().model = CameraModel::SimpleRadial;
    d.cameras.get_mut(&1).unwrap().params = vec![F / 4.0, 32.0, 24.0, -3.0];
    let (_t, root) = project(&d);
    let msg = open_err(&root);
    assert!(msg.contains("cannot be undistorted") && msg.contains("image_undistorter"), "{msg}");
    // A model cdsmvs does not undistort: the model and the fix are named.
    d.cameras.get_mut(&1).unwrap().model = CameraModel::Fov;
    d.cameras.get_mut(&1).unwrap().params = vec![F, F, 32.0, 24.0, 0.9];
    let (_t, root) = project(&d);
    let msg = open_err(&root);
    assert!(
        msg.contains("FOV") && msg.contains("colmap image_undistorter") && msg.contains("cameras.bin"),
        "{msg}"
    );

    // A view that observes no point.
    let mut np = m.clone();
    let victim = np.images[&11].id;
    np.images.get_mut(&victim).unwrap().points2d.iter_mut().for_each(|p| p.point3d_id = None);
    for p in np.points.values_mut() {
        p.track.retain(|e| e.image_id != victim);
    }
    let (_t, root) = project(&np);
    let msg = open_err(&root);
    assert!(msg.contains("img_01.png") && msg.contains("no sparse point"), "{msg}");

    // Corrupt binaries: truncated, trailing garbage, an impossible count, an unknown model id.
    let (_t, root) = project(&m);
    let images_bin = root.join("sparse/0/images.bin");
    let bytes = std::fs::read(&images_bin).unwrap();
    std::fs::write(&images_bin, &bytes[..bytes.len() - 5]).unwrap();
    let e = read_images_bin(&images_bin).unwrap_err();
    assert!(matches!(e, Error::Corrupt { .. }), "{e:?}");
    let msg = open_err(&root);
    assert!(msg.contains("images.bin") && msg.contains("at byte") && msg.contains("truncated"), "{msg}");
    let mut longer = bytes.clone();
    longer.extend([1, 2, 3]);
    std::fs::write(&images_bin, &longer).unwrap();
    assert!(open_err(&root).contains("3 byte(s) follow the last record"));
    let mut huge = bytes.clone();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&images_bin, &huge).unwrap();
    let msg = open_err(&root);
    assert!(msg.contains("at byte 0") && msg.contains("image count"), "{msg}");
    std::fs::write(&images_bin, &bytes).unwrap();
    let cameras_bin = root.join("sparse/0/cameras.bin");
    let mut cam = std::fs::read(&cameras_bin).unwrap();
    cam[12..16].copy_from_slice(&99i32.to_le_bytes());
    std::fs::write(&cameras_bin, &cam).unwrap();
    let msg = open_err(&root);
    assert!(msg.contains("at byte 12") && msg.contains("model id 99"), "{msg}");

    // Text errors name the line.
    let dir = tempfile::tempdir().unwrap();
    m.write_text(dir.path()).unwrap();
    write_images(&m, &dir.path().join("images"));
    let cams = dir.path().join("cameras.txt");
    let text = std::fs::read_to_string(&cams).unwrap();
    std::fs::write(&cams, text.replace("PINHOLE 64 48 60.0", "PINHOLE 64 48 sixty")).unwrap();
    let msg = open_err(dir.path());
    assert!(msg.contains("cameras.txt:4:") && msg.contains("sixty"), "{msg}");
    std::fs::write(&cams, text.replace("PINHOLE", "PINHOLE_PLUS")).unwrap();
    assert!(open_err(dir.path()).contains("unknown camera model `PINHOLE_PLUS`"));
    std::fs::write(&cams, text).unwrap();
    // An image using a camera the model lacks.
    let imgs = dir.path().join("images.txt");
    let text = std::fs::read_to_string(&imgs).unwrap();
    std::fs::write(&imgs, text.replace(" 1 img_00.png", " 7 img_00.png")).unwrap();
    let msg = open_err(dir.path());
    assert!(msg.contains("camera 7") && msg.contains("inconsistent"), "{msg}");
}

#[test]
fn view_without_shared_points_has_no_sources() {
    // Image 13 (img_03) sees only points nobody else sees: it gets no sources (the run skips it).
    let mut m = synthetic_model(4, 12.0);
    for p in m.points.values_mut() {
        p.track.retain(|e| e.image_id != 13);
    }
    let im = m.images.get_mut(&13).unwrap();
    im.points2d.clear();
    let e = im.extrinsic();
    for k in 0..20u64 {
        let pc = Vector3::new(0.01 * k as f64, 0.0, 3.0 + 0.1 * k as f64);
        let x = e.fixed_view::<3, 3>(0, 0).transpose() * (pc - e.fixed_view::<3, 1>(0, 3));
        let id = 10_000 + k;
        im.points2d.push(Point2D { xy: [32.0, 24.0], point3d_id: Some(id) });
        let track = vec![TrackElement { image_id: 13, point2d_idx: k as u32 }];
        m.points.insert(id, ColmapPoint3D { id, xyz: [x.x, x.y, x.z], rgb: [0; 3], error: 1.0, track });
    }
    let (_t, root) = project(&m);
    let s = Scene::open(&root, &SceneOptions::default()).unwrap();
    assert!(s.pairs[3].is_empty(), "{:?}", s.pairs[3]);
    let r = s.views[3].depth.unwrap();
    assert!(r.min < 3.0 && r.max.unwrap() > 4.9, "{r:?}");
    assert!(s.pairs.iter().take(3).all(|p| !p.is_empty() && p.iter().all(|&(j, _)| j != 3)));

    // cdsmvs-run skips it with a warning and fuses the others (needs the published weights).
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("build/official");
    if !models.join("manifest.json").is_file() {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("{} is missing: run `make official-models` (CI=true requires it)", models.display());
        }
        eprintln!("skipping the cdsmvs-run part: {} not found", models.display());
        return;
    }
    let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .arg(&root)
        .args(["--models", models.to_str().unwrap(), "--size", "64x64", "--views", "3", "--quiet"])
        .arg("--out")
        .arg(root.join("fused.ply"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("img_03") && err.contains("no usable source view"), "{err}");
    assert!(root.join("fused.ply").is_file());
}

#[test]
fn unique_names() {
    assert_eq!(unique_view_names(["a.jpg", "b.png", "sub/c.JPG"]), ["a", "b", "sub_c"]);
    assert_eq!(unique_view_names(["x.jpg", "x.png", "y"]), ["x.jpg", "x.png", "y"]);
    assert_eq!(unique_view_names(["a/b.jpg", "a_b.jpg"]), ["a_b.jpg", "a_b.jpg_2"]);
}

#[test]
fn geometric_view_selection_on_dtu_matches_its_pairs() {
    let Some(dtu) = shared_file("data/dtu_scan24") else {
        return;
    };
    let scene = Scene::open_mvsnet(&dtu).unwrap();
    let pairs = pairs_from_cameras(&scene.views, None, &SelectionParams::default(), 10);
    let top: Vec<&str> = pairs[0].iter().take(4).map(|&(j, _)| scene.views[j].name.as_str()).collect();
    eprintln!(
        "DTU view 0 by camera geometry: {:?}",
        pairs[0].iter().map(|&(j, s)| (scene.views[j].name.as_str(), s)).collect::<Vec<_>>()
    );
    assert!(top.iter().all(|n| ["1", "9", "10", "11", "12", "2"].contains(n)), "{top:?}");
    // Most views share most of their top 4 with DTU's pair.txt.
    let mut agree = 0;
    for (i, p) in pairs.iter().enumerate() {
        let ours: Vec<usize> = p.iter().take(4).map(|x| x.0).collect();
        agree += scene.pairs[i].iter().take(4).filter(|x| ours.contains(&x.0)).count();
    }
    let frac = agree as f64 / (4 * pairs.len()) as f64;
    eprintln!("top-4 agreement with DTU's pair.txt over 49 views: {:.1} %", 100.0 * frac);
    assert!(frac > 0.7, "{frac}");
}

#[test]
fn camera_from_quaternion_is_world_to_camera() {
    // 90 degrees about z: qw = qz = sqrt(1/2); the quaternion rotates world into camera coordinates.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let im = ColmapImage {
        id: 1,
        qvec: [h, 0.0, 0.0, h],
        tvec: [0.0, 0.0, 2.0],
        camera_id: 1,
        name: "a".into(),
        points2d: vec![],
    };
    let c = Camera::new(Matrix3::identity(), im.extrinsic());
    let r = c.rotation();
    assert!((r - Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)).abs().max() < 1e-15);
    assert!((c.center() - Vector3::new(0.0, 0.0, -2.0)).norm() < 1e-15);
}
