//! One image through the initializer on one core: features + MLP + cMDS + IK layer + PnP
//! (the paper's path, `--keypoint-fit off`), and the full initializer with the keypoint fit.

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
    let mut full = robot
        .initializer(None, InitializerConfig::default())
        .unwrap();
    c.bench_function("initializer: + multi-hypothesis keypoint fit", |b| {
        b.iter(|| full.estimate(std::hint::black_box(&input)).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
