//! The keypoint initializer: regressor → cMDS → IK layer, then a multi-hypothesis keypoint
//! fit (Levenberg–Marquardt on the reprojection of the FK keypoints) and PnP. By concern:
//! this module holds the types, the set-up and the pipeline (`estimate_into`); what keypoints
//! can tell is the geometry crate's `Observability`; `regressor.rs` the paper's path,
//! `mirror.rs` the mirror hypothesis, `hypotheses.rs` the fitted starts, depth flips, basin
//! hopping and rescue starts, `alternatives.rs` the distinct near-best fits, `workers.rs` the
//! helper threads a batch of independent hypotheses is spread over.

use edmpose_geometry::edm::unpack_upper;
use std::sync::Arc;

use edmpose_geometry::ik_layer::ik_layer_into;
use edmpose_geometry::keypoint_fit::{
    fit_keypoints_in, Damping, FitOptions, FitWorkspace, KeypointObservation,
};
use edmpose_geometry::mds::MdsWorkspace;
use edmpose_geometry::Observability;
use edmpose_geometry::{
    apply_alias_into, rigid_fit, solve_pnp, solve_pnp_closed_form, wrap_into_limits,
    PinholeIntrinsics, PointSetModel, PoseError, StateList,
};
use edmpose_robot::{angle_difference, forward_kinematics, KinematicsData, RobotError, RobotModel};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, UnitQuaternion, Vector2, Vector3};

use crate::features::compute_features;
use crate::{FeatureError, Mlp, MlpScratch};

mod alternatives;
mod hypotheses;
pub use hypotheses::camera_above_base;
mod mirror;
mod regressor;
mod workers;
pub use workers::MAX_INIT_THREADS;

/// Settings of the initializer.
#[derive(Debug, Clone)]
pub struct InitializerConfig {
    /// Refine the regressor's estimate by fitting the keypoints (off: the paper's method).
    pub keypoint_fit: bool,
    /// Levenberg–Marquardt iterations per hypothesis, and for polishing the best.
    pub fit_iterations: usize,
    pub polish_iterations: usize,
    /// Try the "other side" of each joint (the depth-flip ambiguity) as extra hypotheses.
    pub flip_hypotheses: bool,
    /// Rounds of basin hopping from the best fit (each tries every joint's flip and the
    /// mirror, keeps what fits better; stops early when nothing does).
    pub hop_rounds: usize,
    /// When the best fit still reprojects worse than this (pixels RMS), it is in a wrong
    /// basin or the keypoints are noisy: try `rescue_starts` spread-out starts too, a clearly
    /// better fit (0.8× the RMS) replacing the best. The default is the keypoints' noise
    /// floor (0.5 px, as precise as annotations and detectors get: the refiner's
    /// `KEYPOINT_NOISE_FLOOR_PX`): a fit worse than exact keypoints can give may have missed.
    pub rescue_rms_px: f64,
    pub rescue_starts: usize,
    /// Above this best-fit RMS (pixels) the rescue's fits also join the pool the
    /// [`InitialEstimate::alternatives`] are chosen from: keypoints this noisy leave several
    /// basins within their noise, which the refinement's mask chooses among. Below it (a
    /// fit between the noise floor and this) only a clearly better rescue fit counts: as
    /// alternatives there they moved noisy frames both ways (README, "The challenges' losers
    /// weighed again": unknown-camera Azure 9.12 → 9.54°).
    pub rescue_alternatives_px: f64,
    /// How many [`InitialEstimate::alternatives`] to keep with a calibrated camera, with an
    /// unknown one, and how close to the best fit they must be (also within the keypoints'
    /// noise as the best fit implies it: `hypotheses::noise_consistent_rms`). An unknown
    /// camera leaves the fit three residual degrees of freedom of fourteen where a calibrated
    /// one leaves eight, so more basins reproject within the noise and the refinement's mask
    /// chooses among more (README, "The initializer's other basins, stepped").
    pub max_alternatives: usize,
    pub max_alternatives_unknown_camera: usize,
    pub alternative_rms_ratio: f64,
    pub alternative_margin_px: f64,
    /// With an unknown camera, keep only fits whose camera is on the robot's side of the
    /// base's mounting plane (the base frame's `z = 0`; `z` up), when any fit is. A robot
    /// bolted to a floor, table, wall or ceiling is seen from that side: the surface hides
    /// it from the other. The keypoints alone cannot tell: under perspective the arm's depth
    /// reflection (the camera looking up at the base from below the table) reprojects the
    /// keypoints as well as the truth, and on the dev sets it is a fifth of the best fits.
    /// Off for a robot seen from below its base (on a narrow pedestal, or through a glass
    /// table).
    pub camera_above_base: bool,
    /// Threads the independent hypotheses of an estimate (the starts' poses and fits, the
    /// rescue's fits) are spread over: the calling thread and persistent helpers, each with
    /// its own copy of the initializer (0: one per core; at most [`MAX_INIT_THREADS`]; 1:
    /// all on the calling thread). The estimate does not depend on it, bit for bit.
    pub threads: usize,
}

impl Default for InitializerConfig {
    fn default() -> Self {
        Self {
            keypoint_fit: true,
            fit_iterations: 12,
            polish_iterations: 25,
            flip_hypotheses: true,
            hop_rounds: 3,
            rescue_rms_px: 0.5,
            rescue_starts: 96,
            rescue_alternatives_px: 1.0,
            max_alternatives: 4,
            max_alternatives_unknown_camera: 8,
            alternative_rms_ratio: 1.5,
            alternative_margin_px: 1.0,
            camera_above_base: true,
            threads: 0,
        }
    }
}

/// Why an estimate could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InitError {
    #[error("expected {expected} keypoints (the model's input), got {got}")]
    KeypointCount { expected: usize, got: usize },
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("camera pose: {0}")]
    Pose(#[from] PoseError),
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("weights do not match the robot: {0}")]
    ModelMismatch(String),
    #[error("an initializer helper thread failed (a bug in edmpose)")]
    Worker,
}

/// What the initializer reads.
#[derive(Debug, Clone, Copy)]
pub struct KeypointInput<'a> {
    /// Pixels in the keypoint map's order; `None` for a missing keypoint.
    pub pixels: &'a [Option<Vector2<f64>>],
    pub intrinsics: &'a PinholeIntrinsics,
    /// A calibrated camera; `None` = unknown (estimated by PnP).
    pub camera_from_base: Option<Isometry3<f64>>,
}

/// The initializer's estimate.
#[derive(Debug, Clone)]
pub struct InitialEstimate {
    /// All chain joints, radians (unobserved ones at their documented default).
    pub joints: Vec<f64>,
    /// The regressor + cMDS + IK-layer joints, before the keypoint fit.
    pub regressor_joints: Vec<f64>,
    pub camera_from_base: Isometry3<f64>,
    /// Per chain joint: whether the input determines it.
    pub observed: Vec<bool>,
    /// The distance-geometric point set at `joints`, base frame, metres.
    pub points_in_base: Vec<Point3<f64>>,
    /// RMS keypoint reprojection error at the estimate, pixels.
    pub reprojection_rms_px: f64,
    /// Number of hypotheses the keypoint fit tried.
    pub hypotheses: usize,
    /// Other fits nearly as good (RMS within `alternative_rms_ratio` of the best, or
    /// `alternative_margin_px`) in different basins, best first: with noisy keypoints the
    /// best fit is not always the truth, and the silhouette can choose among these.
    pub alternatives: Vec<Alternative>,
    /// Alternatives' buffers not in use (so a reused estimate allocates none).
    spare: Vec<Alternative>,
}

/// A distinct keypoint fit the initializer also found.
#[derive(Debug, Clone)]
pub struct Alternative {
    pub joints: Vec<f64>,
    pub camera_from_base: Isometry3<f64>,
    pub rms_px: f64,
}

/// The keypoint initializer, built once per robot and model; reuses its buffers: after a
/// first estimate, [`Initializer::estimate_into`] allocates nothing.
#[derive(Debug, Clone)]
pub struct Initializer {
    model: RobotModel,
    /// Shared (not copied) with the keypoint observations the fits borrow.
    keypoint_links: Arc<[usize]>,
    point_set: PointSetModel,
    mlp: Mlp,
    mlp_scratch: MlpScratch,
    features: Vec<f32>,
    output: Vec<f32>,
    data: KinematicsData,
    /// The keypoint LM's buffers, reused by every hypothesis: one set per camera mode (the
    /// calibrated camera first) and one for the fixed fit, so no call resizes them.
    fit_ws: [FitWorkspace; 3],
    /// What keypoints can tell: observed joints with and without a calibrated camera, the
    /// camera's gauge joints, the exact aliases (the fit tries both members of each and
    /// breaks the tie with the regressor's estimate).
    observability: Observability,
    config: InitializerConfig,
    /// Every joint at its range midpoint.
    mid: Vec<f64>,
    /// The chain links the mirror fits (moved by a joint), by index.
    mirror_links: Vec<usize>,
    /// Fit options: the observed joints free (per camera mode), or nothing free.
    options_known: FitOptions,
    options_unknown: FitOptions,
    fixed_options: FitOptions,
    buffers: Buffers,
    scratch: Scratch,
    /// Helper threads for the batches of hypotheses (`config.threads`).
    workers: workers::Workers,
}

/// Buffers of the regressor, the mirror and PnP.
#[derive(Debug, Clone, Default)]
struct Buffers {
    packed: Vec<f64>,
    edm: DMatrix<f64>,
    mds: MdsWorkspace,
    mds_points: Vec<Point3<f64>>,
    angles: Vec<f64>,
    q_reg: Vec<f64>,
    mirror_targets: Vec<Point3<f64>>,
    mirror_points: Vec<Point3<f64>>,
    mirror_start: Vec<f64>,
    lm_q: Vec<f64>,
    lm_trial: Vec<f64>,
    lm_jac: Vec<Vector3<f64>>,
    lm_h: DMatrix<f64>,
    lm_g: DVector<f64>,
    lm_step: DVector<f64>,
    lm_factor: DMatrix<f64>,
    pnp_points: Vec<Point3<f64>>,
    pnp_pixels: Vec<Vector2<f64>>,
    /// A depth flip's joints while the starts are posed.
    flip: Vec<f64>,
}

/// The hypotheses of one estimate: starts, starts with their poses, every fit (the
/// alternatives are chosen from them), the first fits, a hop's candidates; the best joints,
/// one joint vector of scratch, the alternatives' order.
#[derive(Debug, Clone, Default)]
struct Scratch {
    starts: StateList,
    posed: StateList,
    pool: StateList,
    fits: StateList,
    cands: StateList,
    /// A basin hop's candidates' own cameras (score NaN: none), and the order its starts
    /// are fitted in (candidate, from its own camera).
    owned: StateList,
    hop_seq: Vec<(usize, bool)>,
    /// A batch of starts handed to [`Initializer::run_batch`], and its fits.
    batch: StateList,
    fitted: StateList,
    best_q: Vec<f64>,
    tmp: Vec<f64>,
    order: Vec<usize>,
}

impl Initializer {
    /// Build an initializer; the model's metadata must match the robot and keypoint map.
    pub fn new(
        model: RobotModel,
        keypoint_names: &[String],
        keypoint_links: Vec<usize>,
        point_set: PointSetModel,
        mlp: Mlp,
        config: InitializerConfig,
    ) -> Result<Self, InitError> {
        let info = mlp.info();
        let joint_names: Vec<String> = model.joint_names().iter().map(|s| s.to_string()).collect();
        if info.joints != joint_names {
            return Err(InitError::ModelMismatch(format!(
                "trained for joints [{}], the robot has [{}]",
                info.joints.join(", "),
                joint_names.join(", ")
            )));
        }
        if info.keypoints != keypoint_names {
            return Err(InitError::ModelMismatch(format!(
                "trained for keypoints [{}], the map has [{}]",
                info.keypoints.join(", "),
                keypoint_names.join(", ")
            )));
        }
        if info.num_points != point_set.num_points() {
            return Err(InitError::ModelMismatch(format!(
                "trained for {} points, the robot's point set has {}",
                info.num_points,
                point_set.num_points()
            )));
        }
        let observability = Observability::of(&model, &keypoint_links, &point_set)?;
        let dof = model.dof();
        let data = KinematicsData::new(&model);
        let options = |free: &[bool], free_pose: bool| FitOptions {
            free_joints: free.to_vec(),
            free_pose,
            iterations: config.fit_iterations,
        };
        let mirror_links = (0..model.links().len())
            .filter(|&l| model.links()[l].moved_by > 0 && model.is_on_chain(l))
            .collect();
        let m = point_set.joints_in_set();
        let buffers = Buffers {
            mds_points: vec![Point3::origin(); point_set.num_points()],
            angles: vec![0.0; m],
            mirror_points: vec![Point3::origin(); point_set.num_points()],
            lm_jac: vec![Vector3::zeros(); dof],
            lm_h: DMatrix::zeros(m, m),
            lm_g: DVector::zeros(m),
            ..Default::default()
        };
        Ok(Self {
            options_known: options(&observability.observed_known, false),
            options_unknown: options(&observability.observed_unknown, true),
            fixed_options: FitOptions {
                free_joints: vec![false; dof],
                free_pose: false,
                iterations: 0,
            },
            mid: model.mid_configuration(),
            mirror_links,
            buffers,
            scratch: Scratch::default(),
            workers: Default::default(),
            mlp_scratch: MlpScratch::new(&mlp),
            features: vec![0.0; info.input_len()],
            output: vec![0.0; info.output_len()],
            data,
            fit_ws: Default::default(),
            observability,
            model,
            keypoint_links: keypoint_links.into(),
            point_set,
            mlp,
            config,
        })
    }

    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    pub fn point_set(&self) -> &PointSetModel {
        &self.point_set
    }

    pub fn config_mut(&mut self) -> &mut InitializerConfig {
        &mut self.config
    }

    /// Joints that are a gauge freedom with an unknown camera (the Panda's joint 1).
    pub fn gauge_joints(&self) -> &[bool] {
        &self.observability.gauge
    }

    /// What the keypoints can tell about each joint (observed, gauges, aliases), as the
    /// refiner takes it.
    pub fn observability(&self) -> &Observability {
        &self.observability
    }

    /// Joint triples `(i, i+1, i+2)` (by first index) that are exact keypoint aliases.
    pub fn aliases(&self) -> &[usize] {
        &self.observability.aliases
    }

    /// Apply alias `i`: `(q_i + π, −q_{i+1}, q_{i+2} + π)`, wrapped into the limits.
    pub fn apply_alias(&self, q: &[f64], i: usize) -> Vec<f64> {
        edmpose_geometry::apply_alias(self.model.joints(), q, i)
    }

    /// Which joints an input determines: observable from the point set, minus the gauge
    /// joints when the camera is unknown. With a calibrated camera a gauge joint is observed
    /// even where the point set (whose distances no rotation about that axis changes) cannot
    /// see it: the keypoints' positions in the image show it.
    pub fn observed_joints(&self, camera_known: bool) -> &[bool] {
        self.observability.observed(camera_known)
    }

    /// An estimate to fill with [`Self::estimate_into`], its buffers sized for this robot.
    pub fn empty_estimate(&self) -> InitialEstimate {
        let dof = self.model.dof();
        let max = self
            .config
            .max_alternatives
            .max(self.config.max_alternatives_unknown_camera);
        InitialEstimate {
            joints: Vec::with_capacity(dof),
            regressor_joints: Vec::with_capacity(dof),
            camera_from_base: Isometry3::identity(),
            observed: Vec::with_capacity(dof),
            points_in_base: Vec::with_capacity(self.point_set.num_points()),
            reprojection_rms_px: f64::NAN,
            hypotheses: 0,
            alternatives: Vec::with_capacity(max),
            spare: (0..max)
                .map(|_| Alternative {
                    joints: Vec::with_capacity(dof),
                    camera_from_base: Isometry3::identity(),
                    rms_px: f64::NAN,
                })
                .collect(),
        }
    }

    /// Estimate joints and camera pose from keypoints.
    ///
    /// # Errors
    /// Wrong keypoint count, fewer than 4 present keypoints, degenerate keypoints.
    pub fn estimate(&mut self, input: &KeypointInput) -> Result<InitialEstimate, InitError> {
        let mut out = self.empty_estimate();
        self.estimate_into(input, &mut out)?;
        Ok(out)
    }

    /// [`Self::estimate`] into `out` (from [`Self::empty_estimate`] or a previous call),
    /// reusing its buffers and the initializer's: no allocation once warm.
    pub fn estimate_into(
        &mut self,
        input: &KeypointInput,
        out: &mut InitialEstimate,
    ) -> Result<(), InitError> {
        let mut q_reg = std::mem::take(&mut self.buffers.q_reg);
        q_reg.clear();
        q_reg.resize(self.model.dof(), 0.0);
        let mut sc = std::mem::take(&mut self.scratch);
        let result = self
            .regress_into(input, &mut q_reg)
            .and_then(|()| self.estimate_from(&q_reg, input, &mut sc, out));
        out.regressor_joints.clear();
        out.regressor_joints.extend_from_slice(&q_reg);
        self.buffers.q_reg = q_reg;
        self.scratch = sc;
        result
    }

    fn estimate_from(
        &mut self,
        q_reg: &[f64],
        input: &KeypointInput,
        sc: &mut Scratch,
        out: &mut InitialEstimate,
    ) -> Result<(), InitError> {
        let camera_known = input.camera_from_base.is_some();
        let links = Arc::clone(&self.keypoint_links);
        let obs = KeypointObservation {
            keypoint_links: &links,
            pixels: input.pixels,
            intrinsics: input.intrinsics,
        };
        out.observed.clear();
        out.observed
            .extend_from_slice(self.observed_joints(camera_known));
        if !self.config.keypoint_fit {
            let pose = self.pose_for(q_reg, input, hypotheses::Pnp::Full)?;
            let (_, rms) = fit_keypoints_in(
                &mut self.fit_ws[2],
                &self.model,
                &mut self.data,
                &obs,
                q_reg,
                &pose,
                &self.fixed_options,
            )?;
            out.joints.clear();
            out.joints.extend_from_slice(q_reg);
            out.camera_from_base = pose;
            out.reprojection_rms_px = rms;
            out.hypotheses = 1;
            out.spare.append(&mut out.alternatives);
        } else {
            // The options are lent out of `self` for the fits (and given back).
            let placeholder = FitOptions {
                free_joints: Vec::new(),
                free_pose: false,
                iterations: 0,
            };
            let slot = if camera_known {
                &mut self.options_known
            } else {
                &mut self.options_unknown
            };
            let mut options = std::mem::replace(slot, placeholder);
            let result = self.fit_hypotheses(&obs, q_reg, input, &mut options, sc, out);
            *(if camera_known {
                &mut self.options_known
            } else {
                &mut self.options_unknown
            }) = options;
            result?;
        }
        // What is returned is a configuration the robot can take (the fits clamp to the
        // limits already; this also covers the regressor alone, whose IK-layer angles may
        // lie in a joint's gap).
        for (v, j) in out.joints.iter_mut().zip(self.model.joints()) {
            *v = j.limits.clamp(*v);
        }
        for alt in out.alternatives.iter_mut() {
            for (v, j) in alt.joints.iter_mut().zip(self.model.joints()) {
                *v = j.limits.clamp(*v);
            }
        }
        let base_from_f0 = *self.point_set.base_from_f0();
        out.points_in_base.clear();
        out.points_in_base
            .resize(self.point_set.num_points(), Point3::origin());
        self.point_set.points(&out.joints, &mut out.points_in_base);
        for p in out.points_in_base.iter_mut() {
            *p = base_from_f0 * *p;
        }
        Ok(())
    }
}
