//! The CPU rasterizer's and the initializer's helper threads allocate nothing per call
//! either: this binary holds one test, so while it is armed the counting allocator counts the
//! allocations of every thread (the caller's and the helpers), not only the calling one as
//! `tests/allocations.rs` does.

mod common;
use common::{asset, fixture, Counting};

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::render::BackendKind;
use edmpose::{Estimate, Estimator, EstimatorConfig, Observation};

static ARMED: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static MINE: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static TEST_THREAD: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn note() {
    if ARMED.load(Ordering::SeqCst) {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        if TEST_THREAD.with(|t| t.get()) {
            MINE.fetch_add(1, Ordering::SeqCst);
        }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting(note);

#[test]
fn every_thread_of_the_refine_path_allocates_nothing_after_warm_up() {
    TEST_THREAD.with(|t| t.set(true));
    let mut config = EstimatorConfig::new(asset("panda/panda.urdf"));
    config.refine.renderer = BackendKind::Cpu;
    let mut est = Estimator::new(config).unwrap();
    let adapter = est.adapter().unwrap();
    if std::thread::available_parallelism().map_or(1, |n| n.get()) > 1 {
        assert!(adapter.contains("threads"), "{adapter}");
    }
    let robot = est.robot().clone();
    let frame = LoadedFrame::read(&robot, &fixture("realsense/000042.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    let (mut out, mut state) = (Estimate::default(), Estimate::default());
    for pass in 0..2 {
        ALLOCATIONS.store(0, Ordering::SeqCst);
        ARMED.store(pass == 1, Ordering::SeqCst);
        est.estimate_into(&obs, &mut out).unwrap();
        ARMED.store(false, Ordering::SeqCst);
        // (`Estimate`'s derived `clone_from` allocates: outside the count.)
        state.clone_from(&out);
        ARMED.store(pass == 1, Ordering::SeqCst);
        est.track_into(&obs, &mut state).unwrap();
        ARMED.store(false, Ordering::SeqCst);
    }
    assert_eq!(
        ALLOCATIONS.load(Ordering::SeqCst),
        0,
        "allocations on some thread ({} on the calling one)",
        MINE.load(Ordering::SeqCst)
    );
    // The counter counts every thread: an allocation on another thread is seen.
    let (all, mine) = (
        ALLOCATIONS.load(Ordering::SeqCst),
        MINE.load(Ordering::SeqCst),
    );
    std::thread::scope(|s| {
        s.spawn(|| {
            ARMED.store(true, Ordering::SeqCst);
            std::hint::black_box(vec![0u8; 32]);
            ARMED.store(false, Ordering::SeqCst);
        });
    });
    let others = ALLOCATIONS.load(Ordering::SeqCst) - all - (MINE.load(Ordering::SeqCst) - mine);
    assert!(others >= 1, "another thread's allocation was not counted");
}
