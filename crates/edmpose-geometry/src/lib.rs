//! # edmpose-geometry: the distance-geometric core
//!
//! This crate owns the math of METHOD.md §1–4 and the camera geometry around it: the robot's
//! distance-geometric point set built from any serial chain ([`PointSetModel`], with which
//! joints the points observe), squared Euclidean distance matrices and their upper-triangle
//! packing ([`edm`]), classical multidimensional scaling ([`mds`]), the exact IK layer that
//! turns a point set back into joint angles whatever its rotation, reflection and translation
//! ([`ik_layer()`]), the pinhole camera ([`PinholeIntrinsics`]), and pose recovery: PnP from 3D
//! points and their pixels, and the rigid (Kabsch) fit of two point sets ([`pose`]); and the
//! flat lists of configurations the searches above it fill ([`StateList`]); and what a robot's
//! keypoints can tell about each joint ([`Observability`]: observed joints, camera gauges,
//! exact aliases); and the damped normal-equation solve every Levenberg–Marquardt loop runs
//! ([`cholesky`]). All f64, no
//! allocation per call once its workspaces are warm; it depends only on the robot model.

pub mod backward;
pub mod camera;
pub mod cholesky;
pub mod edm;
pub mod ik_layer;
pub mod keypoint_fit;
pub mod mds;
pub mod observability;
pub mod point_set;
pub mod pose;
pub mod states;

pub use camera::PinholeIntrinsics;
pub use ik_layer::{
    apply_alias, apply_alias_into, ik_layer, ik_layer_exact, nearest_within_limits,
    wrap_into_limits,
};
pub use mds::classical_mds;
pub use observability::Observability;
pub use point_set::PointSetModel;
pub use pose::{rigid_fit, solve_pnp, solve_pnp_closed_form, PoseError};
pub use states::StateList;
