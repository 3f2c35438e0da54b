use std::path::PathBuf;

/// Everything that can go wrong when building or using a [`crate::RobotModel`].
///
/// Every variant names the element (file, link, joint) it is about.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotError {
    #[error("cannot read URDF {path}: {message}")]
    UrdfRead { path: PathBuf, message: String },
    #[error("URDF: link `{name}` is not defined")]
    UnknownLink { name: String },
    #[error("URDF: link `{name}` has more than one parent joint")]
    MultipleParents { name: String },
    #[error("URDF: the link tree has no root (a joint cycle?)")]
    NoRoot,
    #[error("URDF: the link tree has several roots ({roots}); name the base link")]
    SeveralRoots { roots: String },
    #[error("URDF: tip link `{tip}` is not below base link `{base}`")]
    TipNotBelowBase { base: String, tip: String },
    #[error(
        "URDF: the chain branches at link `{link}` (movable joints {joints}); name a tip link \
         to pick a serial chain"
    )]
    BranchingChain { link: String, joints: String },
    #[error(
        "URDF: joint `{joint}` of type {kind} lies on the chain from `{base}` to `{tip}`; only \
         revolute, continuous and fixed joints can be on the chain"
    )]
    UnsupportedChainJoint {
        joint: String,
        kind: String,
        base: String,
        tip: String,
    },
    #[error("URDF: joint `{joint}` has type {kind}, which the model cannot represent")]
    UnsupportedJoint { joint: String, kind: String },
    #[error("URDF: joint `{joint}` has a zero or non-finite axis")]
    BadAxis { joint: String },
    #[error(
        "URDF: joint `{joint}` has limits lower {lower}, upper {upper} (they must be finite \
         numbers with lower <= upper)"
    )]
    BadLimits {
        joint: String,
        lower: f64,
        upper: f64,
    },
    #[error("URDF: joint `{joint}` mimics `{target}`, which {why}")]
    BadMimic {
        joint: String,
        target: String,
        why: String,
    },
    #[error("held joint value given for `{joint}`, which is not an off-chain movable joint")]
    UnknownHeldJoint { joint: String },
    #[error("held joint `{joint}`: value {value} is not a finite number")]
    BadHeldValue { joint: String, value: f64 },
    #[error("expected {expected} held joint values, got {got}")]
    HeldCount { expected: usize, got: usize },
    #[error("the chain from `{base}` to `{tip}` has no revolute joint")]
    NoJoints { base: String, tip: String },
    #[error("expected {expected} joint values, got {got}")]
    JointCount { expected: usize, got: usize },
    #[error("joint value for `{joint}` is not finite ({value})")]
    NonFiniteJoint { joint: String, value: f64 },
    #[error("unknown joint `{name}` (the chain has {known})")]
    UnknownJoint { name: String, known: String },
    #[error("link index {index} out of range (model has {count} links)")]
    LinkIndex { index: usize, count: usize },
    #[error("mesh {path} of link `{link}` does not load: {message}")]
    Mesh {
        link: String,
        path: PathBuf,
        message: String,
    },
    #[error("link `{link}`: visual geometry {kind} is not supported (only meshes)")]
    UnsupportedGeometry { link: String, kind: String },
    #[error("keypoint map {path}: {message}")]
    KeypointMap { path: PathBuf, message: String },
}
