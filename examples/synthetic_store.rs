//! A synthetic depth store of any size, for the fusion benchmarks (`scripts/bench_fuse_scale.py`):
//!
//! ```sh
//! cargo run --release --example synthetic_store -- OUT N [WxH]
//! ```
//!
//! writes `OUT/scene` (an MVSNet scene: cam files, a pair.txt of the 10 nearest views, and 64x48
//! stand-in images, since fusion reads no pixels of them) and `OUT/store`, a depth store as
//! `cdsmvs-run estimate` makes one: per view the ray-cast depth of [`survey_surfaces`] seen by
//! [`survey_cameras`] at `WxH` (default 1600x1200), three stage confidences and the colours. The
//! scene repeats with the camera lattice, so the depth is ray-cast once and every view has the same
//! depth map (and, to keep a 500-view store quick to make, the same colours): the first view's files
//! are written, the others' are hard links to them, each view with its own record and camera.
//! Fusion reads, checks and holds every view separately, so its time and memory are those of a real
//! store of this size (only the page cache is kinder).
//! `cdsmvs-run fuse OUT/scene --work OUT/store` fuses it.

use std::error::Error;
use std::fmt::Write as _;
use std::path::PathBuf;

use cdsmvs::engine::cascade::BaseRange;
use cdsmvs::engine::{EngineOptions, Resolution};
use cdsmvs::fusion::synthetic::{render_view, survey_cameras, survey_surfaces, texture_color, RenderOptions};
use cdsmvs::scene::Scene;
use cdsmvs::store::{DepthStore, EstimateSettings, InputHasher, ViewParts, ViewRecord};
use ndarray::{Array2, Array3};

const THUMB: (u32, u32) = (64, 48);

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(out), Some(n)) = (args.first(), args.get(1)) else {
        return Err("usage: synthetic_store OUT N [WxH]".into());
    };
    let out = PathBuf::from(out);
    let n: usize = n.parse()?;
    let (w, h) = match args.get(2) {
        Some(s) => {
            let (a, b) = s.split_once('x').ok_or("size must be WxH")?;
            (a.parse::<usize>()?, b.parse::<usize>()?)
        }
        None => (1600, 1200),
    };
    let cams = survey_cameras(n, w, h);
    let scene_dir = out.join("scene");
    std::fs::create_dir_all(scene_dir.join("images"))?;
    std::fs::create_dir_all(scene_dir.join("cams"))?;
    let (min, interval) = (4.0, 0.15625);
    let scale = f64::from(THUMB.0) / w as f64;
    for (i, c) in cams.iter().enumerate() {
        let stem = format!("{i:08}");
        let img = image::GrayImage::from_pixel(THUMB.0, THUMB.1, image::Luma([(i % 256) as u8]));
        img.save(scene_dir.join(format!("images/{stem}.png")))?;
        // The thumbnail's K: the first two rows scaled, the last one kept ([0, 0, 1]).
        let mut k = c.k * scale;
        k.set_row(2, &c.k.row(2));
        let mut text = String::from("extrinsic\n");
        for r in 0..4 {
            let e = &c.extrinsic;
            writeln!(text, "{} {} {} {}", e[(r, 0)], e[(r, 1)], e[(r, 2)], e[(r, 3)])?;
        }
        text.push_str("\nintrinsic\n");
        for r in 0..3 {
            writeln!(text, "{} {} {}", k[(r, 0)], k[(r, 1)], k[(r, 2)])?;
        }
        writeln!(text, "\n{min} {interval}")?;
        std::fs::write(scene_dir.join(format!("cams/{stem}_cam.txt")), text)?;
    }
    let centres: Vec<_> = cams.iter().map(|c| c.center()).collect();
    let mut pair = format!("{n}\n");
    for i in 0..n {
        let mut o: Vec<(f64, usize)> =
            (0..n).filter(|&j| j != i).map(|j| ((centres[j] - centres[i]).norm(), j)).collect();
        o.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        o.truncate(10);
        write!(pair, "{i}\n{}", o.len())?;
        for (d, j) in o {
            write!(pair, " {j} {:.4}", 1.0 / (1.0 + d))?;
        }
        pair.push('\n');
    }
    std::fs::write(scene_dir.join("pair.txt"), pair)?;

    let scene = Scene::open_mvsnet(&scene_dir)?;
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models");
    let options = EngineOptions { resolution: Resolution::Exact(w as u32, h as u32), ..Default::default() };
    let settings = EstimateSettings::new(&options, &models, 0.02)?;
    let store = DepthStore::create(out.join("store"), &settings, false)?;
    let mut hasher = InputHasher::default();
    let range = BaseRange { depth_min: min, interval, depth_max: min + 191.0 * interval, num: 192 };
    let confidences: Vec<Array2<f32>> =
        [4, 2, 1].iter().map(|f| Array2::from_elem((h / f, w / f), 0.9f32)).collect();
    let conf_refs: Vec<&Array2<f32>> = confidences.iter().collect();
    let opts = RenderOptions { depth_noise: 0.0, seed: 7, analytic_normals: false };
    let t0 = std::time::Instant::now();
    let first = render_view("first", 0, &cams[0], w, h, &survey_surfaces(), &opts);
    // World positions of the first view's pixels (NaN where nothing was hit).
    let kinv = cams[0].k.try_inverse().ok_or("singular intrinsics")?;
    let rt = cams[0].rotation().transpose();
    let points: Vec<nalgebra::Vector3<f64>> = (0..w * h)
        .map(|idx| {
            let (x, y) = ((idx % w) as f64, (idx / w) as f64);
            let d = f64::from(first.depth[[idx / w, idx % w]]);
            centres[0] + rt * (kinv * nalgebra::Vector3::new(x, y, 1.0)) * d
        })
        .collect();
    eprintln!("ray-cast the depth map in {:.1} s", t0.elapsed().as_secs_f64());
    // The first view's files are written, the others' are hard links to them (the same bytes: the
    // scene repeats with the lattice, and the colours are the first view's), with their own records.
    let colors = Array3::from_shape_fn((h, w, 3), |(y, x, ch)| texture_color(&points[y * w + x])[ch]);
    let parts = ViewParts {
        depth: &first.depth,
        camera: &cams[0],
        range: &range,
        confidences: &conf_refs,
        colors: &colors,
    };
    let inputs = hasher.inputs(&scene, 0, settings.views)?;
    let record0 = store.write_parts("00000000", &settings, &inputs, &parts)?;
    let out0 = record0.outputs.clone().ok_or("no outputs")?;
    for (i, c) in cams.iter().enumerate().skip(1) {
        let stem = format!("{i:08}");
        let mut outputs = out0.clone();
        outputs.camera = c.into();
        let link = |f: &mut cdsmvs::store::record::StoredFile| -> Result<(), Box<dyn Error>> {
            let name = f.file.replacen("00000000", &stem, 1);
            let dest = store.root.join("depth").join(&name);
            let _ = std::fs::remove_file(&dest);
            std::fs::hard_link(store.root.join("depth").join(&f.file), &dest)?;
            f.file = name;
            Ok(())
        };
        link(&mut outputs.depth)?;
        for f in &mut outputs.confidence {
            link(f)?;
        }
        link(&mut outputs.colors)?;
        let record = ViewRecord {
            inputs: hasher.inputs(&scene, i, settings.views)?,
            outputs: Some(outputs),
            ..record0.clone()
        };
        store.write_record(&stem, &record)?;
    }
    eprintln!("{n} views written in {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
