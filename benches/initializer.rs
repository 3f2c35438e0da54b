//! One image through the initializer: features + MLP + cMDS + IK layer + PnP (the paper's
//! path, `--keypoint-fit off`), and the full initializer with the keypoint fit, on one
//! thread and with its hypotheses spread over two (`InitializerConfig::threads`).

use criterion::{criterion_group, criterion_main, Criterion};
use edmpose::frame::LoadedFrame;
use edmpose::regress::{InitializerConfig, KeypointInput};
use edmpose::{assets_dir, default_robot_urdf, Robot};

fn bench(c: &mut Criterion) {
    let robot = Robot::load(&default_robot_urdf(), None).unwrap();
    let frame =
        LoadedFrame::read(&robot, &assets_dir().join("examples/000000.json"), None).unwrap();
    let input = KeypointInput {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        camera_from_base: None,
    };
    let mut paper = robot
        .initializer(
            None,
            InitializerConfig {
                keypoint_fit: false,
                ..Default::default()
            },
        )
        .unwrap();
    c.bench_function("initializer: features+MLP+cMDS+IK+PnP", |b| {
        b.iter(|| paper.estimate(std::hint::black_box(&input)).unwrap())
    });
    for (name, threads) in [
        ("initializer: + multi-hypothesis keypoint fit", 1),
        ("initializer: + multi-hypothesis keypoint fit, 2 threads", 2),
    ] {
        let mut full = robot
            .initializer(
                None,
                InitializerConfig {
                    threads,
                    ..Default::default()
                },
            )
            .unwrap();
        c.bench_function(name, |b| {
            b.iter(|| full.estimate(std::hint::black_box(&input)).unwrap())
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
