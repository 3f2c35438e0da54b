//! The distance-geometric point set of a serial chain (METHOD.md §1).

use edmpose_robot::{forward_kinematics, KinematicsData, RobotError, RobotModel};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// The point set of a chain, built once from a [`RobotModel`].
///
/// Frames: `F_0` is the frame of joint 1 at the zero configuration; `F_i = F_{i−1}·Rz(θ_i)·T_rel,i`.
/// Points, in `F_0` coordinates and in this order: `p0, x, y, q0, p1, q1, …, pm, qm` with
/// `p_i` the origin of `F_i`, `q_i = p_i + ẑ(F_i)`, `x = p0 + x̂`, `y = p0 − ŷ`.
///
/// The chain is truncated after its last joint that moves an observed link origin off that
/// joint's axis (`m`): for the Panda, joint 7 turns the hand about an axis through every
/// keypoint after it, so `m = 6`, 16 points.
#[derive(Debug, Clone)]
pub struct PointSetModel {
    /// `T_rel,i` for i = 1..m (index i−1).
    t_rel: Vec<Isometry3<f64>>,
    base_from_f0: Isometry3<f64>,
    /// Per chain joint: whether the point set determines it.
    observable: Vec<bool>,
}

/// Why a point set cannot be built from a chain.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PointSetError {
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("no observed link origin moves off any joint axis: the point set would be empty")]
    NothingObservable,
    #[error(
        "joint `{joint}` turns about the same axis as the next joint: the point set cannot \
         separate them"
    )]
    DegenerateJoint { joint: String },
}

const AXIS_EPS: f64 = 1e-9;

impl PointSetModel {
    /// Build the point set of `model`'s chain. `observed_links` are the links whose origins
    /// the camera sees (the keypoints); a joint is observable if it moves one of them off its
    /// axis.
    pub fn new(model: &RobotModel, observed_links: &[usize]) -> Result<Self, PointSetError> {
        let n = model.dof();
        let mut data = KinematicsData::new(model);
        forward_kinematics(model, &mut data, &vec![0.0; n])?;
        let end_frame = |i: usize| {
            if i + 1 < n {
                data.base_from_joint[i + 1]
            } else {
                data.base_from_link[model.tip_link()]
            }
        };
        let t_rel_all: Vec<Isometry3<f64>> = (0..n)
            .map(|i| data.base_from_joint[i].inverse() * end_frame(i))
            .collect();
        // Keypoint observability: some observed origin downstream of joint i, off its axis.
        let mut keypoint_observable = vec![false; n];
        for &l in observed_links {
            let link = model.links().get(l).ok_or(RobotError::LinkIndex {
                index: l,
                count: model.links().len(),
            })?;
            let origin = data.link_origin(l);
            for (i, obs) in keypoint_observable
                .iter_mut()
                .enumerate()
                .take(link.moved_by)
            {
                let local = data.base_from_joint[i].inverse() * origin;
                if local.x.hypot(local.y) > AXIS_EPS {
                    *obs = true;
                }
            }
        }
        let m = keypoint_observable
            .iter()
            .rposition(|&o| o)
            .map(|i| i + 1)
            .ok_or(PointSetError::NothingObservable)?;
        for (i, t) in t_rel_all.iter().enumerate().take(m) {
            let p = t.translation.vector;
            let z = t.rotation * Vector3::z();
            if p.xy().norm() < AXIS_EPS && (p + z).xy().norm() < AXIS_EPS {
                return Err(PointSetError::DegenerateJoint {
                    joint: model.joints()[i].name.clone(),
                });
            }
        }
        let observable = (0..n).map(|i| i < m && keypoint_observable[i]).collect();
        Ok(Self {
            t_rel: t_rel_all[..m].to_vec(),
            base_from_f0: data.base_from_joint[0],
            observable,
        })
    }

    /// Number of joints in the point set (`m`).
    pub fn joints_in_set(&self) -> usize {
        self.t_rel.len()
    }

    /// Number of points, `2m + 4`.
    pub fn num_points(&self) -> usize {
        2 * self.t_rel.len() + 4
    }

    /// Number of distinct pairwise distances, `N(N−1)/2`.
    pub fn num_distances(&self) -> usize {
        let n = self.num_points();
        n * (n - 1) / 2
    }

    /// Per chain joint: whether the point set (and so the keypoints) determine its angle.
    pub fn observable(&self) -> &[bool] {
        &self.observable
    }

    /// `T_rel,i` for i = 1..m.
    pub fn t_rel(&self) -> &[Isometry3<f64>] {
        &self.t_rel
    }

    /// Pose of `F_0` in the robot's base frame.
    pub fn base_from_f0(&self) -> &Isometry3<f64> {
        &self.base_from_f0
    }

    /// The frames `F_1..F_m` at configuration `q` (at least `m` values; extra are ignored).
    pub fn frames(&self, q: &[f64], frames: &mut [Isometry3<f64>]) {
        let mut f = Isometry3::identity();
        for (i, t) in self.t_rel.iter().enumerate() {
            f = f * rz(q[i]) * t;
            frames[i] = f;
        }
    }

    /// Where joint `i`'s frame origin `F_i` is in the point list: after the four reference
    /// points of `F_0` (origin, `+x`, `−y`, `+z`), two points per joint.
    pub const fn origin_index(i: usize) -> usize {
        4 + 2 * i
    }

    /// Where the point one unit along joint `i`'s axis (`F_i`'s `+z`) is in the point list.
    pub const fn axis_index(i: usize) -> usize {
        5 + 2 * i
    }

    /// The points at configuration `q` (at least `m` values), in `F_0` coordinates, written
    /// into `points` (length [`Self::num_points`]).
    pub fn points(&self, q: &[f64], points: &mut [Point3<f64>]) {
        assert_eq!(points.len(), self.num_points(), "points buffer size");
        points[0] = Point3::origin();
        points[1] = Point3::new(1.0, 0.0, 0.0);
        points[2] = Point3::new(0.0, -1.0, 0.0);
        points[3] = Point3::new(0.0, 0.0, 1.0);
        let mut f = Isometry3::identity();
        for (i, t) in self.t_rel.iter().enumerate() {
            f = f * rz(q[i]) * t;
            let p = Point3::from(f.translation.vector);
            points[Self::origin_index(i)] = p;
            points[Self::axis_index(i)] = p + f.rotation * Vector3::z();
        }
    }

    /// Allocating convenience form of [`Self::points`].
    pub fn points_vec(&self, q: &[f64]) -> Vec<Point3<f64>> {
        let mut p = vec![Point3::origin(); self.num_points()];
        self.points(q, &mut p);
        p
    }
}

/// Rotation about z by `angle_rad`, as an isometry.
pub fn rz(angle_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle_rad),
    )
}
