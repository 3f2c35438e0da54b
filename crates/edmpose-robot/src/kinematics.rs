//! Forward kinematics and point Jacobians, written into caller-owned buffers.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::{LinkMotion, RobotError, RobotModel};

/// Check a held-joint vector's length and values.
///
/// # Errors
/// [`RobotError::HeldCount`] or [`RobotError::BadHeldValue`].
pub fn check_held(model: &RobotModel, held: &[f64]) -> Result<(), RobotError> {
    if held.len() != model.held_joints().len() {
        return Err(RobotError::HeldCount {
            expected: model.held_joints().len(),
            got: held.len(),
        });
    }
    if let Some((v, h)) = held
        .iter()
        .zip(model.held_joints())
        .find(|(v, _)| !v.is_finite())
    {
        return Err(RobotError::BadHeldValue {
            joint: h.name.clone(),
            value: *v,
        });
    }
    Ok(())
}

/// Per-configuration kinematic state sized once from a [`RobotModel`] (one per thread).
///
/// After [`forward_kinematics`]: `base_from_link[l]` is the pose of link `l` in the base frame
/// and `base_from_joint[i]` the frame of chain joint `i` (before its rotation; its z axis is
/// the joint axis, its origin a point on the axis).
#[derive(Debug, Clone)]
pub struct KinematicsData {
    pub base_from_link: Vec<Isometry3<f64>>,
    pub base_from_joint: Vec<Isometry3<f64>>,
    /// The configuration the data was last computed at.
    pub q: Vec<f64>,
    /// The values of the model's held joints ([`RobotModel::held_joints`]) that
    /// [`forward_kinematics`] uses; their defaults until changed.
    pub held: Vec<f64>,
    /// Per chain joint: the angle its rotation was last computed at (NaN: never) and that
    /// rotation, `Rz(q)·joint_from_link`. A joint a fit holds still (the Panda's seventh, an
    /// unknown camera's gauge) keeps its angle over thousands of calls: its sine and cosine
    /// are then read, not computed again (the same bits).
    motion_q: Vec<f64>,
    motion: Vec<UnitQuaternion<f64>>,
}

impl KinematicsData {
    pub fn new(model: &RobotModel) -> Self {
        Self {
            base_from_link: vec![Isometry3::identity(); model.links().len()],
            base_from_joint: vec![Isometry3::identity(); model.dof()],
            q: vec![0.0; model.dof()],
            held: model.held_defaults(),
            motion_q: vec![f64::NAN; model.dof()],
            motion: vec![UnitQuaternion::identity(); model.dof()],
        }
    }

    /// Set the held joints' values (empty: their defaults).
    ///
    /// # Errors
    /// [`RobotError::HeldCount`] or [`RobotError::BadHeldValue`]; `self` is unchanged then.
    pub fn set_held(&mut self, model: &RobotModel, held: &[f64]) -> Result<(), RobotError> {
        if held.is_empty() {
            for (v, h) in self.held.iter_mut().zip(model.held_joints()) {
                *v = h.default;
            }
            return Ok(());
        }
        check_held(model, held)?;
        self.held.copy_from_slice(held);
        Ok(())
    }

    /// Origin of link `l` in the base frame, metres.
    pub fn link_origin(&self, l: usize) -> Point3<f64> {
        Point3::from(self.base_from_link[l].translation.vector)
    }
}

/// Compute every link frame at configuration `q` (radians, chain order), the held joints at
/// `data.held`.
///
/// # Errors
/// [`RobotError::JointCount`] or [`RobotError::NonFiniteJoint`] for a bad `q`.
///
/// # Performance
/// No allocation: writes into `data`.
pub fn forward_kinematics(
    model: &RobotModel,
    data: &mut KinematicsData,
    q: &[f64],
) -> Result<(), RobotError> {
    model.check_joints(q)?;
    data.q.copy_from_slice(q);
    for (l, link) in model.links().iter().enumerate() {
        let Some(p) = link.parent else {
            data.base_from_link[l] = Isometry3::identity();
            continue;
        };
        let base_from_joint = data.base_from_link[p] * link.parent_from_joint;
        let motion = match link.motion {
            LinkMotion::Chain { index } => {
                data.base_from_joint[index] = base_from_joint;
                if data.motion_q[index].to_bits() != q[index].to_bits() {
                    data.motion[index] =
                        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q[index])
                            * link.joint_from_link;
                    data.motion_q[index] = q[index];
                }
                data.motion[index]
            }
            LinkMotion::Held {
                index,
                axis,
                prismatic,
                multiplier,
                offset,
            } => {
                let v = multiplier * data.held[index] + offset;
                data.base_from_link[l] = if prismatic {
                    base_from_joint * Translation3::from(axis * v)
                } else {
                    base_from_joint
                        * UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_unchecked(axis), v)
                };
                continue;
            }
            LinkMotion::Fixed | LinkMotion::Root => link.joint_from_link,
        };
        // `base_from_joint · (rotation by motion)`: nalgebra turns the right factor's zero
        // translation by the left's rotation (exactly +0 in every coordinate) and adds it;
        // adding the +0 alone gives the same bits without the turn.
        data.base_from_link[l] = Isometry3::from_parts(
            Translation3::from(base_from_joint.translation.vector + Vector3::zeros()),
            base_from_joint.rotation * motion,
        );
    }
    Ok(())
}

/// Position Jacobian of a point fixed to `link`, in the base frame: column `i` is
/// `∂ point_in_base / ∂ q_i` (zero for joints that do not move the link).
///
/// `data` must hold the result of [`forward_kinematics`]; `jacobian` must have `model.dof()`
/// columns.
///
/// # Errors
/// [`RobotError::LinkIndex`] for a bad link, [`RobotError::JointCount`] for a wrongly sized
/// output.
pub fn point_jacobian(
    model: &RobotModel,
    data: &KinematicsData,
    link: usize,
    point_in_link: &Point3<f64>,
    jacobian: &mut [Vector3<f64>],
) -> Result<(), RobotError> {
    let l = link_of(model, link)?;
    if jacobian.len() != model.dof() {
        return Err(RobotError::JointCount {
            expected: model.dof(),
            got: jacobian.len(),
        });
    }
    let point_in_base = data.base_from_link[link] * point_in_link;
    for (i, column) in jacobian.iter_mut().enumerate() {
        *column = if i < l.moved_by {
            let frame = &data.base_from_joint[i];
            let axis = frame.rotation * Vector3::z();
            let origin = Point3::from(frame.translation.vector);
            axis.cross(&(point_in_base - origin))
        } else {
            Vector3::zeros()
        };
    }
    Ok(())
}

/// Position Jacobian of a point fixed to `link` with respect to the held joints, in the base
/// frame: column `k` is `∂ point_in_base / ∂ held_k` (zero for held joints that do not move
/// the link; a mimic contributes its multiplier).
///
/// `data` must hold the result of [`forward_kinematics`]; `jacobian` must have
/// `model.held_joints().len()` columns.
///
/// # Errors
/// [`RobotError::LinkIndex`] for a bad link, [`RobotError::HeldCount`] for a wrongly sized
/// output.
pub fn held_point_jacobian(
    model: &RobotModel,
    data: &KinematicsData,
    link: usize,
    point_in_link: &Point3<f64>,
    jacobian: &mut [Vector3<f64>],
) -> Result<(), RobotError> {
    link_of(model, link)?;
    if jacobian.len() != model.held_joints().len() {
        return Err(RobotError::HeldCount {
            expected: model.held_joints().len(),
            got: jacobian.len(),
        });
    }
    jacobian.fill(Vector3::zeros());
    let point_in_base = data.base_from_link[link] * point_in_link;
    let mut cur = link;
    while let Some(parent) = model.links()[cur].parent {
        let l = &model.links()[cur];
        if let LinkMotion::Held {
            index,
            axis,
            prismatic,
            multiplier,
            ..
        } = l.motion
        {
            let frame = data.base_from_link[parent] * l.parent_from_joint;
            let axis = frame.rotation * axis;
            jacobian[index] += multiplier
                * if prismatic {
                    axis
                } else {
                    axis.cross(&(point_in_base - Point3::from(frame.translation.vector)))
                };
        }
        cur = parent;
    }
    Ok(())
}

/// Link `link` of `model`, or [`RobotError::LinkIndex`].
fn link_of(model: &RobotModel, link: usize) -> Result<&crate::Link, RobotError> {
    model.links().get(link).ok_or(RobotError::LinkIndex {
        index: link,
        count: model.links().len(),
    })
}
