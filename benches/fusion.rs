//! Fusion benchmarks on synthetic depth maps (a plane with a sphere on it, seen from 49 cameras on a
//! 7 x 7 cap, DTU-like: 1600 x 1200, f = 2892, 6 units away; every pixel has a depth).
//!
//! - `gipuma/49x1600x1200`: Gipuma fusion, DTU settings, every other view checked. Target < 10 s on
//!   the 2-core machine.
//! - `consistency/49x400x300/10src`: consistency fusion with 10 source views per reference.
//!
//! Sample size is criterion's minimum (10) with flat sampling, so one run takes a few minutes.

use std::time::Duration;

use cdsmvs::fusion::synthetic::dtu_like_cap;
use cdsmvs::fusion::{fuse_consistency, fuse_gipuma, ConsistencyOptions, GipumaOptions};
use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use nalgebra::Vector3;

fn bench_fusion(c: &mut Criterion) {
    let views = dtu_like_cap(1600, 1200);
    let opts = GipumaOptions::default();
    let once = fuse_gipuma(&views, None, &opts).expect("gipuma fusion");
    eprintln!("{}", once.summary.to_string().lines().next().unwrap_or_default());
    drop(once);

    let mut group = c.benchmark_group("gipuma");
    group.sampling_mode(SamplingMode::Flat).sample_size(10).warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(60));
    group.bench_function("49x1600x1200", |b| {
        b.iter(|| fuse_gipuma(&views, None, &opts).expect("gipuma fusion"))
    });
    group.finish();
    drop(views);

    let views = dtu_like_cap(400, 300);
    let n = views.len();
    // The 10 nearest views on the cap (by camera centre) as sources.
    let centers: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
    let pairs: Vec<Vec<usize>> = (0..n)
        .map(|r| {
            let mut o: Vec<usize> = (0..n).filter(|&j| j != r).collect();
            o.sort_by(|&a, &b| (centers[a] - centers[r]).norm().total_cmp(&(centers[b] - centers[r]).norm()));
            o.truncate(10);
            o
        })
        .collect();
    let copts = ConsistencyOptions::default();
    let mut group = c.benchmark_group("consistency");
    group.sampling_mode(SamplingMode::Flat).sample_size(10).warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(20));
    group.bench_function("49x400x300/10src", |b| {
        b.iter(|| fuse_consistency(&views, Some(&pairs), &copts).expect("consistency fusion"))
    });
    group.finish();
}

criterion_group!(benches, bench_fusion);
criterion_main!(benches);
