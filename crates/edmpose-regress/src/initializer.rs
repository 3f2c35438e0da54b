//! The keypoint initializer: regressor → cMDS → IK layer, then a multi-hypothesis keypoint
//! fit (Levenberg–Marquardt on the reprojection of the FK keypoints) and PnP.

use edmpose_geometry::edm::unpack_upper;
use std::sync::Arc;

use edmpose_geometry::ik_layer::ik_layer_into;
use edmpose_geometry::keypoint_fit::{
    damped_step, fit_keypoints_in, FitOptions, FitWorkspace, KeypointObservation,
};
use edmpose_geometry::mds::MdsWorkspace;
use edmpose_geometry::Observability;
use edmpose_geometry::{
    apply_alias_into, solve_pnp, wrap_into_limits, PinholeIntrinsics, PointSetModel, PoseError,
    StateList,
};
use edmpose_robot::{angle_difference, forward_kinematics, KinematicsData, RobotError, RobotModel};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, Vector2, Vector3};

use crate::features::compute_features;
use crate::{FeatureError, Mlp, MlpScratch};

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
    /// basin or the keypoints are noisy: try `rescue_starts` spread-out starts too.
    pub rescue_rms_px: f64,
    pub rescue_starts: usize,
    /// How many [`InitialEstimate::alternatives`] to keep, and how close to the best fit
    /// they must be.
    pub max_alternatives: usize,
    pub alternative_rms_ratio: f64,
    pub alternative_margin_px: f64,
}

impl Default for InitializerConfig {
    fn default() -> Self {
        Self {
            keypoint_fit: true,
            fit_iterations: 12,
            polish_iterations: 25,
            flip_hypotheses: true,
            hop_rounds: 3,
            rescue_rms_px: 1.0,
            rescue_starts: 96,
            max_alternatives: 4,
            alternative_rms_ratio: 1.5,
            alternative_margin_px: 1.0,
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
    flip_q: Vec<f64>,
    pnp_points: Vec<Point3<f64>>,
    pnp_pixels: Vec<Vector2<f64>>,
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
        let (dof, max) = (self.model.dof(), self.config.max_alternatives);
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

    /// The regressor alone: features → MLP → cMDS → IK layer, wrapped into the limits.
    /// Joints the point set does not reach take their range midpoint.
    pub fn regress(&mut self, input: &KeypointInput) -> Result<Vec<f64>, InitError> {
        let mut q = vec![0.0; self.model.dof()];
        self.regress_into(input, &mut q)?;
        Ok(q)
    }

    /// [`Self::regress`] into `q` (one value per chain joint).
    pub fn regress_into(&mut self, input: &KeypointInput, q: &mut [f64]) -> Result<(), InitError> {
        let k = self.keypoint_links.len();
        if input.pixels.len() != k {
            return Err(InitError::KeypointCount {
                expected: k,
                got: input.pixels.len(),
            });
        }
        compute_features(
            self.mlp.info().features,
            input.pixels,
            input.intrinsics,
            &mut self.features,
        )?;
        self.mlp
            .forward(&self.features, &mut self.mlp_scratch, &mut self.output);
        let b = &mut self.buffers;
        b.packed.clear();
        b.packed.extend(self.output.iter().map(|&v| v as f64));
        unpack_upper(&b.packed, &mut b.edm);
        b.mds.embed(&b.edm, &mut b.mds_points);
        ik_layer_into(&self.point_set, &b.mds_points, true, &mut b.angles);
        q.copy_from_slice(&self.mid);
        for (i, a) in b.angles.iter().enumerate() {
            if a.is_finite() {
                q[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
        }
        Ok(())
    }

    /// The mirror configuration: the configuration whose link origins are the reflection of
    /// `q`'s through the base's x–z plane (`F_0`'s), base kept. Read off the reflected point
    /// set by the IK layer (axes reflected as polar and as pseudo-vectors: two readings), then
    /// Levenberg–Marquardt on the reflected link origins; the better fit wins. For
    /// mirror-symmetric arms (the Panda) this is `(−q1, q2, −q3, q4, −q5, q6, …)`; joints
    /// beyond the point set keep their value.
    pub fn mirror(&mut self, q: &[f64]) -> Vec<f64> {
        let mut out = q.to_vec();
        self.mirror_into(q, &mut out);
        out
    }

    /// [`Self::mirror`] into `out` (`q.len()` long).
    pub fn mirror_into(&mut self, q: &[f64], out: &mut [f64]) {
        out.copy_from_slice(q);
        let f0 = *self.point_set.base_from_f0();
        let reflect = |p: Point3<f64>| {
            let l = f0.inverse() * p;
            f0 * Point3::new(l.x, -l.y, l.z)
        };
        if forward_kinematics(&self.model, &mut self.data, q).is_err() {
            return;
        }
        let b = &mut self.buffers;
        b.mirror_targets.clear();
        b.mirror_targets.extend(
            self.mirror_links
                .iter()
                .map(|&l| reflect(self.data.link_origin(l))),
        );
        let mut best = f64::INFINITY;
        for pseudo in [false, true] {
            let b = &mut self.buffers;
            self.point_set.points(q, &mut b.mirror_points);
            for i in 0..self.point_set.joints_in_set() {
                let p = b.mirror_points[PointSetModel::origin_index(i)].coords;
                let axis = b.mirror_points[PointSetModel::axis_index(i)].coords - p;
                let sp = Vector3::new(p.x, -p.y, p.z);
                let sa = Vector3::new(axis.x, -axis.y, axis.z);
                b.mirror_points[PointSetModel::origin_index(i)] = Point3::from(sp);
                b.mirror_points[PointSetModel::axis_index(i)] =
                    Point3::from(if pseudo { sp - sa } else { sp + sa });
            }
            ik_layer_into(&self.point_set, &b.mirror_points, true, &mut b.angles);
            b.mirror_start.clear();
            b.mirror_start.extend_from_slice(q);
            for (i, a) in b.angles.iter().enumerate() {
                b.mirror_start[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
            let cost = self.fit_link_origins();
            if cost < best {
                best = cost;
                out.copy_from_slice(&self.buffers.lm_q);
            }
        }
    }

    /// Least squares of the mirror links' origins onto `mirror_targets` (base frame) over
    /// the point set's joints, from `mirror_start`: Levenberg–Marquardt, 20 steps, into
    /// `lm_q`. Returns the final cost.
    fn fit_link_origins(&mut self) -> f64 {
        let m = self.point_set.joints_in_set();
        let b = &mut self.buffers;
        b.lm_q.clear();
        b.lm_q.extend_from_slice(&b.mirror_start);
        b.lm_trial.clear();
        b.lm_trial.extend_from_slice(&b.mirror_start);
        let (model, data, links) = (&self.model, &mut self.data, &self.mirror_links);
        let cost_at = |data: &mut KinematicsData, q: &[f64], targets: &[Point3<f64>]| -> f64 {
            if forward_kinematics(model, data, q).is_err() {
                return f64::INFINITY;
            }
            links
                .iter()
                .zip(targets)
                .map(|(&l, t)| (data.link_origin(l) - t).norm_squared())
                .sum()
        };
        let mut cost = cost_at(data, &b.lm_q, &b.mirror_targets);
        let mut lambda = 1e-3;
        for _ in 0..20 {
            b.lm_h.fill(0.0);
            b.lm_g.fill(0.0);
            forward_kinematics(model, data, &b.lm_q).ok();
            for (&l, t) in links.iter().zip(&b.mirror_targets) {
                let r = data.link_origin(l) - t;
                if edmpose_robot::point_jacobian(model, data, l, &Point3::origin(), &mut b.lm_jac)
                    .is_err()
                {
                    continue;
                }
                for a in 0..m {
                    b.lm_g[a] += b.lm_jac[a].dot(&r);
                    for c in 0..m {
                        b.lm_h[(a, c)] += b.lm_jac[a].dot(&b.lm_jac[c]);
                    }
                }
            }
            if !damped_step(
                &mut b.lm_factor,
                &b.lm_h,
                &b.lm_g,
                lambda,
                1e-9,
                &mut b.lm_step,
            ) {
                break;
            }
            b.lm_trial.copy_from_slice(&b.lm_q);
            for a in 0..m {
                b.lm_trial[a] = model.joints()[a].limits.clamp(b.lm_q[a] + b.lm_step[a]);
            }
            let c = cost_at(data, &b.lm_trial, &b.mirror_targets);
            if c < cost {
                b.lm_q.copy_from_slice(&b.lm_trial);
                cost = c;
                lambda = (lambda * 0.3).max(1e-12);
            } else {
                lambda *= 10.0;
            }
        }
        cost
    }

    /// The other local minimum, over joint `i` alone, of the image error of the first
    /// keypoint it moves off its axis (the depth flip of the arm beyond joint `i`), written
    /// into `out`; `false` when there is none.
    fn flip_joint(
        &mut self,
        q: &[f64],
        i: usize,
        camera_from_base: &Isometry3<f64>,
        input: &KeypointInput,
        out: &mut [f64],
    ) -> bool {
        let limits = self.model.joints()[i].limits;
        let (lo, hi) = if limits.is_bounded() {
            (limits.lower_rad, limits.upper_rad)
        } else {
            (-std::f64::consts::PI, std::f64::consts::PI)
        };
        // First keypoint moved by joint i and off its axis.
        if forward_kinematics(&self.model, &mut self.data, q).is_err() {
            return false;
        }
        let frame = self.data.base_from_joint[i];
        let Some(k) = (0..self.keypoint_links.len()).find(|&k| {
            let l = self.keypoint_links[k];
            let local = frame.inverse() * self.data.link_origin(l);
            self.model.links()[l].moved_by > i
                && local.x.hypot(local.y) > 1e-6
                && input.pixels[k].is_some()
        }) else {
            return false;
        };
        let Some(target) = input.pixels[k] else {
            return false;
        };
        const SAMPLES: usize = 72;
        let mut errs = [0.0f64; SAMPLES];
        let qq = &mut self.buffers.flip_q;
        qq.clear();
        qq.extend_from_slice(q);
        for (s, e) in errs.iter_mut().enumerate() {
            qq[i] = lo + (hi - lo) * s as f64 / (SAMPLES - 1) as f64;
            if forward_kinematics(&self.model, &mut self.data, qq).is_err() {
                return false;
            }
            let p = camera_from_base * self.data.link_origin(self.keypoint_links[k]);
            *e = if p.z > 1e-6 {
                (input.intrinsics.project(&p) - target).norm_squared()
            } else {
                f64::INFINITY
            };
        }
        let mut best: Option<(f64, f64)> = None;
        for s in 0..SAMPLES {
            let left = if s > 0 { errs[s - 1] } else { f64::INFINITY };
            let right = if s + 1 < SAMPLES {
                errs[s + 1]
            } else {
                f64::INFINITY
            };
            if errs[s] <= left && errs[s] <= right {
                let theta = lo + (hi - lo) * s as f64 / (SAMPLES - 1) as f64;
                if angle_difference(theta, q[i]).abs() > 15f64.to_radians()
                    && best.is_none_or(|(e, _)| errs[s] < e)
                {
                    best = Some((errs[s], theta));
                }
            }
        }
        let Some((_, theta)) = best else {
            return false;
        };
        out.copy_from_slice(q);
        out[i] = theta;
        true
    }

    fn pose_for(&mut self, q: &[f64], input: &KeypointInput) -> Result<Isometry3<f64>, InitError> {
        if let Some(p) = input.camera_from_base {
            return Ok(p);
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let b = &mut self.buffers;
        b.pnp_points.clear();
        b.pnp_pixels.clear();
        for (k, &l) in self.keypoint_links.iter().enumerate() {
            if let Some(p) = input.pixels[k] {
                b.pnp_points.push(self.data.link_origin(l));
                b.pnp_pixels.push(p);
            }
        }
        Ok(solve_pnp(&b.pnp_points, &b.pnp_pixels, input.intrinsics)?.camera_from_base)
    }

    /// Fit the keypoints from one start (in the reusable workspace: the joints are in
    /// `fit_ws[slot].joints()`), record the fit in `pool` (the alternatives are chosen from
    /// it) and return its pose and RMS.
    #[allow(clippy::too_many_arguments)]
    fn fit_start(
        &mut self,
        slot: usize,
        obs: &KeypointObservation,
        start: &[f64],
        pose: &Isometry3<f64>,
        options: &FitOptions,
        pool: &mut StateList,
    ) -> Result<(Isometry3<f64>, f64), InitError> {
        let (fp, rms) = fit_keypoints_in(
            &mut self.fit_ws[slot],
            &self.model,
            &mut self.data,
            obs,
            start,
            pose,
            options,
        )?;
        pool.push_scored(self.fit_ws[slot].joints(), fp, rms);
        Ok((fp, rms))
    }

    /// From all fits tried (`pool`), up to `max_alternatives` nearly as good as the best and
    /// in other basins, into `out.alternatives`: a free joint differs by more than 10° from
    /// the best and from each kept one, exact aliases counted as the same basin (the refiner
    /// tries those anyway).
    fn distinct_alternatives(
        &self,
        pool: &StateList,
        best_rms: f64,
        free: &[bool],
        tmp: &mut Vec<f64>,
        order: &mut Vec<usize>,
        out: &mut InitialEstimate,
    ) {
        let limit = (best_rms * self.config.alternative_rms_ratio)
            .max(best_rms + self.config.alternative_margin_px);
        order.clear();
        order.extend(
            (0..pool.len()).filter(|&k| pool.score(k).is_finite() && pool.score(k) <= limit),
        );
        // By RMS, ties in the order tried (a stable order without a sort buffer).
        order.sort_unstable_by(|&a, &b| pool.score(a).total_cmp(&pool.score(b)).then(a.cmp(&b)));
        let joints = self.model.joints();
        let mut same_basin = |a: &[f64], b: &[f64]| -> bool {
            let close = |x: &[f64]| {
                (0..x.len())
                    .filter(|&i| free[i])
                    .all(|i| angle_difference(x[i], b[i]).abs() < 10f64.to_radians())
            };
            if close(a) {
                return true;
            }
            for &k in &self.observability.aliases {
                tmp.resize(a.len(), 0.0);
                let aliased = apply_alias_into(joints, a, k, tmp);
                debug_assert!(
                    aliased,
                    "alias indices are checked where the aliases are found"
                );
                if close(tmp) {
                    return true;
                }
            }
            false
        };
        let InitialEstimate {
            joints: best,
            alternatives,
            spare,
            ..
        } = out;
        spare.append(alternatives);
        for &k in order.iter() {
            if alternatives.len() >= self.config.max_alternatives {
                break;
            }
            let q = pool.joints(k);
            if same_basin(q, best) || alternatives.iter().any(|a| same_basin(q, &a.joints)) {
                continue;
            }
            let mut alt = spare.pop().unwrap_or_else(|| Alternative {
                joints: Vec::with_capacity(q.len()),
                camera_from_base: Isometry3::identity(),
                rms_px: f64::NAN,
            });
            alt.joints.clear();
            alt.joints.extend_from_slice(q);
            alt.camera_from_base = pool.pose(k);
            alt.rms_px = pool.score(k);
            alternatives.push(alt);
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
            let pose = self.pose_for(q_reg, input)?;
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

    /// The multi-hypothesis keypoint fit from the regressor's `q_reg`: starts (the estimate,
    /// its mirror, their aliases, each joint's depth flip), basin hopping from the best fit,
    /// rescue starts when it still misses, a polish; the best into `out`, with the
    /// alternatives.
    fn fit_hypotheses(
        &mut self,
        obs: &KeypointObservation,
        q_reg: &[f64],
        input: &KeypointInput,
        options: &mut FitOptions,
        sc: &mut Scratch,
        out: &mut InitialEstimate,
    ) -> Result<(), InitError> {
        let camera_known = input.camera_from_base.is_some();
        let n = self.model.dof();
        let slot = usize::from(!camera_known);
        let pi = std::f64::consts::PI;
        options.iterations = self.config.fit_iterations;
        let Scratch {
            starts,
            posed,
            pool,
            fits,
            cands,
            best_q,
            tmp,
            order,
        } = sc;
        for l in [
            &mut *starts,
            &mut *posed,
            &mut *pool,
            &mut *fits,
            &mut *cands,
        ] {
            l.reset(n);
        }
        tmp.clear();
        tmp.resize(n, 0.0);
        // Gauge joints (unknown camera) are held at their range midpoint: the camera pose
        // absorbs the rotation, and the pair stays consistent.
        let gauge_mid = |t: &mut [f64], gauge: &[bool], mid: &[f64]| {
            for (i, v) in t.iter_mut().enumerate() {
                if !camera_known && gauge[i] {
                    *v = mid[i];
                }
            }
        };
        let s0 = starts.push(q_reg, Isometry3::identity());
        gauge_mid(s0, &self.observability.gauge, &self.mid);
        self.mirror_into(starts.joints(0), tmp);
        if tmp
            .iter()
            .zip(starts.joints(0))
            .any(|(a, b)| angle_difference(*a, *b).abs() > 1e-3)
        {
            starts.push(tmp, Isometry3::identity());
        }
        for ai in 0..self.observability.aliases.len() {
            let a = self.observability.aliases[ai];
            for k in 0..starts.len() {
                tmp.copy_from_slice(starts.joints(k));
                let t = starts.push(tmp, Isometry3::identity());
                let aliased = apply_alias_into(self.model.joints(), tmp, a, t);
                debug_assert!(
                    aliased,
                    "alias indices are checked where the aliases are found"
                );
                gauge_mid(t, &self.observability.gauge, &self.mid);
            }
        }
        let free = &options.free_joints;
        let mut last_err = None;
        for k in 0..starts.len() {
            // A hypothesis whose keypoints admit no pose is dropped, not fatal.
            let pose = match self.pose_for(starts.joints(k), input) {
                Ok(p) => p,
                Err(e) => {
                    last_err = Some(e);
                    continue;
                }
            };
            posed.push(starts.joints(k), pose);
            if self.config.flip_hypotheses {
                for i in (0..n).filter(|&i| free[i]) {
                    if self.flip_joint(starts.joints(k), i, &pose, input, tmp) {
                        if let Ok(fp) = self.pose_for(tmp, input) {
                            posed.push(tmp, fp);
                        }
                    }
                }
            }
        }
        if posed.is_empty() {
            return Err(last_err.expect("a start failed"));
        }
        let mut tried = 0;
        for k in 0..posed.len() {
            tried += 1;
            let (fp, rms) =
                self.fit_start(slot, obs, posed.joints(k), &posed.pose(k), options, pool)?;
            fits.push_scored(self.fit_ws[slot].joints(), fp, rms);
        }
        // Fits as good as the best (aliases are exactly as good) are told apart by the
        // regressor's estimate, the learned prior.
        let best_rms = (0..fits.len())
            .map(|k| fits.score(k))
            .fold(f64::INFINITY, f64::min);
        let prior_distance = |q: &[f64]| -> f64 {
            (0..q.len())
                .filter(|&i| free[i])
                .map(|i| angle_difference(q[i], q_reg[i]).abs())
                .sum()
        };
        let mut best: Option<usize> = None;
        for k in 0..fits.len() {
            if fits.score(k) > best_rms * 1.05 + 0.05 {
                continue;
            }
            if best.is_none_or(|b| prior_distance(fits.joints(k)) < prior_distance(fits.joints(b)))
            {
                best = Some(k);
            }
        }
        let bk = best.expect("at least one hypothesis");
        best_q.clear();
        best_q.extend_from_slice(fits.joints(bk));
        let (mut bp, mut br) = (fits.pose(bk), fits.score(bk));
        // Basin hopping: from the best fit, try the other side of each joint (and the
        // mirror) and keep any that fits better, for a few rounds.
        for _ in 0..self.config.hop_rounds {
            let mut improved = false;
            cands.reset(n);
            if self.config.flip_hypotheses {
                for i in (0..n).filter(|&i| free[i]) {
                    if self.flip_joint(best_q, i, &bp, input, tmp) {
                        cands.push(tmp, Isometry3::identity());
                    }
                }
            }
            self.mirror_into(best_q, tmp);
            cands.push(tmp, Isometry3::identity());
            // Half-aliases: (q_i + π, −q_{i+1}) turns a segment over its neighbour; with
            // the rest refitted this reaches basins a single-joint flip cannot.
            for i in 0..n.saturating_sub(1) {
                if free[i] && free[i + 1] {
                    let j = self.model.joints();
                    let c = cands.push(best_q, Isometry3::identity());
                    c[i] = wrap_into_limits(best_q[i] + pi, &j[i].limits);
                    c[i + 1] = wrap_into_limits(-best_q[i + 1], &j[i + 1].limits);
                }
            }
            for c in 0..cands.len() {
                let starts_for_c = [Some(bp), self.pose_for(cands.joints(c), input).ok()];
                for pose in starts_for_c.into_iter().flatten() {
                    tried += 1;
                    let (fp, rms) =
                        self.fit_start(slot, obs, cands.joints(c), &pose, options, pool)?;
                    if rms < br * 0.999 - 1e-9 {
                        best_q.copy_from_slice(self.fit_ws[slot].joints());
                        (bp, br) = (fp, rms);
                        improved = true;
                    }
                }
            }
            if !improved {
                break;
            }
        }
        // Rescue: a fit that still misses the keypoints sits in a wrong basin (or the
        // keypoints are noisy); spread-out starts over the free joints' ranges (a fixed
        // low-discrepancy sequence: deterministic), kept only if clearly better.
        if br > self.config.rescue_rms_px {
            for r in 0..self.config.rescue_starts {
                tmp.copy_from_slice(best_q);
                for i in (0..n).filter(|&i| free[i]) {
                    let (lo, hi) = self.model.joints()[i].limits.search_range();
                    tmp[i] = lo + (hi - lo) * halton(r + 1, PRIMES[i % PRIMES.len()]);
                }
                let Ok(pose) = self.pose_for(tmp, input) else {
                    continue;
                };
                tried += 1;
                let (fp, rms) = self.fit_start(slot, obs, tmp, &pose, options, pool)?;
                if rms < br * 0.8 {
                    best_q.copy_from_slice(self.fit_ws[slot].joints());
                    (bp, br) = (fp, rms);
                }
            }
        }
        options.iterations = self.config.polish_iterations;
        let (pose, rms) = fit_keypoints_in(
            &mut self.fit_ws[slot],
            &self.model,
            &mut self.data,
            obs,
            best_q,
            &bp,
            options,
        )?;
        options.iterations = self.config.fit_iterations;
        out.joints.clear();
        out.joints.extend_from_slice(self.fit_ws[slot].joints());
        out.camera_from_base = pose;
        out.reprojection_rms_px = rms;
        out.hypotheses = tried;
        self.distinct_alternatives(pool, rms, &options.free_joints, tmp, order, out);
        Ok(())
    }
}

const PRIMES: [usize; 8] = [2, 3, 5, 7, 11, 13, 17, 19];

/// The `i`-th element of the van der Corput sequence in base `b` (one coordinate of a Halton
/// sequence), in [0, 1).
fn halton(mut i: usize, b: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= b as f64;
        r += f * (i % b) as f64;
        i /= b;
    }
    r
}
