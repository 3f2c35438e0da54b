//! # edmpose-refine: render-and-compare refinement
//!
//! This crate owns the second stage: from an initial estimate (joints + `camera_from_base`),
//! a fixed number of Levenberg–Marquardt iterations that align the robot's rendered silhouette
//! with the observed mask (each rendered contour pixel's residual is the observed mask's signed
//! distance at the pixel's outer edge, in a field whose zero level is the mask's boundary; its
//! Jacobian chains the distance-transform gradient, the projection and the kinematic Jacobian
//! of the rendered surface point, for the chain joints, the held joints such as a gripper's
//! opening, and the camera) together with the keypoint reprojection. Each iteration renders its
//! trial steps in one batch and keeps the best, so the objective never increases. Global
//! searches over what keypoints cannot tell run by batched renders, before the first
//! alignment when the start's keypoints already fit (else after it): with an unknown camera the
//! gauge (the Panda's joint 1), singular splits, the initializer's exact aliases and the
//! unobserved joints; then, in a magnified view of the tip, the held joints, the unobserved
//! joints (the Panda's joint 7) and the held joints again; after the last iteration the tip
//! joint's half- and quarter-turn twins are decided at the image's own resolution. The
//! observed mask's boundary offset (drawn too wide or too thin all round) is estimated per
//! frame and taken out of every comparison when significant. Every candidate is inside the
//! URDF limits; every stage's time and renders are reported ([`StageProfile`]). Each refinement ends with its confidence
//! ([`Confidence`]): per-joint σ's from the Laplace and sandwich covariances under the frame's
//! own noise, and the competitors (aliases, gauge turns, singular splits, tip twins) within
//! the noise. It owns its renderer and buffers ([`Refiner`]); with the CPU renderer,
//! [`Refiner::refine_into`] and [`Refiner::refine_local_into`] allocate nothing once warm.

pub mod dt;
mod refiner;
pub mod silhouette;

pub use refiner::{
    pixel_vote_sigmas, recycle_ambiguities_into, uniform_sigma, Ambiguity, Confidence,
    KeypointConfidence, NoiseModel, RefineConfig, RefineError, RefineEvidence, RefineReport,
    Refiner, RenderCount, Solver, Stage, StageCost, StageProfile, AMBIGUOUS_SIGMAS,
    KEYPOINT_NOISE_FLOOR_PX, MAX_NEIGHBOUR_CORRELATION,
};
