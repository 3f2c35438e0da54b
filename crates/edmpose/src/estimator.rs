//! The library entry point: an [`Estimator`] built once (robot, regressor weights, renderer
//! and the refiner's buffers) whose [`Estimator::estimate`] turns one [`Observation`] into an
//! [`Estimate`], reusing everything it built.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use edmpose_geometry::keypoint_fit::KeypointObservation;
use edmpose_geometry::pose::solve_pnp;
use edmpose_geometry::PinholeIntrinsics;
use edmpose_refine::{
    Ambiguity, Confidence, KeypointConfidence, RefineConfig, RefineReport, Refiner, RenderCount,
    Stage, StageProfile,
};
use edmpose_regress::{InitialEstimate, Initializer, InitializerConfig, KeypointInput};
use edmpose_render::Hypothesis;
use edmpose_robot::{forward_kinematics, KinematicsData};
use nalgebra::{Isometry3, Point3, Vector2};

use crate::rng::SplitMix64;
use crate::{Error, Robot};

/// Where the refinement starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InitMode {
    /// The keypoint initializer (regressor + keypoint fit): the product's path.
    #[default]
    Regressor,
    /// Every joint at the middle of its range (0 for a joint wider than a turn); the camera
    /// from PnP of those joints' keypoints when it is unknown.
    MidRange,
    /// Joints drawn uniformly within their limits by a generator seeded from `seed` and the
    /// observation's keypoints (the same input gives the same start); camera as for
    /// `MidRange`.
    Random {
        /// The generator's seed (mixed with the keypoints).
        seed: u64,
    },
    /// A diagnostic: the refinement starts where the caller says, the frame's ground truth in
    /// `eval`/`estimate --init truth` ([`Estimator::estimate_from_at`]); whether it stays
    /// there tells a wrong objective from a wrong search. [`Estimator::estimate_into`]
    /// refuses it (it has no start to take).
    Truth,
}

impl InitMode {
    /// `regressor`, `mid-range` or `random` (seed 0).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "regressor" => Some(Self::Regressor),
            "mid-range" => Some(Self::MidRange),
            "random" => Some(Self::Random { seed: 0 }),
            "truth" => Some(Self::Truth),
            _ => None,
        }
    }

    /// The name [`Self::parse`] takes (`random` without its seed).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Regressor => "regressor",
            Self::MidRange => "mid-range",
            Self::Random { .. } => "random",
            Self::Truth => "truth",
        }
    }
}

/// Everything an [`Estimator`] is built from.
#[derive(Debug, Clone)]
pub struct EstimatorConfig {
    /// The robot's URDF.
    pub urdf: PathBuf,
    /// Keypoint map (default `<stem>.keypoints.json` beside the URDF).
    pub keypoints: Option<PathBuf>,
    /// Regressor weights (default `<stem>.chiral.safetensors` beside the URDF).
    pub weights: Option<PathBuf>,
    /// Render-and-compare iterations of [`Estimator::estimate`] (0: the initializer only).
    pub iterations: usize,
    /// Where the refinement starts.
    pub init: InitMode,
    /// The initializer's multi-hypothesis keypoint fit (off: the paper's regressor alone).
    pub keypoint_fit: bool,
    /// With an unknown camera, only camera poses on the robot's side of its base's mounting
    /// plane (the initializer's `camera_above_base`): on for a robot bolted to a floor,
    /// table, wall or ceiling; off for one seen from below its base.
    pub camera_above_base: bool,
    /// The refiner's settings (resolution, robust loss, solver).
    pub refine: RefineConfig,
    /// Local iterations of a finished estimate at the observed mask's own resolution (a
    /// second refiner at the image's size; 0: none, and none when the image is at the
    /// refinement's size already): the searches run at `refine`'s resolution, the last word
    /// on every joint at the mask's. Not in [`Estimator::track`].
    pub polish_iterations: usize,
    /// With the polish: the estimate's ambiguities (the competitors its confidence could not
    /// rule out) and the estimates its challenges replaced polished too, and the best of them
    /// taken where the objective at the mask's resolution prefers it by more than the frame's
    /// noise; then the walks by half steps (with an unknown camera the gauge's, then the
    /// singular splits'), and the tip joint's turns (when the keypoints do not observe it),
    /// each weighed the same way ([`edmpose_refine::Refiner::polish_into`]).
    pub polish_rivals: bool,
    /// Local iterations per frame of [`Estimator::track`].
    pub track_iterations: usize,
    /// [`Estimator::track`] calls the fit lost, and re-initializes from the keypoints, when
    /// the final rendered-vs-observed IoU is below `lost_iou` or the keypoints reproject
    /// worse than `lost_keypoint_px` (RMS).
    pub lost_iou: f64,
    /// See [`Self::lost_iou`] (pixels, RMS).
    pub lost_keypoint_px: f64,
    /// A joint counts as observed ([`Estimate::observed`]) when its 1σ is at most this
    /// (degrees; millimetres for a prismatic joint) and no competitor within the noise
    /// changes it.
    pub observed_max_sigma_deg: f64,
    /// How much a tracked joint's σ grows per frame while the frame does not determine it
    /// (its σ at least half its range's uniform σ; degrees): it then keeps its predicted
    /// value.
    pub track_sigma_growth_deg: f64,
}

impl EstimatorConfig {
    /// Defaults for a robot: 3 Gauss–Newton iterations from the keypoint initializer.
    pub fn new(urdf: impl Into<PathBuf>) -> Self {
        Self {
            urdf: urdf.into(),
            keypoints: None,
            weights: None,
            iterations: 3,
            init: InitMode::Regressor,
            keypoint_fit: true,
            camera_above_base: true,
            refine: RefineConfig::default(),
            polish_iterations: POLISH_ITERATIONS,
            polish_rivals: true,
            track_iterations: 1,
            lost_iou: 0.75,
            lost_keypoint_px: 15.0,
            observed_max_sigma_deg: OBSERVED_MAX_SIGMA_DEG,
            track_sigma_growth_deg: 2.0,
        }
    }
}

/// How an estimate was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// From the start given by `config.init` ([`Estimator::estimate`]).
    Initialized,
    /// Warm-started from the previous frame's estimate ([`Estimator::track`]).
    Tracked,
    /// [`Estimator::track`] lost the fit and started again from the initializer.
    Reinitialized,
}

impl Source {
    /// `initialized`, `tracked` or `reinitialized`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Initialized => "initialized",
            Self::Tracked => "tracked",
            Self::Reinitialized => "reinitialized",
        }
    }
}

/// One image's evidence.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Keypoint pixels in the robot's keypoint-map order; `None` = not detected.
    pub pixels: &'a [Option<Vector2<f64>>],
    /// The camera's pinhole and image size (the mask's size).
    pub intrinsics: &'a PinholeIntrinsics,
    /// The robot mask at the image's resolution (row-major, `true` = robot); `None`: the
    /// refinement fits the keypoints alone.
    pub mask: Option<&'a [bool]>,
    /// A calibrated camera (held fixed); `None`: estimated.
    pub camera_from_base: Option<Isometry3<f64>>,
}

/// What the refinement aligned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefinedOn {
    /// No iterations were run.
    Nothing,
    /// No mask: the keypoint reprojection alone.
    KeypointsOnly,
    /// The silhouette against the mask, and the keypoints.
    MaskAndKeypoints,
}

impl RefinedOn {
    /// A short description, as the outputs print it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Nothing => "nothing (initializer only)",
            Self::KeypointsOnly => "keypoints only (no mask)",
            Self::MaskAndKeypoints => "mask+keypoints",
        }
    }
}

/// Milliseconds per stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    /// The start: the keypoint initializer (or the given start's PnP).
    pub initializer_ms: f64,
    /// The render-and-compare refinement, confidence included.
    pub refine_ms: f64,
}

/// The estimate of one observation.
#[derive(Debug, Clone)]
pub struct Estimate {
    /// Joint angles, radians, chain order.
    pub joints: Vec<f64>,
    /// Held (off-chain) joints in [`RobotModel::held_joints`] order (the Panda's finger
    /// opening, metres): estimated by a mask refinement unless given in
    /// [`RefineConfig::known_held`]; otherwise the known value or the model's default.
    ///
    /// [`RobotModel::held_joints`]: edmpose_robot::RobotModel::held_joints
    pub held: Vec<f64>,
    /// The camera pose: the given one when calibrated, else estimated.
    pub camera_from_base: Isometry3<f64>,
    /// Per joint: whether the evidence determines it: its 1σ ([`Self::joint_sigma`]) is at
    /// most [`EstimatorConfig::observed_max_sigma_deg`] and no competitor in
    /// [`Self::ambiguities`] changes it. A controller can act on an observed joint.
    pub observed: Vec<bool>,
    /// 1σ per chain joint (radians; metres for prismatic): the Laplace approximation at the
    /// estimate, or the σ of a uniform distribution over the joint's range where the evidence
    /// does not determine it or a competitor within the noise changes it (at least the
    /// spread of the estimate and its competitors).
    pub joint_sigma: Vec<f64>,
    /// 1σ per held joint (metres for prismatic; 0 when known).
    pub held_sigma: Vec<f64>,
    /// With an unknown camera: 1σ of its rotation (radians) and translation (metres).
    pub camera_sigma: Option<(f64, f64)>,
    /// Configurations that explain the evidence within [`edmpose_refine::AMBIGUOUS_SIGMAS`]
    /// of the estimate (the hand's half or quarter turn, the shoulder's alias, the gauge's
    /// other turn, a singular pair's other split), with their gap in noise σ's.
    pub ambiguities: Vec<Ambiguity>,
    /// The frame's noise the σ's and gaps are in units of, estimated from its residuals.
    pub noise: edmpose_refine::NoiseModel,
    /// Render-and-compare iterations run (0: the start alone).
    pub iterations: usize,
    /// The refinement's objective before the first iteration and after each (empty for 0).
    pub objective: Vec<f64>,
    /// Rendered-vs-observed mask IoU before and after the refinement (mask refinements).
    pub iou_initial: Option<f64>,
    /// See [`Self::iou_initial`].
    pub iou_final: Option<f64>,
    /// What the refinement aligned.
    pub refined_on: RefinedOn,
    /// The initializer's keypoint reprojection RMS and how many hypotheses it tried.
    pub reprojection_rms_px: f64,
    /// See [`Self::reprojection_rms_px`].
    pub hypotheses: usize,
    /// The final estimate's keypoint reprojection RMS over the present keypoints, pixels.
    pub keypoint_rms_px: f64,
    /// How this estimate was made (estimated, tracked, re-initialized).
    pub source: Source,
    /// Joint change since the previous frame (radians per frame) when tracked, else zeros:
    /// [`Estimator::track`] predicts the next frame's start with it (constant velocity).
    pub joint_velocity: Vec<f64>,
    /// Milliseconds per stage.
    pub timing: Timing,
    /// What the refinement rendered (zero without one): the cost of this estimate in renders
    /// and pixels.
    pub renders: RenderCount,
    /// The refinement's time and renders stage by stage (zero without one): where
    /// [`Self::renders`] and the refinement's milliseconds went.
    pub stages: StageProfile,
    /// The chain joints' names (shared with the estimator, not copied per estimate): see
    /// [`Self::joint`].
    pub joint_names: Arc<[String]>,
}

impl Estimate {
    /// A chain joint's angle by its URDF name (radians; `None` for a name not in the chain).
    ///
    /// ```
    /// # use edmpose::{Estimator, EstimatorConfig, Observation};
    /// # let mut config = EstimatorConfig::new(edmpose::default_robot_urdf());
    /// # config.iterations = 0;
    /// # let mut estimator = Estimator::new(config)?;
    /// # let frame = edmpose::frame::LoadedFrame::read(
    /// #     estimator.robot(), &edmpose::assets_dir().join("examples/000000.json"), None)?;
    /// # let obs = Observation { pixels: &frame.pixels, intrinsics: &frame.intrinsics,
    /// #     mask: None, camera_from_base: None };
    /// let est = estimator.estimate(&obs)?;
    /// assert_eq!(est.joint("panda_joint4"), Some(est.joints[3]));
    /// assert_eq!(est.joint("no_such_joint"), None);
    /// assert_eq!(est.joint_sigma_of("panda_joint4"), Some(est.joint_sigma[3]));
    /// # Ok::<(), edmpose::Error>(())
    /// ```
    pub fn joint(&self, name: &str) -> Option<f64> {
        let i = self.joint_names.iter().position(|n| n == name)?;
        self.joints.get(i).copied()
    }

    /// A chain joint's 1σ by its URDF name (radians).
    pub fn joint_sigma_of(&self, name: &str) -> Option<f64> {
        let i = self.joint_names.iter().position(|n| n == name)?;
        self.joint_sigma.get(i).copied()
    }
}

impl Default for Estimate {
    /// An empty estimate, for [`Estimator::estimate_into`] to fill.
    fn default() -> Self {
        Self {
            joints: Vec::new(),
            held: Vec::new(),
            camera_from_base: Isometry3::identity(),
            observed: Vec::new(),
            joint_sigma: Vec::new(),
            held_sigma: Vec::new(),
            camera_sigma: None,
            ambiguities: Vec::new(),
            noise: edmpose_refine::NoiseModel::default(),
            iterations: 0,
            objective: Vec::new(),
            iou_initial: None,
            iou_final: None,
            refined_on: RefinedOn::Nothing,
            reprojection_rms_px: f64::NAN,
            hypotheses: 0,
            keypoint_rms_px: f64::NAN,
            source: Source::Initialized,
            joint_velocity: Vec::new(),
            timing: Timing::default(),
            renders: RenderCount::default(),
            stages: StageProfile::default(),
            joint_names: Arc::from(Vec::new()),
        }
    }
}

/// Joint estimation for one robot; build once, call per image. `Send`: keep one per thread.
pub struct Estimator {
    robot: Robot,
    init: Initializer,
    refiner: Option<Refiner>,
    /// The refiner at the observed image's own size (`config.polish_iterations`), built for
    /// the first image size that needs it.
    polisher: Option<Refiner>,
    /// The refinement's settings the polisher was built from.
    polish_source: RefineConfig,
    polish_report: RefineReport,
    /// The confidence of an estimate the polish moved by a discrete step, computed again at
    /// the refinement's resolution where it now is.
    jumped_report: RefineReport,
    config: EstimatorConfig,
    data: KinematicsData,
    /// Per-call buffers, kept: a warm estimator allocates nothing in
    /// [`Estimator::estimate_into`] and [`Estimator::track_into`] (with the CPU renderer; see
    /// the README). The initializer's output, the refinement's report, the start scores,
    /// the start's joints, the previous frame's joints, PnP's correspondences.
    init_out: InitialEstimate,
    report: RefineReport,
    scores: Vec<f64>,
    start_q: Vec<f64>,
    /// A given start's held joints while [`Self::estimate_from_at`] runs (else empty).
    start_held: Vec<f64>,
    prev_q: Vec<f64>,
    pnp_points: Vec<Point3<f64>>,
    pnp_pixels: Vec<Vector2<f64>>,
    /// A re-initialization's estimate before it replaces the tracked state.
    fresh: Estimate,
    /// The confidence of keypoint-only estimates, its result, and spare ambiguities (their
    /// buffers reused).
    kp_conf: KeypointConfidence,
    conf: Confidence,
    spare: Vec<Ambiguity>,
    /// The tracked state's σ's before this frame's.
    prev_sigma: Vec<f64>,
    /// Tracked frames in a row whose hand twin explained the evidence clearly better, and
    /// the log-likelihood ratio those frames gave it (`gap²/2` each).
    twin_streak: usize,
    twin_evidence: f64,
    /// What it was loaded from, to refuse later changes of it.
    built_with: BuiltWith,
    /// The chain joints' names, shared by every estimate.
    joint_names: Arc<[String]>,
}

impl std::fmt::Debug for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Estimator")
            .field("robot", &self.robot.model.name())
            .field("iterations", &self.config.iterations)
            .field("init", &self.config.init)
            .finish()
    }
}

/// A start the caller gives ([`Estimator::estimate_from_at`]): joints in chain order, the
/// camera (used when the observation's camera is unknown; `None`: PnP of the joints'
/// keypoints) and the held joints in [`edmpose_robot::RobotModel::held_joints`] order (empty:
/// their defaults).
#[derive(Debug, Clone, Copy)]
pub struct GivenStart<'a> {
    /// Chain joints, radians.
    pub joints: &'a [f64],
    /// The camera to start from when the observation's is unknown (`None`: PnP).
    pub camera_from_base: Option<Isometry3<f64>>,
    /// Held joints (empty: their defaults).
    pub held: &'a [f64],
}

/// The start of a refinement; its joints are in `Estimator::start_q`, and when it comes from
/// the initializer its alternatives in `Estimator::init_out`.
#[derive(Debug, Clone, Copy)]
struct Start {
    camera_from_base: Isometry3<f64>,
    from_initializer: bool,
    rms_px: f64,
    hypotheses: usize,
    ms: f64,
}

impl Estimator {
    /// Load the robot and its weights and, when `config.iterations > 0`, open the renderer
    /// (with the GPU backend, no adapter is an error here, not at the first image).
    pub fn new(config: EstimatorConfig) -> Result<Self, Error> {
        let robot = Robot::load(&config.urdf, config.keypoints.as_deref())?;
        Self::with_robot(robot, config)
    }

    /// [`Self::new`] for an already loaded robot (`config.urdf` and `keypoints` unused).
    pub fn with_robot(robot: Robot, config: EstimatorConfig) -> Result<Self, Error> {
        check_known_held(&robot, &config.refine)?;
        let init = robot.initializer(
            config.weights.as_deref(),
            InitializerConfig {
                keypoint_fit: config.keypoint_fit,
                camera_above_base: config.camera_above_base,
                ..Default::default()
            },
        )?;
        let data = KinematicsData::new(&robot.model);
        let dof = robot.model.dof();
        let k = robot.keypoint_links.len();
        let mut est = Self {
            init_out: init.empty_estimate(),
            report: RefineReport::default(),
            scores: Vec::with_capacity(8),
            start_q: Vec::with_capacity(dof),
            start_held: Vec::new(),
            prev_q: Vec::with_capacity(dof),
            pnp_points: Vec::with_capacity(k),
            pnp_pixels: Vec::with_capacity(k),
            fresh: Estimate::default(),
            kp_conf: KeypointConfidence::default(),
            conf: Confidence::default(),
            // Each estimate lists at most five competitors (one per group); the estimate,
            // a tracked state and a re-initialization's can hold them at once.
            spare: Vec::with_capacity(16),
            prev_sigma: Vec::with_capacity(dof),
            twin_streak: 0,
            twin_evidence: 0.0,
            built_with: BuiltWith::of(&config),
            joint_names: robot
                .model
                .joints()
                .iter()
                .map(|j| j.name.clone())
                .collect(),
            robot,
            init,
            refiner: None,
            polisher: None,
            polish_source: RefineConfig::default(),
            polish_report: RefineReport::default(),
            jumped_report: RefineReport::default(),
            config,
            data,
        };
        if est.config.iterations > 0 {
            est.ensure_refiner()?;
        }
        Ok(est)
    }

    /// The robot it estimates.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// The settings it was built with.
    pub fn config(&self) -> &EstimatorConfig {
        &self.config
    }

    /// Settings to change between calls. Iterations, tracking thresholds and the observed
    /// bound take effect at the next call; a changed `refine` rebuilds the refiner there
    /// (its renderer and buffers: one allocating call). What the estimator was loaded from
    /// (`urdf`, `keypoints`, `weights`, `keypoint_fit`) cannot change: the next call refuses
    /// with [`Error::Input`] naming the field (build a new `Estimator`).
    ///
    /// ```
    /// # use edmpose::{Estimator, EstimatorConfig};
    /// let mut estimator = Estimator::new(EstimatorConfig::new(edmpose::default_robot_urdf()))?;
    /// estimator.config_mut().iterations = 0; // the initializer alone from now on
    /// estimator.config_mut().weights = Some("other.safetensors".into());
    /// let (pixels, intrinsics) = (vec![None; 7], edmpose::geometry::PinholeIntrinsics {
    ///     fx: 300.0, fy: 300.0, cx: 160.0, cy: 120.0, width: 320, height: 240 });
    /// let obs = edmpose::Observation { pixels: &pixels, intrinsics: &intrinsics, mask: None,
    ///     camera_from_base: None };
    /// let err = estimator.estimate(&obs).unwrap_err();
    /// assert!(err.to_string().contains("weights"), "{err}");
    /// # Ok::<(), edmpose::Error>(())
    /// ```
    pub fn config_mut(&mut self) -> &mut EstimatorConfig {
        &mut self.config
    }

    /// The adapter (or CPU rasterizer) the refiner renders on, once built.
    pub fn adapter(&self) -> Option<String> {
        self.refiner.as_ref().map(Refiner::adapter)
    }

    /// The initializer's exact keypoint aliases of `joints` (the Panda's shoulder flip): the
    /// configurations keypoints cannot tell from it.
    pub fn aliases_of(&self, joints: &[f64]) -> Vec<Vec<f64>> {
        self.init
            .aliases()
            .iter()
            .map(|&a| self.init.apply_alias(joints, a))
            .collect()
    }

    /// Joints the keypoints determine, with or without a calibrated camera.
    pub fn keypoint_observed(&self, camera_known: bool) -> Vec<bool> {
        self.init.observed_joints(camera_known).to_vec()
    }

    fn ensure_refiner(&mut self) -> Result<&mut Refiner, Error> {
        if self
            .refiner
            .as_ref()
            .is_some_and(|r| r.config() != &self.config.refine)
        {
            // `config_mut().refine` changed since the refiner was built: apply it.
            check_known_held(&self.robot, &self.config.refine)?;
            self.refiner = None;
        }
        if self.refiner.is_none() {
            self.refiner = Some(self.robot.refiner(&self.init, self.config.refine.clone())?);
        }
        Ok(self.refiner.as_mut().expect("just built"))
    }

    /// Estimate joints and camera pose with `config.iterations` refinement iterations.
    pub fn estimate(&mut self, obs: &Observation) -> Result<Estimate, Error> {
        let mut out = Estimate::default();
        self.estimate_into(obs, &mut out)?;
        Ok(out)
    }

    /// [`Self::estimate`] into `out`, reusing its buffers: what a control loop calls. After a
    /// first call (warm-up), the same kind of observation costs no heap allocation with the
    /// CPU renderer (the wgpu backend allocates inside wgpu on every submission). On an error
    /// `out`'s contents are unspecified.
    pub fn estimate_into(&mut self, obs: &Observation, out: &mut Estimate) -> Result<(), Error> {
        self.estimate_with(obs, true, out)
    }

    /// [`Self::estimate_into`], polished at the mask's resolution or not (`polish`: a
    /// tracker's re-acquisition is not, it is charged to the frame rate).
    fn estimate_with(
        &mut self,
        obs: &Observation,
        polish: bool,
        out: &mut Estimate,
    ) -> Result<(), Error> {
        self.validate(obs)?;
        // A new estimate (re)starts the track: the twin evidence gathered for the last
        // tracked state's hand is not evidence about this one's.
        self.twin_streak = 0;
        self.twin_evidence = 0.0;
        let start = self.start(obs)?;
        self.refine_from(obs, &start, self.config.iterations, polish, out)
    }

    /// One estimate per iteration count, all from the same start (evaluation's
    /// iteration-count sweeps).
    pub fn estimate_at(
        &mut self,
        obs: &Observation,
        iterations: &[usize],
    ) -> Result<Vec<Estimate>, Error> {
        self.validate(obs)?;
        let start = self.start(obs)?;
        let mut out = Vec::with_capacity(iterations.len());
        for &k in iterations {
            let mut e = Estimate::default();
            self.refine_from(obs, &start, k, true, &mut e)?;
            out.push(e);
        }
        Ok(out)
    }

    /// [`Self::estimate_at`] from `given` instead of `config.init` (a diagnostic, see
    /// [`InitMode::Truth`]): the joints are brought inside their limits, the searches run as
    /// from any start.
    ///
    /// # Errors
    /// [`Error::Input`] for a start of the wrong length or with a non-finite value; what
    /// [`Self::estimate_at`] returns otherwise.
    pub fn estimate_from_at(
        &mut self,
        obs: &Observation,
        given: &GivenStart,
        iterations: &[usize],
    ) -> Result<Vec<Estimate>, Error> {
        self.validate(obs)?;
        let model = &self.robot.model;
        let (n, nh) = (model.dof(), model.held_joints().len());
        if given.joints.len() != n || given.joints.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "the given start has {} joint values ({} finite); the robot has {n} joints",
                given.joints.len(),
                given.joints.iter().filter(|v| v.is_finite()).count()
            )));
        }
        if !(given.held.is_empty() || given.held.len() == nh)
            || given.held.iter().any(|v| !v.is_finite())
        {
            return Err(Error::Input(format!(
                "the given start has {} held-joint values; the robot has {nh} held joints",
                given.held.len()
            )));
        }
        let t = Instant::now();
        self.start_q.clear();
        self.start_q.extend(
            given
                .joints
                .iter()
                .zip(model.joints())
                .map(|(v, j)| j.limits.clamp(*v)),
        );
        let camera_from_base = match (obs.camera_from_base, given.camera_from_base) {
            (Some(p), _) | (None, Some(p)) => p,
            (None, None) => self.pnp_of_start(obs)?,
        };
        let start = Start {
            camera_from_base,
            from_initializer: false,
            rms_px: f64::NAN,
            hypotheses: 1,
            ms: t.elapsed().as_secs_f64() * 1e3,
        };
        self.start_held.clear();
        self.start_held.extend_from_slice(given.held);
        let mut out = Vec::with_capacity(iterations.len());
        let result = iterations.iter().try_for_each(|&k| {
            let mut e = Estimate::default();
            self.refine_from(obs, &start, k, true, &mut e)?;
            out.push(e);
            Ok::<(), Error>(())
        });
        self.start_held.clear();
        result.map(|()| out)
    }

    fn refine_from(
        &mut self,
        obs: &Observation,
        start: &Start,
        iterations: usize,
        polish: bool,
        est: &mut Estimate,
    ) -> Result<(), Error> {
        let camera_known = obs.camera_from_base.is_some();
        est.joint_names.clone_from(&self.joint_names);
        est.joints.clear();
        est.joints.extend_from_slice(&self.start_q);
        self.start_held_into(&mut est.held);
        est.camera_from_base = start.camera_from_base;
        est.observed.clear();
        est.observed
            .extend_from_slice(self.init.observed_joints(camera_known));
        est.iterations = iterations;
        est.objective.clear();
        est.iou_initial = None;
        est.iou_final = None;
        est.refined_on = RefinedOn::Nothing;
        est.reprojection_rms_px = start.rms_px;
        est.hypotheses = start.hypotheses;
        est.keypoint_rms_px = f64::NAN;
        est.source = Source::Initialized;
        est.joint_velocity.clear();
        est.joint_velocity.resize(self.start_q.len(), 0.0);
        est.timing = Timing {
            initializer_ms: start.ms,
            refine_ms: 0.0,
        };
        est.renders = RenderCount::default();
        est.stages.clear();
        if iterations > 0 {
            self.refine_start(obs, start, iterations, polish, est)?;
        } else {
            let kobs = KeypointObservation {
                keypoint_links: &self.robot.keypoint_links,
                pixels: obs.pixels,
                intrinsics: obs.intrinsics,
            };
            self.kp_conf.compute(
                &self.robot.model,
                &mut self.data,
                &kobs,
                self.init.observed_joints(camera_known),
                camera_known,
                &est.joints,
                &est.camera_from_base,
                &mut self.conf,
                &mut self.spare,
            )?;
            apply_confidence(
                &self.robot.model,
                &self.conf,
                self.config.observed_max_sigma_deg,
                est,
                &mut self.spare,
            );
        }
        est.keypoint_rms_px = keypoint_rms(
            &self.robot,
            &mut self.data,
            obs,
            &est.joints,
            &est.camera_from_base,
        )?;
        Ok(())
    }

    /// The refinement part of [`Self::refine_from`]: choose among the initializer's
    /// hypotheses by silhouette, refine, polish when `polish` ([`Self::polish`]), and write
    /// the result into `est`.
    fn refine_start(
        &mut self,
        obs: &Observation,
        start: &Start,
        iterations: usize,
        polish: bool,
        est: &mut Estimate,
    ) -> Result<(), Error> {
        let camera_known = obs.camera_from_base.is_some();
        let t = Instant::now();
        self.ensure_refiner()?;
        let refiner = self.refiner.as_mut().expect("built");
        refiner.reset_render_count();
        let robs = edmpose_refine::RefineEvidence {
            mask: obs.mask,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
            camera_known,
        };
        // With a mask, the silhouette chooses among the initializer's hypotheses.
        let alternatives = if start.from_initializer {
            self.init_out.alternatives.as_slice()
        } else {
            &[]
        };
        let q_start = self.start_q.as_slice();
        let hypothesis = |k: usize| {
            if k == 0 {
                Hypothesis {
                    joints: q_start,
                    held: &[],
                    camera_from_base: start.camera_from_base,
                }
            } else {
                Hypothesis {
                    joints: &alternatives[k - 1].joints,
                    held: &[],
                    camera_from_base: alternatives[k - 1].camera_from_base,
                }
            }
        };
        let mut chosen = 0;
        let starts_at = Instant::now();
        if obs.mask.is_some() && !alternatives.is_empty() {
            refiner.score_starts(&robs, 1 + alternatives.len(), hypothesis, &mut self.scores)?;
            let scores = &self.scores;
            let best = (0..scores.len())
                .min_by(|&a, &b| scores[a].total_cmp(&scores[b]))
                .unwrap_or(0);
            // The initializer's best fit stands unless another is clearly better (where two
            // fits differ only by a near-invisible split, e.g. at a singularity, the raw
            // silhouette scores are a coin flip).
            if best > 0 && scores[best] < ALTERNATIVE_MARGIN * scores[0] {
                chosen = best;
            }
            refiner.challenge_other_starts(chosen);
        }
        let starts_ms = starts_at.elapsed().as_secs_f64() * 1e3;
        let starts_renders = refiner.render_count();
        let h0 = hypothesis(chosen);
        refiner.refine_held_into(
            &robs,
            h0.joints,
            &h0.camera_from_base,
            &self.start_held,
            iterations,
            &mut self.report,
        )?;
        let mut renders = refiner.render_count();
        let polish = if polish {
            self.polish(obs, &robs)?
        } else {
            None
        };
        est.timing.refine_ms = t.elapsed().as_secs_f64() * 1e3;
        let report = &self.report;
        est.stages = report.stages;
        est.stages.charge(Stage::Starts, starts_ms, starts_renders);
        if let Some(p) = polish {
            est.stages.charge(Stage::Polish, p.ms, p.renders);
            renders += p.renders;
            if let Some((ms, r)) = p.confidence {
                est.stages.charge(Stage::Confidence, ms, r);
                renders += r;
            }
        }
        est.renders = renders;
        est.joints.clear();
        est.joints.extend_from_slice(&report.joints);
        est.held.clear();
        est.held.extend_from_slice(&report.held);
        est.camera_from_base = report.camera_from_base;
        est.objective.extend_from_slice(&report.objective);
        apply_confidence(
            &self.robot.model,
            &report.confidence,
            self.config.observed_max_sigma_deg,
            est,
            &mut self.spare,
        );
        if report.used_mask {
            est.iou_initial = Some(report.iou_initial);
            est.iou_final = Some(report.iou_final);
            est.refined_on = RefinedOn::MaskAndKeypoints;
        } else {
            est.refined_on = RefinedOn::KeypointsOnly;
        }
        Ok(())
    }

    /// The finished estimate in `self.report` polished at the observed mask's own resolution
    /// (`config.polish_iterations` local iterations, the keypoints at the share of their
    /// weight the estimate measured; see [`Refiner::polish_into`]): its joints, camera and
    /// held joints replace the report's, which keeps its objective trace and IoU (at the
    /// refinement's resolution) and, where only the local iterations moved it, its
    /// confidence. Why: the objective at the mask's resolution holds
    /// the truth better than at 320×240 on every dev set, but the searches were made for the
    /// coarser view (README, "The estimate polished at the mask's resolution"). Where the
    /// polish moved the estimate by a discrete step (a rival, a walk, a turn of the hand),
    /// the confidence is computed again at the refinement's resolution where the estimate
    /// now is ([`Refiner::confidence_into`]). Returns its time and renders, `None` when it
    /// did not run.
    fn polish(
        &mut self,
        obs: &Observation,
        robs: &edmpose_refine::RefineEvidence,
    ) -> Result<Option<PolishCost>, Error> {
        let size = (obs.intrinsics.width, obs.intrinsics.height);
        let refine_size = (self.config.refine.width, self.config.refine.height);
        if self.config.polish_iterations == 0
            || obs.mask.is_none()
            || !self.report.used_mask
            || size == refine_size
        {
            return Ok(None);
        }
        let t = Instant::now();
        // Built again only when the image size or the refinement's settings (which it has,
        // but for its size) changed.
        let stale = self.polisher.as_ref().is_none_or(|p| {
            (p.config().width, p.config().height) != size
                || self.polish_source != self.config.refine
        });
        if stale {
            let mut config = self.config.refine.clone();
            (config.width, config.height) = size;
            self.polisher = Some(self.robot.refiner(&self.init, config)?);
            self.polish_source.clone_from(&self.config.refine);
        }
        let polisher = self.polisher.as_mut().expect("built");
        polisher.reset_render_count();
        let r = &self.report;
        // The rivals: every competitor the estimate's confidence could not rule out.
        let losers = self.refiner.as_ref().expect("built").challenge_losers();
        let rivals = self
            .config
            .polish_rivals
            .then_some((r.confidence.ambiguities.as_slice(), losers));
        let jumped = polisher.polish_into(
            robs,
            &r.joints,
            &r.camera_from_base,
            &r.held,
            r.confidence.noise.keypoint_weight,
            self.config.polish_iterations,
            rivals,
            &mut self.polish_report,
        )?;
        let p = &self.polish_report;
        let polish_ms = t.elapsed().as_secs_f64() * 1e3;
        let polish_renders = polisher.render_count();
        let confidence = if jumped {
            // Another configuration than the one the confidence was computed at: computed
            // again there (its competitors from there, the noise as the estimate measured it).
            let t = Instant::now();
            let refiner = self.refiner.as_mut().expect("built");
            let before = refiner.render_count();
            let noise = self.report.confidence.noise;
            refiner.confidence_into(
                robs,
                &p.joints,
                &p.camera_from_base,
                &p.held,
                noise.start_keypoint_px,
                noise.keypoint_weight,
                &mut self.jumped_report,
            )?;
            std::mem::swap(
                &mut self.report.confidence,
                &mut self.jumped_report.confidence,
            );
            Some((
                t.elapsed().as_secs_f64() * 1e3,
                refiner.render_count().since(before),
            ))
        } else {
            // Only the local iterations moved it: the competitors move with the estimate
            // (each stays the same discrete step from it), the polish's change of every joint
            // and of the camera applied to them too.
            let moved = p.camera_from_base * self.report.camera_from_base.inverse();
            for a in self.report.confidence.ambiguities.iter_mut() {
                for (i, v) in a.alternative.iter_mut().enumerate() {
                    let limits = self.robot.model.joints()[i].limits;
                    *v = limits.clamp(*v + (p.joints[i] - self.report.joints[i]));
                }
                a.camera_from_base = moved * a.camera_from_base;
            }
            None
        };
        self.report.joints.clone_from(&p.joints);
        self.report.camera_from_base = p.camera_from_base;
        self.report.held.clone_from(&p.held);
        Ok(Some(PolishCost {
            ms: polish_ms,
            renders: polish_renders,
            confidence,
        }))
    }

    /// Track: refine locally from `previous` (`config.track_iterations` iterations, no
    /// initializer, no global search), so a video stream costs about one iteration per frame.
    /// When the fit is lost (IoU below `config.lost_iou`, or keypoints off by more than
    /// `config.lost_keypoint_px`), start again with [`Self::estimate`]; the result says which
    /// ([`Estimate::source`]).
    pub fn track(&mut self, obs: &Observation, previous: &Estimate) -> Result<Estimate, Error> {
        let mut state = previous.clone();
        self.track_into(obs, &mut state)?;
        Ok(state)
    }

    /// [`Self::track`] in place: `state` holds the previous frame's estimate and becomes this
    /// frame's, reusing its buffers (no allocation once warm, with the CPU renderer). On an
    /// error `state` is left as it was (a controller keeps its last estimate).
    pub fn track_into(&mut self, obs: &Observation, state: &mut Estimate) -> Result<(), Error> {
        self.validate(obs)?;
        self.robot.model.check_joints(&state.joints)?;
        let t = Instant::now();
        let pose0 = obs.camera_from_base.unwrap_or(state.camera_from_base);
        let iterations = self.config.track_iterations.max(1);
        self.prev_q.clear();
        self.prev_q.extend_from_slice(&state.joints);
        // Constant-velocity prediction, inside the limits (no velocity: none known).
        self.start_q.clear();
        for (i, j) in self.robot.model.joints().iter().enumerate() {
            let v = state.joint_velocity.get(i).copied().unwrap_or(0.0);
            self.start_q
                .push(j.limits.clamp(state.joints[i] + VELOCITY_GAIN * v));
        }
        self.ensure_refiner()?;
        let refiner = self.refiner.as_mut().expect("built");
        refiner.reset_render_count();
        refiner.refine_local_into(
            &edmpose_refine::RefineEvidence {
                mask: obs.mask,
                pixels: obs.pixels,
                intrinsics: obs.intrinsics,
                camera_known: obs.camera_from_base.is_some(),
            },
            &self.start_q,
            &pose0,
            &state.held,
            iterations,
            &mut self.report,
        )?;
        let refine_ms = t.elapsed().as_secs_f64() * 1e3;
        let local_renders = refiner.render_count();
        let local_stages = self.report.stages;
        let report = &self.report;
        let keypoint_rms_px = keypoint_rms(
            &self.robot,
            &mut self.data,
            obs,
            &report.joints,
            &report.camera_from_base,
        )?;
        let lost = keypoint_rms_px > self.config.lost_keypoint_px
            || (report.used_mask && report.iou_final < self.config.lost_iou);
        if lost {
            // Into a spare estimate, swapped in on success: a failure leaves `state` as it was.
            let mut fresh = std::mem::take(&mut self.fresh);
            // Without the polish at the mask's resolution: a tracker's re-acquisition is
            // charged to its frame rate, and the next frames refine it anyway.
            let result = self.estimate_with(obs, false, &mut fresh);
            if result.is_ok() {
                std::mem::swap(state, &mut fresh);
                state.source = Source::Reinitialized;
                state.timing.refine_ms += refine_ms;
                state.renders += local_renders;
                state.stages.add(&local_stages);
            }
            self.fresh = fresh;
            return result;
        }
        state.joint_velocity.clear();
        state.joint_velocity.extend(
            report
                .joints
                .iter()
                .zip(&self.prev_q)
                .map(|(a, b)| edmpose_robot::angle_difference(*a, *b)),
        );
        // The hand's twin: taken when it explains the evidence better by more than the noise
        // in TWIN_PERSISTENCE frames running, or in two running whose log-likelihood ratio
        // (`gap²/2` a frame) together is as much as those frames' least (one ragged or
        // occluded frame does not turn the hand; a wrong choice is not carried forever, nor
        // for three frames when two say so many times over: see `TWIN_PERSISTENCE`).
        let tip = report.joints.len().saturating_sub(1);
        let better_twin = report.confidence.ambiguities.iter().position(|a| {
            a.joints == [tip] && a.objective_gap <= -edmpose_refine::AMBIGUOUS_SIGMAS
        });
        if let Some(k) = better_twin {
            self.twin_streak += 1;
            self.twin_evidence += 0.5 * report.confidence.ambiguities[k].objective_gap.powi(2);
        } else {
            self.twin_streak = 0;
            self.twin_evidence = 0.0;
        }
        let enough = TWIN_PERSISTENCE as f64 * 0.5 * edmpose_refine::AMBIGUOUS_SIGMAS.powi(2);
        let take_twin = better_twin.filter(|_| {
            self.twin_streak >= TWIN_PERSISTENCE
                || (self.twin_streak >= 2 && self.twin_evidence >= enough)
        });
        // A joint this frame does not determine keeps its predicted value, its σ growing
        // from the last frame's.
        let growth = self.config.track_sigma_growth_deg.to_radians();
        self.prev_sigma.clear();
        self.prev_sigma.extend_from_slice(&state.joint_sigma);
        state.joint_names.clone_from(&self.joint_names);
        state.joints.clear();
        state.joints.extend_from_slice(&report.joints);
        if let Some(k) = take_twin {
            state.joints[tip] = report.confidence.ambiguities[k].alternative[tip];
            self.twin_streak = 0;
            self.twin_evidence = 0.0;
        }
        apply_confidence(
            &self.robot.model,
            &report.confidence,
            self.config.observed_max_sigma_deg,
            state,
            &mut self.spare,
        );
        for (i, j) in self.robot.model.joints().iter().enumerate() {
            let ambiguous = state.ambiguities.iter().any(|a| a.joints.contains(&i));
            let uniform = edmpose_refine::uniform_sigma(&j.limits);
            if state.joint_sigma[i] >= UNDETERMINED_FRACTION * uniform && !ambiguous {
                state.joints[i] = self.start_q[i];
                let prev = self.prev_sigma.get(i).copied().unwrap_or(0.0);
                state.joint_sigma[i] = state.joint_sigma[i].max(prev + growth).min(uniform);
            }
        }
        state.held.clear();
        state.held.extend_from_slice(&report.held);
        state.camera_from_base = report.camera_from_base;
        state.iterations = iterations;
        state.objective.clear();
        state.objective.extend_from_slice(&report.objective);
        state.iou_initial = report.used_mask.then_some(report.iou_initial);
        state.iou_final = report.used_mask.then_some(report.iou_final);
        state.refined_on = if report.used_mask {
            RefinedOn::MaskAndKeypoints
        } else {
            RefinedOn::KeypointsOnly
        };
        state.reprojection_rms_px = f64::NAN;
        state.hypotheses = 0;
        state.keypoint_rms_px = keypoint_rms_px;
        state.source = Source::Tracked;
        state.timing = Timing {
            initializer_ms: 0.0,
            refine_ms,
        };
        state.renders = local_renders;
        state.stages = local_stages;
        Ok(())
    }

    /// The held joints a refinement starts from, into `out`: as known
    /// ([`RefineConfig::known_held`]), else a given start's value (inside the range), else the
    /// model's default.
    fn start_held_into(&self, out: &mut Vec<f64>) {
        let model = &self.robot.model;
        out.clear();
        out.extend(model.held_joints().iter().enumerate().map(|(k, h)| {
            self.config
                .refine
                .known_held
                .iter()
                .find(|(n, _)| model.held_index(n) == model.held_index(&h.name))
                .map(|(_, v)| *v)
                .or_else(|| self.start_held.get(k).map(|v| h.limits.clamp(*v)))
                .unwrap_or(h.default)
        }));
    }

    /// Reject what no stage can use: a keypoint list of the wrong length, non-finite pixels.
    /// (Keypoints outside the image are allowed: a detector may extrapolate.)
    fn validate(&self, obs: &Observation) -> Result<(), Error> {
        self.built_with.check(&self.config)?;
        let names = &self.robot.keypoints.keypoints;
        if obs.pixels.len() != names.len() {
            return Err(Error::KeypointCount {
                got: obs.pixels.len(),
                expected: names.len(),
                robot: self.robot.model.name().to_string(),
            });
        }
        for (p, k) in obs.pixels.iter().zip(names) {
            if let Some(p) = p {
                if !p.x.is_finite() || !p.y.is_finite() {
                    return Err(Error::NonFiniteKeypoint {
                        name: k.name.clone(),
                        u: p.x,
                        v: p.y,
                    });
                }
            }
        }
        let k = obs.intrinsics;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(k.fx)
            || !positive(k.fy)
            || !k.cx.is_finite()
            || !k.cy.is_finite()
            || k.width == 0
            || k.height == 0
        {
            return Err(Error::Input(format!(
                "intrinsics fx={} fy={} cx={} cy={} for a {}×{} image: the focal lengths must \
                 be positive and finite, the principal point finite, the image not empty",
                k.fx, k.fy, k.cx, k.cy, k.width, k.height
            )));
        }
        if let Some(mask) = obs.mask {
            let pixels = k.width as usize * k.height as usize;
            if mask.len() != pixels {
                return Err(Error::Input(format!(
                    "mask has {} pixels, the camera's {}×{} image {pixels}",
                    mask.len(),
                    k.width,
                    k.height
                )));
            }
            if let Some(problem) = crate::frame::mask_problem(mask) {
                return Err(Error::Input(format!("mask {problem}")));
            }
        }
        if let Some(c) = obs.camera_from_base {
            let finite = c.translation.vector.iter().all(|v| v.is_finite())
                && c.rotation.coords.iter().all(|v| v.is_finite());
            if !finite {
                return Err(Error::Input("camera_from_base is not finite".into()));
            }
        }
        Ok(())
    }

    /// The refinement's start, by `config.init`: its joints into `start_q`.
    fn start(&mut self, obs: &Observation) -> Result<Start, Error> {
        let t = Instant::now();
        let input = KeypointInput {
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
            camera_from_base: obs.camera_from_base,
        };
        self.start_q.clear();
        if self.config.init == InitMode::Truth {
            return Err(Error::Input(
                "init mode `truth` takes its start from the caller: use estimate_from_at".into(),
            ));
        }
        if self.config.init == InitMode::Regressor {
            // The initializer spreads its hypotheses over the rasterizer's share of the cores.
            self.init.config_mut().threads = self.config.refine.cpu_threads;
            self.init.estimate_into(&input, &mut self.init_out)?;
            let e = &self.init_out;
            self.start_q.extend_from_slice(&e.joints);
            return Ok(Start {
                camera_from_base: e.camera_from_base,
                from_initializer: true,
                rms_px: e.reprojection_rms_px,
                hypotheses: e.hypotheses,
                ms: t.elapsed().as_secs_f64() * 1e3,
            });
        }
        match self.config.init {
            InitMode::Random { seed } => {
                let mut rng = SplitMix64(seed ^ hash_pixels(obs.pixels));
                self.start_q
                    .extend(self.robot.model.joints().iter().map(|j| {
                        let (lo, hi) = j.limits.search_range();
                        lo + (hi - lo) * rng.next_f64()
                    }));
            }
            _ => self
                .start_q
                .extend(self.robot.model.joints().iter().map(|j| {
                    let (lo, hi) = j.limits.search_range();
                    0.5 * (lo + hi)
                })),
        }
        let camera_from_base = match obs.camera_from_base {
            Some(p) => p,
            None => self.pnp_of_start(obs)?,
        };
        Ok(Start {
            camera_from_base,
            from_initializer: false,
            rms_px: f64::NAN,
            hypotheses: 1,
            ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// The camera pose that best reprojects the start joints' keypoints onto the observed
    /// ones.
    fn pnp_of_start(&mut self, obs: &Observation) -> Result<Isometry3<f64>, Error> {
        forward_kinematics(&self.robot.model, &mut self.data, &self.start_q)?;
        self.pnp_points.clear();
        self.pnp_pixels.clear();
        for (p, &l) in obs.pixels.iter().zip(&self.robot.keypoint_links) {
            if let Some(p) = p {
                self.pnp_points.push(self.data.link_origin(l));
                self.pnp_pixels.push(*p);
            }
        }
        Ok(solve_pnp(&self.pnp_points, &self.pnp_pixels, obs.intrinsics)?.camera_from_base)
    }
}

/// RMS reprojection error of `joints`' keypoints over the present ones, pixels (∞ when a
/// keypoint falls behind the camera).
fn keypoint_rms(
    robot: &Robot,
    data: &mut KinematicsData,
    obs: &Observation,
    joints: &[f64],
    camera_from_base: &Isometry3<f64>,
) -> Result<f64, Error> {
    forward_kinematics(&robot.model, data, joints)?;
    let (mut sum, mut n) = (0.0, 0usize);
    for (p, &l) in obs.pixels.iter().zip(&robot.keypoint_links) {
        let Some(p) = p else { continue };
        let c = camera_from_base * data.link_origin(l);
        if c.z <= 1e-6 {
            return Ok(f64::INFINITY);
        }
        sum += (obs.intrinsics.project(&c) - p).norm_squared();
        n += 1;
    }
    Ok(if n == 0 {
        f64::NAN
    } else {
        (sum / n as f64).sqrt()
    })
}

/// Tracked frames in a row a hand twin must win by more than the noise to be taken (two
/// suffice when their log-likelihood ratio is as large as these frames' at the noise's
/// margin). Why two: on the noisy 80-frame video a re-acquisition landed with the hand a
/// quarter turn off, the next two frames preferred the turn by 4.5 and 18.7σ, and the third,
/// with the hand rolled half-way by then, by 1.5σ only: the hand was carried wrong for six
/// frames (README, "The wrist's turns").
const TWIN_PERSISTENCE: usize = 3;

/// A tracked joint whose σ is at least this fraction of its range's uniform σ is not
/// determined by the frame (the evidence narrowed the prior by less than half): it keeps its
/// predicted value.
const UNDETERMINED_FRACTION: f64 = 0.5;

/// The default of [`EstimatorConfig::observed_max_sigma_deg`].
pub const OBSERVED_MAX_SIGMA_DEG: f64 = 2.0;

/// What [`Estimator::polish`] cost: its own time (ms) and renders, and those of the
/// confidence computed again where it moved the estimate by a discrete step.
struct PolishCost {
    ms: f64,
    renders: RenderCount,
    confidence: Option<(f64, RenderCount)>,
}

/// Local iterations of an estimate polished at the mask's own resolution (the default of
/// [`EstimatorConfig::polish_iterations`]): on the noisy dev sets with a calibrated camera a
/// second iteration gained about half as much as the first (README, "The estimate polished at
/// the mask's resolution").
pub const POLISH_ITERATIONS: usize = 2;

/// A refinement's (or the keypoints') confidence into `est`: the σ's, the ambiguities
/// (reusing `est`'s buffers and `spare`'s), each ambiguous joint's σ at least the spread of
/// its competitors (a uniform distribution over the interval the estimate and its
/// alternatives span either side: `max |Δ| / √3`, capped at the range's uniform σ), and
/// `observed` for the joints with σ at most `max_sigma_deg` and no competitor.
fn apply_confidence(
    model: &edmpose_robot::RobotModel,
    conf: &Confidence,
    max_sigma_deg: f64,
    est: &mut Estimate,
    spare: &mut Vec<Ambiguity>,
) {
    est.joint_sigma.clear();
    est.joint_sigma.extend_from_slice(&conf.joint_sigma);
    est.held_sigma.clear();
    est.held_sigma.extend_from_slice(&conf.held_sigma);
    est.camera_sigma = conf.camera_sigma;
    est.noise = conf.noise;
    edmpose_refine::recycle_ambiguities_into(spare, &mut est.ambiguities);
    for a in &conf.ambiguities {
        let mut b = spare.pop().unwrap_or_default();
        b.clone_from(a);
        est.ambiguities.push(b);
    }
    let n = model.dof();
    est.joint_sigma.resize(n, f64::INFINITY);
    for (i, j) in model.joints().iter().enumerate() {
        let cap = edmpose_refine::uniform_sigma(&j.limits);
        for a in est.ambiguities.iter().filter(|a| a.joints.contains(&i)) {
            let spread = edmpose_robot::angle_difference(a.alternative[i], est.joints[i]).abs()
                / 3f64.sqrt();
            est.joint_sigma[i] = est.joint_sigma[i].max(spread.min(cap));
        }
    }
    let thr = max_sigma_deg.to_radians();
    est.observed.clear();
    est.observed.extend((0..n).map(|i| {
        est.joint_sigma[i] <= thr && !est.ambiguities.iter().any(|a| a.joints.contains(&i))
    }));
}

/// An initializer alternative replaces its best fit as the refinement's start only when its
/// objective is lower by this factor.
const ALTERNATIVE_MARGIN: f64 = 0.9;

/// Fraction of the last frame's joint change [`Estimator::track`] extrapolates (below 1: the
/// change is itself an estimate, and overshooting costs more than lagging).
const VELOCITY_GAIN: f64 = 0.8;

/// FNV-1a over the keypoints' bits: ties a random start to its input.
fn hash_pixels(pixels: &[Option<Vector2<f64>>]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for p in pixels {
        let bits = p.map_or([u64::MAX; 2], |p| [p.x.to_bits(), p.y.to_bits()]);
        for b in bits {
            for byte in b.to_le_bytes() {
                h ^= byte as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_send<T: Send>() {}

    #[test]
    fn estimator_is_send() {
        assert_send::<Estimator>();
    }

    #[test]
    fn random_starts_depend_on_the_input_only() {
        let a = [Some(Vector2::new(1.0, 2.0)), None];
        let b = [Some(Vector2::new(1.0, 2.5)), None];
        assert_eq!(hash_pixels(&a), hash_pixels(&a));
        assert_ne!(hash_pixels(&a), hash_pixels(&b));
        let mut r = SplitMix64(7);
        let v: Vec<f64> = (0..1000).map(|_| r.next_f64()).collect();
        assert!(v.iter().all(|x| (0.0..1.0).contains(x)));
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        assert!((mean - 0.5).abs() < 0.05, "mean {mean}");
    }

    #[test]
    fn init_modes_parse() {
        for m in ["regressor", "mid-range", "random"] {
            assert_eq!(InitMode::parse(m).unwrap().as_str(), m);
        }
        assert!(InitMode::parse("zero").is_none());
    }
}

/// The settings an [`Estimator`] loads from at construction: fixed for its life.
#[derive(Debug, Clone, PartialEq)]
struct BuiltWith {
    urdf: PathBuf,
    keypoints: Option<PathBuf>,
    weights: Option<PathBuf>,
    keypoint_fit: bool,
}

impl BuiltWith {
    fn of(config: &EstimatorConfig) -> Self {
        Self {
            urdf: config.urdf.clone(),
            keypoints: config.keypoints.clone(),
            weights: config.weights.clone(),
            keypoint_fit: config.keypoint_fit,
        }
    }

    /// An error naming the first of them `config` changes.
    fn check(&self, config: &EstimatorConfig) -> Result<(), Error> {
        let changed = if config.urdf != self.urdf {
            Some("urdf")
        } else if config.keypoints != self.keypoints {
            Some("keypoints")
        } else if config.weights != self.weights {
            Some("weights")
        } else if config.keypoint_fit != self.keypoint_fit {
            Some("keypoint_fit")
        } else {
            None
        };
        match changed {
            Some(field) => Err(Error::Input(format!(
                "EstimatorConfig::{field} changed after the Estimator was built; it is read \
                 only when building one: build a new Estimator"
            ))),
            None => Ok(()),
        }
    }
}

/// Every known held joint names one of the robot's and lies in its range.
fn check_known_held(robot: &Robot, config: &RefineConfig) -> Result<(), Error> {
    for (name, value) in &config.known_held {
        let Some(k) = robot.model.held_index(name) else {
            return Err(edmpose_robot::RobotError::UnknownHeldJoint {
                joint: name.clone(),
            }
            .into());
        };
        let limits = robot.model.held_joints()[k].limits;
        if !value.is_finite() || !limits.contains(*value) {
            return Err(Error::Input(format!(
                "held joint {name}={value}: outside its range [{}, {}]",
                limits.lower_rad, limits.upper_rad
            )));
        }
    }
    Ok(())
}
