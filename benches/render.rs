//! Render + readback on whatever adapter `GpuContext::new` finds (lavapipe without a GPU):
//! single silhouettes at 640×480 and 320×240 (full and simplified meshes) and a batch of 16;
//! then the CPU rasterizer on the refinement's cases: a single render on every core (in bands
//! of rows) and on one, batches in which every link moves (the base turns a little per
//! hypothesis) and a batch in which only the hand turns (layered).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edmpose::frame::LoadedFrame;
use edmpose::render::{
    simplify_meshes, BackendKind, Hypothesis, Readback, RenderBackend, RenderOutput,
    SilhouetteRenderer,
};
use edmpose::robot::load_visual_meshes;
use edmpose::{assets_dir, default_robot_urdf, Robot};

fn bench(c: &mut Criterion) {
    let robot = Robot::load(&default_robot_urdf(), None).unwrap();
    let frame =
        LoadedFrame::read(&robot, &assets_dir().join("examples/000000.json"), None).unwrap();
    let q = frame.true_joints(&robot).unwrap();
    let pose = frame.true_camera_from_base(&robot).unwrap();
    let full = load_visual_meshes(&robot.model).unwrap();
    let lod = simplify_meshes(&full, edmpose::REFINEMENT_MESH_RATIO);
    let mut group = c.benchmark_group("render");
    group.sample_size(20);
    use BackendKind::{Cpu, Gpu};
    for (name, kind, meshes, w, h, batch, readback) in [
        ("full 640x480", Gpu, &full, 640, 480, 1, Readback::All),
        ("lod 640x480", Gpu, &lod, 640, 480, 1, Readback::All),
        ("lod 320x240", Gpu, &lod, 320, 240, 1, Readback::All),
        (
            "lod 320x240 batch 16",
            Gpu,
            &lod,
            320,
            240,
            16,
            Readback::All,
        ),
        (
            "lod 320x240 batch 16 silhouette only",
            Gpu,
            &lod,
            320,
            240,
            16,
            Readback::Silhouette,
        ),
        ("cpu full 640x480", Cpu, &full, 640, 480, 1, Readback::All),
        ("cpu lod 320x240", Cpu, &lod, 320, 240, 1, Readback::All),
        (
            "cpu lod 320x240 one thread",
            Cpu,
            &lod,
            320,
            240,
            1,
            Readback::All,
        ),
        (
            "cpu lod 320x240 batch 16",
            Cpu,
            &lod,
            320,
            240,
            16,
            Readback::All,
        ),
        (
            "cpu lod 320x240 batch 16 silhouette only",
            Cpu,
            &lod,
            320,
            240,
            16,
            Readback::Silhouette,
        ),
        (
            "cpu lod 320x240 batch 16 coverage",
            Cpu,
            &lod,
            320,
            240,
            16,
            Readback::Coverage,
        ),
        (
            "cpu lod 320x240 batch 8 hand turns silhouette only",
            Cpu,
            &lod,
            320,
            240,
            8,
            Readback::Silhouette,
        ),
    ] {
        // The CPU rasterizer on every core (a single render in bands of rows), or on one.
        let threads = usize::from(name.contains("one thread"));
        let backend = RenderBackend::open(kind).unwrap().with_cpu_threads(threads);
        let mut r =
            SilhouetteRenderer::with_backend(backend, &robot.model, meshes, w, h, batch).unwrap();
        eprintln!("adapter: {}", r.adapter());
        let cam = frame.intrinsics.scaled(w, h);
        // Distinct hypotheses (identical ones would all be one still layer): the base turned
        // by a milliradian per hypothesis, or only the hand turned.
        let joint = if name.contains("hand") { 6 } else { 0 };
        let qs: Vec<Vec<f64>> = (0..batch)
            .map(|k| {
                let mut t = q.clone();
                t[joint] += if joint == 6 { 0.3 } else { 1e-3 } * k as f64;
                t
            })
            .collect();
        let hyps: Vec<Hypothesis> = qs.iter().map(|t| Hypothesis::new(t, pose)).collect();
        let mut outs: Vec<RenderOutput> = (0..batch).map(|_| RenderOutput::new(w, h)).collect();
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_function(name, |b| {
            b.iter(|| r.render(&cam, &hyps, &mut outs, readback).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
