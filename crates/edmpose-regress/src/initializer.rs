//! The keypoint initializer: regressor → cMDS → IK layer, then a multi-hypothesis keypoint
//! fit (Levenberg–Marquardt on the reprojection of the FK keypoints) and PnP.

use edmpose_geometry::edm::unpack_upper;
use edmpose_geometry::keypoint_fit::{
    fit_keypoints, fit_keypoints_in, FitOptions, FitWorkspace, KeypointObservation,
};
use edmpose_geometry::{
    classical_mds, ik_layer, solve_pnp, wrap_into_limits, PinholeIntrinsics, PointSetModel,
    PoseError,
};
use edmpose_robot::{angle_difference, forward_kinematics, KinematicsData, RobotError, RobotModel};
use nalgebra::{DMatrix, Isometry3, Point3, Vector2};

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
}

/// A distinct keypoint fit the initializer also found.
#[derive(Debug, Clone)]
pub struct Alternative {
    pub joints: Vec<f64>,
    pub camera_from_base: Isometry3<f64>,
    pub rms_px: f64,
}

/// The keypoint initializer, built once per robot and model; reuses its buffers.
#[derive(Debug, Clone)]
pub struct Initializer {
    model: RobotModel,
    keypoint_links: Vec<usize>,
    point_set: PointSetModel,
    mlp: Mlp,
    scratch: MlpScratch,
    features: Vec<f32>,
    output: Vec<f32>,
    data: KinematicsData,
    /// The keypoint LM's buffers, reused by every hypothesis.
    fit_ws: FitWorkspace,
    /// Joints that are a gauge freedom of the camera pose (every keypoint they do not move
    /// lies on their axis): unobservable without a calibrated camera.
    gauge: Vec<bool>,
    /// Exact keypoint aliases: triples `(i, i+1, i+2)` for which `(q_i + π, −q_{i+1},
    /// q_{i+2} + π)` moves no keypoint (the Panda's shoulder flip). Keypoints cannot tell
    /// these apart; the fit tries both and breaks the tie with the regressor's estimate.
    aliases: Vec<usize>,
    config: InitializerConfig,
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
        // Gauge test at a generic configuration (at special ones, e.g. the Panda's q2 = 0, a
        // later axis can line up with an earlier one).
        let generic: Vec<f64> = model
            .joints()
            .iter()
            .map(|j| {
                if j.limits.is_bounded() {
                    j.limits.lower_rad + 0.37 * (j.limits.upper_rad - j.limits.lower_rad)
                } else {
                    0.37
                }
            })
            .collect();
        let mut data = KinematicsData::new(&model);
        forward_kinematics(&model, &mut data, &generic)?;
        let gauge = (0..model.dof())
            .map(|i| {
                let frame = data.base_from_joint[i];
                keypoint_links
                    .iter()
                    .filter(|&&l| model.links()[l].moved_by <= i)
                    .all(|&l| {
                        let local = frame.inverse() * data.link_origin(l);
                        local.x.hypot(local.y) < 1e-9
                    })
            })
            .collect();
        let aliases = find_aliases(&model, &keypoint_links, &mut data)?;
        Ok(Self {
            aliases,
            scratch: MlpScratch::new(&mlp),
            features: vec![0.0; info.input_len()],
            output: vec![0.0; info.output_len()],
            data,
            fit_ws: FitWorkspace::default(),
            gauge,
            model,
            keypoint_links,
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
        &self.gauge
    }

    /// Joint triples `(i, i+1, i+2)` (by first index) that are exact keypoint aliases.
    pub fn aliases(&self) -> &[usize] {
        &self.aliases
    }

    /// Apply alias `i`: `(q_i + π, −q_{i+1}, q_{i+2} + π)`, wrapped into the limits.
    pub fn apply_alias(&self, q: &[f64], i: usize) -> Vec<f64> {
        edmpose_geometry::apply_alias(self.model.joints(), q, i)
    }

    /// Which joints an input determines: observable from the point set, minus the gauge
    /// joints when the camera is unknown. With a calibrated camera a gauge joint is observed
    /// even where the point set (whose distances no rotation about that axis changes) cannot
    /// see it: the keypoints' positions in the image show it.
    pub fn observed_joints(&self, camera_known: bool) -> Vec<bool> {
        (0..self.model.dof())
            .map(|i| {
                if self.gauge[i] {
                    camera_known
                } else {
                    self.point_set.observable()[i]
                }
            })
            .collect()
    }

    /// The regressor alone: features → MLP → cMDS → IK layer, wrapped into the limits.
    /// Joints the point set does not reach take their range midpoint.
    pub fn regress(&mut self, input: &KeypointInput) -> Result<Vec<f64>, InitError> {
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
            .forward(&self.features, &mut self.scratch, &mut self.output);
        let packed: Vec<f64> = self.output.iter().map(|&v| v as f64).collect();
        let n = self.point_set.num_points();
        let mut d = DMatrix::zeros(n, n);
        unpack_upper(&packed, &mut d);
        let angles = ik_layer(&self.point_set, &classical_mds(&d));
        let mut q = self.model.mid_configuration();
        for (i, a) in angles.iter().enumerate() {
            if a.is_finite() {
                q[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
        }
        Ok(q)
    }

    /// The mirror configuration: the configuration whose link origins are the reflection of
    /// `q`'s through the base's x–z plane (`F_0`'s), base kept. Read off the reflected point
    /// set by the IK layer (axes reflected as polar and as pseudo-vectors: two readings), then
    /// Levenberg–Marquardt on the reflected link origins; the better fit wins. For
    /// mirror-symmetric arms (the Panda) this is `(−q1, q2, −q3, q4, −q5, q6, …)`; joints
    /// beyond the point set keep their value.
    pub fn mirror(&mut self, q: &[f64]) -> Vec<f64> {
        let f0 = *self.point_set.base_from_f0();
        let reflect = |p: Point3<f64>| {
            let l = f0.inverse() * p;
            f0 * Point3::new(l.x, -l.y, l.z)
        };
        if forward_kinematics(&self.model, &mut self.data, q).is_err() {
            return q.to_vec();
        }
        let links: Vec<usize> = (0..self.model.links().len())
            .filter(|&l| self.model.links()[l].moved_by > 0 && self.model.is_on_chain(l))
            .collect();
        let targets: Vec<Point3<f64>> = links
            .iter()
            .map(|&l| reflect(self.data.link_origin(l)))
            .collect();
        let mut best = (f64::INFINITY, q.to_vec());
        for pseudo in [false, true] {
            let mut pts = self.point_set.points_vec(q);
            for i in 0..self.point_set.joints_in_set() {
                let p = pts[4 + 2 * i].coords;
                let axis = pts[5 + 2 * i].coords - p;
                let sp = nalgebra::Vector3::new(p.x, -p.y, p.z);
                let sa = nalgebra::Vector3::new(axis.x, -axis.y, axis.z);
                pts[4 + 2 * i] = Point3::from(sp);
                pts[5 + 2 * i] = Point3::from(if pseudo { sp - sa } else { sp + sa });
            }
            let mut start = q.to_vec();
            for (i, a) in ik_layer(&self.point_set, &pts).iter().enumerate() {
                start[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
            let (cost, fit) = self.fit_link_origins(&start, &links, &targets);
            if cost < best.0 {
                best = (cost, fit);
            }
        }
        best.1
    }

    /// Least squares of `links`' origins onto `targets` (base frame) over the point set's
    /// joints: Levenberg–Marquardt, 20 steps. Returns the final cost and joints.
    fn fit_link_origins(
        &mut self,
        q0: &[f64],
        links: &[usize],
        targets: &[Point3<f64>],
    ) -> (f64, Vec<f64>) {
        let m = self.point_set.joints_in_set();
        let n = self.model.dof();
        let mut q = q0.to_vec();
        let mut jac = vec![nalgebra::Vector3::zeros(); n];
        let cost_at = |s: &mut Self, q: &[f64]| -> f64 {
            if forward_kinematics(&s.model, &mut s.data, q).is_err() {
                return f64::INFINITY;
            }
            links
                .iter()
                .zip(targets)
                .map(|(&l, t)| (s.data.link_origin(l) - t).norm_squared())
                .sum()
        };
        let mut cost = cost_at(self, &q);
        let mut lambda = 1e-3;
        for _ in 0..20 {
            let mut h = DMatrix::<f64>::zeros(m, m);
            let mut g = nalgebra::DVector::<f64>::zeros(m);
            forward_kinematics(&self.model, &mut self.data, &q).ok();
            for (&l, t) in links.iter().zip(targets) {
                let r = self.data.link_origin(l) - t;
                if edmpose_robot::point_jacobian(
                    &self.model,
                    &self.data,
                    l,
                    &Point3::origin(),
                    &mut jac,
                )
                .is_err()
                {
                    continue;
                }
                for a in 0..m {
                    g[a] += jac[a].dot(&r);
                    for b in 0..m {
                        h[(a, b)] += jac[a].dot(&jac[b]);
                    }
                }
            }
            for a in 0..m {
                h[(a, a)] += lambda * (h[(a, a)] + 1e-9);
            }
            let Some(step) = h.cholesky().map(|c| c.solve(&(-&g))) else {
                break;
            };
            let mut trial = q.clone();
            for a in 0..m {
                trial[a] = self.model.joints()[a].limits.clamp(q[a] + step[a]);
            }
            let c = cost_at(self, &trial);
            if c < cost {
                q = trial;
                cost = c;
                lambda = (lambda * 0.3).max(1e-12);
            } else {
                lambda *= 10.0;
            }
        }
        (cost, q)
    }

    /// The other local minimum, over joint `i` alone, of the image error of the first
    /// keypoint it moves off its axis (the depth flip of the arm beyond joint `i`).
    fn flip_joint(
        &mut self,
        q: &[f64],
        i: usize,
        camera_from_base: &Isometry3<f64>,
        input: &KeypointInput,
    ) -> Option<Vec<f64>> {
        let limits = self.model.joints()[i].limits;
        let (lo, hi) = if limits.is_bounded() {
            (limits.lower_rad, limits.upper_rad)
        } else {
            (-std::f64::consts::PI, std::f64::consts::PI)
        };
        // First keypoint moved by joint i and off its axis.
        forward_kinematics(&self.model, &mut self.data, q).ok()?;
        let frame = self.data.base_from_joint[i];
        let k = (0..self.keypoint_links.len()).find(|&k| {
            let l = self.keypoint_links[k];
            let local = frame.inverse() * self.data.link_origin(l);
            self.model.links()[l].moved_by > i
                && local.x.hypot(local.y) > 1e-6
                && input.pixels[k].is_some()
        })?;
        let target = input.pixels[k]?;
        const SAMPLES: usize = 72;
        let mut errs = [0.0f64; SAMPLES];
        let mut qq = q.to_vec();
        for (s, e) in errs.iter_mut().enumerate() {
            qq[i] = lo + (hi - lo) * s as f64 / (SAMPLES - 1) as f64;
            forward_kinematics(&self.model, &mut self.data, &qq).ok()?;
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
        let (_, theta) = best?;
        let mut out = q.to_vec();
        out[i] = theta;
        Some(out)
    }

    fn pose_for(&mut self, q: &[f64], input: &KeypointInput) -> Result<Isometry3<f64>, InitError> {
        if let Some(p) = input.camera_from_base {
            return Ok(p);
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let (mut pts, mut px) = (Vec::new(), Vec::new());
        for (k, &l) in self.keypoint_links.iter().enumerate() {
            if let Some(p) = input.pixels[k] {
                pts.push(self.data.link_origin(l));
                px.push(p);
            }
        }
        Ok(solve_pnp(&pts, &px, input.intrinsics)?.camera_from_base)
    }

    /// Fit the keypoints from one start (in the reusable workspace), record the fit in `pool`
    /// (the alternatives are chosen from it) and return it.
    fn fit_start(
        &mut self,
        obs: &KeypointObservation,
        start: &[f64],
        pose: &Isometry3<f64>,
        options: &FitOptions,
        pool: &mut Vec<Fit>,
    ) -> Result<Fit, InitError> {
        let (fp, rms) = fit_keypoints_in(
            &mut self.fit_ws,
            &self.model,
            &mut self.data,
            obs,
            start,
            pose,
            options,
        )?;
        let fit = (self.fit_ws.joints().to_vec(), fp, rms);
        pool.push(fit.clone());
        Ok(fit)
    }

    /// From all fits tried, up to `max_alternatives` nearly as good as the best and in other
    /// basins: a free joint differs by more than 10° from the best and from each kept one,
    /// exact aliases counted as the same basin (the refiner tries those anyway).
    fn distinct_alternatives(
        &self,
        mut pool: Vec<Fit>,
        best: &[f64],
        best_rms: f64,
        free: &[bool],
    ) -> Vec<Alternative> {
        let limit = (best_rms * self.config.alternative_rms_ratio)
            .max(best_rms + self.config.alternative_margin_px);
        pool.retain(|f| f.2.is_finite() && f.2 <= limit);
        pool.sort_by(|a, b| a.2.total_cmp(&b.2));
        let same_basin = |a: &[f64], b: &[f64]| -> bool {
            let close = |x: &[f64]| {
                (0..x.len())
                    .filter(|&i| free[i])
                    .all(|i| angle_difference(x[i], b[i]).abs() < 10f64.to_radians())
            };
            close(a) || self.aliases.iter().any(|&k| close(&self.apply_alias(a, k)))
        };
        let mut kept: Vec<Alternative> = Vec::new();
        for (q, pose, rms) in pool {
            if kept.len() >= self.config.max_alternatives {
                break;
            }
            if same_basin(&q, best) || kept.iter().any(|k| same_basin(&q, &k.joints)) {
                continue;
            }
            kept.push(Alternative {
                joints: q,
                camera_from_base: pose,
                rms_px: rms,
            });
        }
        kept
    }

    /// Estimate joints and camera pose from keypoints.
    ///
    /// # Errors
    /// Wrong keypoint count, fewer than 4 present keypoints, degenerate keypoints.
    pub fn estimate(&mut self, input: &KeypointInput) -> Result<InitialEstimate, InitError> {
        let q_reg = self.regress(input)?;
        let camera_known = input.camera_from_base.is_some();
        let observed = self.observed_joints(camera_known);
        let obs = KeypointObservation {
            keypoint_links: &self.keypoint_links.clone(),
            pixels: input.pixels,
            intrinsics: input.intrinsics,
        };
        let (q, pose, rms, hypotheses, alternatives) = if !self.config.keypoint_fit {
            let pose = self.pose_for(&q_reg, input)?;
            let fit = fit_keypoints(
                &self.model,
                &mut self.data,
                &obs,
                &q_reg,
                &pose,
                &FitOptions {
                    free_joints: vec![false; self.model.dof()],
                    free_pose: false,
                    iterations: 0,
                },
            )?;
            (q_reg.clone(), pose, fit.rms_px, 1, Vec::new())
        } else {
            // Gauge joints (unknown camera) are held at their range midpoint: the camera pose
            // absorbs the rotation, and the pair stays consistent.
            let free_joints = self.observed_joints(camera_known);
            let mut q_start = q_reg.clone();
            for (i, v) in q_start.iter_mut().enumerate() {
                if !camera_known && self.gauge[i] {
                    *v = self.model.joints()[i].limits.midpoint();
                }
            }
            let mut starts = vec![q_start.clone()];
            let mirrored = self.mirror(&q_start);
            if mirrored
                .iter()
                .zip(&q_start)
                .any(|(a, b)| angle_difference(*a, *b).abs() > 1e-3)
            {
                starts.push(mirrored);
            }
            let mut best: Option<(Vec<f64>, Isometry3<f64>, f64)> = None;
            let mut tried = 0;
            for a in self.aliases.clone() {
                for s in starts.clone() {
                    let mut t = self.apply_alias(&s, a);
                    for (i, v) in t.iter_mut().enumerate() {
                        if !camera_known && self.gauge[i] {
                            *v = self.model.joints()[i].limits.midpoint();
                        }
                    }
                    starts.push(t);
                }
            }
            let base_starts = starts.clone();
            let mut all_starts = Vec::new();
            let mut last_err = None;
            for s in &base_starts {
                // A hypothesis whose keypoints admit no pose is dropped, not fatal.
                let pose = match self.pose_for(s, input) {
                    Ok(p) => p,
                    Err(e) => {
                        last_err = Some(e);
                        continue;
                    }
                };
                all_starts.push((s.clone(), pose));
                if self.config.flip_hypotheses {
                    for (i, &free) in free_joints.iter().enumerate() {
                        if free {
                            if let Some(f) = self.flip_joint(s, i, &pose, input) {
                                if let Ok(fp) = self.pose_for(&f, input) {
                                    all_starts.push((f, fp));
                                }
                            }
                        }
                    }
                }
            }
            if all_starts.is_empty() {
                return Err(last_err.expect("a start failed"));
            }
            let options = FitOptions {
                free_joints: free_joints.clone(),
                free_pose: !camera_known,
                iterations: self.config.fit_iterations,
            };
            let mut fits: Vec<Fit> = Vec::new();
            let mut pool: Vec<Fit> = Vec::new();
            for (s, pose) in &all_starts {
                tried += 1;
                fits.push(self.fit_start(&obs, s, pose, &options, &mut pool)?);
            }
            // Fits as good as the best (aliases are exactly as good) are told apart by the
            // regressor's estimate, the learned prior.
            let best_rms = fits.iter().map(|f| f.2).fold(f64::INFINITY, f64::min);
            let prior_distance = |q: &[f64]| -> f64 {
                (0..q.len())
                    .filter(|&i| free_joints[i])
                    .map(|i| angle_difference(q[i], q_reg[i]).abs())
                    .sum()
            };
            for f in fits {
                if f.2 > best_rms * 1.05 + 0.05 {
                    continue;
                }
                if best
                    .as_ref()
                    .is_none_or(|b| prior_distance(&f.0) < prior_distance(&b.0))
                {
                    best = Some(f);
                }
            }
            let (mut bq, mut bp, mut br) = best.expect("at least one hypothesis");
            // Basin hopping: from the best fit, try the other side of each joint (and the
            // mirror) and keep any that fits better, for a few rounds.
            for _ in 0..self.config.hop_rounds {
                let mut improved = false;
                let mut candidates: Vec<Vec<f64>> = Vec::new();
                if self.config.flip_hypotheses {
                    for (i, &free) in free_joints.iter().enumerate() {
                        if free {
                            if let Some(f) = self.flip_joint(&bq, i, &bp, input) {
                                candidates.push(f);
                            }
                        }
                    }
                }
                candidates.push(self.mirror(&bq));
                // Half-aliases: (q_i + π, −q_{i+1}) turns a segment over its neighbour; with
                // the rest refitted this reaches basins a single-joint flip cannot.
                for i in 0..free_joints.len().saturating_sub(1) {
                    if free_joints[i] && free_joints[i + 1] {
                        let j = self.model.joints();
                        let mut c = bq.clone();
                        c[i] = wrap_into_limits(bq[i] + std::f64::consts::PI, &j[i].limits);
                        c[i + 1] = wrap_into_limits(-bq[i + 1], &j[i + 1].limits);
                        candidates.push(c);
                    }
                }
                for c in candidates {
                    let starts_for_c = [Some(bp), self.pose_for(&c, input).ok()];
                    for pose in starts_for_c.into_iter().flatten() {
                        tried += 1;
                        let (fq, fp, rms) = self.fit_start(&obs, &c, &pose, &options, &mut pool)?;
                        if rms < br * 0.999 - 1e-9 {
                            (bq, bp, br) = (fq, fp, rms);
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
                let j = self.model.joints().to_vec();
                for r in 0..self.config.rescue_starts {
                    let mut c = bq.clone();
                    for (i, &free) in free_joints.iter().enumerate() {
                        if free {
                            let (lo, hi) = j[i].limits.search_range();
                            c[i] = lo + (hi - lo) * halton(r + 1, PRIMES[i % PRIMES.len()]);
                        }
                    }
                    let Ok(pose) = self.pose_for(&c, input) else {
                        continue;
                    };
                    tried += 1;
                    let (fq, fp, rms) = self.fit_start(&obs, &c, &pose, &options, &mut pool)?;
                    if rms < br * 0.8 {
                        (bq, bp, br) = (fq, fp, rms);
                    }
                }
            }
            let fit = fit_keypoints(
                &self.model,
                &mut self.data,
                &obs,
                &bq,
                &bp,
                &FitOptions {
                    iterations: self.config.polish_iterations,
                    ..options
                },
            )?;
            let alternatives =
                self.distinct_alternatives(pool, &fit.joints, fit.rms_px, &free_joints);
            (
                fit.joints,
                fit.camera_from_base,
                fit.rms_px,
                tried,
                alternatives,
            )
        };
        let base_from_f0 = *self.point_set.base_from_f0();
        let points_in_base = self
            .point_set
            .points_vec(&q)
            .into_iter()
            .map(|p| base_from_f0 * p)
            .collect();
        Ok(InitialEstimate {
            joints: q,
            regressor_joints: q_reg,
            camera_from_base: pose,
            observed,
            points_in_base,
            reprojection_rms_px: rms,
            hypotheses,
            alternatives,
        })
    }
}

/// A keypoint fit: joints, camera pose, RMS reprojection error (pixels).
type Fit = (Vec<f64>, Isometry3<f64>, f64);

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

/// Exact keypoint aliases of a chain (see [`Initializer::aliases`]), found numerically at a
/// few configurations.
fn find_aliases(
    model: &RobotModel,
    keypoint_links: &[usize],
    data: &mut KinematicsData,
) -> Result<Vec<usize>, InitError> {
    let n = model.dof();
    let configs: Vec<Vec<f64>> = [0.23, 0.61, 0.87]
        .iter()
        .map(|t| {
            model
                .joints()
                .iter()
                .enumerate()
                .map(|(i, j)| {
                    let f = (t + 0.13 * i as f64) % 1.0;
                    if j.limits.is_bounded() {
                        j.limits.lower_rad + f * (j.limits.upper_rad - j.limits.lower_rad)
                    } else {
                        f * 6.0 - 3.0
                    }
                })
                .collect()
        })
        .collect();
    let mut out = Vec::new();
    for i in 0..n.saturating_sub(2) {
        let mut exact = true;
        for q in &configs {
            forward_kinematics(model, data, q)?;
            let before: Vec<Point3<f64>> = keypoint_links
                .iter()
                .map(|&l| data.link_origin(l))
                .collect();
            let mut a = q.clone();
            a[i] += std::f64::consts::PI;
            a[i + 1] = -a[i + 1];
            a[i + 2] += std::f64::consts::PI;
            forward_kinematics(model, data, &a)?;
            if keypoint_links
                .iter()
                .zip(&before)
                .any(|(&l, b)| (data.link_origin(l) - b).norm() > 1e-9)
            {
                exact = false;
                break;
            }
        }
        if exact {
            out.push(i);
        }
    }
    Ok(out)
}
