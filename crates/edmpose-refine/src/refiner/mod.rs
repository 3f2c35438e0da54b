//! The refiner: its settings, errors and report, the `Refiner` with its buffers and renderer,
//! the public refinement calls and the Levenberg–Marquardt loop that schedules the searches.

mod boundary;
mod challenges;
mod config;
mod cost;
mod linearise;
mod lm;
mod native;
mod render;
mod search;
mod tip;
mod uncertainty;
mod view;

use config::*;
pub use config::{
    Confidence, RefineConfig, RefineError, RefineEvidence, RefineReport, Solver, Stage, StageCost,
    StageProfile,
};
pub use render::RenderCount;
use render::*;
pub use uncertainty::{
    pixel_vote_sigmas, recycle_ambiguities_into, uniform_sigma, Ambiguity, KeypointConfidence,
    NoiseModel, AMBIGUOUS_SIGMAS, KEYPOINT_NOISE_FLOOR_PX, MAX_NEIGHBOUR_CORRELATION,
};
use uncertainty::{UncBuffers, RIVALS_MAX, TWIN_TURNS};

use edmpose_geometry::keypoint_fit::{
    apply_step_into, damped_step, fit_keypoints_in, Damping, FitOptions, FitWorkspace,
    KeypointObservation,
};
use edmpose_geometry::{
    apply_alias_into, nearest_within_limits, wrap_into_limits, Observability, PinholeIntrinsics,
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
use crate::silhouette::for_each_contour;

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
    /// The observed mask's signed distances as the objective reads them: `sdt_raw` less the
    /// frame's boundary offset (see `boundary.rs`).
    sdt: Vec<f64>,
    /// The observed mask's signed distances (refinement pixels; negative inside).
    sdt_raw: Vec<f64>,
    /// The observed mask as the boundary offset corrects it (`sdt < 0`), for the region term,
    /// and the observed mask's contour pixels (at least 50), its normaliser.
    region_mask: Vec<bool>,
    observed_contour_px: f64,
    /// The observed mask and its signed distances in the zoomed view of the tip.
    zoom_mask: Vec<bool>,
    zoom_sdt: Vec<f64>,
    /// The zoomed view's mask's own signed distances; `zoom_sdt` is them less `zoom_shift`,
    /// the boundary offset in the zoomed view's pixels.
    zoom_sdt_raw: Vec<f64>,
    zoom_shift: f64,
    /// The frame's boundary offset in use, refinement pixels: the mean contour residual where
    /// the fit is right (positive: the rendered contour lies outside the observed mask, which
    /// is drawn too thin; negative: too wide).
    boundary_px: f64,
    zoom_contour: Vec<usize>,
    /// The challenges' saved estimate (joints, held joints).
    challenge_q: Vec<f64>,
    challenge_held: Vec<f64>,
    /// The last state whose finite-difference probe failed (see `probe_trials`).
    probed: ProbedState,
    /// A stepped challenger's held joints while the estimate's noise is measured.
    settled_held: Vec<f64>,
    /// This estimate's gauge and shoulder challengers as their steps left them, and the
    /// estimates they replaced: competitors at their own alignment, for the confidence.
    settled_rivals: States,
    /// The estimates this estimate's challenges replaced (by the noise margin at this
    /// resolution), for the polish to weigh again at the mask's own ([`Self::challenge_losers`]).
    challenge_losers: States,
    /// The rivals a polish challenges the estimate with ([`Self::polish_into`]).
    polish_rivals: States,
    /// The best settled rival of a round so far, and the round's start (restored after
    /// each rival).
    rival_best: SavedState,
    round_start: SavedState,
    /// The tip's turns by their raw objective (scratch).
    rival_order: Vec<usize>,
    /// Whether this polish also weighs the turns after its listed rivals (the gauge's half
    /// steps, the tip joint's turns): with the rivals on.
    polish_turns: bool,
    /// Whether the last polish took a discrete step: a rival, a walk's half step or a turn
    /// of the tip ([`Self::polish_jumped`]).
    polish_jumped: bool,
    /// What this estimate's stepped gauge turn gained by its steps over its raw score
    /// (objective units) and the objective's silhouette weight `n_ref` then.
    gauge_align: Option<(f64, f64)>,
    /// The last covariance's joint σ's, before the competitors' mixture spread.
    sigma_base: Vec<f64>,
    /// Every rival's gap from the last selection (noise σ's).
    rival_gaps: Vec<f64>,
    /// The keypoints' noise the start's residual shows (image pixels; NaN: not measured) and
    /// the share of the configured keypoint balance the refinement runs with.
    kp_noise: (f64, f64),
    /// Keypoint residual buffers and the all-fixed options of [`Self::keypoint_cost`].
    /// Per camera mode (index `usize::from(free pose)`), so alternating calibrated and
    /// uncalibrated frames resizes nothing: the keypoint residual buffers, the keypoint fit's.
    kp_ws: [FitWorkspace; 2],
    kp_fit_ws: [FitWorkspace; 2],
    kp_fixed: FitOptions,
    /// The image-resolution mask `observed_mask`/`sdt` were computed from.
    last_mask: Vec<bool>,
    last_mask_size: (u32, u32),
    /// Scratch: each render column's range of image columns in the mask's box filter.
    box_cols: Vec<(usize, usize)>,
    /// The box filter's robot count per image column over one render row's image rows.
    box_sums: Vec<u32>,
    /// Scratch: each zoomed render column's image column.
    zoom_cols: Vec<Option<usize>>,
    /// Scratch: a render's rows as runs, for its distance field at the observed contour.
    runs: RowRuns,
    /// The linearisation's contour pixels (off the image's border), raster order.
    lin_contour: Vec<usize>,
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
    /// The tip search's scores (objective, joint value) of one sweep's candidates.
    tip_scores: Vec<(f64, f64)>,
    /// The tip search's half-turn twin of its choice.
    tip_twin: Vec<f64>,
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
    /// The tip polish's reduced systems, by size (it polishes one joint and then all the
    /// unobserved ones: one set of buffers per size, so none is resized per estimate).
    sub: Vec<SubSystem>,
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
    /// The confidence's matrices per camera mode; the contour residuals as an image (NaN off
    /// the contour) and their magnitudes; scored candidates' (silhouette, keypoint) costs;
    /// spare ambiguities (their buffers reused); the last twin decision's evidence against
    /// its winner (tip joint value, pixels for the winner, pixels for that value).
    unc: [UncBuffers; 2],
    res_img: Vec<f64>,
    res_abs: Vec<f64>,
    /// The contour pixels' indices, in raster order, beside `res_img`.
    res_idx: Vec<usize>,
    /// `score_starts`'s candidates' starts, and each start's best objective and the
    /// candidate that scored it.
    start_owner: Vec<usize>,
    start_best: Vec<f64>,
    start_best_at: Vec<usize>,
    /// Each start of the last `score_starts` at its best (its best gauge turn with an unknown
    /// camera), and the one the caller refines ([`Self::challenge_other_starts`]): the next
    /// estimate's other starts challenge it ([`Self::starts_challenge`]).
    start_rivals: States,
    start_chosen: Option<usize>,
    parts: Vec<(f64, f64)>,
    spare_ambiguities: Vec<Ambiguity>,
    twin_counts: Vec<(f64, usize, usize)>,
    /// The twin decision's silhouettes (one window per candidate), its boundary moved by the
    /// frame's boundary offset, and a scratch window.
    twin_sil: Vec<bool>,
    twin_tmp: Vec<bool>,
    /// The confidence of a refinement without a mask.
    kp_conf: KeypointConfidence,
    /// The last competitor check: its candidates, their groups (aliases, gauge turns,
    /// singular splits, tip twins, stepped challengers) and the estimate's (silhouette,
    /// keypoint) costs.
    rivals: States,
    rival_groups: [(usize, usize); 6],
    rival_est: (f64, f64),
    /// A run of mask errors in the refinement's pixels for the rivals' gaps (0: not
    /// compared), and per rival the pixels where its render differs from the estimate's.
    rival_run_px: f64,
    rival_differ: Vec<f64>,
    /// While the confidence is computed: its tile size (0: off) and the per-tile gradients
    /// (one row per tile); the inverse information and a product buffer.
    tile_px: usize,
    tile_g: DMatrix<f64>,
    /// While the confidence is computed: the gradient's change per pixel of a uniform shift
    /// of the observed boundary.
    offset_g: DVector<f64>,
    /// The confidence's prior precisions and its variances (Laplace, then the larger).
    unc_prior: Vec<f64>,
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

/// A state kept to come back to or to compare with: chain joints, camera, held joints.
#[derive(Debug)]
struct SavedState {
    joints: Vec<f64>,
    pose: Isometry3<f64>,
    held: Vec<f64>,
}

impl SavedState {
    fn with_capacity(dof: usize, held: usize) -> Self {
        Self {
            joints: Vec::with_capacity(dof),
            pose: Isometry3::identity(),
            held: Vec::with_capacity(held),
        }
    }

    /// Keep (`q`, `pose`, `held`).
    fn save(&mut self, q: &[f64], pose: &Isometry3<f64>, held: &[f64]) {
        self.joints.clear();
        self.joints.extend_from_slice(q);
        self.pose = *pose;
        self.held.clear();
        self.held.extend_from_slice(held);
    }

    /// Write the kept state into `q`, `pose` and the held joints (`held`, and the forward
    /// kinematics' copy `data_held`).
    fn restore(
        &self,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        held: &mut [f64],
        data_held: &mut [f64],
    ) {
        q.copy_from_slice(&self.joints);
        *pose = self.pose;
        held.copy_from_slice(&self.held);
        data_held.copy_from_slice(&self.held);
    }

    /// Whether (`q`, `pose`, `held`) is the kept state.
    fn is(&self, q: &[f64], pose: &Isometry3<f64>, held: &[f64]) -> bool {
        self.pose == *pose && self.joints == q && self.held == held
    }
}

/// A state whose finite-difference probe failed, and its objective; a NaN objective matches
/// none.
#[derive(Debug)]
struct ProbedState {
    objective: f64,
    state: SavedState,
}

impl ProbedState {
    /// Whether (`objective`, `pose`, `q`, `held`) is this state.
    fn is(&self, objective: f64, pose: &Isometry3<f64>, q: &[f64], held: &[f64]) -> bool {
        self.objective == objective && self.state.is(q, pose, held)
    }

    fn set(&mut self, objective: f64, pose: &Isometry3<f64>, q: &[f64], held: &[f64]) {
        self.objective = objective;
        self.state.save(q, pose, held);
    }
}

/// What a refinement is for: it decides the searches, the keypoints' weight and the
/// confidence.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Run {
    /// An estimate: the global searches and challenges, the keypoints weighted by the noise
    /// the start's fit shows, the confidence with every competitor.
    Estimate,
    /// Tracking: local iterations from the last frame's state, the tip twins' confidence.
    Track,
    /// A finished estimate polished (at another resolution): local iterations with the
    /// keypoints at the given share of their weight (the estimate's), a stalled step probed,
    /// no confidence (the estimate's stands).
    Polish(f64),
    /// The confidence alone at a given state (no iterations, no search), the keypoints at
    /// the given noise and share of their weight (an estimate's, measured at its start).
    Confidence(f64, f64),
}

impl Refiner {
    /// Build a refiner over `meshes` (use simplified ones), for a robot whose keypoints are
    /// `keypoint_links` and what they can tell about each joint, `observability` (the
    /// initializer's: its aliases are tried at the start, its joints observed with a
    /// calibrated camera are free in the keypoint fit, its gauges searched with an unknown
    /// camera).
    ///
    /// The decisions at the image's own resolution use the visual meshes as they are, loaded
    /// here from the model's files (the given ones where they cannot be, e.g. a robot built
    /// in memory); [`Self::with_full_meshes`] takes them instead.
    pub fn new(
        backend: RenderBackend,
        model: &RobotModel,
        meshes: &[LinkMesh],
        keypoint_links: Vec<usize>,
        observability: &Observability,
        config: RefineConfig,
    ) -> Result<Self, RefineError> {
        let full = edmpose_robot::load_visual_meshes(model).unwrap_or_else(|_| meshes.to_vec());
        Self::with_full_meshes(
            backend,
            model,
            meshes,
            std::sync::Arc::new(full),
            keypoint_links,
            observability,
            config,
        )
    }

    /// [`Self::new`] with the visual meshes as they are given (`full`: for the decisions at
    /// the image's own resolution), not loaded again: a caller that simplified `meshes` from
    /// them saves parsing every mesh file twice, and refiners built from one set share it.
    pub fn with_full_meshes(
        backend: RenderBackend,
        model: &RobotModel,
        meshes: &[LinkMesh],
        full: std::sync::Arc<Vec<LinkMesh>>,
        keypoint_links: Vec<usize>,
        observability: &Observability,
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
        if keypoint_links.iter().any(|&l| l >= model.links().len()) || !observability.fits(dof) {
            return Err(RefineError::Input {
                what: "refiner set-up".into(),
                problem: format!(
                    "{} keypoint links and an observability of {} joints (aliases {:?}) do not \
                     fit a {dof}-joint robot with {} links",
                    keypoint_links.len(),
                    observability.dof(),
                    observability.aliases,
                    model.links().len()
                ),
            });
        }
        let observed = observability.observed_known.clone();
        let (aliases, gauge) = (observability.aliases.clone(), &observability.gauge);
        let renderer = SilhouetteRenderer::with_backend(
            backend.with_cpu_threads(config.cpu_threads),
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
            unc: Default::default(),
            res_img: Vec::with_capacity(n),
            res_abs: Vec::with_capacity(n),
            res_idx: Vec::with_capacity(n),
            start_owner: Vec::new(),
            start_best: Vec::new(),
            start_best_at: Vec::new(),
            start_rivals: States::default(),
            start_chosen: None,
            parts: Vec::with_capacity(32),
            spare_ambiguities: Vec::with_capacity(8),
            twin_counts: Vec::with_capacity(BATCH as usize),
            twin_sil: Vec::new(),
            twin_tmp: Vec::new(),
            kp_conf: KeypointConfidence::default(),
            rivals: States::default(),
            rival_groups: [(0, 0); 6],
            rival_est: (f64::NAN, f64::NAN),
            rival_run_px: 0.0,
            rival_differ: Vec::with_capacity(RIVALS_MAX),
            tile_px: 0,
            tile_g: DMatrix::zeros(0, 0),
            offset_g: DVector::zeros(0),
            unc_prior: Vec::with_capacity(cols),
            held_known,
            held_free,
            unobserved: (0..dof).filter(|&i| !observed[i]).collect(),
            gauges: (0..dof).filter(|&i| gauge[i]).collect(),
            cands: States::default(),
            bases: States::default(),
            values: Vec::new(),
            trials: States::default(),
            chosen: vec![0.0; dof],
            // A sweep's coarse samples (at most a turn in 4 fine steps, and the current
            // value) or its basins' fine steps.
            tip_scores: Vec::with_capacity(
                ((std::f64::consts::TAU / (4.0 * FINE_STEP_RAD)).ceil() as usize + 1)
                    .max(5 * TIP_BASINS),
            ),
            tip_twin: vec![0.0; dof],
            sys_h: [DMatrix::zeros(dof + m, dof + m), DMatrix::zeros(cols, cols)],
            sys_g: [DVector::zeros(dof + m), DVector::zeros(cols)],
            factor: [DMatrix::zeros(dof + m, dof + m), DMatrix::zeros(cols, cols)],
            step: [DVector::zeros(dof + m), DVector::zeros(cols)],
            rows: [DVector::zeros(dof + m), DVector::zeros(cols)],
            tip_h: DMatrix::zeros(0, 0),
            tip_g: DVector::zeros(0),
            sub: (0..=dof).map(SubSystem::of_size).collect(),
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
            // The visual meshes as they are for decisions at the image's resolution.
            renderer: CountingRenderer::new(renderer, full, config.cpu_threads),
            data: KinematicsData::new(model),
            jac: vec![Vector3::zeros(); model.dof()],
            model: model.clone(),
            keypoint_links,
            aliases,
            observed,
            ws: DtWorkspace::default(),
            observed_mask: vec![false; n],
            sdt: vec![0.0; n],
            sdt_raw: vec![0.0; n],
            region_mask: vec![false; n],
            observed_contour_px: 50.0,
            zoom_mask: vec![false; n],
            zoom_sdt: vec![0.0; n],
            zoom_sdt_raw: vec![0.0; n],
            zoom_shift: 0.0,
            boundary_px: 0.0,
            zoom_contour: Vec::new(),
            kp_noise: (f64::NAN, 1.0),
            challenge_q: Vec::with_capacity(dof),
            challenge_held: Vec::with_capacity(model.held_joints().len()),
            probed: ProbedState {
                objective: f64::NAN,
                state: SavedState::with_capacity(dof, model.held_joints().len()),
            },
            settled_held: Vec::with_capacity(model.held_joints().len()),
            settled_rivals: States::default(),
            challenge_losers: States::default(),
            polish_rivals: States::default(),
            rival_best: SavedState::with_capacity(dof, model.held_joints().len()),
            round_start: SavedState::with_capacity(dof, model.held_joints().len()),
            rival_order: Vec::with_capacity(challenges::POLISH_TIP_TURNS),
            polish_turns: false,
            polish_jumped: false,
            gauge_align: None,
            sigma_base: Vec::with_capacity(dof),
            rival_gaps: Vec::with_capacity(RIVALS_MAX),
            kp_ws: Default::default(),
            kp_fit_ws: Default::default(),
            kp_fixed: FitOptions {
                free_joints: vec![false; model.dof()],
                free_pose: false,
                iterations: 0,
            },
            last_mask: Vec::new(),
            last_mask_size: (0, 0),
            box_cols: Vec::new(),
            box_sums: Vec::new(),
            zoom_cols: Vec::new(),
            runs: RowRuns::default(),
            lin_contour: Vec::new(),
            outputs: (0..BATCH)
                .map(|_| RenderOutput::new(config.width, config.height))
                .collect(),
            config,
        })
    }

    pub fn adapter(&self) -> String {
        self.renderer.adapter()
    }

    /// The settings it was built with.
    pub fn config(&self) -> &RefineConfig {
        &self.config
    }

    /// The renders made since the last [`Self::reset_render_count`] (or since built).
    pub fn render_count(&self) -> RenderCount {
        self.renderer.count()
    }

    /// Start counting renders afresh.
    pub fn reset_render_count(&mut self) {
        self.renderer.reset();
    }

    /// Refine from `q0`, `pose0` for exactly `iterations` iterations, with the global
    /// searches (aliases, unobserved joints, the joint-1 gauge) after the first.
    pub fn refine(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
    ) -> Result<RefineReport, RefineError> {
        let mut report = RefineReport::default();
        self.refine_with(obs, q0, pose0, &[], iterations, Run::Estimate, &mut report)?;
        Ok(report)
    }

    /// [`Self::refine`] into `report`, reusing its buffers: after the first call with a given
    /// robot, image and camera mode, a refinement allocates nothing.
    pub fn refine_into(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.refine_with(obs, q0, pose0, &[], iterations, Run::Estimate, report)
    }

    /// [`Self::refine_into`] with the held joints starting at `held0` (in
    /// [`RobotModel::held_joints`] order; empty: their defaults) instead of their defaults;
    /// known held joints stay at their known values.
    pub fn refine_held_into(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.refine_with(obs, q0, pose0, held0, iterations, Run::Estimate, report)
    }

    /// The refinement objective of each of the `count` starts `start(0..count)` against the
    /// observation, rendered in batches, with the weights the refinement of the first would
    /// use, into `out` (one per start): to choose where to refine from among the
    /// initializer's hypotheses. Without a mask, the keypoint term alone. The states are
    /// scored as given (the refinement itself brings a start inside the limits).
    ///
    /// With an unknown camera each start is scored at its best of `STARTS_GAUGE_TURNS` (16)
    /// turns of the gauge (the camera turned back, so only the base's look changes): the
    /// keypoints cannot tell the gauge, so a start's own gauge is arbitrary, and compared at
    /// it the starts' silhouettes differ by the base's wrong look as much as by their own
    /// shapes (a start that explains the image once its base is turned right lost to one
    /// that happened to fit the wrong base).
    pub fn score_starts<'a>(
        &mut self,
        obs: &RefineEvidence,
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
        // Every start's candidates (itself, then its gauge's turns), each with its start; the
        // keypoint term is the start's (a gauge turn with the camera turned back keeps every
        // keypoint where it was).
        let mut cands = std::mem::take(&mut self.cands);
        let mut owner = std::mem::take(&mut self.start_owner);
        self.start_chosen = None;
        let result = (|| {
            let n = self.model.dof();
            cands.reset(n);
            owner.clear();
            for k in 0..count {
                let h = start(k);
                self.model.check_joints(h.joints)?;
                out.push(self.keypoint_cost(obs, h.joints, &h.camera_from_base)?);
                cands.push(h.joints, h.camera_from_base);
                owner.push(k);
                let Some(&g) = self.gauges.first().filter(|_| !obs.camera_known) else {
                    continue;
                };
                forward_kinematics(&self.model, &mut self.data, h.joints)?;
                let turns = self.push_gauge_turns(g, h.joints, &h.camera_from_base, &mut cands);
                owner.extend(std::iter::repeat_n(k, turns));
            }
            // `out` holds the keypoint terms; the best objective per start replaces each.
            self.start_best.clear();
            self.start_best.resize(count, f64::INFINITY);
            self.start_best_at.clear();
            self.start_best_at.resize(count, 0);
            let mut weights: Option<Weights> = None;
            let mut first = 0;
            while first < cands.len() {
                // A batch is full at BATCH; with gauge turns it holds one start's (they share
                // every link but the base, which the renderer then draws alone over a layer).
                let mut end = first + 1;
                while end < cands.len()
                    && end - first < BATCH as usize
                    && (obs.camera_known || owner[end] == owner[first])
                {
                    end += 1;
                }
                let hyps = hypotheses(&cands, first..end, &self.held);
                self.renderer.render(
                    &cam,
                    hyps.as_slice(),
                    &mut self.outputs[..end - first],
                    Readback::Coverage,
                )?;
                for (slot, &k) in owner[first..end].iter().enumerate() {
                    let (s, n_c) = self.silhouette_cost(slot);
                    let c = first + slot;
                    let share = match self.keypoint_noise(obs, out[0], n_kp) {
                        Some(sigma) if self.config.keypoint_noise_weight => {
                            (KEYPOINT_NOISE_FLOOR_PX / sigma).powi(2).min(1.0)
                        }
                        _ => 1.0,
                    };
                    let balance = self.config.keypoint_balance * share;
                    let w = *weights.get_or_insert_with(|| Weights::new(n_c, balance, n_kp));
                    let f = w.objective(s, out[k]);
                    if f < self.start_best[k] {
                        self.start_best[k] = f;
                        self.start_best_at[k] = c;
                    }
                }
                first = end;
            }
            out.copy_from_slice(&self.start_best);
            self.start_rivals.reset(n);
            for &c in &self.start_best_at {
                self.start_rivals.push(cands.joints(c), cands.pose(c));
            }
            Ok(())
        })();
        self.cands = cands;
        self.start_owner = owner;
        result
    }

    /// Let the next estimate ([`Self::refine_held_into`] and the like, the run after this
    /// call) be challenged by the other starts of the last [`Self::score_starts`], each at its
    /// best as scored there, when it refines start `chosen` of them: with an unknown camera,
    /// after the last iteration, the best of them stepped twice and kept where the objective
    /// prefers it by the frame's 2σ margin ([`RefineConfig::starts_challenge`]). Any
    /// refinement consumes this; without it, or after a new `score_starts`, no start
    /// challenges.
    pub fn challenge_other_starts(&mut self, chosen: usize) {
        self.start_chosen = (chosen < self.start_rivals.len()).then_some(chosen);
    }

    /// The gradient of the refinement objective at (`q`, `pose`) as `solver` sees it:
    /// analytic (Gauss–Newton's `Jᵀ W r`) or by central differences; joints first, then the
    /// camera twist `(ω, v)` when the camera is unknown. For checks and diagnostics: the two
    /// agree where the analytic silhouette Jacobian is right (Gauss–Newton's has the region
    /// term as the area between the outlines, the differences its pixel count).
    pub fn objective_gradient(
        &mut self,
        obs: &RefineEvidence,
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
        } = self.begin(obs, mask, q, pose, Run::Estimate)?;
        match solver {
            Solver::GaussNewton => self.gn_system(obs, &cam, q, pose, w)?,
            Solver::FiniteDifference => self.fd_system(obs, &cam, q, pose, w, f0, false)?,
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
    ///
    /// `from_fit`: the start is a fit to these keypoints (an estimate's: the initializer's
    /// or a given start), so its residual measures their noise and sets the keypoint term's
    /// weight ([`Self::keypoint_noise`]); tracking's start is the last frame's state, whose
    /// residual is the motion since, and keeps the configured balance.
    fn begin(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &[f64],
        pose: &Isometry3<f64>,
        run: Run,
    ) -> Result<Start, RefineError> {
        self.set_mask(mask, obs.intrinsics)?;
        let cam = obs.intrinsics.scaled(self.config.width, self.config.height);
        let n_kp = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
        self.render_slot0(&cam, q, pose)?;
        // The mask's boundary offset, first at the start (the searches compare candidates
        // with it), again at each linearisation.
        let m = self.boundary_offset_at(0);
        self.set_boundary_offset(m);
        let (s0, n_c) = self.silhouette_cost(0);
        let kp = self.keypoint_cost(obs, q, pose)?;
        self.kp_noise = (f64::NAN, 1.0);
        match run {
            Run::Estimate if self.config.keypoint_noise_weight => {
                if let Some(sigma) = self.keypoint_noise(obs, kp, n_kp) {
                    self.kp_noise = (sigma, (KEYPOINT_NOISE_FLOOR_PX / sigma).powi(2).min(1.0));
                }
            }
            Run::Polish(share) => self.kp_noise = (f64::NAN, share),
            Run::Confidence(sigma, share) => self.kp_noise = (sigma, share),
            _ => {}
        }
        let w = Weights::new(n_c, self.config.keypoint_balance * self.kp_noise.1, n_kp);
        let objective = w.objective(s0, kp);
        Ok(Start { cam, w, objective })
    }

    /// The keypoints' noise (image pixels, per coordinate) as the residual of a start fitted
    /// to them shows it, whose keypoint cost (½Σr²) is `kp_cost` over `n_kp` present
    /// keypoints: the residual over its degrees of freedom, `2·n_kp` coordinates less the
    /// parameters the keypoints fit (the observed joints, and with an unknown camera its six
    /// less the gauges it shares with them). The keypoint term is then weighted by
    /// `(KEYPOINT_NOISE_FLOOR_PX / σ)²` (at most 1): the configured balance is for keypoints
    /// as precise as annotations get, and a keypoint with noise σ carries that share of the
    /// information. Measured on the dev sets (README, "The keypoints' weight from their
    /// noise"): 0.00 px on the clean ones, so their balance is as configured, and about
    /// 2.5 px on the noisy ones (their generator's keypoint noise). `None` where there is
    /// nothing to measure: no residual degree of freedom, or a start whose keypoints are off
    /// by more than [`SEARCH_START_RMS_PX`] (a random or mid-range start, not a fit).
    fn keypoint_noise(&self, obs: &RefineEvidence, kp_cost: f64, n_kp: usize) -> Option<f64> {
        let observed = self.observed.iter().filter(|&&o| o).count();
        let fitted = if obs.camera_known {
            observed
        } else {
            (observed + 6).saturating_sub(self.gauges.len())
        };
        if (kp_cost / n_kp as f64).sqrt() > SEARCH_START_RMS_PX {
            return None;
        }
        edmpose_geometry::keypoint_fit::residual_noise(2.0 * kp_cost, 2 * n_kp, fitted)
    }

    /// Local refinement only (no global searches): for tracking, where the start is the
    /// previous frame's estimate (joints, camera, and held joints `held0`: empty for their
    /// defaults) and already in the right basin.
    pub fn refine_local(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
    ) -> Result<RefineReport, RefineError> {
        let mut report = RefineReport::default();
        self.refine_with(obs, q0, pose0, held0, iterations, Run::Track, &mut report)?;
        Ok(report)
    }

    /// [`Self::refine_local`] into `report`, reusing its buffers (no allocation once warm).
    pub fn refine_local_into(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.refine_with(obs, q0, pose0, held0, iterations, Run::Track, report)
    }

    /// Polish a finished estimate (joints `q0`, camera `pose0`, held joints `held0`) by
    /// `iterations` local Levenberg–Marquardt iterations at this refiner's resolution, the
    /// keypoints at `keypoint_weight` of their configured balance (the estimate's share from
    /// their measured noise), a stalled step probed: for a refiner at the observed mask's own
    /// resolution after the searches ran at a coarser one. With `rivals` (the estimate's
    /// ambiguities: discrete competitors its confidence could not rule out at the coarser
    /// resolution; and the estimates its challenges replaced there,
    /// [`Self::challenge_losers`]), each takes as many Levenberg–Marquardt steps from its
    /// own state, and the best of them replaces the polished estimate if its objective here
    /// is lower by more than the frame's noise allows ([`AMBIGUOUS_SIGMAS`] of it, as the
    /// searches' challenges demand); then the walks, and when the keypoints do not observe
    /// the tip joint its turns by eighths of a turn, weighed the same way, a winner also
    /// winning the tip's pixels. `report` gets the joints, camera, held
    /// joints, objective trace and IoU of the result; its confidence is left empty. Returns
    /// whether a discrete step took over ([`Self::polish_jumped`]): then the estimate's
    /// confidence is of another configuration ([`Self::confidence_into`]).
    #[allow(clippy::too_many_arguments)]
    pub fn polish_into(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        keypoint_weight: f64,
        iterations: usize,
        rivals: Option<(&[Ambiguity], &States)>,
        report: &mut RefineReport,
    ) -> Result<bool, RefineError> {
        self.polish_rivals.reset(q0.len());
        self.polish_turns = rivals.is_some();
        let (listed, losers) = rivals.unzip();
        for a in listed.unwrap_or_default() {
            self.push_polish_rival(&a.alternative, a.camera_from_base)?;
        }
        if let Some(losers) = losers {
            for k in 0..losers.len() {
                self.push_polish_rival(losers.joints(k), losers.pose(k))?;
            }
        }
        self.polish_jumped = false;
        self.refine_with(
            obs,
            q0,
            pose0,
            held0,
            iterations,
            Run::Polish(keypoint_weight),
            report,
        )?;
        Ok(self.polish_jumped)
    }

    /// A rival of the next polish (checked, brought inside the limits).
    fn push_polish_rival(&mut self, q: &[f64], pose: Isometry3<f64>) -> Result<(), RefineError> {
        self.model.check_joints(q)?;
        let r = self.polish_rivals.push(q, pose);
        for (v, j) in r.iter_mut().zip(self.model.joints()) {
            *v = j.limits.clamp(*v);
        }
        Ok(())
    }

    /// Whether the last [`Self::polish_into`] took a discrete step (a rival, a walk's half
    /// step or a turn of the tip) rather than only its local iterations: then the estimate's
    /// confidence is of another configuration ([`Self::confidence_into`]).
    pub fn polish_jumped(&self) -> bool {
        self.polish_jumped
    }

    /// The confidence of a given state (joints `q`, camera `pose`, held joints `held`) as an
    /// estimate's is computed ([`Self::refine_held_into`] with no iterations: the σ's, the
    /// competitors and their gaps at this refiner's resolution), the keypoints at the noise
    /// `keypoint_px` and weight share `keypoint_weight` an estimate measured at its start
    /// ([`NoiseModel::start_keypoint_px`], [`NoiseModel::keypoint_weight`]). For an
    /// estimate a polish moved by a discrete step: its confidence was of the state before.
    #[allow(clippy::too_many_arguments)]
    pub fn confidence_into(
        &mut self,
        obs: &RefineEvidence,
        q: &[f64],
        pose: &Isometry3<f64>,
        held: &[f64],
        keypoint_px: f64,
        keypoint_weight: f64,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        let run = Run::Confidence(keypoint_px, keypoint_weight);
        self.refine_with(obs, q, pose, held, 0, run, report)
    }

    /// The estimates the last estimate's challenges replaced, in the order they were
    /// replaced (each by the frame's noise margin at this refiner's resolution).
    pub fn challenge_losers(&self) -> &States {
        &self.challenge_losers
    }

    /// Render (`q`, `pose`) with the current held joints through `cam` fully (every target:
    /// the next linearisation, the confidence and the IoU read it) into slot 0.
    fn render_slot0(
        &mut self,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<(), RefineError> {
        let hyp = [Hypothesis::new(q, *pose).with_held(&self.held)];
        self.renderer.render_checked(
            &self.model,
            cam,
            &hyp,
            &mut self.outputs[..1],
            Readback::All,
        )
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

    /// The observation fits this robot: one pixel slot per keypoint, finite pixels, a
    /// usable pinhole.
    fn check_observation(&self, obs: &RefineEvidence) -> Result<(), RefineError> {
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

    fn keypoints_only(
        &mut self,
        obs: &RefineEvidence,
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
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        self.kp_conf.compute(
            &self.model,
            &mut self.data,
            &kobs,
            &self.observed,
            obs.camera_known,
            &report.joints,
            &pose,
            &mut report.confidence,
            &mut self.spare_ambiguities,
        )?;
        report.camera_from_base = pose;
        report.iou_initial = f64::NAN;
        report.iou_final = f64::NAN;
        report.used_mask = false;
        Ok(())
    }
}

/// A reduced damped system (a few joints' rows and columns of the Gauss–Newton system), its
/// factor and step.
#[derive(Debug, Default)]
pub(super) struct SubSystem {
    pub(super) h: DMatrix<f64>,
    pub(super) g: DVector<f64>,
    pub(super) step: DVector<f64>,
    pub(super) factor: DMatrix<f64>,
}

impl SubSystem {
    fn of_size(m: usize) -> Self {
        Self {
            h: DMatrix::zeros(m, m),
            g: DVector::zeros(m),
            step: DVector::zeros(m),
            factor: DMatrix::zeros(m, m),
        }
    }
}
