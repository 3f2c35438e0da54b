//! Heap allocations per call after warm-up, counted by a wrapping global allocator: one
//! batched render on each backend, and `estimate_into` (initializer only, and with 3
//! iterations) and `track_into` with each renderer, on the example frame (mask, unknown
//! camera). Prints one line per path. `tests/allocations.rs` asserts the zeros.
//!
//! ```sh
//! cargo run --release --example alloc_report
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::render::{BackendKind, RenderBackend};
use edmpose::{assets_dir, default_robot_urdf, Estimate, Estimator, EstimatorConfig, Observation};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static BYTES: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        BYTES.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's contract is the system allocator's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        BYTES.fetch_add(new_size, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    let (a, b) = (
        ALLOCS.load(Ordering::Relaxed),
        BYTES.load(Ordering::Relaxed),
    );
    let out = f();
    (
        out,
        ALLOCS.load(Ordering::Relaxed) - a,
        BYTES.load(Ordering::Relaxed) - b,
    )
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None)?;
    let frame = LoadedFrame::read(&robot, &assets_dir().join("examples/000000.json"), None)?;
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics)?;
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    let meshes = robot.refinement_meshes()?;
    let cam = frame.intrinsics.scaled(320, 240);
    let q = frame.true_joints(&robot)?;
    let pose = frame.true_camera_from_base(&robot)?;
    let hyps: Vec<_> = (0..4)
        .map(|_| edmpose::render::Hypothesis {
            joints: &q,
            held: &[],
            camera_from_base: pose,
        })
        .collect();
    for kind in [BackendKind::Gpu, BackendKind::Cpu] {
        // One batched render + readback on its own (what every refinement iteration does).
        let mut renderer = edmpose::render::SilhouetteRenderer::with_backend(
            RenderBackend::open(kind)?,
            &robot.model,
            &meshes,
            320,
            240,
            4,
        )?;
        let mut outs: Vec<_> = (0..4)
            .map(|_| edmpose::render::RenderOutput::new(320, 240))
            .collect();
        let readback = edmpose::render::Readback::Silhouette;
        renderer.render(&cam, &hyps, &mut outs, readback)?; // warm-up
        let (r, n, bytes) = count(|| renderer.render(&cam, &hyps, &mut outs, readback));
        r?;
        println!(
            "{kind:?}: render, batch of 4 at 320x240 ({}): {n} allocations, {bytes} bytes per call",
            renderer.adapter()
        );
        for iterations in [0usize, 3] {
            let mut config = EstimatorConfig::new(default_robot_urdf());
            config.iterations = iterations;
            config.refine.renderer = kind;
            let mut est = Estimator::new(config)?;
            let mut out = Estimate::default();
            est.estimate_into(&obs, &mut out)?; // warm-up
            let (r, n, bytes) = count(|| est.estimate_into(&obs, &mut out));
            r?;
            println!(
                "{kind:?}: estimate_into, {iterations} iterations: {n} allocations, {bytes} bytes per call"
            );
            if iterations > 0 {
                let first = out.clone();
                let mut state = first.clone();
                est.track_into(&obs, &mut state)?; // warm-up
                state.clone_from(&first);
                let (r, n, bytes) = count(|| est.track_into(&obs, &mut state));
                r?;
                println!(
                    "{kind:?}: track_into, 1 iteration: {n} allocations, {bytes} bytes per call"
                );
            }
        }
    }
    Ok(())
}
