//! The refiner.

use edmpose_geometry::keypoint_fit::{
    apply_step_into, damped_step, fit_keypoints_in, FitOptions, FitWorkspace, KeypointObservation,
};
use edmpose_geometry::{
    apply_alias_into, nearest_within_limits, wrap_into_limits, PinholeIntrinsics,
    StateList as States,
};
use edmpose_render::{
    BackendKind, Hypothesis, Readback, RenderBackend, RenderError, RenderOutput, RenderTally,
    SilhouetteRenderer,
};
use edmpose_robot::{
    check_held, forward_kinematics, held_point_jacobian, point_jacobian, KinematicsData, LinkMesh,
    RobotError, RobotModel,
};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, Vector2, Vector3};

use crate::dt::{signed_distance, DtWorkspace, RowRuns};

/// Settings of the refiner.
#[derive(Debug, Clone)]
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
    /// Held (off-chain) joints whose value the user knows, by URDF name: fixed at it. Every
    /// other held joint (the Panda's finger opening) is estimated: a search over its range in
    /// the tip view, then a parameter of the Gauss–Newton steps.
    pub known_held: Vec<(String, f64)>,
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
const SEARCH_START_RMS_PX: f64 = 5.0;

/// A contour pixel is a silhouette pixel next to the background; the silhouette's edge lies
/// half a pixel further out. Its residual is the other mask's signed distance (zero on that
/// mask's boundary, see [`signed_distance`]) at that edge: the pixel's value plus half a
/// pixel. So an exactly aligned contour costs zero, and one a pixel too wide or too narrow
/// costs the same ±1.
const CONTOUR_EDGE_PX: f64 = 0.5;

/// Two joint axes count as coincident (a singular configuration) within these.
const SINGULAR_AXIS_SIN: f64 = 0.2;
const SINGULAR_OFFSET_M: f64 = 0.02;
/// A split along a singular pair must lower the objective by 5 % to be taken.
const SINGULAR_MARGIN: f64 = 0.95;

/// Gauss–Newton iterations on the unobserved joints in the zoomed view of the tip.
const ZOOM_GN_ITERATIONS: usize = 2;

/// Spacing of the tip search's fine candidates around the coarse winner and its half turn.
const FINE_STEP_RAD: f64 = 0.14;

/// Finite-difference probe widths: joints, camera rotation, camera translation.
const FD_JOINT_RAD: f64 = 0.0175;
const FD_ROTATION_RAD: f64 = 0.0087;
const FD_TRANSLATION_M: f64 = 0.005;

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
            known_held: Vec::new(),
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
pub struct Observation<'a> {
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
        }
    }
}

/// Render-and-compare refinement; owns its renderer and buffers.
pub struct Refiner {
    renderer: CountingRenderer,
    model: RobotModel,
    keypoint_links: Vec<usize>,
    /// Exact keypoint aliases `(i, i+1, i+2)` to try at the start.
    aliases: Vec<usize>,
    /// Joints the keypoints observe (others get multi-starts).
    observed: Vec<bool>,
    config: RefineConfig,
    data: KinematicsData,
    ws: DtWorkspace,
    observed_mask: Vec<bool>,
    sdt: Vec<f64>,
    /// The observed mask and its signed distances in the zoomed view of the tip.
    zoom_mask: Vec<bool>,
    zoom_sdt: Vec<f64>,
    zoom_contour: Vec<usize>,
    /// Keypoint residual buffers and the all-fixed options of [`Self::keypoint_cost`].
    /// Per camera mode (index `usize::from(free pose)`), so alternating calibrated and
    /// uncalibrated frames resizes nothing: the keypoint residual buffers, the keypoint fit's.
    kp_ws: [FitWorkspace; 2],
    kp_fit_ws: [FitWorkspace; 2],
    kp_fixed: FitOptions,
    /// The image-resolution mask `observed_mask`/`sdt` were computed from.
    last_mask: Vec<bool>,
    last_mask_size: (u32, u32),
    /// Scratch: a render's rows as runs, for its distance field at the observed contour.
    runs: RowRuns,
    outputs: Vec<RenderOutput>,
    jac: Vec<Vector3<f64>>,
    /// The unobserved joints, and the joints that are a gauge of the camera pose for the
    /// keypoints (swept when the camera is unknown), by index.
    unobserved: Vec<usize>,
    gauges: Vec<usize>,
    /// Scratch of a search: its candidates, the states they vary (the estimate and its
    /// aliases), their objectives; a refinement's trial steps; the tip search's choice.
    cands: States,
    bases: States,
    values: Vec<f64>,
    trials: States,
    chosen: Vec<f64>,
    /// The linear system of an iteration, the damped solve's factor and step, one Jacobian
    /// row per camera mode; the tip polish's reduced system.
    /// (Per camera mode, as `kp_ws`.)
    sys_h: [DMatrix<f64>; 2],
    sys_g: [DVector<f64>; 2],
    factor: [DMatrix<f64>; 2],
    step: [DVector<f64>; 2],
    rows: [DVector<f64>; 2],
    tip_h: DMatrix<f64>,
    tip_g: DVector<f64>,
    sub_h: DMatrix<f64>,
    sub_g: DVector<f64>,
    sub_step: DVector<f64>,
    sub_factor: DMatrix<f64>,
    /// Keypoint-fit options: everything free (the GN system), the observed joints free
    /// (refinement without a mask).
    kp_all_free: FitOptions,
    kp_observed: FitOptions,
    all_joints: Vec<usize>,
    /// Held joints: the current values every render uses, which are known (fixed), the
    /// estimated ones by index, their point Jacobian, the GN trials' and the held search's
    /// values (flat, `held.len()` per entry).
    held: Vec<f64>,
    held_known: Vec<Option<f64>>,
    held_free: Vec<usize>,
    held_jac: Vec<Vector3<f64>>,
    trial_held: Vec<f64>,
    held_cands: Vec<f64>,
    held_best: Vec<f64>,
    /// The start brought inside the limits.
    start_q: Vec<f64>,
    /// The zoomed view `zoom_mask`, `zoom_sdt` and `zoom_contour` hold (none after a new
    /// mask): the held and tip searches look at the same tip point and reuse them.
    zoom_key: Option<PinholeIntrinsics>,
}

const BATCH: u32 = 8;

/// What a refinement cost in renders: whole-robot renders, layered ones (only the links that
/// move across their batch, drawn over a layer of the still ones rendered once per batch:
/// the CPU rasterizer's [`RenderTally`]), and the pixels they could touch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderCount {
    pub full: usize,
    pub partial: usize,
    pub pixels: u64,
}

/// The refiner's renderer, counting what it renders.
#[derive(Debug)]
struct CountingRenderer {
    renderer: SilhouetteRenderer,
    /// The renderer's tally at the last reset.
    since: RenderTally,
}

impl CountingRenderer {
    /// Render `hypotheses` after checking that each is a configuration the robot can take:
    /// every chain and held joint within its URDF limits. The searches build their candidates
    /// inside the limits; a candidate outside them is a bug in a search, reported rather than
    /// scored.
    fn render_checked(
        &mut self,
        model: &RobotModel,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RefineError> {
        for h in hypotheses {
            let chain = model
                .joints()
                .iter()
                .zip(h.joints)
                .map(|(j, v)| (&j.name, j.limits, *v));
            let held = model
                .held_joints()
                .iter()
                .zip(h.held)
                .map(|(j, v)| (&j.name, j.limits, *v));
            if let Some((joint, limits, value)) =
                chain.chain(held).find(|(_, l, v)| !l.contains(*v))
            {
                return Err(RefineError::OutsideLimits {
                    joint: joint.clone(),
                    value,
                    lower: limits.lower_rad,
                    upper: limits.upper_rad,
                });
            }
        }
        self.render(intrinsics, hypotheses, outputs, readback)
    }

    /// Render `hypotheses` as given, counted.
    fn render(
        &mut self,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RefineError> {
        self.renderer
            .render(intrinsics, hypotheses, outputs, readback)?;
        Ok(())
    }
}

/// Entries `range` (at most [`BATCH`]) of `states` as render hypotheses, the held joints at
/// `held`.
fn hypotheses<'a>(states: &'a States, range: std::ops::Range<usize>, held: &'a [f64]) -> Batch<'a> {
    let mut b = Batch::default();
    for k in range {
        b.push(Hypothesis::new(states.joints(k), states.pose(k)).with_held(held));
    }
    b
}

/// Up to [`BATCH`] hypotheses on the stack.
struct Batch<'a> {
    hyps: [Hypothesis<'a>; BATCH as usize],
    len: usize,
}

impl Default for Batch<'_> {
    fn default() -> Self {
        Self {
            hyps: [Hypothesis {
                joints: &[],
                held: &[],
                camera_from_base: Isometry3::identity(),
            }; BATCH as usize],
            len: 0,
        }
    }
}

impl<'a> Batch<'a> {
    fn push(&mut self, hypothesis: Hypothesis<'a>) {
        self.hyps[self.len] = hypothesis;
        self.len += 1;
    }

    fn as_slice(&self) -> &[Hypothesis<'a>] {
        &self.hyps[..self.len]
    }
}

impl std::fmt::Debug for Refiner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Refiner")
            .field("renderer", &self.renderer)
            .finish()
    }
}

/// The objective's weights: the silhouette term's scale (the start's contour size) and the
/// keypoint term's.
#[derive(Debug, Clone, Copy)]
struct Weights {
    n_ref: f64,
    kp_weight: f64,
}

impl Weights {
    /// For a start whose render has `contour` contour pixels and `n_kp` present keypoints:
    /// the keypoint term gets `balance` times the silhouette term's total weight.
    fn new(contour: usize, balance: f64, n_kp: usize) -> Self {
        let n_ref = contour.max(50) as f64;
        Self {
            n_ref,
            kp_weight: balance * n_ref / (2.0 * n_kp as f64),
        }
    }

    /// The objective from a mean silhouette cost and a keypoint cost.
    fn objective(&self, silhouette_mean: f64, keypoint_cost: f64) -> f64 {
        self.n_ref * silhouette_mean + self.kp_weight * keypoint_cost
    }
}

/// A refinement's start: the render camera, the weights and the objective there.
struct Start {
    cam: PinholeIntrinsics,
    w: Weights,
    objective: f64,
}

impl Refiner {
    /// Build a refiner over `meshes` (use simplified ones), for a robot whose keypoints are
    /// `keypoint_links`, with the initializer's `aliases`, `observed` and `gauge` joints.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        backend: RenderBackend,
        model: &RobotModel,
        meshes: &[LinkMesh],
        keypoint_links: Vec<usize>,
        aliases: Vec<usize>,
        observed: Vec<bool>,
        gauge: Vec<bool>,
        config: RefineConfig,
    ) -> Result<Self, RefineError> {
        let n = (config.width * config.height) as usize;
        if config.width < 16 || config.height < 16 {
            return Err(RefineError::Input {
                what: "refine resolution".into(),
                problem: format!(
                    "{}×{} is too small (at least 16×16)",
                    config.width, config.height
                ),
            });
        }
        let dof = model.dof();
        if keypoint_links.iter().any(|&l| l >= model.links().len())
            || aliases.iter().any(|&a| a + 2 >= dof)
            || observed.len() != dof
            || gauge.len() != dof
        {
            return Err(RefineError::Input {
                what: "refiner set-up".into(),
                problem: format!(
                    "{} keypoint links, aliases {aliases:?}, {} observed and {} gauge flags do \
                     not fit a {dof}-joint robot with {} links",
                    keypoint_links.len(),
                    observed.len(),
                    gauge.len(),
                    model.links().len()
                ),
            });
        }
        let renderer = SilhouetteRenderer::with_backend(
            backend,
            model,
            meshes,
            config.width,
            config.height,
            BATCH,
        )?;
        let nh = model.held_joints().len();
        let mut held_known = vec![None; nh];
        for (name, value) in &config.known_held {
            let Some(k) = model.held_index(name) else {
                return Err(RobotError::UnknownHeldJoint {
                    joint: name.clone(),
                }
                .into());
            };
            let h = &model.held_joints()[k];
            if !value.is_finite() || !h.limits.contains(*value) {
                return Err(RefineError::Input {
                    what: format!("held joint {name}"),
                    problem: format!(
                        "value {value} is outside its range [{}, {}]",
                        h.limits.lower_rad, h.limits.upper_rad
                    ),
                });
            }
            held_known[k] = Some(*value);
        }
        let held_free: Vec<usize> = (0..nh).filter(|&k| held_known[k].is_none()).collect();
        let m = held_free.len();
        let cols = dof + 6 + m;
        Ok(Self {
            held: model.held_defaults(),
            held_jac: vec![Vector3::zeros(); nh],
            trial_held: Vec::with_capacity(3 * nh),
            held_cands: Vec::with_capacity(BATCH as usize * nh),
            held_best: Vec::with_capacity(nh),
            start_q: Vec::with_capacity(dof),
            zoom_key: None,
            held_known,
            held_free,
            unobserved: (0..dof).filter(|&i| !observed[i]).collect(),
            gauges: (0..dof).filter(|&i| gauge[i]).collect(),
            cands: States::default(),
            bases: States::default(),
            values: Vec::new(),
            trials: States::default(),
            chosen: vec![0.0; dof],
            sys_h: [DMatrix::zeros(dof + m, dof + m), DMatrix::zeros(cols, cols)],
            sys_g: [DVector::zeros(dof + m), DVector::zeros(cols)],
            factor: [DMatrix::zeros(dof + m, dof + m), DMatrix::zeros(cols, cols)],
            step: [DVector::zeros(dof + m), DVector::zeros(cols)],
            rows: [DVector::zeros(dof + m), DVector::zeros(cols)],
            tip_h: DMatrix::zeros(0, 0),
            tip_g: DVector::zeros(0),
            sub_h: DMatrix::zeros(0, 0),
            sub_g: DVector::zeros(0),
            sub_step: DVector::zeros(0),
            sub_factor: DMatrix::zeros(0, 0),
            kp_all_free: FitOptions {
                free_joints: vec![true; dof],
                free_pose: false,
                iterations: 0,
            },
            kp_observed: FitOptions {
                free_joints: observed.clone(),
                free_pose: false,
                iterations: 1,
            },
            all_joints: (0..dof).collect(),
            renderer: CountingRenderer {
                renderer,
                since: RenderTally::default(),
            },
            data: KinematicsData::new(model),
            jac: vec![Vector3::zeros(); model.dof()],
            model: model.clone(),
            keypoint_links,
            aliases,
            observed,
            ws: DtWorkspace::default(),
            observed_mask: vec![false; n],
            sdt: vec![0.0; n],
            zoom_mask: vec![false; n],
            zoom_sdt: vec![0.0; n],
            zoom_contour: Vec::new(),
            kp_ws: Default::default(),
            kp_fit_ws: Default::default(),
            kp_fixed: FitOptions {
                free_joints: vec![false; model.dof()],
                free_pose: false,
                iterations: 0,
            },
            last_mask: Vec::new(),
            last_mask_size: (0, 0),
            runs: RowRuns::default(),
            outputs: (0..BATCH)
                .map(|_| RenderOutput::new(config.width, config.height))
                .collect(),
            config,
        })
    }

    pub fn adapter(&self) -> String {
        self.renderer.renderer.adapter()
    }

    /// The renders made since the last [`Self::reset_render_count`] (or since built).
    pub fn render_count(&self) -> RenderCount {
        let (now, since) = (self.renderer.renderer.tally(), self.renderer.since);
        RenderCount {
            full: (now.full - since.full) as usize,
            partial: (now.partial - since.partial) as usize,
            pixels: now.pixels - since.pixels,
        }
    }

    /// Start counting renders afresh.
    pub fn reset_render_count(&mut self) {
        self.renderer.since = self.renderer.renderer.tally();
    }

    /// Box-filter the image-resolution mask to the render resolution and take its signed
    /// distance transform.
    fn set_mask(&mut self, mask: &[bool], intr: &PinholeIntrinsics) -> Result<(), RefineError> {
        let (iw, ih) = (intr.width as usize, intr.height as usize);
        if mask.len() != iw * ih {
            return Err(RefineError::MaskSize {
                got: mask.len(),
                expected: iw * ih,
                width: intr.width,
                height: intr.height,
            });
        }
        let robot = mask.iter().filter(|&&m| m).count();
        if robot == 0 {
            return Err(RefineError::EmptyMask);
        }
        if robot == mask.len() {
            return Err(RefineError::FullMask);
        }
        // The same mask again (scoring starts, then refining): its distances are in place.
        if self.last_mask.as_slice() == mask && self.last_mask_size == (intr.width, intr.height) {
            return Ok(());
        }
        self.last_mask.clear();
        self.last_mask.extend_from_slice(mask);
        self.last_mask_size = (intr.width, intr.height);
        self.zoom_key = None;
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        for y in 0..h {
            let (y0, y1) = (y * ih / h, ((y + 1) * ih / h).max(y * ih / h + 1));
            for x in 0..w {
                let (x0, x1) = (x * iw / w, ((x + 1) * iw / w).max(x * iw / w + 1));
                let (mut on, mut all) = (0, 0);
                for yy in y0..y1.min(ih) {
                    for xx in x0..x1.min(iw) {
                        on += mask[yy * iw + xx] as usize;
                        all += 1;
                    }
                }
                self.observed_mask[y * w + x] = 2 * on >= all.max(1);
            }
        }
        signed_distance(&self.observed_mask, w, h, &mut self.ws, &mut self.sdt);
        Ok(())
    }

    fn huber(&self, s: f64) -> f64 {
        let a = s.abs().min(self.config.clip_px);
        let d = self.config.huber_px;
        if a <= d {
            0.5 * a * a
        } else {
            d * (a - d * 0.5)
        }
    }

    fn contour(out: &RenderOutput, x: usize, y: usize) -> bool {
        let (w, h) = (out.width as usize, out.height as usize);
        let i = y * w + x;
        if out.link[i] == 0 {
            return false;
        }
        x == 0
            || y == 0
            || x + 1 == w
            || y + 1 == h
            || out.link[i - 1] == 0
            || out.link[i + 1] == 0
            || out.link[i - w] == 0
            || out.link[i + w] == 0
    }

    /// Mean silhouette cost over the rendered contour of output `k`, and the contour count.
    fn silhouette_cost(&self, k: usize) -> (f64, usize) {
        self.silhouette_cost_on(k, &self.sdt)
    }

    /// Render up to [`BATCH`] `candidates` through `cam` and return the index of the one with
    /// the lowest [`Self::symmetric_cost`] against `sdt` and `observed_contour`.
    fn best_in_view(
        &mut self,
        cam: &PinholeIntrinsics,
        candidates: &States,
        sdt: &[f64],
        observed_contour: &[usize],
    ) -> Result<usize, RefineError> {
        let n = candidates.len();
        let hyps = hypotheses(candidates, 0..n, &self.held);
        self.renderer.render_checked(
            &self.model,
            cam,
            hyps.as_slice(),
            &mut self.outputs[..n],
            Readback::Silhouette,
        )?;
        let mut best = (f64::INFINITY, 0usize);
        for c in 0..n {
            let cost = self.symmetric_cost(c, sdt, observed_contour, best.0);
            if cost < best.0 {
                best = (cost, c);
            }
        }
        Ok(best.1)
    }

    /// Both directions of contour alignment for output `k`: the mean robust observed signed
    /// distance over the rendered contour (model→image) plus the mean robust rendered signed
    /// distance over the observed contour pixels `observed_contour` (image→model: features
    /// the observation has and the render lacks, such as the side of a nearly symmetric hand).
    ///
    /// Only a cost below `bound` matters to the searches (each keeps the lowest so far): the
    /// image→model term is never negative, so when model→image alone reaches `bound`, that
    /// term is skipped and model→image returned, which is still `>= bound`; and its sum stops
    /// once it is clearly past `bound`. The choice is the same as with every term computed.
    fn symmetric_cost(
        &mut self,
        k: usize,
        sdt: &[f64],
        observed_contour: &[usize],
        bound: f64,
    ) -> f64 {
        let (m2i, _) = self.silhouette_cost_on(k, sdt);
        if observed_contour.is_empty() || m2i >= bound {
            return m2i;
        }
        // The render's signed distance only where it is read, at the observed contour, from
        // its rows' runs: exact up to the Huber clip, and any larger value clips the same.
        let out = &self.outputs[k];
        let (w, h) = (out.width as usize, out.height as usize);
        self.runs.build(w, h, |j| out.link[j] != 0);
        let reach = self.config.clip_px.max(0.0).ceil() as usize + 1;
        let n = observed_contour.len() as f64;
        let mut sum = 0.0;
        for (c, &i) in observed_contour.iter().enumerate() {
            let d = self.runs.signed_distance_at(i % w, i / w, reach);
            sum += self.huber(d + CONTOUR_EDGE_PX);
            // The terms are not negative: once the partial sum is clearly past `bound`
            // (a relative margin far above rounding), the whole is too; stop.
            if c % 32 == 31 && m2i + sum / n > bound * (1.0 + 1e-12) {
                return m2i + sum / n;
            }
        }
        m2i + sum / n
    }

    /// [`Self::silhouette_cost`] against the signed distances `sdt`.
    fn silhouette_cost_on(&self, k: usize, sdt: &[f64]) -> (f64, usize) {
        let out = &self.outputs[k];
        let (w, h) = (out.width as usize, out.height as usize);
        let (mut sum, mut n) = (0.0, 0usize);
        for y in 0..h {
            for x in 0..w {
                if Self::contour(out, x, y) {
                    sum += self.huber(sdt[y * w + x] + CONTOUR_EDGE_PX);
                    n += 1;
                }
            }
        }
        if n == 0 {
            (self.huber(self.config.clip_px), 0)
        } else {
            (sum / n as f64, n)
        }
    }

    fn iou(&self, k: usize) -> f64 {
        let out = &self.outputs[k];
        let (mut i, mut u) = (0usize, 0usize);
        for (l, &m) in out.link.iter().zip(&self.observed_mask) {
            let r = *l != 0;
            i += (r && m) as usize;
            u += (r || m) as usize;
        }
        if u == 0 {
            1.0
        } else {
            i as f64 / u as f64
        }
    }

    fn keypoint_cost(
        &mut self,
        obs: &Observation,
        q: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<f64, RefineError> {
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        let r = self.kp_ws[usize::from(!obs.camera_known)].residuals(
            &self.model,
            &mut self.data,
            &kobs,
            q,
            pose,
            &self.kp_fixed,
        )?;
        Ok(0.5 * r.norm_squared())
    }

    /// Refine from `q0`, `pose0` for exactly `iterations` iterations, with the global
    /// searches (aliases, unobserved joints, the joint-1 gauge) after the first.
    pub fn refine(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
    ) -> Result<RefineReport, RefineError> {
        let mut report = RefineReport::default();
        self.refine_with(obs, q0, pose0, &[], iterations, true, &mut report)?;
        Ok(report)
    }

    /// [`Self::refine`] into `report`, reusing its buffers: after the first call with a given
    /// robot, image and camera mode, a refinement allocates nothing.
    pub fn refine_into(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.refine_with(obs, q0, pose0, &[], iterations, true, report)
    }

    /// The refinement objective of each of the `count` starts `start(0..count)` against the
    /// observation, rendered in batches, with the weights the refinement of the first would
    /// use, into `out` (one per start): to choose where to refine from among the
    /// initializer's hypotheses. Without a mask, the keypoint term alone. The states are
    /// scored as given (the refinement itself brings a start inside the limits).
    pub fn score_starts<'a>(
        &mut self,
        obs: &Observation,
        count: usize,
        start: impl Fn(usize) -> Hypothesis<'a>,
        out: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        out.clear();
        let Some(mask) = obs.mask else {
            for k in 0..count {
                let h = start(k);
                out.push(self.keypoint_cost(obs, h.joints, &h.camera_from_base)?);
            }
            return Ok(());
        };
        self.set_mask(mask, obs.intrinsics)?;
        self.reset_held();
        let cam = obs.intrinsics.scaled(self.config.width, self.config.height);
        let n_kp = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
        let mut weights: Option<Weights> = None;
        for first in (0..count).step_by(BATCH as usize) {
            let end = (first + BATCH as usize).min(count);
            let mut kp = [0.0; BATCH as usize];
            for k in first..end {
                let h = start(k);
                self.model.check_joints(h.joints)?;
                kp[k - first] = self.keypoint_cost(obs, h.joints, &h.camera_from_base)?;
            }
            let mut batch = Batch::default();
            for k in first..end {
                batch.push(start(k).with_held(&self.held));
            }
            self.renderer.render(
                &cam,
                batch.as_slice(),
                &mut self.outputs[..end - first],
                Readback::Silhouette,
            )?;
            for (k, kp_cost) in kp.iter().enumerate().take(end - first) {
                let (s, n_c) = self.silhouette_cost(k);
                let balance = self.config.keypoint_balance;
                let w = *weights.get_or_insert_with(|| Weights::new(n_c, balance, n_kp));
                out.push(w.objective(s, *kp_cost));
            }
        }
        Ok(())
    }

    /// The gradient of the refinement objective at (`q`, `pose`) as `solver` sees it:
    /// analytic (Gauss–Newton's `Jᵀ W r`) or by central differences; joints first, then the
    /// camera twist `(ω, v)` when the camera is unknown. For checks and diagnostics: the two
    /// agree where the analytic silhouette Jacobian is right.
    pub fn objective_gradient(
        &mut self,
        obs: &Observation,
        q: &[f64],
        pose: &Isometry3<f64>,
        solver: Solver,
    ) -> Result<Vec<f64>, RefineError> {
        self.model.check_joints(q)?;
        self.check_observation(obs)?;
        self.reset_held();
        let mask = obs.mask.ok_or(RefineError::EmptyMask)?;
        let Start {
            cam,
            w,
            objective: f0,
        } = self.begin(obs, mask, q, pose)?;
        match solver {
            Solver::GaussNewton => self.gn_system(obs, &cam, q, pose, w)?,
            Solver::FiniteDifference => self.fd_system(obs, &cam, q, pose, w, f0)?,
        };
        // Joints and camera (the held joints' entries, which only Gauss–Newton has, left out).
        let cols = q.len() + if obs.camera_known { 0 } else { 6 };
        Ok(self.sys_g[usize::from(!obs.camera_known)]
            .iter()
            .take(cols)
            .copied()
            .collect())
    }

    /// Take the mask, render the start fully into slot 0 and fix the weights: keypoints
    /// (full-resolution pixels) against the silhouette's mean cost, scaled by the start's
    /// contour size.
    fn begin(
        &mut self,
        obs: &Observation,
        mask: &[bool],
        q: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<Start, RefineError> {
        self.set_mask(mask, obs.intrinsics)?;
        let cam = obs.intrinsics.scaled(self.config.width, self.config.height);
        let n_kp = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
        let hyp = [Hypothesis::new(q, *pose).with_held(&self.held)];
        self.renderer.render_checked(
            &self.model,
            &cam,
            &hyp,
            &mut self.outputs[..1],
            Readback::All,
        )?;
        let (s0, n_c) = self.silhouette_cost(0);
        let w = Weights::new(n_c, self.config.keypoint_balance, n_kp);
        let objective = w.objective(s0, self.keypoint_cost(obs, q, pose)?);
        Ok(Start { cam, w, objective })
    }

    /// Local refinement only (no global searches): for tracking, where the start is the
    /// previous frame's estimate (joints, camera, and held joints `held0`: empty for their
    /// defaults) and already in the right basin.
    pub fn refine_local(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
    ) -> Result<RefineReport, RefineError> {
        let mut report = RefineReport::default();
        self.refine_with(obs, q0, pose0, held0, iterations, false, &mut report)?;
        Ok(report)
    }

    /// [`Self::refine_local`] into `report`, reusing its buffers (no allocation once warm).
    pub fn refine_local_into(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.refine_with(obs, q0, pose0, held0, iterations, false, report)
    }

    /// The held joints at their start: the known values, the others at `held0` (empty: their
    /// defaults).
    fn reset_held_to(&mut self, held0: &[f64]) -> Result<(), RefineError> {
        if !held0.is_empty() {
            check_held(&self.model, held0)?;
        }
        for (k, h) in self.model.held_joints().iter().enumerate() {
            self.held[k] = match self.held_known[k] {
                Some(v) => v,
                None if held0.is_empty() => h.default,
                None => h.limits.clamp(held0[k]),
            };
        }
        self.data.held.copy_from_slice(&self.held);
        Ok(())
    }

    /// [`Self::reset_held_to`] the defaults.
    fn reset_held(&mut self) {
        self.reset_held_to(&[]).expect("no values to check");
    }

    #[allow(clippy::too_many_arguments)]
    fn refine_with(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
        global: bool,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.model.check_joints(q0)?;
        self.check_observation(obs)?;
        self.reset_held_to(held0)?;
        // A start outside the limits (a perturbed or predicted configuration) is brought
        // inside first: the refinement only visits configurations the robot can take.
        let mut start = std::mem::take(&mut self.start_q);
        start.clear();
        start.extend(
            q0.iter()
                .zip(self.model.joints())
                .map(|(v, j)| j.limits.clamp(*v)),
        );
        let out = self.refine_clamped(obs, &start, pose0, iterations, global, report);
        self.start_q = start;
        out
    }

    fn refine_clamped(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
        global: bool,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        report.held.clear();
        report.held.extend_from_slice(&self.held);
        let Some(mask) = obs.mask else {
            return self.keypoints_only(obs, q0, pose0, iterations, report);
        };
        let Start {
            cam,
            w,
            objective: f0,
        } = self.begin(obs, mask, q0, pose0)?;
        let n_kp = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
        let iou_initial = self.iou(0);
        let RefineReport {
            joints: q,
            objective,
            ..
        } = report;
        q.clear();
        q.extend_from_slice(q0);
        let mut pose = *pose0;
        let mut current = f0;
        objective.clear();
        objective.push(current);
        let mut mu = 1e-2;
        // Where the final state's silhouette is: slot 0, or the last accepted trial's slot.
        let mut final_slot = 0;
        let free_pose = !obs.camera_known;
        let n = q.len();
        // The global searches over what keypoints cannot tell (gauge, singular splits, aliases,
        // unobserved joints) run first, before an alignment biases the comparison towards the
        // start; the tip search after one alignment (its zoomed view is centred on the
        // current tip, which must be in place), or first too when there is one iteration.
        // A start whose keypoints are off (a perturbed or random start, not the initializer's
        // fit) is aligned once before any search: raw candidates compare fairly only once the
        // keypoints are in place.
        let start_rms_px = (self.keypoint_cost(obs, q0, pose0)? / n_kp as f64).sqrt();
        let first = usize::from(start_rms_px > SEARCH_START_RMS_PX && iterations >= 2);
        let (restart_at, tip_at) = if global {
            (first, (first + 1).min(iterations.saturating_sub(1)))
        } else {
            (usize::MAX, usize::MAX)
        };
        for it in 0..iterations {
            if it == restart_at && !obs.camera_known && !self.gauges.is_empty() {
                self.gauge_sweep(obs, &cam, q, &mut pose, w, &mut current)?;
                self.gauge_fine(obs, mask, q, &mut pose, w, &mut current)?;
            }
            if it == restart_at {
                self.singular_sweep(obs, &cam, q, &pose, w, &mut current)?;
                self.multi_start(obs, &cam, q, &mut pose, w, &mut current)?;
            }
            if it == tip_at {
                // The hand's turn is judged with the fingers as open as they look, and the
                // opening again with the hand turned right.
                self.held_search(obs, mask, q, &pose, w, &mut current)?;
                self.tip_search(obs, mask, q, &pose, w, &mut current)?;
                self.held_search(obs, mask, q, &pose, w, &mut current)?;
            }
            // Linearise at the current render (slot 0).
            match self.config.solver {
                Solver::GaussNewton => self.gn_system(obs, &cam, q, &pose, w)?,
                Solver::FiniteDifference => self.fd_system(obs, &cam, q, &pose, w, current)?,
            }
            // Three damped steps, rendered in one batch.
            let mus = [mu * 0.1, mu, mu * 10.0];
            let mut trials = std::mem::take(&mut self.trials);
            trials.reset(n);
            self.trial_held.clear();
            for m in mus {
                let slot = usize::from(free_pose);
                if !damped_step(
                    &mut self.factor[slot],
                    &self.sys_h[slot],
                    &self.sys_g[slot],
                    m,
                    1e-6,
                    &mut self.step[slot],
                ) {
                    self.step[slot].fill(0.0);
                }
                let t = trials.push(q, pose);
                let p = apply_step_into(
                    &self.model,
                    q,
                    &pose,
                    &self.all_joints,
                    free_pose,
                    &self.step[slot],
                    t,
                );
                *trials.pose_mut(trials.len() - 1) = p;
                // The held joints' part of the step (after the pose's), inside their range.
                let first_held = n + if free_pose { 6 } else { 0 };
                let nh = self.held.len();
                let base = self.trial_held.len();
                self.trial_held.extend_from_slice(&self.held);
                if self.step[slot].len() == first_held + self.held_free.len() {
                    for (a, &k) in self.held_free.iter().enumerate() {
                        let l = self.model.held_joints()[k].limits;
                        self.trial_held[base + k] =
                            l.clamp(self.held[k] + self.step[slot][first_held + a]);
                    }
                }
                debug_assert_eq!(self.trial_held.len(), base + nh);
            }
            let nh = self.held.len();
            let mut hyps = Batch::default();
            for t in 0..3 {
                hyps.push(
                    Hypothesis::new(trials.joints(t), trials.pose(t))
                        .with_held(&self.trial_held[t * nh..(t + 1) * nh]),
                );
            }
            self.renderer.render_checked(
                &self.model,
                &cam,
                hyps.as_slice(),
                &mut self.outputs[1..4],
                Readback::Silhouette,
            )?;
            let mut best: Option<(f64, usize)> = None;
            for t in 0..3 {
                let (s, _) = self.silhouette_cost(1 + t);
                let f = w.objective(
                    s,
                    self.keypoint_cost(obs, trials.joints(t), &trials.pose(t))?,
                );
                if f < current && best.is_none_or(|(b, _)| f < b) {
                    best = Some((f, t));
                }
            }
            match best {
                Some((f, t)) => {
                    q.copy_from_slice(trials.joints(t));
                    pose = trials.pose(t);
                    self.held
                        .copy_from_slice(&self.trial_held[t * nh..(t + 1) * nh]);
                    self.data.held.copy_from_slice(&self.held);
                    current = f;
                    if it + 1 < iterations {
                        // The next linearisation needs the surface points: render the step
                        // fully.
                        let accepted = [Hypothesis::new(q, pose).with_held(&self.held)];
                        self.renderer.render_checked(
                            &self.model,
                            &cam,
                            &accepted,
                            &mut self.outputs[..1],
                            Readback::All,
                        )?;
                    } else {
                        // The last step: its silhouette (slot 1 + t) is all the IoU needs.
                        final_slot = 1 + t;
                    }
                    mu = mus[t].clamp(1e-6, 1e6);
                }
                None => mu = (mu * 100.0).min(1e6),
            }
            self.trials = trials;
            objective.push(current);
        }
        report.iou_final = self.iou(final_slot);
        report.held.clear();
        report.held.extend_from_slice(&self.held);
        report.camera_from_base = pose;
        report.iou_initial = iou_initial;
        report.used_mask = true;
        Ok(())
    }

    /// The Gauss–Newton system `(JᵀWJ, JᵀWr)` at the current render (slot 0), into
    /// `sys_h`, `sys_g`: analytic Jacobians of the signed distance at every rendered contour
    /// pixel (kinematic Jacobian of the rendered surface point, projection,
    /// distance-transform gradient; Huber weights), plus the weighted keypoint reprojection
    /// residuals.
    fn gn_system(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
    ) -> Result<(), RefineError> {
        let sdt = std::mem::take(&mut self.sdt);
        let slot = usize::from(!obs.camera_known);
        let mut h = std::mem::take(&mut self.sys_h[slot]);
        let mut g = std::mem::take(&mut self.sys_g[slot]);
        let out = self.gn_system_on(obs, cam, &sdt, q, pose, w, &mut h, &mut g);
        self.sdt = sdt;
        self.sys_h[slot] = h;
        self.sys_g[slot] = g;
        out
    }

    /// The Gauss–Newton system into `h`, `g` against the signed distances `sdt` seen through
    /// `cam` (the full view or the zoomed view of the tip); `kp_weight = 0` leaves the
    /// keypoints out.
    #[allow(clippy::too_many_arguments)]
    fn gn_system_on(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        sdt: &[f64],
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        h: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
    ) -> Result<(), RefineError> {
        let Weights { n_ref, kp_weight } = w;
        let free_pose = !obs.camera_known;
        let n = q.len();
        // Columns: the joints, the camera twist when free, the estimated held joints.
        let first_held = n + if free_pose { 6 } else { 0 };
        let cols = first_held + self.held_free.len();
        if h.shape() != (cols, cols) {
            *h = DMatrix::zeros(cols, cols);
        }
        if g.len() != cols {
            *g = DVector::zeros(cols);
        }
        h.fill(0.0);
        g.fill(0.0);
        self.data.held.copy_from_slice(&self.held);
        forward_kinematics(&self.model, &mut self.data, q)?;
        let (w, hh) = (self.config.width as usize, self.config.height as usize);
        let (_, n_c) = self.silhouette_cost_on(0, sdt);
        let scale = n_ref / n_c.max(1) as f64;
        let rot = pose.rotation.to_rotation_matrix();
        // One row buffer per camera mode (the tip polish holds the camera, the main loop may
        // not): neither is resized once warm.
        let slot = usize::from(free_pose);
        let mut row = std::mem::take(&mut self.rows[slot]);
        if row.len() != cols {
            row = DVector::zeros(cols);
        }
        for y in 1..hh - 1 {
            for x in 1..w - 1 {
                if !Self::contour(&self.outputs[0], x, y) {
                    continue;
                }
                let i = y * w + x;
                let s = (sdt[i] + CONTOUR_EDGE_PX).clamp(-self.config.clip_px, self.config.clip_px);
                if s.abs() >= self.config.clip_px {
                    continue;
                }
                let grad = Vector2::new(
                    0.5 * (sdt[i + 1] - sdt[i - 1]),
                    0.5 * (sdt[i + w] - sdt[i - w]),
                );
                let link = self.outputs[0].link[i] as usize - 1;
                let pl = self.outputs[0].point_in_link[i];
                let p_link = Point3::new(pl[0] as f64, pl[1] as f64, pl[2] as f64);
                let p_cam = pose * (self.data.base_from_link[link] * p_link);
                if p_cam.z <= 1e-3 {
                    continue;
                }
                let (_, jp) = cam.project_with_jacobian(&p_cam);
                // d s / d p_cam = ∇sᵀ · Jπ.
                let a = Vector3::new(
                    grad.x * jp[0][0] + grad.y * jp[1][0],
                    grad.x * jp[0][1] + grad.y * jp[1][1],
                    grad.x * jp[0][2] + grad.y * jp[1][2],
                );
                point_jacobian(&self.model, &self.data, link, &p_link, &mut self.jac)?;
                for c in 0..n {
                    row[c] = a.dot(&(rot * self.jac[c]));
                }
                if free_pose {
                    let wv = p_cam.coords.cross(&a);
                    for c in 0..3 {
                        row[n + c] = wv[c];
                        row[n + 3 + c] = a[c];
                    }
                }
                if !self.held_free.is_empty() {
                    held_point_jacobian(
                        &self.model,
                        &self.data,
                        link,
                        &p_link,
                        &mut self.held_jac,
                    )?;
                    for (c, &k) in self.held_free.iter().enumerate() {
                        row[first_held + c] = a.dot(&(rot * self.held_jac[k]));
                    }
                }
                let weight = scale * (self.config.huber_px / s.abs().max(1e-9)).min(1.0);
                h.ger(weight, &row, &row, 1.0);
                g.axpy(weight * s, &row, 1.0);
            }
        }
        self.rows[slot] = row;
        if kp_weight == 0.0 {
            return Ok(());
        }
        // Keypoints.
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        self.kp_all_free.free_pose = free_pose;
        let (r, jk) = self.kp_ws[slot].residuals_and_jacobian(
            &self.model,
            &mut self.data,
            &kobs,
            q,
            pose,
            &self.kp_all_free,
        )?;
        // The keypoints do not depend on the held joints: their block is the leading one.
        h.view_mut((0, 0), (first_held, first_held))
            .gemm_tr(kp_weight, jk, jk, 1.0);
        g.rows_mut(0, first_held).gemv_tr(kp_weight, jk, r, 1.0);
        Ok(())
    }

    /// The finite-difference baseline on the same objective, into `sys_h`, `sys_g`: central
    /// differences of the objective along each parameter (all `2·cols` perturbed states
    /// rendered in batches) give the gradient and the diagonal curvature; the system is that
    /// diagonal Newton model, with the curvature floored at `|g|/(4h)` where the
    /// pixel-quantised objective shows none (a step of at most four probe widths).
    fn fd_system(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        f0: f64,
    ) -> Result<(), RefineError> {
        let free_pose = !obs.camera_known;
        let n = q.len();
        let cols = n + if free_pose { 6 } else { 0 };
        let probe = |c: usize| -> f64 {
            if c < n {
                FD_JOINT_RAD
            } else if c < n + 3 {
                FD_ROTATION_RAD
            } else {
                FD_TRANSLATION_M
            }
        };
        let mut states = std::mem::take(&mut self.cands);
        states.reset(n);
        let slot = usize::from(free_pose);
        if self.step[slot].len() != cols {
            self.step[slot] = DVector::zeros(cols);
        }
        for c in 0..cols {
            for sign in [1.0, -1.0] {
                self.step[slot].fill(0.0);
                self.step[slot][c] = sign * probe(c);
                let t = states.push(q, *pose);
                let p = apply_step_into(
                    &self.model,
                    q,
                    pose,
                    &self.all_joints,
                    free_pose,
                    &self.step[slot],
                    t,
                );
                *states.pose_mut(states.len() - 1) = p;
            }
        }
        let mut values = std::mem::take(&mut self.values);
        self.objectives_of(obs, cam, &states, w, &mut values)?;
        if self.sys_h[slot].shape() != (cols, cols) {
            self.sys_h[slot] = DMatrix::zeros(cols, cols);
        }
        if self.sys_g[slot].len() != cols {
            self.sys_g[slot] = DVector::zeros(cols);
        }
        let (h, g) = (&mut self.sys_h[slot], &mut self.sys_g[slot]);
        h.fill(0.0);
        g.fill(0.0);
        for c in 0..cols {
            let (fp, fm, d) = (values[2 * c], values[2 * c + 1], probe(c));
            // A probe clamped at a joint limit moved less: use the actual spacing.
            let (dp, dm) = if c < n {
                (
                    states.joints(2 * c)[c] - q[c],
                    q[c] - states.joints(2 * c + 1)[c],
                )
            } else {
                (d, d)
            };
            let span = dp + dm;
            if span <= 1e-12 {
                h[(c, c)] = 1.0;
                continue;
            }
            g[c] = (fp - fm) / span;
            let curvature = 2.0 * (fp * dm + fm * dp - f0 * span) / (dp * dm * span).max(1e-18);
            h[(c, c)] = curvature.max(g[c].abs() / (4.0 * d)).max(1e-9);
        }
        self.values = values;
        self.cands = states;
        Ok(())
    }

    /// Set up the magnified view (`config.tip_zoom`) centred on the camera-frame point
    /// `centre`: its pinhole, the observed mask resampled into it (`zoom_mask`), the mask's
    /// signed distances (`zoom_sdt`) and its contour pixels (`zoom_contour`). `None` when
    /// the point is behind the camera or the view shows no robot / only robot.
    fn zoom_on(
        &mut self,
        obs: &Observation,
        mask: &[bool],
        centre: &Point3<f64>,
    ) -> Option<PinholeIntrinsics> {
        let intr = obs.intrinsics;
        if centre.z <= 1e-3 {
            return None;
        }
        let centre = intr.project(centre);
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        // Zoomed camera: render pixel = s·(image pixel − centre) + half the render size, with
        // s the zoom over the image-to-render scale.
        let s = self.config.tip_zoom * self.config.width as f64 / intr.width as f64;
        let zoom = PinholeIntrinsics {
            fx: intr.fx * s,
            fy: intr.fy * s,
            cx: s * (intr.cx - centre.x) + 0.5 * w as f64,
            cy: s * (intr.cy - centre.y) + 0.5 * h as f64,
            width: self.config.width,
            height: self.config.height,
        };
        if self.zoom_key == Some(zoom) {
            return Some(zoom);
        }
        self.zoom_key = None;
        let (iw, ih) = (intr.width as i64, intr.height as i64);
        for y in 0..h {
            for x in 0..w {
                let u = ((x as f64 - 0.5 * w as f64) / s + centre.x).round() as i64;
                let v = ((y as f64 - 0.5 * h as f64) / s + centre.y).round() as i64;
                self.zoom_mask[y * w + x] =
                    u >= 0 && v >= 0 && u < iw && v < ih && mask[(v * iw + u) as usize];
            }
        }
        if !self.zoom_mask.iter().any(|&m| m) || self.zoom_mask.iter().all(|&m| m) {
            return None;
        }
        signed_distance(&self.zoom_mask, w, h, &mut self.ws, &mut self.zoom_sdt);
        self.zoom_contour.clear();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                if self.zoom_mask[i]
                    && (!self.zoom_mask[i - 1]
                        || !self.zoom_mask[i + 1]
                        || !self.zoom_mask[i - w]
                        || !self.zoom_mask[i + w])
                {
                    self.zoom_contour.push(i);
                }
            }
        }
        self.zoom_key = Some(zoom);
        Some(zoom)
    }

    /// Choose the unobserved joints (the Panda's joint 7) in a magnified view of the tip link:
    /// at the refinement's resolution a turn of the hand moves it by less than a pixel. The
    /// candidates over each joint's range are scored on their silhouettes in the zoomed view;
    /// the best is kept (written into `q`, `current`) if the full objective does not rise.
    fn tip_search(
        &mut self,
        obs: &Observation,
        mask: &[bool],
        q: &mut [f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.unobserved.is_empty() || self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let tip = pose * self.data.link_origin(self.model.tip_link());
        let Some(zoom) = self.zoom_on(obs, mask, &tip) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut cands = std::mem::take(&mut self.cands);
        let mut chosen = std::mem::take(&mut self.chosen);
        let unobserved = std::mem::take(&mut self.unobserved);
        let result = self.tip_choose(
            &zoom,
            q,
            pose,
            &zsdt,
            &zcontour,
            &unobserved,
            &mut cands,
            &mut chosen,
        );
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        self.cands = cands;
        self.unobserved = unobserved;
        if let Err(e) = result {
            self.chosen = chosen;
            return Err(e);
        }
        // Back to the full view (the zoomed renders used slot 0).
        let found = self.keep_if_better(obs, (q, pose), (&chosen, pose), w, *current);
        if let Ok(Some(f)) = found {
            *current = f;
            q.copy_from_slice(&chosen);
        }
        self.chosen = chosen;
        found.map(|_| ())
    }

    /// Choose the estimated held joints (the Panda's finger opening) in the magnified view of
    /// the tip, one after the other: the current value and `BATCH − 1` bin centres of its
    /// range, then ±1, 2, 3 quarter bins around the winner, scored on both directions of
    /// contour alignment; the best is kept if the full objective does not rise. Gauss–Newton
    /// then refines it with everything else.
    fn held_search(
        &mut self,
        obs: &Observation,
        mask: &[bool],
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.held_free.is_empty() || self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        self.data.held.copy_from_slice(&self.held);
        forward_kinematics(&self.model, &mut self.data, q)?;
        let tip = pose * self.data.link_origin(self.model.tip_link());
        let Some(zoom) = self.zoom_on(obs, mask, &tip) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut best = std::mem::take(&mut self.held_best);
        best.clear();
        best.extend_from_slice(&self.held);
        let k = BATCH as usize - 1;
        let mut result = Ok(());
        for fi in 0..self.held_free.len() {
            let j = self.held_free[fi];
            let l = self.model.held_joints()[j].limits;
            let (lo, hi) = if l.is_bounded() {
                (l.lower_rad, l.upper_rad)
            } else {
                (-std::f64::consts::PI, std::f64::consts::PI)
            };
            // Coarse: the current value and `k` bin centres of the range; fine: the winner and
            // ±1, 2, 3 steps of a quarter bin around it (covering the winner's bin).
            for pass in 0..2 {
                self.held_cands.clear();
                self.held_cands.extend_from_slice(&best);
                let centre = best[j];
                let bin = (hi - lo) / k as f64;
                let values = if pass == 0 { k } else { 6 };
                for v in 0..values {
                    let base = self.held_cands.len();
                    self.held_cands.extend_from_slice(&best);
                    self.held_cands[base + j] = if pass == 0 {
                        lo + bin * (v as f64 + 0.5)
                    } else {
                        let quarter = [-3.0, -2.0, -1.0, 1.0, 2.0, 3.0][v];
                        (centre + quarter * 0.25 * bin).clamp(lo, hi)
                    };
                }
                if let Err(e) = self.held_pass(&zoom, q, pose, &zsdt, &zcontour, &mut best) {
                    result = Err(e);
                    break;
                }
            }
            if result.is_err() {
                break;
            }
        }
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        if result.is_ok() {
            // Back to the full view (the zoomed renders used slot 0).
            let held = std::mem::take(&mut self.held);
            match self.keep_if_better_held(obs, (q, pose), (q, pose), (&held, &best), w, *current) {
                Ok(Some(f)) => {
                    *current = f;
                    let mut held = held;
                    held.copy_from_slice(&best);
                    self.held = held;
                }
                Ok(None) => self.held = held,
                Err(e) => {
                    self.held = held;
                    result = Err(e);
                }
            }
            self.data.held.copy_from_slice(&self.held);
        }
        self.held_best = best;
        result
    }

    /// Render the held-joint candidates in `held_cands` (one batch, joints `q`) through
    /// `zoom` and write the best by [`Self::symmetric_cost`] into `best`.
    fn held_pass(
        &mut self,
        zoom: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        zsdt: &[f64],
        zcontour: &[usize],
        best: &mut [f64],
    ) -> Result<(), RefineError> {
        let nh = best.len();
        let count = self.held_cands.len() / nh.max(1);
        let mut batch = Batch::default();
        for c in 0..count {
            batch.push(Hypothesis::new(q, *pose).with_held(&self.held_cands[c * nh..(c + 1) * nh]));
        }
        self.renderer.render_checked(
            &self.model,
            zoom,
            batch.as_slice(),
            &mut self.outputs[..count],
            Readback::Silhouette,
        )?;
        let mut win = (f64::INFINITY, 0usize);
        for c in 0..count {
            let cost = self.symmetric_cost(c, zsdt, zcontour, win.0);
            if cost < win.0 {
                win = (cost, c);
            }
        }
        best.copy_from_slice(&self.held_cands[win.1 * nh..(win.1 + 1) * nh]);
        Ok(())
    }

    /// The observation fits this robot: one pixel slot per keypoint, finite pixels, a
    /// usable pinhole.
    fn check_observation(&self, obs: &Observation) -> Result<(), RefineError> {
        if obs.pixels.len() != self.keypoint_links.len() {
            return Err(RefineError::Input {
                what: "keypoints".into(),
                problem: format!(
                    "{} given, the robot's keypoint map has {}",
                    obs.pixels.len(),
                    self.keypoint_links.len()
                ),
            });
        }
        if let Some(i) = obs
            .pixels
            .iter()
            .position(|p| p.is_some_and(|p| !p.x.is_finite() || !p.y.is_finite()))
        {
            return Err(RefineError::Input {
                what: format!("keypoint {i}"),
                problem: "pixel is not finite".into(),
            });
        }
        let k = obs.intrinsics;
        let finite = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite());
        if !finite || k.fx <= 0.0 || k.fy <= 0.0 || k.width == 0 || k.height == 0 {
            return Err(RefineError::Input {
                what: "intrinsics".into(),
                problem: format!(
                    "fx {} fy {} cx {} cy {} {}×{} is not a pinhole camera",
                    k.fx, k.fy, k.cx, k.cy, k.width, k.height
                ),
            });
        }
        Ok(())
    }

    /// The tip search in the zoomed view `zoom` (signed distances `zsdt`, contour
    /// `zcontour`), from `q`: the choice into `chosen`.
    #[allow(clippy::too_many_arguments)]
    fn tip_choose(
        &mut self,
        zoom: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        zsdt: &[f64],
        zcontour: &[usize],
        unobserved: &[usize],
        cands: &mut States,
        chosen: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        // A 1D sweep per unobserved joint, in chain order (joints nearer the tip see the
        // previous one's choice): the current value and `BATCH − 1` bin centres of a turn,
        // in one batch.
        let k = BATCH as usize - 1;
        let n = q.len();
        chosen.clear();
        chosen.extend_from_slice(q);
        for &i in unobserved {
            cands.reset(n);
            cands.push(chosen, *pose);
            for v in 0..k {
                let t = cands.push(chosen, *pose);
                self.sweep_joint(t, i, v, k);
            }
            let best = self.best_in_view(zoom, cands, zsdt, zcontour)?;
            chosen.copy_from_slice(cands.joints(best));
            // Finer: around the winner and around its half turn (the hand's near-symmetry:
            // the two must be compared at the same resolution, not one on the coarse grid).
            let b = chosen[i];
            let l = self.model.joints()[i].limits;
            let d = FINE_STEP_RAD;
            let flip = b + std::f64::consts::PI;
            cands.reset(n);
            cands.push(chosen, *pose);
            for v in [
                b - 2.0 * d,
                b - d,
                b + d,
                b + 2.0 * d,
                flip - d,
                flip,
                flip + d,
            ] {
                let c = cands.push(chosen, *pose);
                c[i] = nearest_within_limits(v, &l);
            }
            let best = self.best_in_view(zoom, cands, zsdt, zcontour)?;
            chosen.copy_from_slice(cands.joints(best));
        }
        // Polish the unobserved joints by Gauss–Newton in the zoomed view, where a degree of
        // the hand is a few pixels (the search's grid is 8°).
        let local_pixels: &[Option<Vector2<f64>>] = &[];
        let local_intrinsics = *zoom;
        let local = Observation {
            mask: None,
            pixels: local_pixels,
            intrinsics: &local_intrinsics,
            camera_known: true,
        };
        let m = unobserved.len();
        let mut h = std::mem::take(&mut self.tip_h);
        let mut g = std::mem::take(&mut self.tip_g);
        for _ in 0..ZOOM_GN_ITERATIONS {
            let hyp = [Hypothesis::new(chosen, *pose).with_held(&self.held)];
            self.renderer.render_checked(
                &self.model,
                zoom,
                &hyp,
                &mut self.outputs[..1],
                Readback::All,
            )?;
            let (c0, n_c) = self.silhouette_cost_on(0, zsdt);
            if n_c == 0 {
                break;
            }
            self.gn_system_on(
                &local,
                zoom,
                zsdt,
                chosen,
                pose,
                Weights {
                    n_ref: n_c as f64,
                    kp_weight: 0.0,
                },
                &mut h,
                &mut g,
            )?;
            if self.sub_h.shape() != (m, m) {
                self.sub_h = DMatrix::zeros(m, m);
            }
            if self.sub_g.len() != m {
                self.sub_g = DVector::zeros(m);
            }
            for (a, &i) in unobserved.iter().enumerate() {
                self.sub_g[a] = g[i];
                for (b, &k) in unobserved.iter().enumerate() {
                    self.sub_h[(a, b)] = h[(i, k)];
                }
            }
            cands.reset(n);
            for mu in [1e-3, 1e-2, 1e-1] {
                if !damped_step(
                    &mut self.sub_factor,
                    &self.sub_h,
                    &self.sub_g,
                    mu,
                    1e-6,
                    &mut self.sub_step,
                ) {
                    continue;
                }
                let t = cands.push(chosen, *pose);
                for (a, &i) in unobserved.iter().enumerate() {
                    let l = self.model.joints()[i].limits;
                    t[i] = l.clamp(chosen[i] + self.sub_step[a].clamp(-0.2, 0.2));
                }
            }
            if cands.is_empty() {
                break;
            }
            let hyps = hypotheses(cands, 0..cands.len(), &self.held);
            self.renderer.render_checked(
                &self.model,
                zoom,
                hyps.as_slice(),
                &mut self.outputs[1..1 + cands.len()],
                Readback::Silhouette,
            )?;
            let mut best = (c0, None);
            for k in 0..cands.len() {
                let (c, _) = self.silhouette_cost_on(1 + k, zsdt);
                if c < best.0 {
                    best = (c, Some(k));
                }
            }
            match best.1 {
                Some(k) => chosen.copy_from_slice(cands.joints(k)),
                None => break,
            }
        }
        self.tip_h = h;
        self.tip_g = g;
        Ok(())
    }

    /// The gauge, finer: only the base link's shape (which the gauge turn rotates in the
    /// image, while everything after the gauge joint stays put) decides it, and at the
    /// refinement's resolution the base is a few dozen pixels. So in a magnified view of the
    /// base (centred between its origin and the first joint), try the current turn and
    /// ±2.8°, ±5.6°, ±11.25° (camera turned back), scored on both directions of contour
    /// alignment; the winner is kept (written into `q`, `pose`, `current`) if the full
    /// objective does not rise.
    fn gauge_fine(
        &mut self,
        obs: &Observation,
        mask: &[bool],
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let first = self.data.base_from_joint[0].translation.vector;
        let centre = *pose * Point3::from(0.5 * first);
        let Some(zoom) = self.zoom_on(obs, mask, &centre) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut cands = std::mem::take(&mut self.cands);
        let mut best = std::mem::take(&mut self.chosen);
        best.clear();
        best.extend_from_slice(q);
        let mut best_pose = *pose;
        let n = q.len();
        let mut result = Ok(());
        for gi in 0..self.gauges.len() {
            let g = self.gauges[gi];
            let limits = self.model.joints()[g].limits;
            let axis_frame = self.data.base_from_joint[g];
            cands.reset(n);
            cands.push(&best, best_pose);
            for deg in [-11.25f64, -5.625, -2.8125, 2.8125, 5.625, 11.25] {
                let turned = limits.clamp(best[g] + deg.to_radians());
                let applied = turned - best[g];
                let about_axis =
                    axis_frame * edmpose_geometry::point_set::rz(applied) * axis_frame.inverse();
                let t = cands.push(&best, best_pose * about_axis.inverse());
                t[g] = turned;
            }
            let hyps = hypotheses(&cands, 0..cands.len(), &self.held);
            if let Err(e) = self.renderer.render_checked(
                &self.model,
                &zoom,
                hyps.as_slice(),
                &mut self.outputs[..cands.len()],
                Readback::Silhouette,
            ) {
                result = Err(e);
                break;
            }
            let mut win = (f64::INFINITY, 0usize);
            for c in 0..cands.len() {
                let cost = self.symmetric_cost(c, &zsdt, &zcontour, win.0);
                if cost < win.0 {
                    win = (cost, c);
                }
            }
            best.copy_from_slice(cands.joints(win.1));
            best_pose = cands.pose(win.1);
        }
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        self.cands = cands;
        if result.is_ok() {
            // Back to the full view (the zoomed renders used slot 0).
            match self.keep_if_better(obs, (q, pose), (&best, &best_pose), w, *current) {
                Ok(Some(f)) => {
                    *current = f;
                    q.copy_from_slice(&best);
                    *pose = best_pose;
                }
                Ok(None) => {}
                Err(e) => result = Err(e),
            }
        }
        self.chosen = best;
        result
    }

    /// After a search in a zoomed view: render `candidate` in the full view into slot 0 and
    /// return its objective if it is no worse than `current`; otherwise (or when it is the
    /// current state) leave slot 0 showing `current_state` and return `None`.
    fn keep_if_better(
        &mut self,
        obs: &Observation,
        current_state: (&[f64], &Isometry3<f64>),
        candidate: (&[f64], &Isometry3<f64>),
        w: Weights,
        current: f64,
    ) -> Result<Option<f64>, RefineError> {
        let held = std::mem::take(&mut self.held);
        let out =
            self.keep_if_better_held(obs, current_state, candidate, (&held, &held), w, current);
        self.held = held;
        out
    }

    /// [`Self::keep_if_better`] where the states' held joints differ too (`held`: the
    /// current's and the candidate's).
    fn keep_if_better_held(
        &mut self,
        obs: &Observation,
        current_state: (&[f64], &Isometry3<f64>),
        candidate: (&[f64], &Isometry3<f64>),
        held: (&[f64], &[f64]),
        w: Weights,
        current: f64,
    ) -> Result<Option<f64>, RefineError> {
        let cam = obs.intrinsics.scaled(self.config.width, self.config.height);
        let render = |this: &mut Self, (q, p): (&[f64], &Isometry3<f64>), h: &[f64]| {
            let hyp = [Hypothesis::new(q, *p).with_held(h)];
            this.renderer.render_checked(
                &this.model,
                &cam,
                &hyp,
                &mut this.outputs[..1],
                Readback::All,
            )
        };
        if candidate.0 == current_state.0 && candidate.1 == current_state.1 && held.0 == held.1 {
            render(self, current_state, held.0)?;
            return Ok(None);
        }
        render(self, candidate, held.1)?;
        let (sc, _) = self.silhouette_cost(0);
        let f = w.objective(sc, self.keypoint_cost(obs, candidate.0, candidate.1)?);
        if f <= current {
            return Ok(Some(f));
        }
        render(self, current_state, held.0)?;
        Ok(None)
    }

    /// With an unknown camera, the keypoints leave each gauge joint free with the camera's turn
    /// about its axis: sweep it over the full turn in 22.5° steps (for the estimate and each
    /// of its exact aliases), the camera turned back so the keypoints stay put, and keep the
    /// turn whose silhouette fits best (a global 1D search; only the base's shape decides).
    fn gauge_sweep(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        let mut bases = std::mem::take(&mut self.bases);
        let mut cands = std::mem::take(&mut self.cands);
        let aliased = self.with_aliases(q, pose, obs.camera_known, &mut bases);
        if let Err(e) = aliased {
            self.bases = bases;
            self.cands = cands;
            return Err(e);
        }
        cands.reset(q.len());
        for bi in 0..bases.len() {
            let b = bases.joints(bi);
            let base_pose = bases.pose(bi);
            forward_kinematics(&self.model, &mut self.data, b)?;
            for &g in &self.gauges {
                let limits = self.model.joints()[g].limits;
                let axis_frame = self.data.base_from_joint[g];
                for v in 0..16 {
                    let delta = v as f64 * std::f64::consts::PI / 8.0;
                    if v == 0 && b == &*q {
                        continue;
                    }
                    let turned = wrap_into_limits(b[g] + delta, &limits);
                    if turned < limits.lower_rad || turned > limits.upper_rad {
                        continue;
                    }
                    // The actual turn after wrapping into the limits.
                    let applied = turned - b[g];
                    let about_axis = axis_frame
                        * edmpose_geometry::point_set::rz(applied)
                        * axis_frame.inverse();
                    let t = cands.push(b, base_pose * about_axis.inverse());
                    t[g] = turned;
                }
            }
        }
        let found = self.best_of(obs, cam, &cands, w, *current)?;
        if let Some((f, k)) = found {
            *current = f;
            q.copy_from_slice(cands.joints(k));
            *pose = cands.pose(k);
        }
        self.bases = bases;
        self.cands = cands;
        Ok(())
    }

    /// At a singular configuration two joints' axes coincide (the Panda's joints 1 and 3 when
    /// joint 2 is near zero): only the sum of their turns moves the keypoints, and the
    /// split is free. Sweep it over a full turn in 22.5° steps (one joint turned by δ, the
    /// other back by δ) and let the silhouette of the links between them decide.
    fn singular_sweep(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        forward_kinematics(&self.model, &mut self.data, q)?;
        let n = q.len();
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        let joints = self.model.joints();
        for i in 0..n {
            for k in i + 2..n {
                let (a, b) = (self.data.base_from_joint[i], self.data.base_from_joint[k]);
                let (za, zb) = (a.rotation * Vector3::z(), b.rotation * Vector3::z());
                let offset = b.translation.vector - a.translation.vector;
                let off_axis = (offset - za * za.dot(&offset)).norm();
                if za.cross(&zb).norm() > SINGULAR_AXIS_SIN || off_axis > SINGULAR_OFFSET_M {
                    continue;
                }
                let sign = za.dot(&zb).signum();
                for v in 1..16 {
                    let delta = v as f64 * std::f64::consts::PI / 8.0;
                    let t = cands.push(q, *pose);
                    t[i] = wrap_into_limits(q[i] + delta, &joints[i].limits);
                    t[k] = wrap_into_limits(q[k] - sign * delta, &joints[k].limits);
                    if !joints[i].limits.contains(t[i]) || !joints[k].limits.contains(t[k]) {
                        cands.pop();
                    }
                }
            }
        }
        // Only the links between the two joints tell the split: demand a clear win.
        if !cands.is_empty() {
            if let Some((f, k)) = self.best_of(obs, cam, &cands, w, *current * SINGULAR_MARGIN)? {
                *current = f;
                q.copy_from_slice(cands.joints(k));
            }
        }
        self.cands = cands;
        Ok(())
    }

    /// The objective of each of `states` into `values`, rendered in batches into slots 1..=7
    /// (slot 0, the current state's full render, is left alone).
    fn objectives_of(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        states: &States,
        w: Weights,
        values: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        values.clear();
        let per = BATCH as usize - 1;
        for start in (0..states.len()).step_by(per) {
            let end = (start + per).min(states.len());
            let hyps = hypotheses(states, start..end, &self.held);
            self.renderer.render_checked(
                &self.model,
                cam,
                hyps.as_slice(),
                &mut self.outputs[1..1 + end - start],
                Readback::Silhouette,
            )?;
            for k in start..end {
                let (s, _) = self.silhouette_cost(1 + k - start);
                values.push(w.objective(
                    s,
                    self.keypoint_cost(obs, states.joints(k), &states.pose(k))?,
                ));
            }
        }
        Ok(())
    }

    /// Score `candidates` by their silhouettes in batches (slots 1..=7); if the best beats
    /// `current`, render it fully into slot 0 and return its objective and index.
    fn best_of(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        candidates: &States,
        w: Weights,
        current: f64,
    ) -> Result<Option<(f64, usize)>, RefineError> {
        let mut values = std::mem::take(&mut self.values);
        self.objectives_of(obs, cam, candidates, w, &mut values)?;
        let best = values
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, f)| (f, i));
        self.values = values;
        let Some((f, idx)) = best else {
            return Ok(None);
        };
        if f >= current {
            return Ok(None);
        }
        let winner =
            [Hypothesis::new(candidates.joints(idx), candidates.pose(idx)).with_held(&self.held)];
        self.renderer.render_checked(
            &self.model,
            cam,
            &winner,
            &mut self.outputs[..1],
            Readback::All,
        )?;
        Ok(Some((f, idx)))
    }

    /// Render the variants of `q` in batches: the exact aliases and the unobserved joints
    /// across their range. If the best beats `current`, it replaces `q`, `pose`, `current`,
    /// fully rendered into slot 0 (otherwise slot 0 untouched).
    fn multi_start(
        &mut self,
        obs: &Observation,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        let mut bases = std::mem::take(&mut self.bases);
        let mut cands = std::mem::take(&mut self.cands);
        let aliased = self.with_aliases(q, pose, obs.camera_known, &mut bases);
        if let Err(e) = aliased {
            self.bases = bases;
            self.cands = cands;
            return Err(e);
        }
        cands.reset(q.len());
        // `unobserved_starts` values per unobserved joint (a product grid).
        let m = self.unobserved.len() as u32;
        let k = self.config.unobserved_starts.pow(m);
        for bi in 0..bases.len() {
            let b = bases.joints(bi);
            let base_pose = bases.pose(bi);
            if b != &*q {
                cands.push(b, base_pose);
            }
            for v in 0..self.grid_len(k) {
                let t = cands.push(b, base_pose);
                self.spread_unobserved(t, v, k);
            }
        }
        let found = self.best_of(obs, cam, &cands, w, *current)?;
        if let Some((f, idx)) = found {
            *current = f;
            q.copy_from_slice(cands.joints(idx));
            *pose = cands.pose(idx);
        }
        self.bases = bases;
        self.cands = cands;
        Ok(())
    }

    /// `q` at `pose` followed by each of its exact aliases, into `out`, every one inside the
    /// limits. An alias joint that leaves its range (the Panda's joint 1 at 0 aliases to
    /// ±180°, against ±166°) is clamped onto it; when that joint is a gauge of an unknown
    /// camera, the camera is turned back about its axis by the difference, so the keypoints
    /// stay exactly where the alias put them.
    fn with_aliases(
        &mut self,
        q: &[f64],
        pose: &Isometry3<f64>,
        camera_known: bool,
        out: &mut States,
    ) -> Result<(), RefineError> {
        out.reset(q.len());
        out.push(q, *pose);
        for ai in 0..self.aliases.len() {
            let a = self.aliases[ai];
            let k = out.len();
            let t = out.push(q, *pose);
            let aliased = apply_alias_into(self.model.joints(), q, a, t);
            debug_assert!(
                aliased,
                "alias indices are checked where the aliases are found"
            );
            let mut p = *pose;
            for i in a..a + 3 {
                let limits = self.model.joints()[i].limits;
                let inside = limits.clamp(out.joints(k)[i]);
                let outside = out.joints(k)[i];
                if inside == outside {
                    continue;
                }
                if !camera_known && self.gauges.contains(&i) {
                    forward_kinematics(&self.model, &mut self.data, out.joints(k))?;
                    let axis = self.data.base_from_joint[i];
                    let about =
                        axis * edmpose_geometry::point_set::rz(inside - outside) * axis.inverse();
                    p *= about.inverse();
                }
                out.joints_mut(k)[i] = inside;
            }
            *out.pose_mut(k) = p;
        }
        Ok(())
    }

    /// The unobserved joints of `t` at the `v`-th point of a grid of about `k` points:
    /// `k` values for one unobserved joint, `⌈k^(1/m)⌉` values each (a product grid) for `m`
    /// of them. Each joint's values are the bin centres of its range, or of one turn centred
    /// on zero when the range is wider than a turn (the UR5's ±2π).
    fn spread_unobserved(&self, t: &mut [f64], v: usize, k: usize) {
        let per = self.grid_per_joint(k);
        let mut rest = v;
        for &i in &self.unobserved {
            let l = self.model.joints()[i].limits;
            let (lo, hi) = l.search_range();
            let idx = rest % per;
            rest /= per;
            t[i] = nearest_within_limits(lo + (hi - lo) * (idx as f64 + 0.5) / per as f64, &l);
        }
    }

    /// Joint `i` of `t` at the `v`-th of `k` bin centres of its range (or of one turn
    /// centred on zero when the range is wider).
    fn sweep_joint(&self, t: &mut [f64], i: usize, v: usize, k: usize) {
        let l = self.model.joints()[i].limits;
        let (lo, hi) = l.search_range();
        t[i] = nearest_within_limits(lo + (hi - lo) * (v as f64 + 0.5) / k as f64, &l);
    }

    /// Values per unobserved joint in a grid of about `k` points.
    fn grid_per_joint(&self, k: usize) -> usize {
        let m = self.observed.iter().filter(|&&o| !o).count().max(1) as u32;
        let mut per = 1usize;
        while per.pow(m) < k {
            per += 1;
        }
        per.max(1)
    }

    /// Size of the grid [`Self::spread_unobserved`] spans for about `k` points.
    fn grid_len(&self, k: usize) -> usize {
        let m = self.observed.iter().filter(|&&o| !o).count() as u32;
        if m == 0 {
            return 0;
        }
        self.grid_per_joint(k).pow(m)
    }

    fn keypoints_only(
        &mut self,
        obs: &Observation,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        report.objective.clear();
        report.objective.push(self.keypoint_cost(obs, q0, pose0)?);
        report.joints.clear();
        report.joints.extend_from_slice(q0);
        let mut pose = *pose0;
        self.kp_observed.free_pose = !obs.camera_known;
        let slot = usize::from(!obs.camera_known);
        for _ in 0..iterations {
            let kobs = KeypointObservation {
                keypoint_links: &self.keypoint_links,
                pixels: obs.pixels,
                intrinsics: obs.intrinsics,
            };
            let (p, _) = fit_keypoints_in(
                &mut self.kp_fit_ws[slot],
                &self.model,
                &mut self.data,
                &kobs,
                &report.joints,
                &pose,
                &self.kp_observed,
            )?;
            report.joints.copy_from_slice(self.kp_fit_ws[slot].joints());
            pose = p;
            report
                .objective
                .push(self.keypoint_cost(obs, &report.joints, &pose)?);
        }
        report.camera_from_base = pose;
        report.iou_initial = f64::NAN;
        report.iou_final = f64::NAN;
        report.used_mask = false;
        Ok(())
    }
}
