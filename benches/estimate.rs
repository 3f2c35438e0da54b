//! Per-image latency of the library call a controller makes: `Estimator::estimate_into` with
//! the initializer only and with 1 and 3 refinement iterations (the example frame, unknown
//! camera, its mask), and `Estimator::track_into` per frame of a generated sequence; the
//! refinement on each renderer (wgpu, the CPU rasterizer). Criterion reports the mean; the
//! p50/p99 lines after it come from a separate run of `LATENCY_RUNS` calls each.

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::render::BackendKind;
use edmpose::{assets_dir, default_robot_urdf, Estimate, Estimator, EstimatorConfig, Observation};
use edmpose_cli::sequence::{write_sequence, SequenceConfig};

const LATENCY_RUNS: usize = 40;

fn percentiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[(((p / 100.0) * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    (at(50.0), at(99.0))
}

fn estimator(iterations: usize, renderer: BackendKind) -> Estimator {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = iterations;
    config.refine.renderer = renderer;
    Estimator::new(config).unwrap()
}

fn bench(c: &mut Criterion) {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let frame =
        LoadedFrame::read(&robot, &assets_dir().join("examples/000000.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    let mut report = Vec::new();
    let mut group = c.benchmark_group("estimate");
    group.sample_size(10);
    let mut out = Estimate::default();
    for (iterations, renderer) in [
        (0usize, BackendKind::Gpu),
        (1, BackendKind::Gpu),
        (3, BackendKind::Gpu),
        (1, BackendKind::Cpu),
        (3, BackendKind::Cpu),
    ] {
        let mut est = estimator(iterations, renderer);
        est.estimate_into(&obs, &mut out).unwrap(); // warm-up: pipelines, buffers
        let name = if iterations == 0 {
            "initializer only".to_string()
        } else {
            format!("{iterations} iterations, {renderer:?} renderer")
        };
        group.bench_function(&name, |b| {
            b.iter(|| {
                est.estimate_into(std::hint::black_box(&obs), &mut out)
                    .unwrap()
            })
        });
        let ms: Vec<f64> = (0..LATENCY_RUNS)
            .map(|_| {
                let t = Instant::now();
                est.estimate_into(&obs, &mut out).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        report.push((format!("estimate, {name}"), percentiles(ms)));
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
            held: Vec::new(),
            camera_name: "bench".into(),
            noise: None,
        },
        &dir,
    )
    .unwrap();
    let seq: Vec<(LoadedFrame, Vec<bool>)> = (0..10)
        .map(|k| {
            let f = LoadedFrame::read(&robot, &dir.join(format!("{k:06}.json")), None).unwrap();
            let m = read_mask(&f.frame.mask_path(), &f.intrinsics).unwrap();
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
    for renderer in [BackendKind::Gpu, BackendKind::Cpu] {
        let mut est = estimator(3, renderer);
        let mut state = Estimate::default();
        est.estimate_into(&obs_of(0), &mut state).unwrap();
        let mut step = 0usize;
        let name = format!("track, per frame, {renderer:?} renderer");
        group.bench_function(&name, |b| {
            b.iter(|| {
                step += 1;
                let k = order[step % order.len()];
                est.track_into(&obs_of(k), &mut state).unwrap();
            })
        });
        let ms: Vec<f64> = (0..LATENCY_RUNS)
            .map(|_| {
                step += 1;
                let k = order[step % order.len()];
                let t = Instant::now();
                est.track_into(&obs_of(k), &mut state).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        report.push((name, percentiles(ms)));
    }
    group.finish();
    std::fs::remove_dir_all(&dir).ok();
    for (name, (p50, p99)) in report {
        println!("latency {name}: p50 {p50:.1} ms, p99 {p99:.1} ms ({LATENCY_RUNS} calls)");
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
