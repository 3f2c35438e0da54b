//! Per-image latency of the library call a controller makes: `Estimator::estimate` with the
//! initializer only and with 1 and 3 refinement iterations (the example frame, unknown camera,
//! its mask), and `Estimator::track` per frame of a generated sequence. Criterion reports the
//! mean; the p50/p99 lines after it come from a separate run of `LATENCY_RUNS` calls each.

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::sequence::{write_sequence, SequenceConfig};
use edmpose::{assets_dir, default_robot_urdf, Estimate, Estimator, EstimatorConfig, Observation};

const LATENCY_RUNS: usize = 40;

fn percentiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[(((p / 100.0) * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    (at(50.0), at(99.0))
}

fn estimator(iterations: usize) -> Estimator {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = iterations;
    Estimator::new(config).unwrap()
}

fn bench(c: &mut Criterion) {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let frame =
        LoadedFrame::read(&robot, &assets_dir().join("examples/000000.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics, 1).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    let mut report = Vec::new();
    let mut group = c.benchmark_group("estimate");
    group.sample_size(10);
    for iterations in [0usize, 1, 3] {
        let mut est = estimator(iterations);
        est.estimate(&obs).unwrap(); // warm-up: pipelines, buffers
        group.bench_function(format!("{iterations} iterations"), |b| {
            b.iter(|| est.estimate(std::hint::black_box(&obs)).unwrap())
        });
        let ms: Vec<f64> = (0..LATENCY_RUNS)
            .map(|_| {
                let t = Instant::now();
                est.estimate(&obs).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        report.push((
            format!("estimate, {iterations} iterations"),
            percentiles(ms),
        ));
    }

    // Tracking over a generated sequence, back and forth so every step is a small motion.
    let dir = std::env::temp_dir().join(format!("edmpose-bench-seq-{}", std::process::id()));
    let truth = frame.true_joints(&robot).unwrap();
    write_sequence(
        &robot,
        &SequenceConfig {
            frames: 10,
            amplitude_rad: 15f64.to_radians(),
            period_frames: 60.0,
            intrinsics: frame.intrinsics,
            camera_from_base: frame.true_camera_from_base(&robot).unwrap(),
            start: truth,
            camera_name: "bench".into(),
        },
        &dir,
    )
    .unwrap();
    let seq: Vec<(LoadedFrame, Vec<bool>)> = (0..10)
        .map(|k| {
            let f = LoadedFrame::read(&robot, &dir.join(format!("{k:06}.json")), None).unwrap();
            let m = read_mask(&f.frame.mask_path(), &f.intrinsics, 0).unwrap();
            (f, m)
        })
        .collect();
    let order: Vec<usize> = (0..10).chain((0..10).rev()).collect();
    let obs_of = |k: usize| Observation {
        pixels: &seq[k].0.pixels,
        intrinsics: &seq[k].0.intrinsics,
        mask: Some(&seq[k].1),
        camera_from_base: None,
    };
    let mut est = estimator(3);
    let mut previous: Estimate = est.estimate(&obs_of(0)).unwrap();
    let mut step = 0usize;
    group.bench_function("track, per frame", |b| {
        b.iter(|| {
            step += 1;
            let k = order[step % order.len()];
            previous = est.track(&obs_of(k), &previous).unwrap();
        })
    });
    let ms: Vec<f64> = (0..LATENCY_RUNS)
        .map(|_| {
            step += 1;
            let k = order[step % order.len()];
            let t = Instant::now();
            previous = est.track(&obs_of(k), &previous).unwrap();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    report.push(("track, per frame".into(), percentiles(ms)));
    group.finish();
    std::fs::remove_dir_all(&dir).ok();
    for (name, (p50, p99)) in report {
        println!("latency {name}: p50 {p50:.1} ms, p99 {p99:.1} ms ({LATENCY_RUNS} calls)");
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
