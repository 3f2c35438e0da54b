//! # edmpose-regress: the EDM regressor of the keypoint initializer
//!
//! This crate owns the paper's learned stage (METHOD.md §5): turning 2D keypoints and
//! intrinsics into camera-independent features ([`features`]: the paper's 2D EDM, or a
//! chirality-aware variant with signed triangle areas), the shallow MLP that maps them to the
//! robot's full 3D EDM ([`Mlp`], f32, weights apart from the activations in [`MlpScratch`],
//! batch norm folded at load time), its safetensors file format with metadata that ties a
//! model to its robot, and — behind the `train` cargo feature — synthetic training data from
//! the URDF alone and the training loop (candle), with the angle loss back-propagated through
//! the analytic cMDS and IK-layer backward passes of `edmpose-geometry`.

pub mod features;
pub mod initializer;
mod mlp;
#[cfg(feature = "train")]
pub mod synth;
#[cfg(feature = "train")]
pub mod train;

pub use features::{FeatureError, FeatureKind};
pub use initializer::{
    camera_above_base, Alternative, InitError, InitialEstimate, Initializer, InitializerConfig,
    KeypointInput,
};
pub use mlp::{Mlp, MlpError, MlpScratch, ModelInfo, HIDDEN};
