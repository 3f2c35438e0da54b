//! The JSON documents `eval --json` and `track --json` write, as types: the commands build
//! them, tests read them back. (`estimate --json` prints the library's
//! [`edmpose::EstimateRecord`].)

use edmpose::record::f64_or_nan;
use serde::{Deserialize, Serialize};

use crate::score::ResultRow;

/// `eval --json`: one entry per dataset × start.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalDoc {
    pub datasets: Vec<EvalDataset>,
}

/// One dataset evaluated from one start.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalDataset {
    pub path: String,
    /// `regressor`, `mid-range`, `random` or `truth`.
    pub init: String,
    /// `gn` or `fd`.
    pub solver: String,
    /// `known` (`--camera-pose`) or `unknown`.
    pub camera: String,
    pub frames: usize,
    pub skipped: usize,
    /// One row per iteration count.
    pub results: Vec<ResultRow>,
    /// Per iteration count, every scored frame.
    pub per_frame: Vec<PerFrameRun>,
}

/// The frames of one iteration count.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerFrameRun {
    pub iterations: usize,
    pub frames: Vec<PerFrame>,
}

/// One frame's errors and confidence, chain order.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerFrame {
    pub frame: String,
    pub error_deg: Vec<f64>,
    pub sigma_deg: Vec<f64>,
    pub observed: Vec<bool>,
    pub ambiguous: Vec<bool>,
    pub noise: NoiseRecord,
    /// With `eval --mask-iou`: the estimate's and the ground truth's IoU with the observed
    /// mask at its own resolution.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_iou: Option<crate::score::MaskIou>,
}

/// The frame's noise model as the estimate saw it.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct NoiseRecord {
    #[serde(deserialize_with = "f64_or_nan")]
    pub silhouette_px: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub inflation: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub keypoint_px: f64,
    pub contour_pixels: usize,
    /// The mask's boundary offset taken out, refinement pixels (0: none significant).
    #[serde(default)]
    pub boundary_offset_px: f64,
    /// The keypoints' noise the initializer's fit showed, image pixels (NaN: not measured),
    /// and the share of the keypoint term's configured weight the refinement used.
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub start_keypoint_px: f64,
    #[serde(default = "one")]
    pub keypoint_weight: f64,
}

fn nan() -> f64 {
    f64::NAN
}

fn one() -> f64 {
    1.0
}

impl From<edmpose::refine::NoiseModel> for NoiseRecord {
    fn from(n: edmpose::refine::NoiseModel) -> Self {
        Self {
            silhouette_px: n.silhouette_px,
            inflation: n.inflation,
            keypoint_px: n.keypoint_px,
            contour_pixels: n.contour_pixels,
            boundary_offset_px: n.boundary_offset_px,
            start_keypoint_px: n.start_keypoint_px,
            keypoint_weight: n.keypoint_weight,
        }
    }
}

/// `track --json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackDoc {
    pub dataset: String,
    pub summary: TrackSummary,
    pub frames: Vec<TrackFrame>,
}

/// The video's totals.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackSummary {
    pub frames: usize,
    pub skipped: usize,
    pub reinitialized: usize,
    #[serde(deserialize_with = "f64_or_nan")]
    pub mae_deg_all: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub ms_mean: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub ms_p50: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub ms_p99: f64,
    /// Mean over the frames refined from the previous one.
    #[serde(deserialize_with = "f64_or_nan")]
    pub tracked_ms_mean: f64,
}

/// One frame of the video.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackFrame {
    pub frame: String,
    /// `initialized`, `tracked` or `reinitialized`.
    pub source: String,
    pub ms: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub mae_deg_all: f64,
    pub joint_error_deg: Vec<f64>,
    /// Mask IoU after the refinement (none without a mask).
    pub iou: Option<f64>,
    /// RMS distance of the estimate's keypoints from the observed ones, image pixels (none
    /// when no keypoint is observed).
    #[serde(default)]
    pub keypoint_rms_px: Option<f64>,
    /// Each chain joint's 1σ, degrees (as `estimate --json`'s `uncertainty_deg`).
    #[serde(default)]
    pub sigma_deg: Vec<f64>,
    /// Whether each chain joint is reported observed (σ under the threshold, no open
    /// ambiguity).
    #[serde(default)]
    pub observed: Vec<bool>,
}
