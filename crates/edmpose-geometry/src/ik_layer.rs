//! The IK layer (METHOD.md §4): point set → joint angles, invariant to rotation, reflection and
//! translation of the points.

use edmpose_robot::JointLimits;
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::point_set::rz;
use crate::PointSetModel;

/// Recover the point set's `m` joint angles from points in any rigid placement (rotation,
/// reflection, translation), e.g. the output of classical MDS, noisy or not.
///
/// The base frame `[x̂, −ŷ, ẑ]` read from the points is projected to the nearest orthogonal
/// matrix (polar decomposition) and each angle is the least-squares rotation about its axis
/// that carries both child points (`p_i` and the re-normalised `q_i`) onto the measured ones.
/// On exact points this equals [`ik_layer_exact`].
///
/// # Returns
/// `m` angles in (−π, π] (wrap them into the joint limits with [`wrap_into_limits`]).
pub fn ik_layer(model: &PointSetModel, points: &[Point3<f64>]) -> Vec<f64> {
    let mut angles = vec![0.0; model.joints_in_set()];
    ik_layer_into(model, points, true, &mut angles);
    angles
}

/// The IK layer exactly as METHOD.md §4 states it for exact points: the base frame is used as
/// read (no orthonormalisation).
pub fn ik_layer_exact(model: &PointSetModel, points: &[Point3<f64>]) -> Vec<f64> {
    let mut angles = vec![0.0; model.joints_in_set()];
    ik_layer_into(model, points, false, &mut angles);
    angles
}

/// The base frame the IK layer reads from the points: columns `x̂, −ŷ, ẑ` (unit vectors
/// from `p0` to `x`, `y`, `q0`), optionally projected to the nearest orthogonal matrix.
pub fn base_frame(points: &[Point3<f64>], orthonormalize: bool) -> Matrix3<f64> {
    let p0 = points[0];
    let x = (points[1] - p0).normalize();
    let y = -(points[2] - p0).normalize();
    let z = (points[3] - p0).normalize();
    let r = Matrix3::from_columns(&[x, y, z]);
    if orthonormalize {
        nearest_orthogonal(&r)
    } else {
        r
    }
}

/// The orthogonal matrix (rotation or reflection) nearest to `m` in the Frobenius norm.
pub fn nearest_orthogonal(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return *m;
    };
    u * v_t
}

/// [`ik_layer`] into a caller's buffer (length `m`); `orthonormalize` selects the noisy-points
/// variant.
pub fn ik_layer_into(
    model: &PointSetModel,
    points: &[Point3<f64>],
    orthonormalize: bool,
    angles: &mut [f64],
) {
    assert_eq!(points.len(), model.num_points(), "point count");
    assert_eq!(angles.len(), model.joints_in_set(), "angle count");
    let r_b = base_frame(points, orthonormalize);
    let p0 = points[0];
    // Points in F0: R_B⁻¹(x − p0); R_B is orthogonal (or nearly), so R_B⁻¹ = R_Bᵀ.
    let r_bt = r_b.transpose();
    let to_f0 = |p: &Point3<f64>| Point3::from(r_bt * (p - p0));
    let mut frame = Isometry3::identity();
    for (i, t) in model.t_rel().iter().enumerate() {
        let p_meas = to_f0(&points[PointSetModel::origin_index(i)]);
        let q_dir = to_f0(&points[PointSetModel::axis_index(i)]) - p_meas;
        let q_meas = p_meas + q_dir.try_normalize(1e-12).unwrap_or_else(Vector3::z);
        // Into the frame of joint i (after F_{i−1}, before its rotation).
        let a_p = frame.inverse_transform_point(&p_meas);
        let a_q = frame.inverse_transform_point(&q_meas);
        let m_p = Point3::from(t.translation.vector);
        let m_q = m_p + t.rotation * Vector3::z();
        let mut s = 0.0;
        let mut c = 0.0;
        for (m, b) in [(m_p, a_p), (m_q, a_q)] {
            s += m.x * b.y - m.y * b.x;
            c += m.x * b.x + m.y * b.y;
        }
        let theta = s.atan2(c);
        angles[i] = theta;
        frame = frame * rz(theta) * t;
    }
}

/// Bring an angle towards a joint's limits: add the multiple of 2π that lands inside them,
/// or where none does (an angle in the gap of a joint with less than a full turn, e.g. the
/// Panda's joint 1 at ±180° against ±166°), the representative nearest to the range, which is
/// then *outside* it. That is what comparing angles needs (and what a gauge joint, free with
/// the camera, may pass through); a configuration to render or return needs
/// [`nearest_within_limits`].
pub fn wrap_into_limits(angle_rad: f64, limits: &JointLimits) -> f64 {
    if !limits.is_bounded() {
        return angle_rad;
    }
    let tau = std::f64::consts::TAU;
    let base = edmpose_robot::wrap_angle(angle_rad);
    let mut best = base;
    let mut best_gap = f64::INFINITY;
    for k in -2..=2 {
        let a = base + k as f64 * tau;
        let gap = if a < limits.lower_rad {
            limits.lower_rad - a
        } else if a > limits.upper_rad {
            a - limits.upper_rad
        } else {
            0.0
        };
        if gap < best_gap - 1e-15 {
            best_gap = gap;
            best = a;
        }
    }
    best
}

/// [`wrap_into_limits`], then clamped onto the nearer limit: always a value the joint can
/// take.
pub fn nearest_within_limits(angle_rad: f64, limits: &JointLimits) -> f64 {
    limits.clamp(wrap_into_limits(angle_rad, limits))
}

/// `(q_a + π, −q_{a+1}, q_{a+2} + π)`, wrapped into the limits: the keypoint alias of the joint
/// triple starting at `a` (the Panda's shoulder flip moves no link origin).
pub fn apply_alias(joints: &[edmpose_robot::ChainJoint], q: &[f64], a: usize) -> Vec<f64> {
    let mut s = q.to_vec();
    // An index that does not fit gives `q` back unchanged (no alias).
    let _ = apply_alias_into(joints, q, a, &mut s);
    s
}

/// [`apply_alias`] into `out` (`q.len()` long; may hold anything). A triple that does not fit
/// the chain (`a + 2 >= q.len()`, or `joints`, `out` of another length) leaves `out` a copy
/// of what fits of `q` and returns `false`.
#[must_use = "false: the alias index does not fit the chain and nothing was aliased"]
pub fn apply_alias_into(
    joints: &[edmpose_robot::ChainJoint],
    q: &[f64],
    a: usize,
    out: &mut [f64],
) -> bool {
    let n = q.len().min(out.len());
    out[..n].copy_from_slice(&q[..n]);
    if a + 2 >= q.len() || joints.len() != q.len() || out.len() != q.len() {
        return false;
    }
    out[a] = wrap_into_limits(q[a] + std::f64::consts::PI, &joints[a].limits);
    out[a + 1] = wrap_into_limits(-q[a + 1], &joints[a + 1].limits);
    out[a + 2] = wrap_into_limits(q[a + 2] + std::f64::consts::PI, &joints[a + 2].limits);
    true
}
