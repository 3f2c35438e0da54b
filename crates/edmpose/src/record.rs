//! An [`Estimate`] as plain named data: what `edmpose estimate --json` prints and the Python
//! package returns. Joints are keyed by name in chain order, angles in radians, σ's in degrees
//! (millimetres for prismatic held joints), the camera as a row-major 4×4 `camera_from_base`.
//! It serializes with serde (and deserializes, for tests and tools reading the JSON back).

use indexmap::IndexMap;
use serde::{Deserialize, Serialize};

use crate::estimator::{Estimate, Estimator};
use crate::frame::matrix_rows;

/// One estimate by name. See the README's "Output" section for each field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimateRecord {
    /// Chain joints, radians, chain order.
    pub joints: IndexMap<String, f64>,
    /// Held (off-chain) joints: metres for prismatic, radians for revolute.
    pub held_joints: IndexMap<String, f64>,
    /// The camera pose, row-major 4×4, metres.
    pub camera_from_base: [[f64; 4]; 4],
    /// The joints the evidence determines (σ at most the observed bound, no competitor).
    pub observed_joints: Vec<String>,
    /// 1σ of chain joints and revolute held joints, degrees.
    pub uncertainty_deg: IndexMap<String, f64>,
    /// 1σ of prismatic held joints, millimetres.
    pub uncertainty_mm: IndexMap<String, f64>,
    /// Configurations within the noise of the estimate.
    pub ambiguities: Vec<AmbiguityRecord>,
    /// With an unknown camera: 1σ of its rotation and translation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_uncertainty: Option<CameraUncertainty>,
    /// Render-and-compare iterations run.
    pub iterations: usize,
    /// Where the refinement started (`regressor`, `mid-range`, `random`, `truth`).
    pub init: String,
    /// `gn` or `fd`.
    pub solver: String,
    /// How this estimate was made: `initialized`, `tracked` or `reinitialized`.
    pub source: String,
    /// Stage timings.
    pub timing_ms: TimingRecord,
    /// What the refinement rendered (with iterations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub renders: Option<RenderRecord>,
    /// Where the refinement's time and renders went, per stage that ran (with iterations):
    /// `starts`, `prepare`, `gauge`, `singular`, `multi_start`, `held`, `tip`, `steps`,
    /// `native_twins`, `confidence`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stages: Option<IndexMap<String, StageRecord>>,
    /// The renderer's adapter (with iterations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub renderer: Option<String>,
    /// The refinement's objective before the first iteration and after each (with
    /// iterations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<Vec<f64>>,
    /// What the refinement fitted: `mask`, `keypoints` or `nothing` (with iterations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refined_on: Option<String>,
    /// Rendered-vs-observed mask IoU before and after the refinement (mask refinements).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iou: Option<IouRecord>,
}

/// A competitor within the noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmbiguityRecord {
    /// The joints it changes.
    pub joints: Vec<String>,
    /// Their values in the alternative, radians.
    pub alternative: IndexMap<String, f64>,
    /// How much worse it explains the evidence, in noise σ's (negative: better).
    pub objective_gap: f64,
}

/// 1σ of an estimated camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraUncertainty {
    /// Rotation, degrees.
    pub rotation_deg: f64,
    /// Translation, millimetres.
    pub translation_mm: f64,
}

/// Stage timings, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimingRecord {
    /// The start (keypoint initializer).
    pub initializer: f64,
    /// The refinement, confidence included.
    pub refine: f64,
    /// Drawing the overlay (the CLI's `--overlay`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub overlay: Option<f64>,
    /// The whole call as its caller measured it (the CLI: reading the frame to printing).
    pub total: f64,
}

/// Renders and pixels of one refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RenderRecord {
    /// Renders of every link.
    pub full: usize,
    /// Renders of the moving links over a layer of the still ones.
    pub partial: usize,
    /// Pixels those renders could touch.
    pub pixels: u64,
}

/// One refinement stage's cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// Wall time, milliseconds.
    pub ms: f64,
    /// Renders of every link.
    pub full: usize,
    /// Layered renders.
    pub partial: usize,
}

/// Mask IoU before and after.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IouRecord {
    /// Before the first iteration.
    pub initial: f64,
    /// After the last.
    pub r#final: f64,
}

impl EstimateRecord {
    /// The record of `est`, made by `estimator`; `timing_ms.total` is the estimator's own
    /// time (initializer + refinement) until the caller sets it.
    ///
    /// ```
    /// # use edmpose::{Estimator, EstimatorConfig, Observation, EstimateRecord};
    /// # let mut config = EstimatorConfig::new(edmpose::default_robot_urdf());
    /// # config.iterations = 0;
    /// # let mut estimator = Estimator::new(config)?;
    /// # let frame = edmpose::frame::LoadedFrame::read(
    /// #     estimator.robot(), &edmpose::assets_dir().join("examples/000000.json"), None)?;
    /// # let obs = Observation { pixels: &frame.pixels, intrinsics: &frame.intrinsics,
    /// #     mask: None, camera_from_base: None };
    /// let est = estimator.estimate(&obs)?;
    /// let record = EstimateRecord::new(&estimator, &est);
    /// assert_eq!(record.joints["panda_joint2"], est.joints[1]);
    /// assert_eq!(record.camera_from_base[3], [0.0, 0.0, 0.0, 1.0]);
    /// assert!(record.renders.is_none()); // no refinement ran
    /// # Ok::<(), edmpose::Error>(())
    /// ```
    pub fn new(estimator: &Estimator, est: &Estimate) -> Self {
        let robot = estimator.robot();
        let model = &robot.model;
        let names = model.joint_names();
        let by_name = |values: &[f64]| -> IndexMap<String, f64> {
            names
                .iter()
                .zip(values)
                .map(|(n, v)| (n.to_string(), *v))
                .collect()
        };
        let mut uncertainty_deg = by_name(
            &est.joint_sigma
                .iter()
                .map(|s| s.to_degrees())
                .collect::<Vec<_>>(),
        );
        let mut uncertainty_mm = IndexMap::new();
        for (h, s) in model.held_joints().iter().zip(&est.held_sigma) {
            if h.prismatic {
                uncertainty_mm.insert(h.name.clone(), s * 1000.0);
            } else {
                uncertainty_deg.insert(h.name.clone(), s.to_degrees());
            }
        }
        let ambiguities = est
            .ambiguities
            .iter()
            .map(|a| AmbiguityRecord {
                joints: a.joints.iter().map(|&i| names[i].to_string()).collect(),
                alternative: a
                    .joints
                    .iter()
                    .map(|&i| (names[i].to_string(), a.alternative[i]))
                    .collect(),
                objective_gap: a.objective_gap,
            })
            .collect();
        let config = estimator.config();
        let refined = est.iterations > 0;
        Self {
            joints: by_name(&est.joints),
            held_joints: model
                .held_joints()
                .iter()
                .zip(&est.held)
                .map(|(h, v)| (h.name.clone(), *v))
                .collect(),
            camera_from_base: matrix_rows(&est.camera_from_base),
            observed_joints: names
                .iter()
                .zip(&est.observed)
                .filter(|(_, &o)| o)
                .map(|(n, _)| n.to_string())
                .collect(),
            uncertainty_deg,
            uncertainty_mm,
            ambiguities,
            camera_uncertainty: est.camera_sigma.map(|(r, t)| CameraUncertainty {
                rotation_deg: r.to_degrees(),
                translation_mm: t * 1000.0,
            }),
            iterations: est.iterations,
            init: config.init.as_str().to_string(),
            solver: config.refine.solver.as_str().to_string(),
            source: est.source.as_str().to_string(),
            timing_ms: TimingRecord {
                initializer: est.timing.initializer_ms,
                refine: est.timing.refine_ms,
                overlay: None,
                total: est.timing.initializer_ms + est.timing.refine_ms,
            },
            renders: refined.then_some(RenderRecord {
                full: est.renders.full,
                partial: est.renders.partial,
                pixels: est.renders.pixels,
            }),
            stages: refined.then(|| {
                est.stages
                    .iter()
                    .filter(|(_, c)| c.ms > 0.0 || c.renders.full + c.renders.partial > 0)
                    .map(|(s, c)| {
                        (
                            s.name().to_string(),
                            StageRecord {
                                ms: c.ms,
                                full: c.renders.full,
                                partial: c.renders.partial,
                            },
                        )
                    })
                    .collect()
            }),
            renderer: if refined { estimator.adapter() } else { None },
            objective: refined.then(|| est.objective.clone()),
            refined_on: refined.then(|| est.refined_on.as_str().to_string()),
            iou: match (refined, est.iou_initial, est.iou_final) {
                (true, Some(initial), Some(r#final)) => Some(IouRecord { initial, r#final }),
                _ => None,
            },
        }
    }
}

/// Deserialize an `f64` that JSON may hold as `null` (serde_json writes NaN as `null`), as
/// NaN: for `#[serde(deserialize_with = "f64_or_nan")]` on fields that can be NaN.
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}
