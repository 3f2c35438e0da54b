//! The refiner's settings, its errors, what it compares against and what it reports, and the
//! constants its searches share.

use super::*;

/// Settings of the refiner.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineConfig {
    /// Render resolution (the observed mask is box-filtered to it).
    pub width: u32,
    pub height: u32,
    /// Huber threshold of the silhouette residuals, render pixels.
    pub huber_px: f64,
    /// Signed distances beyond this (render pixels) count as this much.
    pub clip_px: f64,
    /// Keypoint weight relative to the whole silhouette term (1 = equal total weight).
    pub keypoint_balance: f64,
    /// Joint-7-style starts: values tried for joints the keypoints do not observe.
    pub unobserved_starts: usize,
    /// Magnification of the view of the tip link used to choose the unobserved joints
    /// (1 = off).
    pub tip_zoom: f64,
    /// How each iteration linearises the objective.
    pub solver: Solver,
    /// Where the silhouettes are rasterized: `Auto` (default: wgpu on a hardware GPU, else
    /// the CPU rasterizer), wgpu, or the CPU rasterizer (no driver, no allocation per call).
    /// Read by whoever opens the [`RenderBackend`].
    pub renderer: BackendKind,
    /// Threads the CPU rasterizer spreads each render over (0, the default: one per core, at
    /// most 8). A caller that runs several refiners at once (`eval --jobs`) gives each its
    /// share of the cores, so that they do not take turns on them.
    pub cpu_threads: usize,
    /// Held (off-chain) joints whose value the user knows, by URDF name: fixed at it. Every
    /// other held joint (the Panda's finger opening) is estimated: a search over its range in
    /// the tip view, then a parameter of the Gauss–Newton steps.
    pub known_held: Vec<(String, f64)>,
    /// Decide the tip joint's twins (half and quarter turns) at the image's own resolution
    /// after the last iteration, when the keypoints do not observe it (default on; off saves
    /// a window render per twin, ~10 ms on two CPU cores).
    pub native_twins: bool,
    /// Challenge the wrist's first joint (the chain's third from last on an arm of six or
    /// more joints: the Panda's joint 5, the UR5's wrist 1) after the last iteration by its
    /// turns in sixteenths of a turn, the best stepped and kept by the frame's noise (default
    /// on; see `Refiner::wrist_challenge`; off saves ~20 ms on two CPU cores).
    pub wrist_turns: bool,
    /// Challenge the estimate after the last iteration by the initializer's other starts (its
    /// other basins, as `Refiner::score_starts` scored them; the caller names the one it
    /// refines with `Refiner::challenge_other_starts`), the best stepped and kept by the
    /// frame's noise (default on; see `Refiner::starts_challenge`).
    pub starts_challenge: bool,
    /// How many half steps of the 320×240 sweeps (11.25°) each walk may take: the polish's
    /// walks of the gauge joint (an unknown camera) and then of each singular pair's split
    /// (`Refiner::polish_into` with rivals), and with a calibrated camera the estimate's own
    /// walk of the split after its challenges. Each turn is kept only where it wins by the
    /// frame's noise, and the next is tried only after a win (default 3: a step and a half
    /// of the sweeps; 0: no walks). See `Refiner::rivals_challenge` and `Refiner::half_step`.
    pub walk_steps: usize,
    /// Estimate the observed mask's boundary offset per frame (a mask drawn too wide or too
    /// thin all round, as segmentation gives) and take it out of the silhouette term when it
    /// is significant (default on; see `boundary.rs`).
    pub boundary_offset: bool,
    /// Weight the keypoint term by the keypoints' noise, measured per frame from the
    /// residual of the start (the initializer's fit) over its degrees of freedom: the
    /// configured `keypoint_balance` for keypoints as precise as annotations get (0.5 px),
    /// `(0.5 px / σ)²` of it for noisier ones (default on; tracking keeps the configured
    /// balance: its start is the last frame's state).
    pub keypoint_noise_weight: bool,
    /// Weight of the region term in the objective: the pixels where the render and the
    /// observed mask (as the boundary offset corrects it) disagree, per contour pixel of the
    /// observed mask (a constant per frame; 0: off). It is in the contour term's unit: a contour a pixel off all round
    /// leaves about one disagreeing pixel per contour pixel, and costs about half a pixel's
    /// worth there (the Huber loss of 1 px). A ragged boundary's dropouts and an eroded
    /// margin move it hardly at all, where they pull contour pixels. Gauss–Newton steps on it
    /// as the area between the outlines (an L1 term on the contour residuals, see
    /// `gn_system_on`); the steps and every search are kept or rejected on the sum.
    pub region_weight: f64,
}

/// The refiner's linearisation of the objective; both run the same iterations, multi-starts
/// and damped steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Solver {
    /// Gauss–Newton with analytic Jacobians: one full render per iteration.
    #[default]
    GaussNewton,
    /// Central finite differences of the objective (the baseline): `2·(parameters)` renders
    /// per iteration, batched.
    FiniteDifference,
}

impl Solver {
    /// `gn` or `fd`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "gn" => Some(Self::GaussNewton),
            "fd" => Some(Self::FiniteDifference),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::GaussNewton => "gn",
            Self::FiniteDifference => "fd",
        }
    }
}

/// The global searches run before the first alignment when the start's keypoints reproject
/// within this (RMS, pixels), after it otherwise.
pub(super) const SEARCH_START_RMS_PX: f64 = 5.0;

/// A contour pixel is a silhouette pixel next to the background; the silhouette's edge lies
/// half a pixel further out. Its residual is the other mask's signed distance (zero on that
/// mask's boundary, see [`signed_distance`]) at that edge: the pixel's value plus half a
/// pixel. So an exactly aligned contour costs zero, and one a pixel too wide or too narrow
/// costs the same ±1.
pub(super) const CONTOUR_EDGE_PX: f64 = 0.5;

/// The region term's reweighting in Gauss–Newton treats a contour residual below this as this
/// (refinement pixels): distances between pixel centres do not resolve the boundary finer
/// than half a pixel, and an L1 weight `1/|s|` without a floor would pin the step to the
/// pixels that happen to read 0. (1 px was measured too: noisy sets worse, README.)
pub(super) const REGION_L1_FLOOR_PX: f64 = 0.5;

/// Two joint axes count as coincident (a singular configuration) within these: the sine of
/// the angle between them, and for the restart's raw sweep the second joint's origin off the
/// first's axis (the stepped searches take the same cone instead: `push_singular_splits`).
pub(super) const SINGULAR_AXIS_SIN: f64 = 0.2;
pub(super) const SINGULAR_OFFSET_M: f64 = 0.02;
/// A split along a singular pair must lower the objective by 5 % to be taken.
pub(super) const SINGULAR_MARGIN: f64 = 0.95;

/// With an unknown camera the starts are compared at this many turns of the gauge each (the
/// gauge sweep's spacing; in batches that draw only the base over a layer of the rest).
pub(super) const STARTS_GAUGE_TURNS: usize = 16;

/// Gauss–Newton iterations on the unobserved joints in the zoomed view of the tip.
pub(super) const ZOOM_GN_ITERATIONS: usize = 2;

/// Gauss–Newton iterations on each of the hand's twins before the tip search compares them.
pub(super) const TWIN_GN_ITERATIONS: usize = 1;

/// Levenberg–Marquardt steps a challenger of the final estimate (the tip joint's half-turn
/// twin, the gauge's best other turn) takes before the full objective compares the two
/// ([`Refiner::twin_challenge`]): the estimate has had the refinement's iterations, the
/// challenger, turned raw, has its neighbouring joints, camera and finger opening fitted to
/// the other state. Four steps were tried: mixed, for twice the cost (README).
pub(super) const TWIN_CHALLENGE_STEPS: usize = 2;

/// Spacing of the tip search's fine candidates around the coarse winner and its half turn.
pub(super) const FINE_STEP_RAD: f64 = 0.14;

/// Basins of the tip search's coarse sweep refined by its fine steps (the best samples more
/// than 1.5 coarse steps apart): the coarse grid cannot rank narrow basins by one sample each.
pub(super) const TIP_BASINS: usize = 2;

/// Finite-difference probe widths: joints, camera rotation, camera translation.
pub(super) const FD_JOINT_RAD: f64 = 0.0175;
pub(super) const FD_ROTATION_RAD: f64 = 0.0087;
pub(super) const FD_TRANSLATION_M: f64 = 0.005;

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            huber_px: 2.0,
            clip_px: 30.0,
            keypoint_balance: 1.0,
            unobserved_starts: 4,
            tip_zoom: 4.5,
            solver: Solver::GaussNewton,
            renderer: BackendKind::Auto,
            cpu_threads: 0,
            known_held: Vec::new(),
            native_twins: true,
            wrist_turns: true,
            starts_challenge: true,
            walk_steps: 3,
            boundary_offset: true,
            keypoint_noise_weight: true,
            region_weight: 1.0,
        }
    }
}

/// Errors of the refiner.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RefineError {
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("mask has {got} pixels, the image {width}×{height} needs {expected}")]
    MaskSize {
        got: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error("mask is empty (no robot pixel)")]
    EmptyMask,
    #[error("mask is all robot (no background pixel)")]
    FullMask,
    #[error("{what}: {problem}")]
    Input { what: String, problem: String },
    #[error(
        "internal: a refinement candidate has {joint} = {value} outside its limits [{lower}, \
         {upper}]"
    )]
    OutsideLimits {
        joint: String,
        value: f64,
        lower: f64,
        upper: f64,
    },
}

/// What the refiner compares against.
#[derive(Debug, Clone, Copy)]
pub struct RefineEvidence<'a> {
    /// Robot mask at the image's resolution (row-major); `None`: keypoints only.
    pub mask: Option<&'a [bool]>,
    /// Keypoint pixels in the keypoint map's order.
    pub pixels: &'a [Option<Vector2<f64>>],
    pub intrinsics: &'a PinholeIntrinsics,
    /// Whether `camera_from_base` is calibrated (held fixed).
    pub camera_known: bool,
}

/// The result of a refinement.
#[derive(Debug, Clone)]
pub struct RefineReport {
    pub joints: Vec<f64>,
    /// Held joints' values ([`RobotModel::held_joints`] order): estimated, or as known.
    pub held: Vec<f64>,
    pub camera_from_base: Isometry3<f64>,
    /// Objective before the first iteration, then after each.
    pub objective: Vec<f64>,
    pub iou_initial: f64,
    pub iou_final: f64,
    /// False when there was no mask and only the keypoints were fitted.
    pub used_mask: bool,
    /// How sure the refinement is of it (empty without a mask).
    pub confidence: Confidence,
    /// Where its time and renders went, stage by stage.
    pub stages: StageProfile,
}

/// A stage of a refinement, in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// The initializer's alternative starts scored by their silhouettes (the estimator's).
    Starts,
    /// The observed mask resampled, its distance field, the start's full render.
    Prepare,
    /// The joint-1 gauge's sweep and fine pass (unknown camera).
    Gauge,
    /// The singular splits' sweep.
    Singular,
    /// The unobserved joints' and aliases' multi-start.
    MultiStart,
    /// The held joints (finger opening).
    Held,
    /// The tip joint's turn in its zoomed view.
    Tip,
    /// The Levenberg–Marquardt steps: linearisations and their trial renders.
    Steps,
    /// The challenges of the estimate after its iterations: the tip joint's half-turn twin
    /// and (unknown camera) the gauge's best other turn, each stepped by the refinement's own
    /// Levenberg–Marquardt steps and compared with the estimate by the full objective.
    Challenges,
    /// The twins decided at the image's own resolution.
    NativeTwins,
    /// The final render, the σ's and the competitors.
    Confidence,
    /// The estimate polished at the observed mask's own resolution (the estimator's second
    /// refiner).
    Polish,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 12] = [
        Stage::Starts,
        Stage::Prepare,
        Stage::Gauge,
        Stage::Singular,
        Stage::MultiStart,
        Stage::Held,
        Stage::Tip,
        Stage::Steps,
        Stage::Challenges,
        Stage::NativeTwins,
        Stage::Confidence,
        Stage::Polish,
    ];

    /// Its name in reports (`snake_case`).
    pub fn name(self) -> &'static str {
        match self {
            Stage::Starts => "starts",
            Stage::Prepare => "prepare",
            Stage::Gauge => "gauge",
            Stage::Singular => "singular",
            Stage::MultiStart => "multi_start",
            Stage::Held => "held",
            Stage::Tip => "tip",
            Stage::Steps => "steps",
            Stage::Challenges => "challenges",
            Stage::NativeTwins => "native_twins",
            Stage::Confidence => "confidence",
            Stage::Polish => "polish",
        }
    }
}

/// What one stage cost: wall time and renders.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageCost {
    /// Milliseconds of wall time.
    pub ms: f64,
    /// The renders it made.
    pub renders: RenderCount,
}

/// Where a refinement's time and renders went: one [`StageCost`] per [`Stage`] (zero for
/// the stages that did not run).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageProfile {
    costs: [StageCost; Stage::ALL.len()],
}

impl StageProfile {
    /// The cost of `stage`.
    pub fn get(&self, stage: Stage) -> StageCost {
        self.costs[stage as usize]
    }

    /// Every stage with its cost, in order.
    pub fn iter(&self) -> impl Iterator<Item = (Stage, StageCost)> + '_ {
        Stage::ALL.iter().map(|&s| (s, self.costs[s as usize]))
    }

    /// Add `ms` and `renders` to `stage`.
    pub fn charge(&mut self, stage: Stage, ms: f64, renders: RenderCount) {
        let c = &mut self.costs[stage as usize];
        c.ms += ms;
        c.renders += renders;
    }

    /// Add every stage of `other`.
    pub fn add(&mut self, other: &StageProfile) {
        for (stage, c) in other.iter() {
            self.charge(stage, c.ms, c.renders);
        }
    }

    /// Back to zero.
    pub fn clear(&mut self) {
        *self = Self::default();
    }
}

/// How sure a refinement is of its result.
#[derive(Debug, Clone, Default)]
pub struct Confidence {
    /// 1σ per chain joint (radians; metres for prismatic), from the Laplace approximation at
    /// the final state, capped at the σ of a uniform distribution over the joint's range.
    pub joint_sigma: Vec<f64>,
    /// 1σ per held joint ([`RobotModel::held_joints`] order; 0 for known ones).
    pub held_sigma: Vec<f64>,
    /// With an unknown camera: 1σ of the camera's rotation (radians, the rotation vector's
    /// RMS length) and translation (metres, likewise).
    pub camera_sigma: Option<(f64, f64)>,
    /// The frame's noise the σ's and gaps are in units of.
    pub noise: NoiseModel,
    /// Competitors within [`AMBIGUOUS_SIGMAS`] of the estimate.
    pub ambiguities: Vec<Ambiguity>,
}

impl Default for RefineReport {
    /// An empty report, for [`Refiner::refine_into`] to fill.
    fn default() -> Self {
        Self {
            joints: Vec::new(),
            held: Vec::new(),
            camera_from_base: Isometry3::identity(),
            objective: Vec::new(),
            iou_initial: f64::NAN,
            iou_final: f64::NAN,
            used_mask: false,
            confidence: Confidence::default(),
            stages: StageProfile::default(),
        }
    }
}
