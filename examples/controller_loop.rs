//! A controller's loop: one `Estimator` built up front, then a frame every `1/rate` seconds —
//! the first estimated, the rest tracked in place from the previous estimate
//! (`estimate_into`/`track_into`: no allocation per frame with the CPU renderer) — and
//! latency percentiles at the end. Frames come from a DREAM-format folder (masks beside them;
//! e.g. one written by `edmpose synth-sequence`).
//!
//! ```sh
//! cargo run --release -- synth-sequence --like assets/examples/000000.json --out /tmp/seq
//! cargo run --release --example controller_loop -- /tmp/seq 10 [gpu|cpu]
//! ```

use std::time::{Duration, Instant};

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::{default_robot_urdf, Estimate, Estimator, EstimatorConfig, Observation, Source};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or("usage: controller_loop DIR [RATE_HZ] (DIR: DREAM frames with masks)")?;
    let rate_hz: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10.0);
    let renderer: edmpose::render::BackendKind = args.next().as_deref().unwrap_or("gpu").parse()?;
    let period = Duration::from_secs_f64(1.0 / rate_hz);

    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.refine.renderer = renderer;
    let mut estimator = Estimator::new(config)?;
    let robot = estimator.robot().clone();
    let frames = edmpose::dataset::list_frames(std::path::Path::new(&dir))?;
    // The estimate, updated in place each frame (its buffers reused).
    let mut state = Estimate::default();
    let mut started = false;
    let (mut latency_ms, mut overruns, mut lost) = (Vec::new(), 0, 0);
    let mut next_tick = Instant::now();
    for path in &frames {
        // In a real controller the frame arrives from the camera; here it is read from disk,
        // outside the timed part.
        let frame = LoadedFrame::read(&robot, path, None)?;
        let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).ok();
        let obs = Observation {
            pixels: &frame.pixels,
            intrinsics: &frame.intrinsics,
            mask: mask.as_deref(),
            camera_from_base: None,
        };
        let t = Instant::now();
        let result = if started {
            estimator.track_into(&obs, &mut state)
        } else {
            estimator.estimate_into(&obs, &mut state)
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(()) => {
                if state.source == Source::Reinitialized {
                    lost += 1;
                }
                latency_ms.push(ms);
                started = true;
            }
            // A bad frame: keep the last estimate and go on, as a controller must.
            Err(err) => eprintln!("{}: {err}", path.display()),
        }
        next_tick += period;
        match next_tick.checked_duration_since(Instant::now()) {
            Some(wait) => std::thread::sleep(wait),
            None => {
                overruns += 1;
                next_tick = Instant::now();
            }
        }
    }
    let first = latency_ms.first().copied().unwrap_or(f64::NAN);
    let mut tracked: Vec<f64> = latency_ms.iter().skip(1).copied().collect();
    tracked.sort_by(f64::total_cmp);
    let pct = |p: f64| -> f64 {
        if tracked.is_empty() {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * tracked.len() as f64).ceil() as usize;
        tracked[rank.clamp(1, tracked.len()) - 1]
    };
    println!(
        "{} frames at {rate_hz} Hz: first (initializer + 3 iterations) {first:.1} ms; tracked p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms; {overruns} overruns, {lost} re-initializations",
        latency_ms.len(),
        pct(50.0),
        pct(90.0),
        pct(99.0),
        pct(100.0)
    );
    if started {
        let e = &state;
        println!(
            "last estimate: joints {:?} (rad), IoU {:.3}",
            e.joints
                .iter()
                .map(|v| (v * 1e4).round() / 1e4)
                .collect::<Vec<_>>(),
            e.iou_final.unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
