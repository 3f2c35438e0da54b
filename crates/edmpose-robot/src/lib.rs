//! # edmpose-robot: the robot model at the bottom of edmpose
//!
//! This crate owns everything that is a fact about the robot and nothing about images: it turns
//! a URDF (parsed by `urdf-rs`) into an immutable [`RobotModel`], the serial chain of revolute
//! joints from a base link to a tip link with every other link of the tree attached to it (the
//! movable joints off the chain, such as gripper fingers, become [`HeldJoint`]s whose values
//! each configuration may set, their mimics following); it
//! computes forward kinematics of every link frame into a reusable [`KinematicsData`] (the
//! Pinocchio `Model`/`Data` split: sized once, no allocation per call) and the analytic
//! position Jacobian of any point fixed to any link; it loads the visual meshes (OBJ through
//! `tobj`, every `o` part, visual origins and scales applied) as per-link triangle lists for
//! the renderer; and it reads the robot's keypoint map, the data file that says which link
//! origin each named 2D keypoint is. Nothing in it is specific to one robot: the Panda is only
//! the default data.

mod error;
mod keypoints;
mod kinematics;
mod mesh;
mod model;

pub use error::RobotError;
pub use keypoints::{KeypointMap, KeypointSpec};
pub use kinematics::{
    check_held, forward_kinematics, held_point_jacobian, point_jacobian, KinematicsData,
};
pub use mesh::{load_visual_meshes, LinkMesh};
pub use model::{
    ChainJoint, ChainSpec, HeldJoint, JointLimits, Link, LinkMotion, RobotModel, VisualSpec,
};

/// Wrap an angle to (−π, π].
pub fn wrap_angle(angle_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = angle_rad.rem_euclid(two_pi);
    if a > std::f64::consts::PI {
        a -= two_pi;
    }
    a
}

/// The wrapped difference `a − b` in (−π, π]: the angle error measure used everywhere.
pub fn angle_difference(a_rad: f64, b_rad: f64) -> f64 {
    wrap_angle(a_rad - b_rad)
}
