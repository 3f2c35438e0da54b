//! Per-call heap allocations after warm-up, counted by a wrapping global allocator on the
//! calling thread: none on the initializer path (`estimate_into` with 0 iterations) and none
//! on the refine path (`estimate_into` with 3 iterations, `track_into`) with the CPU
//! renderer, for the Panda (mask with and without a calibrated camera, keypoints only) and
//! the UR5. "Warm-up" is one pass over the same frames: buffers grow to what those inputs
//! need and are then reused.
//!
//! (The wgpu backend allocates inside wgpu on every submission, which no caller can avoid:
//! `cargo run --release --example alloc_report` prints those counts.)

mod common;
use common::{asset, fixture, Counting};

use std::cell::Cell;

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::render::BackendKind;
use edmpose::{Estimate, Estimator, EstimatorConfig, Observation};

thread_local! {
    /// Count only this thread's allocations, and only while armed (other tests' threads and
    /// the harness allocate concurrently).
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn note() {
    if ARMED.with(Cell::get) {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting(note);

/// Allocations `f` makes on this thread.
fn allocations<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let before = ALLOCATIONS.with(Cell::get);
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, ALLOCATIONS.with(Cell::get) - before)
}

/// A frame's evidence, loaded (and allocated) before anything is counted.
struct Frame {
    name: String,
    frame: LoadedFrame,
    mask: Vec<bool>,
}

fn frames(robot: &edmpose::Robot, rels: &[&str]) -> Vec<Frame> {
    rels.iter()
        .map(|rel| {
            let frame = LoadedFrame::read(robot, &fixture(rel), None).unwrap();
            let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
            Frame {
                name: rel.to_string(),
                frame,
                mask,
            }
        })
        .collect()
}

#[derive(Clone, Copy, Debug)]
enum Evidence {
    MaskUnknownCamera,
    MaskKnownCamera,
    KeypointsOnly,
}

fn observation<'a>(f: &'a Frame, robot: &edmpose::Robot, e: Evidence) -> Observation<'a> {
    Observation {
        pixels: &f.frame.pixels,
        intrinsics: &f.frame.intrinsics,
        mask: match e {
            Evidence::KeypointsOnly => None,
            _ => Some(&f.mask),
        },
        camera_from_base: match e {
            Evidence::MaskKnownCamera => Some(f.frame.true_camera_from_base(robot).unwrap()),
            _ => None,
        },
    }
}

/// Warm up `est` on every frame and evidence kind, then count a second pass: estimate with
/// `iterations` and (when refining) one tracking step from it.
fn assert_no_allocation_after_warm_up(urdf: std::path::PathBuf, rels: &[&str], iterations: usize) {
    let mut config = EstimatorConfig::new(urdf);
    config.iterations = iterations;
    config.refine.renderer = BackendKind::Cpu;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let frames = frames(&robot, rels);
    let kinds = [
        Evidence::MaskUnknownCamera,
        Evidence::MaskKnownCamera,
        Evidence::KeypointsOnly,
    ];
    let mut out = Estimate::default();
    let mut state = Estimate::default();
    for pass in 0..2 {
        for f in &frames {
            for kind in kinds {
                let obs = observation(f, &robot, kind);
                let (r, n) = allocations(|| est.estimate_into(&obs, &mut out));
                r.unwrap();
                assert!(out.joints.iter().all(|q| q.is_finite()));
                if pass == 1 {
                    assert_eq!(
                        n, 0,
                        "{}, {kind:?}: estimate_into with {iterations} iterations allocated {n} times",
                        f.name
                    );
                }
                if iterations > 0 {
                    state.clone_from(&out);
                    let (r, n) = allocations(|| est.track_into(&obs, &mut state));
                    r.unwrap();
                    if pass == 1 {
                        assert_eq!(n, 0, "{}, {kind:?}: track_into allocated {n} times", f.name);
                    }
                }
            }
        }
    }
}

#[test]
fn the_initializer_path_allocates_nothing_after_warm_up() {
    assert_no_allocation_after_warm_up(
        asset("panda/panda.urdf"),
        // The last: its best keypoint fits see the base from below, so the initializer
        // fits their depth reflection too.
        &[
            "realsense/000000.json",
            "realsense/000042.json",
            "realsense-reflection/000001.json",
        ],
        0,
    );
}

#[test]
fn the_refine_path_allocates_nothing_after_warm_up() {
    assert_no_allocation_after_warm_up(
        asset("panda/panda.urdf"),
        // The last two: with an unknown camera their polish takes discrete steps (the
        // gauge's walk; the estimate a challenge replaced, weighed again), so the
        // confidence is computed a second time.
        &[
            "realsense/000007.json",
            "kinect-gauge-walk/000039.json",
            "kinect-challenge-loser/000042.json",
        ],
        3,
    );
}

#[test]
fn the_ur5_allocates_nothing_after_warm_up_either() {
    assert_no_allocation_after_warm_up(asset("ur5/ur5.urdf"), &["ur5/000003.json"], 2);
}

/// The counter counts: a path that does allocate is seen (so a zero above is a measurement).
#[test]
fn the_counter_sees_allocations() {
    let (v, n) = allocations(|| vec![1u8; 64]);
    assert_eq!(v.len(), 64);
    assert!(n >= 1);
}
