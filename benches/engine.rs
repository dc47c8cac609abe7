//! Micro-benchmarks of the depth estimator on the DTU scene with the published weights: one
//! stage's warping kernels, the hypothesis schedule, each ONNX Runtime call, each native kernel,
//! and a printed breakdown of whole estimates on each backend (native kernels, ONNX Runtime).
//!
//! `cargo bench --bench engine` (needs `build/official`, `make official-models`, and
//! `../shared/data/dtu_scan24`; skips otherwise). `CDSMVS_BENCH_SIZE=WxH` (default 640x512),
//! `CDSMVS_BENCH_THREADS` (default 2); criterion's filter selects groups, e.g.
//! `cargo bench --bench engine -- warp`.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use cdsmvs::engine::buffers::{AlignedVec, Pool};
use cdsmvs::engine::cascade::stage_hypotheses;
use cdsmvs::engine::warp::{
    accumulate_cost, pair_entropy, pixel_major, warp_into, CostSource, PaddedPixels, WarpMatrix,
};
use cdsmvs::engine::{BackendKind, DepthProblem, Engine, EngineOptions, Resolution, Timings, Tuning};
use cdsmvs::io::models::ModelSet;
use cdsmvs::native::conv::SlabLayout;
use cdsmvs::native::cost_conv0::{conv0_slab, conv0_weights};
use cdsmvs::native::feature_net::FeatureNet;
use cdsmvs::native::visibility::VisNet;
use cdsmvs::onnx::runtime::{
    environment, find_onnxruntime, graph_constants, open_session, OrtSearch, SessionOptions,
};
use cdsmvs::scene::Scene;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ndarray::{Array, Array3, ArrayD, IxDyn};
use ort::session::Session;
use ort::value::TensorRef;
use rayon::prelude::*;

const CHANNELS: [usize; 3] = [32, 16, 8];
const NDEPTHS: [usize; 3] = [48, 32, 8];
const SCALES: [usize; 3] = [8, 4, 2];

struct Setup {
    models: ModelSet,
    problem: DepthProblem,
    threads: usize,
    size: (usize, usize),
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bench_size() -> (u32, u32) {
    std::env::var("CDSMVS_BENCH_SIZE")
        .ok()
        .and_then(|s| {
            let (w, h) = s.split_once('x')?;
            Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
        })
        .unwrap_or((640, 512))
}

fn setup() -> Option<&'static Setup> {
    static SETUP: OnceLock<Option<Setup>> = OnceLock::new();
    SETUP
        .get_or_init(|| {
            let models_dir = root().join("build/official");
            let scene_dir = root().join("../shared/data/dtu_scan24");
            if !models_dir.join("manifest.json").is_file() || !scene_dir.join("pair.txt").is_file() {
                eprintln!(
                    "skipping the engine benches: {} or {} is missing (make official-models)",
                    models_dir.display(),
                    scene_dir.display()
                );
                return None;
            }
            let threads =
                std::env::var("CDSMVS_BENCH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
            rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().ok();
            let (w, h) = bench_size();
            let models = ModelSet::open(&models_dir).expect("models");
            let scene = Scene::open_mvsnet(&scene_dir).expect("scene");
            let opts = EngineOptions {
                resolution: Resolution::Exact(w, h),
                interval_scale: 1.06,
                threads,
                ort_library: ort_library(),
                ..Default::default()
            };
            let engine = Engine::new(models.clone(), opts).expect("engine");
            let problem = engine.problem(&scene, 1).expect("problem");
            Some(Setup { models, problem, threads, size: (h as usize, w as usize) })
        })
        .as_ref()
}

fn engine(s: &Setup, backend: BackendKind) -> Option<Engine> {
    let (h, w) = s.size;
    let opts = EngineOptions {
        resolution: Resolution::Exact(w as u32, h as u32),
        interval_scale: 1.06,
        threads: s.threads,
        backend,
        ..Default::default()
    };
    match Engine::new(s.models.clone(), opts) {
        Ok(e) => Some(e),
        Err(e) => {
            eprintln!("skipping the {backend} backend: {e}");
            None
        }
    }
}

/// CPU seconds (user + system, all threads) this process has used, from `/proc/self/stat`; the
/// machine is shared, so CPU time says more about the work than wall time does.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // Fields after the parenthesised command name, from the state: utime and stime are 11 and 12.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN);
    // utime and stime in clock ticks (100 per second on Linux).
    (tick(11) + tick(12)) / 100.0
}

fn print_timings(label: &str, t: &Timings) {
    eprintln!(
        "{label}: total {:.3} s = features {:.3} + warp {:.3} + visibility {:.3} + regularisation {:.3} + refine {:.3} (other {:.3})",
        t.total,
        t.features,
        t.warp,
        t.visibility,
        t.regularisation,
        t.refine,
        t.total - t.features - t.warp - t.visibility - t.regularisation - t.refine
    );
}

/// Whether a command-line filter (criterion's positional argument) can select `group`.
fn wanted(group: &str) -> bool {
    let filters: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    filters.is_empty() || filters.iter().any(|f| group.contains(f.as_str()) || f.starts_with(group))
}

/// Whole estimates, with the per-part breakdown of the median run printed.
fn bench_estimate(c: &mut Criterion) {
    if !wanted("estimate") {
        return;
    }
    let Some(s) = setup() else { return };
    let mut g = c.benchmark_group("estimate");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(5));
    for backend in [BackendKind::Native, BackendKind::Onnx] {
        let name = backend.name();
        let Some(e) = engine(s, backend) else { continue };
        e.estimate(&s.problem).expect("estimate");
        let cpu0 = cpu_seconds();
        let mut runs: Vec<Timings> =
            (0..3).map(|_| e.estimate(&s.problem).expect("estimate").timings).collect();
        let cpu = (cpu_seconds() - cpu0) / 3.0;
        runs.sort_by(|a, b| a.total.total_cmp(&b.total));
        let (h, w) = s.size;
        print_timings(
            &format!("{name} {w}x{h} (median of 3 after a warm-up; {cpu:.2} CPU-s each)"),
            &runs[1],
        );
        g.bench_function(name, |b| b.iter(|| e.estimate(&s.problem).expect("estimate")));
    }
    g.finish();
}

fn stage_dims(s: &Setup, stage: usize) -> (usize, usize, usize, usize) {
    let (h, w) = s.size;
    (CHANNELS[stage], NDEPTHS[stage], h / SCALES[stage], w / SCALES[stage])
}

fn smooth(c: usize, h: usize, w: usize, seed: f32) -> Array3<f32> {
    Array3::from_shape_fn((c, h, w), |(k, y, x)| {
        ((x as f32 * 0.07 + seed) * (k + 1) as f32 + y as f32 * 0.05).sin().tanh()
    })
}

/// One stage's warping for the four sources: the entropy pass, the cost accumulation, and the
/// plain warp (the spec's definition) for comparison.
fn bench_warp(c: &mut Criterion) {
    let Some(s) = setup() else { return };
    let p = &s.problem;
    let (hh, ww) = s.size;
    let mut g = c.benchmark_group("warp");
    g.sample_size(10).warm_up_time(Duration::from_millis(200)).measurement_time(Duration::from_secs(3));
    let mut prev = None;
    for stage in 0..3 {
        let (ch, d, hs, ws) = stage_dims(s, stage);
        let hyp = stage_hypotheses(
            &p.range,
            stage + 1,
            prev.as_ref().map(|a: &ndarray::Array2<f32>| a.view()),
            d,
            [4.0, 1.5, 0.75][stage],
            hh,
            ww,
        )
        .expect("hypotheses");
        prev = Some(hyp.index_axis(ndarray::Axis(0), d / 2).to_owned());
        let mats: Vec<WarpMatrix> = (1..p.cameras.len())
            .map(|i| WarpMatrix::for_stage(&p.cameras[0], &p.cameras[i], stage + 1).expect("matrix"))
            .collect();
        let srcs: Vec<PaddedPixels> =
            (0..mats.len()).map(|i| PaddedPixels::from_chw(smooth(ch, hs, ws, i as f32).view())).collect();
        let refs: Vec<AlignedVec> =
            (0..mats.len()).map(|i| pixel_major(smooth(ch, hs, ws, 9.0 + i as f32).view())).collect();
        let mut ent = vec![0f32; hs * ws];
        g.bench_function(BenchmarkId::new("entropy_one_source", stage + 1), |b| {
            b.iter(|| pair_entropy(&srcs[0], &refs[0], &mats[0], hyp.view(), &mut ent).expect("entropy"))
        });
        let sources: Vec<CostSource<'_>> =
            (0..mats.len()).map(|i| CostSource { src: &srcs[i], m: mats[i], weights: &refs[i] }).collect();
        let mut cost = vec![0f32; ch * d * hs * ws];
        g.bench_function(BenchmarkId::new("cost_all_sources", stage + 1), |b| {
            b.iter(|| accumulate_cost(&sources, hyp.view(), &mut cost).expect("cost"))
        });
        let plain = smooth(ch, hs, ws, 0.0);
        g.bench_function(BenchmarkId::new("plain_warp_one_source", stage + 1), |b| {
            b.iter(|| warp_into(plain.view(), hyp.view(), &mats[0], &mut cost).expect("warp"))
        });
    }
    g.finish();
}

/// The depth-hypothesis schedule of each stage.
fn bench_hypotheses(c: &mut Criterion) {
    let Some(s) = setup() else { return };
    let (hh, ww) = s.size;
    let range = s.problem.range;
    let mut g = c.benchmark_group("hypotheses");
    g.sample_size(20).measurement_time(Duration::from_secs(2));
    let prev: Vec<ndarray::Array2<f32>> = (0..3)
        .map(|st| {
            ndarray::Array2::from_elem((hh / SCALES[st], ww / SCALES[st]), range.depth_min as f32 + 300.0)
        })
        .collect();
    for stage in 0..3 {
        let p = if stage == 0 { None } else { Some(prev[stage - 1].view()) };
        g.bench_function(BenchmarkId::from_parameter(stage + 1), |b| {
            b.iter(|| {
                stage_hypotheses(&range, stage + 1, p, NDEPTHS[stage], [4.0, 1.5, 0.75][stage], hh, ww)
                    .expect("hyp")
            })
        });
    }
    g.finish();
}

/// ONNX Runtime from this checkout's `.venv` (the library itself searches only the system's folders).
fn ort_library() -> Option<PathBuf> {
    let search = OrtSearch { exe: None, cwd: Some(std::path::Path::new(env!("CARGO_MANIFEST_DIR"))) };
    find_onnxruntime(None, &search).ok()
}

fn session(s: &Setup, key: &str) -> Option<Session> {
    let path = s.models.graph_path(key).ok()?;
    let env = environment(ort_library().as_deref(), 0).expect("onnxruntime");
    let opts = SessionOptions { threads: s.threads, ..Tuning::default().session };
    Some(open_session(env, &path, opts).expect("session"))
}

fn rand_array(shape: &[usize], lo: f32, hi: f32) -> ArrayD<f32> {
    let mut state = 0x2545_f491_u32;
    Array::from_shape_fn(IxDyn(shape), |_| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        lo + (hi - lo) * (state as f32 / u32::MAX as f32)
    })
}

fn run(sess: &mut Session, inputs: &[(&str, &ArrayD<f32>)]) {
    let values: Vec<(String, ort::session::SessionInputValue<'_>)> = inputs
        .iter()
        .map(|(n, a)| (n.to_string(), TensorRef::from_array_view(a.view()).expect("input").into()))
        .collect();
    sess.run(values).expect("run");
}

/// Each ONNX Runtime call of an estimate at the bench size, with inputs of the right shapes.
fn bench_ort(c: &mut Criterion) {
    let Some(s) = setup() else { return };
    let (hh, ww) = s.size;
    let (h, w) = (hh / 2, ww / 2);
    let pairs = s.problem.images.len() - 1;
    let mut g = c.benchmark_group("ort");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(4));
    let epi = {
        let mut e = rand_array(&[2 * pairs, 3], -900.0, 900.0);
        for i in 0..2 * pairs {
            e[[i, 2]] = 1.0;
        }
        e
    };
    if let Some(mut stem) = session(s, "feature_stem") {
        let img = rand_array(&[1, 3, h, w], 0.0, 1.0);
        g.bench_function("feature_stem_one_image", |b| b.iter(|| run(&mut stem, &[("image", &img)])));
        if let Some(mut tail) = session(s, "feature_tail") {
            let br: Vec<ArrayD<f32>> = (0..3).map(|_| rand_array(&[1, 11, h, w], -1.0, 1.0)).collect();
            let e1 = epi.slice(ndarray::s![0..1, ..]).to_owned().into_dyn();
            g.bench_function("feature_tail_one_image", |b| {
                b.iter(|| {
                    run(
                        &mut tail,
                        &[("branch0", &br[0]), ("branch1", &br[1]), ("branch2", &br[2]), ("epipole", &e1)],
                    )
                })
            });
        }
    }
    for st in 0..3 {
        let (ch, d, hs, ws) = stage_dims(s, st);
        if let Some(mut sess) = session(s, &format!("stage{}_vis", st + 1)) {
            let e = rand_array(&[pairs, 1, hs, ws], 0.0, 3.0);
            let cv = rand_array(&[pairs, 1, hs, ws], 0.0, 1.0);
            g.bench_function(BenchmarkId::new("vis_all_pairs", st + 1), |b| {
                b.iter(|| run(&mut sess, &[("entropy", &e), ("ref_curvature", &cv)]))
            });
        }
        if let Some(mut sess) = session(s, &format!("stage{}_conv0", st + 1)) {
            let cost = rand_array(&[1, ch, d + 2, hs, ws], -0.3, 0.3);
            g.bench_function(BenchmarkId::new("conv0_whole_volume", st + 1), |b| {
                b.iter(|| run(&mut sess, &[("cost", &cost)]))
            });
        }
        if let Some(mut sess) = session(s, &format!("stage{}_cost_rest", st + 1)) {
            let skip = rand_array(&[1, 8, d, hs, ws], 0.0, 0.5);
            g.bench_function(BenchmarkId::new("cost_rest", st + 1), |b| {
                b.iter(|| run(&mut sess, &[("skip", &skip)]))
            });
        }
    }
    if let Some(mut sess) = session(s, "refine_res") {
        let img = rand_array(&[1, 3, hh, ww], 0.0, 1.0);
        let dep = rand_array(&[1, h, w], 500.0, 900.0);
        let dr = ArrayD::from_shape_vec(IxDyn(&[1, 3]), vec![425.0f32, 931.15, 2.65]).expect("range");
        g.bench_function("refine_residual", |b| {
            b.iter(|| run(&mut sess, &[("image", &img), ("depth", &dep), ("depth_range", &dr)]))
        });
    }
    g.finish();
}

/// The native kernels at the bench size: the feature network's stem and tail for one image, each
/// stage's first U-Net layer on its whole cost volume, and its visibility network on one pair.
fn bench_native(c: &mut Criterion) {
    let Some(s) = setup() else { return };
    let isa = cdsmvs::native::Isa::best();
    if !isa.is_vector() || !s.models.has_graph("kernel_weights") {
        eprintln!("skipping the native benches: no AVX-512 or AVX2, or no kernel_weights graph");
        return;
    }
    let env = environment(ort_library().as_deref(), 0).expect("onnxruntime");
    let path = s.models.graph_path("kernel_weights").expect("kernel_weights");
    let map = graph_constants(env, &path, Tuning::default().session).expect("kernel weights");
    let net = FeatureNet::from_tensors(&map).expect("feature network");
    let pool = Pool::default();
    let (hh, ww) = s.size;
    let mut g = c.benchmark_group("native");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(4));
    let img = smooth(3, hh / 2, ww / 2, 0.3);
    g.bench_function("feature_stem_one_image", |b| {
        b.iter(|| net.stem(img.view(), isa, &pool).expect("stem").recycle(&pool))
    });
    let stem = net.stem(img.view(), isa, &pool).expect("stem");
    g.bench_function("feature_tail_one_image", |b| {
        b.iter(|| net.tail(&stem, [700.0, -300.0, 1.0], true, isa, &pool).expect("tail"))
    });
    for st in 0..3 {
        let (ch, d, h, w) = stage_dims(s, st);
        let weights = conv0_weights(&map, st + 1).expect("conv0");
        let layout = SlabLayout::new(ch, d + 2, h, w);
        let cost = rand_array(&[layout.len()], -1.0, 1.0).into_raw_vec_and_offset().0;
        let mut out = vec![0f32; 8 * d * h * w];
        g.bench_function(BenchmarkId::new("conv0_whole_volume", st + 1), |b| {
            b.iter(|| conv0_slab(&weights, &cost, layout, &mut out, d, 0, isa).expect("conv0"))
        });
        let vis = VisNet::load(&map, st + 1).expect("vis");
        let (e, k) = (vec![2.0f32; h * w], vec![0.1f32; h * w]);
        g.bench_function(BenchmarkId::new("vis_one_pair", st + 1), |b| {
            b.iter(|| vis.run(&e, &k, h, w, isa, &pool).expect("vis"))
        });
    }
    g.finish();
}

/// Single convolutions on the fp32 tiles (the best level here) and the bf16 tiles (where the CPU
/// has AVX512_BF16); the throughput is in multiply-add flops ("elem/s" reads as FLOP/s).
fn bench_tiles(c: &mut Criterion) {
    use cdsmvs::native::conv::{conv, ConvOutput, ConvWeights, Padded};
    let isa = cdsmvs::native::Isa::best();
    let mut g = c.benchmark_group("conv_tiles");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(2));
    // (input channels, output channels, kernel size, height, width), as the feature network and
    // the 3D U-Nets have them at 640x512.
    for (cin, cout, ks, h, w) in
        [(8, 11, 7, 256, 320), (16, 19, 5, 128, 160), (48, 8, 3, 128, 160), (96, 8, 3, 64, 80)]
    {
        let mut p = Padded::zeros(cin, h, w, (ks - 1) / 2);
        p.rows_mut().for_each(|(i, y, row)| {
            row.iter_mut().enumerate().for_each(|(x, v)| *v = ((i + y + x) % 7) as f32 * 0.1)
        });
        let wt = vec![0.01f32; cout * cin * ks * ks];
        let fp32 = ConvWeights::new(&wt, cout, cin, ks, None).expect("weights");
        let mut kinds = vec![("fp32", fp32.clone())];
        match cdsmvs::native::Bf16::here() {
            Some(cpu) => kinds.push(("bf16", fp32.into_bf16(cpu))),
            None => eprintln!("no AVX512_BF16 here: the bf16 tiles are not benched"),
        }
        let mut out = vec![0f32; cout * h * w];
        g.throughput(Throughput::Elements(2 * (cin * cout * ks * ks * h * w) as u64));
        for (name, weights) in &kinds {
            let case = format!("{cin}-{cout}-k{ks}-{h}x{w}");
            g.bench_function(BenchmarkId::new(*name, case), |b| {
                b.iter(|| {
                    let planes = (0..cout).map(|o| o * h * w).collect();
                    let input = p.input(-((ks as isize - 1) / 2)).expect("input");
                    conv(isa, &input, weights, h, w, ConvOutput { data: &mut out, planes, stride: w })
                        .expect("conv")
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_estimate, bench_warp, bench_hypotheses, bench_ort, bench_native, bench_tiles);
criterion_main!(benches);
