//! Levenberg–Marquardt on the reprojection of forward-kinematics keypoints, over the joints
//! and (unless the camera is calibrated) the camera pose.

use edmpose_robot::{forward_kinematics, KinematicsData, RobotModel};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, Vector2, Vector3, Vector6};

use crate::pose::twist_exp;
use crate::PinholeIntrinsics;

/// Residual (pixels, per axis) of a keypoint behind the camera.
pub const BEHIND_CAMERA_PX: f64 = 1e4;

/// What the fit sees: keypoint link indices and their pixels (`None` = missing).
#[derive(Debug, Clone, Copy)]
pub struct KeypointObservation<'a> {
    pub keypoint_links: &'a [usize],
    pub pixels: &'a [Option<Vector2<f64>>],
    pub intrinsics: &'a PinholeIntrinsics,
}

/// Which parameters move.
#[derive(Debug, Clone, Default)]
pub struct FitOptions {
    /// Per chain joint: optimised or held at its start value.
    pub free_joints: Vec<bool>,
    /// Optimise the camera pose (a left-multiplied twist) too.
    pub free_pose: bool,
    pub iterations: usize,
}

/// A fit's result.
#[derive(Debug, Clone)]
pub struct KeypointFit {
    pub joints: Vec<f64>,
    pub camera_from_base: Isometry3<f64>,
    /// Root-mean-square reprojection error over the present keypoints, pixels.
    pub rms_px: f64,
}

/// Reprojection residuals (2 per present keypoint, pixels) at `q`, `camera_from_base`, and
/// their Jacobian: columns for the free joints in order, then 6 twist columns `(ω, v)` when
/// `free_pose`. Points behind the camera get [`BEHIND_CAMERA_PX`] and a zero row.
#[allow(clippy::too_many_arguments)]
pub fn keypoint_residuals(
    model: &RobotModel,
    data: &mut KinematicsData,
    obs: &KeypointObservation,
    q: &[f64],
    camera_from_base: &Isometry3<f64>,
    options: &FitOptions,
    residuals: &mut DVector<f64>,
    jacobian: Option<&mut DMatrix<f64>>,
) -> Result<(), edmpose_robot::RobotError> {
    let mut index = IndexBuffers::default();
    residuals_with(
        model,
        data,
        obs,
        q,
        camera_from_base,
        options,
        &mut index,
        residuals,
        jacobian,
        Kinematics::Compute,
    )
}

/// Whether [`residuals_with`] runs the forward kinematics at `q`, or `data` already holds
/// them (the accepted trial step's, evaluated just before: the same joints, so the same
/// numbers, one FK fewer per accepted step).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kinematics {
    Compute,
    Current,
}

/// Index and Jacobian scratch of [`residuals_with`].
#[derive(Debug, Clone, Default)]
struct IndexBuffers {
    present: Vec<usize>,
    free: Vec<usize>,
    jac_point: Vec<Vector3<f64>>,
    /// Per chain joint: its axis and a point on it, base frame (for the point Jacobians).
    axes: Vec<(Vector3<f64>, Point3<f64>)>,
}

/// [`keypoint_residuals`] with caller-owned scratch (no allocation once sized).
#[allow(clippy::too_many_arguments)]
fn residuals_with(
    model: &RobotModel,
    data: &mut KinematicsData,
    obs: &KeypointObservation,
    q: &[f64],
    camera_from_base: &Isometry3<f64>,
    options: &FitOptions,
    index: &mut IndexBuffers,
    residuals: &mut DVector<f64>,
    jacobian: Option<&mut DMatrix<f64>>,
    kinematics: Kinematics,
) -> Result<(), edmpose_robot::RobotError> {
    if kinematics == Kinematics::Compute {
        forward_kinematics(model, data, q)?;
    }
    let IndexBuffers {
        present,
        free,
        jac_point,
        axes,
    } = index;
    present.clear();
    present.extend((0..obs.pixels.len()).filter(|&k| obs.pixels[k].is_some()));
    free.clear();
    free.extend((0..q.len()).filter(|&i| options.free_joints[i]));
    let cols = free.len() + if options.free_pose { 6 } else { 0 };
    if residuals.len() != 2 * present.len() {
        *residuals = DVector::zeros(2 * present.len());
    }
    jac_point.resize(q.len(), Vector3::zeros());
    let mut jacobian = jacobian;
    if let Some(j) = jacobian.as_deref_mut() {
        if j.shape() != (2 * present.len(), cols) {
            *j = DMatrix::zeros(2 * present.len(), cols);
        }
    }
    let rot = camera_from_base.rotation.to_rotation_matrix();
    if jacobian.is_some() {
        axes.clear();
        axes.extend(data.base_from_joint.iter().map(|frame| {
            (
                frame.rotation * Vector3::z(),
                Point3::from(frame.translation.vector),
            )
        }));
    }
    for (row, &k) in present.iter().enumerate() {
        let link = obs.keypoint_links[k];
        let p_base = data.link_origin(link);
        let p = camera_from_base * p_base;
        let target = obs.pixels[k].expect("present");
        if p.z <= 1e-3 {
            // Behind the camera: a large constant residual (no gradient), so no fit can hide
            // a keypoint there.
            residuals[2 * row] = BEHIND_CAMERA_PX;
            residuals[2 * row + 1] = BEHIND_CAMERA_PX;
            if let Some(j) = jacobian.as_deref_mut() {
                j.row_mut(2 * row).fill(0.0);
                j.row_mut(2 * row + 1).fill(0.0);
            }
            continue;
        }
        let (proj, jp) = obs.intrinsics.project_with_jacobian(&p);
        let r = proj - target;
        residuals[2 * row] = r.x;
        residuals[2 * row + 1] = r.y;
        if let Some(j) = jacobian.as_deref_mut() {
            // The point's velocity per free joint (`point_jacobian`'s columns, with the
            // joint axes read once per call above), in the camera frame, once for both axes.
            let moved_by = model
                .links()
                .get(link)
                .ok_or(edmpose_robot::RobotError::LinkIndex {
                    index: link,
                    count: model.links().len(),
                })?
                .moved_by;
            let point_in_base = data.base_from_link[link] * Point3::origin();
            for &i in free.iter() {
                let column = if i < moved_by {
                    let (axis, origin) = axes[i];
                    axis.cross(&(point_in_base - origin))
                } else {
                    Vector3::zeros()
                };
                jac_point[i] = rot * column;
            }
            for axis in 0..2 {
                let a = Vector3::new(jp[axis][0], jp[axis][1], jp[axis][2]);
                for (c, &i) in free.iter().enumerate() {
                    j[(2 * row + axis, c)] = a.dot(&jac_point[i]);
                }
                if options.free_pose {
                    let w = p.coords.cross(&a);
                    for c in 0..3 {
                        j[(2 * row + axis, free.len() + c)] = w[c];
                        j[(2 * row + axis, free.len() + 3 + c)] = a[c];
                    }
                }
            }
        }
    }
    Ok(())
}

/// Reusable buffers of [`fit_keypoints_in`]: after the first fit of a given size, a fit
/// allocates nothing.
#[derive(Debug, Clone, Default)]
pub struct FitWorkspace {
    index: IndexBuffers,
    free: Vec<usize>,
    r: DVector<f64>,
    r_try: DVector<f64>,
    j: DMatrix<f64>,
    h: DMatrix<f64>,
    g: DVector<f64>,
    damped: DMatrix<f64>,
    step: DVector<f64>,
    q: Vec<f64>,
    q_try: Vec<f64>,
}

impl FitWorkspace {
    /// The joints of the last [`fit_keypoints_in`].
    pub fn joints(&self) -> &[f64] {
        &self.q
    }

    /// [`keypoint_residuals`] (no Jacobian) into this workspace's buffers.
    pub fn residuals(
        &mut self,
        model: &RobotModel,
        data: &mut KinematicsData,
        obs: &KeypointObservation,
        q: &[f64],
        camera_from_base: &Isometry3<f64>,
        options: &FitOptions,
    ) -> Result<&DVector<f64>, edmpose_robot::RobotError> {
        residuals_with(
            model,
            data,
            obs,
            q,
            camera_from_base,
            options,
            &mut self.index,
            &mut self.r_try,
            None,
            Kinematics::Compute,
        )?;
        Ok(&self.r_try)
    }

    /// [`keypoint_residuals`] with the Jacobian, into this workspace's buffers: the residuals
    /// and the Jacobian (columns as in [`keypoint_residuals`]).
    pub fn residuals_and_jacobian(
        &mut self,
        model: &RobotModel,
        data: &mut KinematicsData,
        obs: &KeypointObservation,
        q: &[f64],
        camera_from_base: &Isometry3<f64>,
        options: &FitOptions,
    ) -> Result<(&DVector<f64>, &DMatrix<f64>), edmpose_robot::RobotError> {
        residuals_with(
            model,
            data,
            obs,
            q,
            camera_from_base,
            options,
            &mut self.index,
            &mut self.r,
            Some(&mut self.j),
            Kinematics::Compute,
        )?;
        Ok((&self.r, &self.j))
    }
}

/// The damping schedule every Levenberg–Marquardt loop of the project runs (the keypoint fit,
/// the initializer's mirror fit, the refiner): `λ` times `shrink` after a step that lowered
/// the cost, times `grow` after one that did not, kept within `[min, max]`; a loop that tries
/// several damped steps at once (the refiner's batched trials) takes the winner's `λ` with
/// [`Damping::set`]. The step itself is [`damped_step`].
///
/// ```
/// use edmpose_geometry::keypoint_fit::Damping;
/// let mut d = Damping::new(1e-3, 0.3, 10.0, 1e-9, 1e9);
/// d.accepted();
/// assert!((d.lambda - 3e-4).abs() < 1e-18);
/// d.rejected();
/// d.rejected();
/// assert!((d.lambda - 3e-2).abs() < 1e-15);
/// d.set(1e12); // clamped
/// assert_eq!(d.lambda, 1e9);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Damping {
    /// The current damping.
    pub lambda: f64,
    shrink: f64,
    grow: f64,
    min: f64,
    max: f64,
}

impl Damping {
    /// A schedule starting at `initial`.
    pub const fn new(initial: f64, shrink: f64, grow: f64, min: f64, max: f64) -> Self {
        Self {
            lambda: initial,
            shrink,
            grow,
            min,
            max,
        }
    }

    /// A step lowered the cost: damp less.
    pub fn accepted(&mut self) {
        self.lambda = (self.lambda * self.shrink).max(self.min);
    }

    /// A step did not lower the cost, or the damped system had no solution: damp more.
    pub fn rejected(&mut self) {
        self.lambda = (self.lambda * self.grow).min(self.max);
    }

    /// The damping a winning trial step used (clamped into the bounds).
    pub fn set(&mut self, lambda: f64) {
        self.lambda = lambda.clamp(self.min, self.max);
    }

    /// [`damped_step`] at the current damping.
    pub fn step(
        &self,
        buffer: &mut DMatrix<f64>,
        h: &DMatrix<f64>,
        g: &DVector<f64>,
        floor: f64,
        step: &mut DVector<f64>,
    ) -> bool {
        damped_step(buffer, h, g, self.lambda, floor, step)
    }
}

/// The keypoint fit's schedule.
const KEYPOINT_FIT_DAMPING: Damping = Damping::new(1e-3, 0.3, 10.0, 1e-9, 1e9);

/// The damped Gauss–Newton / Levenberg–Marquardt step: `step = −(H + λ·(diag H + floor))⁻¹ g`
/// by Cholesky: on the stack up to [`crate::cholesky::MAX_FIXED`] parameters, else factoring
/// in `buffer` (kept between calls: no allocation once it has `H`'s size), the same bits
/// either way. `false` (and `step` unspecified) when the damped matrix is not positive
/// definite.
pub fn damped_step(
    buffer: &mut DMatrix<f64>,
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    lambda: f64,
    floor: f64,
    step: &mut DVector<f64>,
) -> bool {
    let n = h.nrows();
    if step.len() != n {
        *step = DVector::zeros(n);
    }
    if let Some(solved) = crate::cholesky::damped_solve(
        n,
        h.as_slice(),
        g.as_slice(),
        lambda,
        floor,
        step.as_mut_slice(),
    ) {
        return solved;
    }
    let mut damped = std::mem::replace(buffer, DMatrix::zeros(0, 0));
    if damped.shape() != (n, n) {
        damped = DMatrix::zeros(n, n);
    }
    damped.copy_from(h);
    for k in 0..n {
        damped[(k, k)] += lambda * (h[(k, k)] + floor);
    }
    if step.len() != n {
        *step = DVector::zeros(n);
    }
    // The factorisation takes the buffer and gives it back; a failed one drops it (the next
    // call sizes a new one).
    let Some(chol) = damped.cholesky() else {
        return false;
    };
    step.copy_from(g);
    step.scale_mut(-1.0);
    chol.solve_mut(step);
    *buffer = chol.unpack();
    true
}

/// Levenberg–Marquardt from `q0`, `camera_from_base0`: exactly `options.iterations` steps
/// (a step that does not lower the cost raises the damping instead), joints clamped into
/// their limits.
pub fn fit_keypoints(
    model: &RobotModel,
    data: &mut KinematicsData,
    obs: &KeypointObservation,
    q0: &[f64],
    camera_from_base0: &Isometry3<f64>,
    options: &FitOptions,
) -> Result<KeypointFit, edmpose_robot::RobotError> {
    let mut ws = FitWorkspace::default();
    let (camera_from_base, rms_px) =
        fit_keypoints_in(&mut ws, model, data, obs, q0, camera_from_base0, options)?;
    Ok(KeypointFit {
        joints: ws.q,
        camera_from_base,
        rms_px,
    })
}

/// [`fit_keypoints`] in a reusable workspace: returns the camera pose and the RMS
/// reprojection error; the joints are in [`FitWorkspace::joints`].
pub fn fit_keypoints_in(
    ws: &mut FitWorkspace,
    model: &RobotModel,
    data: &mut KinematicsData,
    obs: &KeypointObservation,
    q0: &[f64],
    camera_from_base0: &Isometry3<f64>,
    options: &FitOptions,
) -> Result<(Isometry3<f64>, f64), edmpose_robot::RobotError> {
    ws.q.clear();
    ws.q.extend_from_slice(q0);
    ws.q_try.clear();
    ws.q_try.extend_from_slice(q0);
    ws.free.clear();
    ws.free
        .extend((0..q0.len()).filter(|&i| options.free_joints[i]));
    let mut pose = *camera_from_base0;
    residuals_with(
        model,
        data,
        obs,
        &ws.q,
        &pose,
        options,
        &mut ws.index,
        &mut ws.r,
        Some(&mut ws.j),
        Kinematics::Compute,
    )?;
    let cols = ws.j.ncols();
    if ws.h.shape() != (cols, cols) {
        ws.h = DMatrix::zeros(cols, cols);
    }
    if ws.g.len() != cols {
        ws.g = DVector::zeros(cols);
        ws.step = DVector::zeros(cols);
    }
    let mut cost = ws.r.norm_squared();
    let mut damping = KEYPOINT_FIT_DAMPING;
    // The normal equations change only when a step is taken (a rejected one leaves the
    // residuals and Jacobian as they were, and only the damping grows).
    let mut stale = true;
    for _ in 0..options.iterations {
        if stale {
            normal_matrix_into(&ws.j, &mut ws.h);
            ws.g.gemv_tr(1.0, &ws.j, &ws.r, 0.0);
            stale = false;
        }
        if !damping.step(&mut ws.damped, &ws.h, &ws.g, 1e-6, &mut ws.step) {
            damping.rejected();
            continue;
        }
        let pose_try = apply_step_into(
            model,
            &ws.q,
            &pose,
            &ws.free,
            options.free_pose,
            &ws.step,
            &mut ws.q_try,
        );
        residuals_with(
            model,
            data,
            obs,
            &ws.q_try,
            &pose_try,
            options,
            &mut ws.index,
            &mut ws.r_try,
            None,
            Kinematics::Compute,
        )?;
        let c = ws.r_try.norm_squared();
        if c < cost {
            ws.q.copy_from_slice(&ws.q_try);
            pose = pose_try;
            cost = c;
            damping.accepted();
            residuals_with(
                model,
                data,
                obs,
                &ws.q,
                &pose,
                options,
                &mut ws.index,
                &mut ws.r,
                Some(&mut ws.j),
                Kinematics::Current,
            )?;
            stale = true;
        } else {
            damping.rejected();
        }
    }
    let present = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
    Ok((pose, (cost / present as f64).sqrt()))
}

/// `h = jᵀj` by its upper triangle, mirrored: each entry the dot product of two columns, as
/// `gemm_tr` computes it (the same products summed in the same order), half the work.
fn normal_matrix_into(j: &DMatrix<f64>, h: &mut DMatrix<f64>) {
    let n = j.ncols();
    for c in 0..n {
        for k in 0..=c {
            let v = j.column(k).dot(&j.column(c));
            h[(k, c)] = v;
            h[(c, k)] = v;
        }
    }
}

/// Apply a Gauss–Newton/LM step: `step[c]` moves joint `free[c]` (clamped into its limits);
/// with `free_pose`, the six entries after them are a twist `(ω, v)` left-multiplied onto the
/// pose.
pub fn apply_step(
    model: &RobotModel,
    q: &[f64],
    camera_from_base: &Isometry3<f64>,
    free: &[usize],
    free_pose: bool,
    step: &DVector<f64>,
) -> (Vec<f64>, Isometry3<f64>) {
    let mut out = q.to_vec();
    let pose = apply_step_into(model, q, camera_from_base, free, free_pose, step, &mut out);
    (out, pose)
}

/// [`apply_step`] writing the joints into `out` (`q.len()` long); returns the pose.
pub fn apply_step_into(
    model: &RobotModel,
    q: &[f64],
    camera_from_base: &Isometry3<f64>,
    free: &[usize],
    free_pose: bool,
    step: &DVector<f64>,
    out: &mut [f64],
) -> Isometry3<f64> {
    out.copy_from_slice(q);
    for (c, &i) in free.iter().enumerate() {
        out[i] = model.joints()[i].limits.clamp(q[i] + step[c]);
    }
    if free_pose {
        let n = free.len();
        let xi = Vector6::new(
            step[n],
            step[n + 1],
            step[n + 2],
            step[n + 3],
            step[n + 4],
            step[n + 5],
        );
        twist_exp(&xi) * camera_from_base
    } else {
        *camera_from_base
    }
}

/// The keypoints' noise per coordinate (pixels) that a fit's residual implies: its sum of
/// squares `sum_sq` over `coordinates` residuals, `fitted` parameters fitted to them, over
/// the residual degrees of freedom (`√(Σr² / (m − p))`, the unbiased estimate); `None` where
/// none are left (the fit explains any keypoints exactly, so its residual says nothing).
pub fn residual_noise(sum_sq: f64, coordinates: usize, fitted: usize) -> Option<f64> {
    (coordinates > fitted).then(|| (sum_sq / (coordinates - fitted) as f64).sqrt())
}

/// Camera-frame keypoints behind the camera make a pose useless: count them.
pub fn keypoints_behind(
    data: &KinematicsData,
    keypoint_links: &[usize],
    camera_from_base: &Isometry3<f64>,
) -> usize {
    keypoint_links
        .iter()
        .filter(|&&l| (camera_from_base * data.link_origin(l)).z <= 0.0)
        .count()
}
