//! Scoring estimates against ground truth, per frame and per dataset.

use serde::{Deserialize, Serialize};

use edmpose::frame::LoadedFrame;
use edmpose::robot::{angle_difference, forward_kinematics, KinematicsData};
use edmpose::{Error, Estimate, Robot};

/// One frame's errors.
#[derive(Debug, Clone)]
pub struct FrameScore {
    /// Absolute wrapped joint errors, degrees, chain order.
    pub joint_error_deg: Vec<f64>,
    /// Mean over the joints the estimate reports observed, degrees (NaN when none is).
    pub observed_mae_deg: f64,
    /// The same, for the best of the estimate's exact keypoint aliases (the Panda's shoulder
    /// flip): what keypoints can determine at all. Diagnostic; the truth only picks the alias.
    pub observed_mae_deg_up_to_alias: f64,
    /// Mean distance of the estimated keypoints (camera frame) from the true ones, mm.
    pub add_mm: f64,
    /// Per held joint (model order): the absolute error, mm for prismatic and degrees for
    /// revolute joints, where the frame lists the true value.
    pub held_error: Vec<Option<f64>>,
    pub ms: f64,
    /// Milliseconds by stage: the initializer, then each refinement stage that cost time
    /// ([`edmpose::refine::Stage`] order).
    pub stage_ms: Vec<(&'static str, f64)>,
    /// The estimate's 1σ per joint, degrees, and whether it reported the joint observed.
    pub sigma_deg: Vec<f64>,
    pub observed: Vec<bool>,
    /// The frame's noise as the estimate saw it.
    pub noise: edmpose::refine::NoiseModel,
    /// Per joint: whether a competitor within the noise changes it.
    pub ambiguous: Vec<bool>,
    /// With `eval --mask-iou`: the estimate's and the ground truth's IoU with the observed
    /// mask at its own resolution (full meshes).
    pub mask_iou: Option<MaskIou>,
}

/// One estimate's and the truth's overlap with the observed mask, and the mask's vote where
/// their silhouettes differ.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct MaskIou {
    pub estimate: f64,
    pub truth: f64,
    /// Pixels where the estimate's silhouette and the truth's differ, and of those, the ones
    /// where the mask agrees with the truth.
    pub differ_px: usize,
    pub truth_px: usize,
}

impl MaskIou {
    /// Which the mask prefers where the two silhouettes differ: `Some(true)` the truth,
    /// `Some(false)` the estimate, `None` neither. The refiner's own test for the hand's twins
    /// at the image's resolution ([`edmpose::refine::pixel_vote_sigmas`]: runs of 4 pixels
    /// counted once), decided beyond [`edmpose::refine::AMBIGUOUS_SIGMAS`].
    pub fn prefers_truth(&self) -> Option<bool> {
        let gap = edmpose::refine::pixel_vote_sigmas(
            self.truth_px,
            self.differ_px.saturating_sub(self.truth_px),
        );
        (gap.abs() > edmpose::refine::AMBIGUOUS_SIGMAS).then_some(gap > 0.0)
    }
}

/// With `eval --mask-iou`: the result's failures (a joint before the last more than
/// [`FAILURE_DEG`] off, or the last more than [`WRONG_DEG`]) split by what the observed mask
/// prefers where the estimate's and the truth's silhouettes differ ([`MaskIou::prefers_truth`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct FailureSplit {
    pub failures: usize,
    /// The truth fits the mask better: the search lost it.
    pub truth_fits_better: usize,
    /// The estimate fits the mask better: the evidence prefers the wrong answer.
    pub estimate_fits_better: usize,
    /// Neither, beyond the pixels' own noise: the mask cannot tell them apart.
    pub tie: usize,
}

/// A joint before the last this far off (degrees) makes the frame a failure for
/// [`FailureSplit`] (the last joint, the hand's turn, at [`WRONG_DEG`]).
pub const FAILURE_DEG: f64 = 10.0;

/// Whether a frame with these joint errors (degrees, chain order) is a failure for
/// [`FailureSplit`].
pub fn is_failure(errors: &[f64]) -> bool {
    errors
        .split_last()
        .is_some_and(|(last, rest)| *last > WRONG_DEG || rest.iter().any(|&e| e > FAILURE_DEG))
}

/// Score an estimate of one frame (`aliases`: the estimate's exact keypoint aliases; `ms`:
/// what it cost).
pub fn score_frame(
    robot: &Robot,
    frame: &LoadedFrame,
    estimate: &Estimate,
    aliases: &[Vec<f64>],
    ms: f64,
) -> Result<FrameScore, Error> {
    let Estimate {
        joints,
        held,
        camera_from_base,
        observed,
        ..
    } = estimate;
    let truth = frame.true_joints(robot)?;
    let errors = |q: &[f64]| -> Vec<f64> {
        q.iter()
            .zip(&truth)
            .map(|(a, b)| angle_difference(*a, *b).abs().to_degrees())
            .collect()
    };
    let observed_mean = |e: &[f64]| -> f64 {
        let obs: Vec<f64> = e
            .iter()
            .zip(observed)
            .filter(|(_, &o)| o)
            .map(|(e, _)| *e)
            .collect();
        if obs.is_empty() {
            f64::NAN
        } else {
            obs.iter().sum::<f64>() / obs.len() as f64
        }
    };
    let joint_error_deg = errors(joints);
    let observed_mae_deg = observed_mean(&joint_error_deg);
    let observed_mae_deg_up_to_alias = aliases
        .iter()
        .map(|a| observed_mean(&errors(a)))
        .fold(observed_mae_deg, f64::min);
    // ADD: estimated keypoints in the camera frame vs the truth.
    let true_cam = frame.true_camera_from_base(robot)?;
    let mut data = KinematicsData::new(&robot.model);
    forward_kinematics(&robot.model, &mut data, &truth)?;
    let true_pts: Vec<_> = robot
        .keypoint_links
        .iter()
        .map(|&l| true_cam * data.link_origin(l))
        .collect();
    forward_kinematics(&robot.model, &mut data, joints)?;
    let add_mm = robot
        .keypoint_links
        .iter()
        .zip(&true_pts)
        .map(|(&l, t)| (camera_from_base * data.link_origin(l) - t).norm())
        .sum::<f64>()
        / true_pts.len() as f64
        * 1000.0;
    let held_error = frame
        .listed_held(robot)
        .iter()
        .zip(robot.model.held_joints())
        .enumerate()
        .map(|(k, (truth, h))| {
            let (t, e) = ((*truth)?, *held.get(k)?);
            Some(if h.prismatic {
                (e - t).abs() * 1000.0
            } else {
                angle_difference(e, t).abs().to_degrees()
            })
        })
        .collect();
    Ok(FrameScore {
        joint_error_deg,
        observed_mae_deg,
        observed_mae_deg_up_to_alias,
        add_mm,
        held_error,
        ms,
        stage_ms: std::iter::once(("initializer", estimate.timing.initializer_ms))
            .chain(estimate.stages.iter().map(|(s, c)| (s.name(), c.ms)))
            .collect(),
        sigma_deg: estimate
            .joint_sigma
            .iter()
            .map(|s| s.to_degrees())
            .collect(),
        observed: observed.clone(),
        noise: estimate.noise,
        ambiguous: (0..joints.len())
            .map(|i| estimate.ambiguities.iter().any(|a| a.joints.contains(&i)))
            .collect(),
        mask_iou: None,
    })
}

/// One row of a dataset's results (one iteration count).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ResultRow {
    pub iterations: usize,
    pub mae_deg: serde_json::Map<String, serde_json::Value>,
    /// Mean error over the joint estimates reported observed (σ within the threshold, no
    /// competitor), degrees: what a controller acting on `observed` gets.
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub mae_deg_observed: f64,
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub mae_deg_all: f64,
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub top50_mae_deg_observed: f64,
    /// Mean over frames of [`FrameScore::observed_mae_deg_up_to_alias`].
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub alias_mae_deg_observed: f64,
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub add_mm: f64,
    /// Per held joint: mean absolute error over the frames that list its truth, mm
    /// (prismatic) or degrees (revolute).
    pub held_joint_mae: serde_json::Map<String, serde_json::Value>,
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub ms_per_frame: f64,
    /// Mean milliseconds per frame by stage (`initializer`, then the refinement's stages
    /// that ran: `starts`, `prepare`, `gauge`, …, `confidence`).
    #[serde(default)]
    pub ms_per_stage: serde_json::Map<String, serde_json::Value>,
    /// Per joint: the fraction of frames whose error is within twice the reported σ (a
    /// calibrated σ gives about 0.95).
    pub calibration: serde_json::Map<String, serde_json::Value>,
    /// The fraction of joint estimates reported observed.
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub observed_fraction: f64,
    /// Mean error over the joint estimates reported not observed (degrees; NaN when none).
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub mae_deg_unobserved: f64,
    /// Of the joint estimates more than [`WRONG_DEG`] off, the fraction reported not observed
    /// (NaN when none is that far off).
    #[serde(deserialize_with = "edmpose::record::f64_or_nan")]
    pub wrong_flagged_fraction: f64,
    /// With `eval --mask-iou` (over the frames it scored): the failures and how many of them
    /// the truth fits the mask better.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure_split: Option<FailureSplit>,
}

/// A joint estimate this far off (degrees) is wrong, not merely imprecise: the confidence
/// must flag it.
pub const WRONG_DEG: f64 = 30.0;

/// Aggregate frame scores into a result row.
pub fn aggregate(robot: &Robot, iterations: usize, scores: &[FrameScore]) -> ResultRow {
    let n = scores.len().max(1) as f64;
    let dof = robot.model.dof();
    let mut mae_deg = serde_json::Map::new();
    let mut all = 0.0;
    for (i, j) in robot.model.joints().iter().enumerate() {
        let m = scores.iter().map(|s| s.joint_error_deg[i]).sum::<f64>() / n;
        all += m;
        mae_deg.insert(j.name.clone(), serde_json::json!(m));
    }
    // Frames with no observed joint have no observed error.
    let mut per_frame: Vec<f64> = scores
        .iter()
        .map(|s| s.observed_mae_deg)
        .filter(|e| e.is_finite())
        .collect();
    per_frame.sort_by(f64::total_cmp);
    let half = per_frame.len().div_ceil(2).max(1);
    let mut held_joint_mae = serde_json::Map::new();
    for (k, h) in robot.model.held_joints().iter().enumerate() {
        let e: Vec<f64> = scores
            .iter()
            .filter_map(|s| s.held_error.get(k).copied().flatten())
            .collect();
        if !e.is_empty() {
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            held_joint_mae.insert(h.name.clone(), serde_json::json!(mean));
        }
    }
    let mut calibration = serde_json::Map::new();
    for (i, j) in robot.model.joints().iter().enumerate() {
        let within = scores
            .iter()
            .filter(|s| s.joint_error_deg[i] <= 2.0 * s.sigma_deg[i])
            .count();
        calibration.insert(j.name.clone(), serde_json::json!(within as f64 / n));
    }
    let pairs = || {
        scores
            .iter()
            .flat_map(|s| s.joint_error_deg.iter().zip(&s.observed))
    };
    let total = pairs().count().max(1) as f64;
    let observed_count = pairs().filter(|(_, &o)| o).count();
    let unobserved: Vec<f64> = pairs().filter(|(_, &o)| !o).map(|(e, _)| *e).collect();
    let wrong: Vec<bool> = pairs()
        .filter(|(e, _)| **e > WRONG_DEG)
        .map(|(_, &o)| !o)
        .collect();
    let mean_or_nan = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let scored: Vec<(&FrameScore, MaskIou)> = scores
        .iter()
        .filter_map(|s| s.mask_iou.map(|m| (s, m)))
        .collect();
    let failure_split = (!scored.is_empty()).then(|| {
        let failed = || {
            scored
                .iter()
                .filter(|(s, _)| is_failure(&s.joint_error_deg))
        };
        let prefers = |p: Option<bool>| failed().filter(|(_, m)| m.prefers_truth() == p).count();
        FailureSplit {
            failures: failed().count(),
            truth_fits_better: prefers(Some(true)),
            estimate_fits_better: prefers(Some(false)),
            tie: prefers(None),
        }
    });
    ResultRow {
        failure_split,
        calibration,
        observed_fraction: observed_count as f64 / total,
        mae_deg_unobserved: mean_or_nan(&unobserved),
        wrong_flagged_fraction: if wrong.is_empty() {
            f64::NAN
        } else {
            wrong.iter().filter(|&&f| f).count() as f64 / wrong.len() as f64
        },
        iterations,
        mae_deg,
        mae_deg_observed: pairs().filter(|(_, &o)| o).map(|(e, _)| *e).sum::<f64>()
            / observed_count.max(1) as f64,
        mae_deg_all: all / dof as f64,
        top50_mae_deg_observed: per_frame.iter().take(half).sum::<f64>() / half as f64,
        alias_mae_deg_observed: {
            let v: Vec<f64> = scores
                .iter()
                .map(|s| s.observed_mae_deg_up_to_alias)
                .filter(|e| e.is_finite())
                .collect();
            mean_or_nan(&v)
        },
        add_mm: scores.iter().map(|s| s.add_mm).sum::<f64>() / n,
        held_joint_mae,
        ms_per_frame: scores.iter().map(|s| s.ms).sum::<f64>() / n,
        ms_per_stage: {
            let mut m = serde_json::Map::new();
            if let Some(first) = scores.first() {
                for (k, (name, _)) in first.stage_ms.iter().enumerate() {
                    let mean = scores.iter().map(|s| s.stage_ms[k].1).sum::<f64>() / n;
                    if mean > 0.0 {
                        m.insert(name.to_string(), serde_json::json!(mean));
                    }
                }
            }
            m
        },
    }
}

#[cfg(test)]
mod tests {
    use super::{is_failure, MaskIou};

    /// A failure: a joint before the last more than 10° off, or the last more than 30°.
    #[test]
    fn failures_are_a_joint_past_its_bound() {
        assert!(!is_failure(&[9.9, 0.0, 29.9]));
        assert!(is_failure(&[10.1, 0.0, 0.0]));
        assert!(is_failure(&[0.0, 0.0, 30.1]));
        assert!(!is_failure(&[]));
    }

    /// The mask's vote where the silhouettes differ decides only beyond twice the spread of
    /// a fair coin over runs of 4 pixels: 2·√(4·differ) = 40 of 100 differing pixels.
    #[test]
    fn the_masks_vote_needs_more_than_the_pixels_noise() {
        let vote = |differ_px, truth_px| {
            MaskIou {
                estimate: 0.0,
                truth: 0.0,
                differ_px,
                truth_px,
            }
            .prefers_truth()
        };
        assert_eq!(vote(100, 71), Some(true)); // margin 42 > 40
        assert_eq!(vote(100, 70), None); // margin 40
        assert_eq!(vote(100, 29), Some(false));
        assert_eq!(vote(0, 0), None);
        assert_eq!(vote(16, 16), None); // margin 16 = 2·√64
        assert_eq!(vote(17, 17), Some(true));
    }
}
