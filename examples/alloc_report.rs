//! Heap allocations per call after warm-up, counted by a wrapping global allocator: the
//! initializer alone, estimate with 3 iterations, and track, on the example frame (mask, unknown
//! camera). Prints one line per path.
//!
//! ```sh
//! cargo run --release --example alloc_report
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::{assets_dir, default_robot_urdf, Estimator, EstimatorConfig, Observation};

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
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics, 1)?;
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    // One batched render + readback on its own (what every refinement iteration does).
    {
        let meshes = edmpose::render::simplify_meshes(
            &edmpose::robot::load_visual_meshes(&robot.model)?,
            0.15,
        );
        let mut renderer = edmpose::render::SilhouetteRenderer::new(
            edmpose::render::GpuContext::new()?,
            &robot.model,
            &meshes,
            320,
            240,
            4,
        )?;
        let cam = frame.intrinsics.scaled(320, 240);
        let q = frame.true_joints(&robot)?;
        let pose = frame.true_camera_from_base(&robot)?;
        let hyps: Vec<_> = (0..4)
            .map(|_| edmpose::render::Hypothesis {
                joints: &q,
                camera_from_base: pose,
            })
            .collect();
        let mut outs: Vec<_> = (0..4)
            .map(|_| edmpose::render::RenderOutput::new(320, 240))
            .collect();
        let readback = edmpose::render::Readback::Silhouette;
        renderer.render(&cam, &hyps, &mut outs, readback)?; // warm-up
        let (r, n, bytes) = count(|| renderer.render(&cam, &hyps, &mut outs, readback));
        r?;
        println!("render, batch of 4 at 320x240 (wgpu + readback): {n} allocations, {bytes} bytes per call");
    }
    for iterations in [0usize, 3] {
        let mut config = EstimatorConfig::new(default_robot_urdf());
        config.iterations = iterations;
        let mut est = Estimator::new(config)?;
        let first = est.estimate(&obs)?; // warm-up
        let (_, n, bytes) = count(|| est.estimate(&obs));
        println!("estimate, {iterations} iterations: {n} allocations, {bytes} bytes per call");
        if iterations > 0 {
            est.track(&obs, &first)?; // warm-up
            let (_, n, bytes) = count(|| est.track(&obs, &first));
            println!("track, 1 iteration: {n} allocations, {bytes} bytes per call");
        }
    }
    Ok(())
}
