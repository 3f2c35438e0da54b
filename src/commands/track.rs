//! `edmpose track`: a folder's frames in order as a video.

use super::observation;
use crate::args::InitArgs;
use anyhow::{Context, Result};
use edmpose::frame::LoadedFrame;
use edmpose::Robot;

/// Percentile `p` (0–100) of `v` (sorted in place; nearest rank).
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

pub fn track(
    robot: &Robot,
    args: &InitArgs,
    dir: &std::path::Path,
    track_iterations: usize,
    json_out: Option<&std::path::Path>,
) -> Result<()> {
    let iterations = args.iterations(&[3]);
    let inits = args.inits();
    let [init] = inits[..] else {
        return Err(edmpose::Error::Input("track takes one --init".into()).into());
    };
    let mut estimator = {
        let mut e = args.estimator(robot, init, &iterations)?;
        e.config_mut().track_iterations = track_iterations;
        e
    };
    let frames = edmpose::dataset::list_frames(dir)?;
    let mut previous: Option<edmpose::Estimate> = None;
    let (mut rows, mut skipped, mut ms, mut errs) = (Vec::new(), 0usize, Vec::new(), Vec::new());
    let mut reinit = 0usize;
    println!(
        "{:>8} {:>14} {:>9} {:>10} {:>7}",
        "frame", "source", "ms", "error °", "IoU"
    );
    for path in &frames {
        let result = (|| -> Result<(edmpose::Estimate, f64, Vec<f64>)> {
            let frame = LoadedFrame::read(robot, path, None)?;
            let camera_from_base = args.camera_pose(robot, &frame)?;
            let mask = args.mask(&frame)?;
            let obs = observation(&frame, mask.as_deref(), camera_from_base);
            let t = std::time::Instant::now();
            let est = match &previous {
                Some(p) => estimator.track(&obs, p),
                None => estimator.estimate(&obs),
            }
            .with_context(|| format!("estimating {}", path.display()))?;
            let elapsed = t.elapsed().as_secs_f64() * 1e3;
            let score = crate::score::score_frame(
                robot,
                &frame,
                &est,
                &estimator.aliases_of(&est.joints),
                elapsed,
            )?;
            Ok((est, elapsed, score.joint_error_deg))
        })();
        match result {
            Ok((est, elapsed, joint_err)) => {
                let err = joint_err.iter().sum::<f64>() / joint_err.len().max(1) as f64;
                let name = path
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                println!(
                    "{name:>8} {:>14} {elapsed:>9.1} {err:>10.2} {:>7.3}",
                    est.source.as_str(),
                    est.iou_final.unwrap_or(f64::NAN)
                );
                if est.source == edmpose::Source::Reinitialized {
                    reinit += 1;
                }
                rows.push(crate::output::TrackFrame {
                    frame: name.to_string(),
                    source: est.source.as_str().to_string(),
                    ms: elapsed,
                    mae_deg_all: err,
                    joint_error_deg: joint_err,
                    iou: est.iou_final,
                    keypoint_rms_px: Some(est.keypoint_rms_px).filter(|r| r.is_finite()),
                    sigma_deg: est.joint_sigma.iter().map(|s| s.to_degrees()).collect(),
                    observed: est.observed.clone(),
                });
                ms.push(elapsed);
                errs.push(err);
                previous = Some(est);
            }
            Err(e) => {
                skipped += 1;
                eprintln!("warning: skipping {}: {e:#}", path.display());
            }
        }
    }
    let tracked_ms: Vec<f64> = rows
        .iter()
        .filter(|r| r.source == "tracked")
        .map(|r| r.ms)
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let summary = crate::output::TrackSummary {
        frames: rows.len(),
        skipped,
        reinitialized: reinit,
        mae_deg_all: mean(&errs),
        ms_mean: mean(&ms),
        ms_p50: percentile(&mut ms.clone(), 50.0),
        ms_p99: percentile(&mut ms.clone(), 99.0),
        tracked_ms_mean: mean(&tracked_ms),
    };
    println!(
        "{} frames ({skipped} skipped, {reinit} re-initialized): mean error {:.2}°, {:.1} ms per frame (p50 {:.1}, p99 {:.1}; tracked frames {:.1})",
        rows.len(),
        mean(&errs),
        mean(&ms),
        summary.ms_p50,
        summary.ms_p99,
        mean(&tracked_ms)
    );
    if let Some(path) = json_out {
        let doc = crate::output::TrackDoc {
            dataset: dir.display().to_string(),
            summary,
            frames: rows,
        };
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
