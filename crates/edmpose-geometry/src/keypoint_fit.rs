//! Levenberg–Marquardt on the reprojection of forward-kinematics keypoints, over the joints
//! and (unless the camera is calibrated) the camera pose.

use edmpose_robot::{forward_kinematics, point_jacobian, KinematicsData, RobotModel};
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
#[derive(Debug, Clone)]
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
    forward_kinematics(model, data, q)?;
    let present: Vec<usize> = (0..obs.pixels.len())
        .filter(|&k| obs.pixels[k].is_some())
        .collect();
    let free: Vec<usize> = (0..q.len()).filter(|&i| options.free_joints[i]).collect();
    let cols = free.len() + if options.free_pose { 6 } else { 0 };
    if residuals.len() != 2 * present.len() {
        *residuals = DVector::zeros(2 * present.len());
    }
    let mut jac_point = vec![Vector3::zeros(); q.len()];
    let mut jacobian = jacobian;
    if let Some(j) = jacobian.as_deref_mut() {
        if j.shape() != (2 * present.len(), cols) {
            *j = DMatrix::zeros(2 * present.len(), cols);
        }
    }
    let rot = camera_from_base.rotation.to_rotation_matrix();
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
            point_jacobian(model, data, link, &Point3::origin(), &mut jac_point)?;
            for axis in 0..2 {
                let a = Vector3::new(jp[axis][0], jp[axis][1], jp[axis][2]);
                for (c, &i) in free.iter().enumerate() {
                    j[(2 * row + axis, c)] = a.dot(&(rot * jac_point[i]));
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
    let mut q = q0.to_vec();
    let mut pose = *camera_from_base0;
    let free: Vec<usize> = (0..q.len()).filter(|&i| options.free_joints[i]).collect();
    let mut r = DVector::zeros(0);
    let mut j = DMatrix::zeros(0, 0);
    keypoint_residuals(model, data, obs, &q, &pose, options, &mut r, Some(&mut j))?;
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut q_try = q.clone();
    let mut r_try = DVector::zeros(0);
    for _ in 0..options.iterations {
        let jt = j.transpose();
        let h = &jt * &j;
        let g = &jt * &r;
        let mut damped = h.clone();
        for k in 0..h.nrows() {
            damped[(k, k)] += lambda * (h[(k, k)] + 1e-6);
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&(-&g))) else {
            lambda *= 10.0;
            continue;
        };
        let (stepped, pose_try) = apply_step(model, &q, &pose, &free, options.free_pose, &step);
        q_try.copy_from_slice(&stepped);
        keypoint_residuals(
            model, data, obs, &q_try, &pose_try, options, &mut r_try, None,
        )?;
        let c = r_try.norm_squared();
        if c < cost {
            q.copy_from_slice(&q_try);
            pose = pose_try;
            cost = c;
            lambda = (lambda * 0.3).max(1e-9);
            keypoint_residuals(model, data, obs, &q, &pose, options, &mut r, Some(&mut j))?;
        } else {
            lambda = (lambda * 10.0).min(1e9);
            q_try.copy_from_slice(&q);
        }
    }
    let present = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
    Ok(KeypointFit {
        joints: q,
        camera_from_base: pose,
        rms_px: (cost / present as f64).sqrt(),
    })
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
    for (c, &i) in free.iter().enumerate() {
        out[i] = model.joints()[i].limits.clamp(q[i] + step[c]);
    }
    let pose = if free_pose {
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
    };
    (out, pose)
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
