//! # edmpose-geometry: the distance-geometric core
//!
//! This crate owns the math of METHOD.md §1–4 and the camera geometry around it: the robot's
//! distance-geometric point set built from any serial chain ([`PointSetModel`], with which
//! joints the points observe), squared Euclidean distance matrices and their upper-triangle
//! packing ([`edm`]), classical multidimensional scaling ([`mds`]), the exact IK layer that
//! turns a point set back into joint angles whatever its rotation, reflection and translation
//! ([`ik_layer`]), the pinhole camera ([`PinholeIntrinsics`]), and pose recovery: PnP from 3D
//! points and their pixels, and the rigid (Kabsch) fit of two point sets ([`pose`]). All f64;
//! it depends only on the robot model.

pub mod backward;
pub mod camera;
pub mod edm;
pub mod ik_layer;
pub mod keypoint_fit;
pub mod mds;
pub mod point_set;
pub mod pose;

pub use camera::PinholeIntrinsics;
pub use ik_layer::{apply_alias, ik_layer, ik_layer_exact, wrap_into_limits};
pub use mds::classical_mds;
pub use point_set::PointSetModel;
pub use pose::{rigid_fit, solve_pnp, PoseError};
