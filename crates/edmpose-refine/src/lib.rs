//! # edmpose-refine: render-and-compare refinement
//!
//! This crate owns the second stage: from an initial estimate (joints + `camera_from_base`),
//! a fixed number of Levenberg–Marquardt iterations that align the robot's rendered silhouette
//! with the observed mask (each rendered contour pixel's residual is the observed mask's signed
//! distance there; its Jacobian chains the distance-transform gradient, the projection and the
//! kinematic Jacobian of the rendered surface point) together with the keypoint reprojection.
//! Each iteration renders its trial steps in one batch and keeps the best, so the objective
//! never increases. After the first alignment, the initializer's exact aliases, the unobserved
//! joint (in a magnified view of the tip) and, with an unknown camera, the joint-1 gauge are
//! searched by batched renders. It owns its renderer and buffers ([`Refiner`]); with the CPU
//! renderer, [`Refiner::refine_into`] and [`Refiner::refine_local_into`] allocate nothing once
//! warm.

pub mod dt;
mod refiner;

pub use refiner::{Observation, RefineConfig, RefineError, RefineReport, Refiner, Solver};
