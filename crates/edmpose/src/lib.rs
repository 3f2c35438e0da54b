//! # edmpose
//!
//! Recover a serial robot arm's joint angles and the camera-to-robot pose from one RGB image.
//! This crate is the library a robot controller links: the [`Estimator`] (estimate once, then
//! track every frame), its evidence and result types, what every stage needs about a robot
//! ([`Robot`]: model, keypoint map, point set) behind one loader with the shipped assets'
//! lookup ([`assets_dir`]), and DREAM frames → observations ([`frame`]). It re-exports the
//! stage crates. It has no command-line, plotting or training dependencies: the `edmpose`
//! binary (crate `edmpose-cli`) is built on it.
//!
//! ```
//! use edmpose::frame::{read_mask, LoadedFrame};
//! use edmpose::{Estimator, EstimatorConfig, Observation};
//!
//! let mut config = EstimatorConfig::new(edmpose::default_robot_urdf()); // weights beside it
//! config.iterations = 3;
//! config.refine.renderer = edmpose::render::BackendKind::Cpu; // no GPU needed
//! let mut estimator = Estimator::new(config)?;
//! // The shipped DREAM frame: keypoints, camera and mask (a detector's output in real use).
//! let path = edmpose::assets_dir().join("examples/000000.json");
//! let frame = LoadedFrame::read(estimator.robot(), &path, None)?;
//! let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics)?;
//! let obs = Observation {
//!     pixels: &frame.pixels,
//!     intrinsics: &frame.intrinsics,
//!     mask: Some(&mask),
//!     camera_from_base: None, // unknown: estimated too
//! };
//! let est = estimator.estimate(&obs)?;
//! let truth = frame.true_joints(estimator.robot())?; // scoring only
//! let elbow = est.joint("panda_joint4").unwrap();
//! assert!((elbow - truth[3]).abs().to_degrees() < 2.0);
//! assert!(est.observed[3] && est.joint_sigma[3].to_degrees() < 2.0);
//! # Ok::<(), edmpose::Error>(())
//! ```

#![warn(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

pub mod background;
pub mod estimator;
pub mod frame;
pub mod record;
pub mod rng;

pub use estimator::{
    Estimate, Estimator, EstimatorConfig, GivenStart, InitMode, Observation, RefinedOn, Source,
    Timing, OBSERVED_MAX_SIGMA_DEG, POLISH_ITERATIONS,
};
pub use record::EstimateRecord;

pub use edmpose_dataset as dataset;
pub use edmpose_geometry as geometry;
pub use edmpose_refine as refine;
pub use edmpose_regress as regress;
pub use edmpose_render as render;
pub use edmpose_robot as robot;

use edmpose_geometry::point_set::PointSetError;
use edmpose_geometry::PointSetModel;
use edmpose_robot::{KeypointMap, LinkMesh, RobotError, RobotModel};

/// Errors of the facade.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The URDF, the keypoint map or the chain they describe.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// The robot's point set (METHOD.md) cannot be built from its keypoints.
    #[error(transparent)]
    PointSet(#[from] PointSetError),
    /// A DREAM frame, camera-settings or camera-pose file.
    #[error(transparent)]
    Dataset(#[from] edmpose_dataset::DatasetError),
    /// PnP or a rigid fit failed on the given points.
    #[error(transparent)]
    Pose(#[from] edmpose_geometry::PoseError),
    /// The regressor's weights file.
    #[error(transparent)]
    Weights(#[from] edmpose_regress::MlpError),
    /// The keypoint initializer.
    #[error(transparent)]
    Init(#[from] edmpose_regress::InitError),
    /// The renderer (no adapter, a device error, a bad size).
    #[error(transparent)]
    Render(#[from] edmpose_render::RenderError),
    /// The refinement.
    #[error(transparent)]
    Refine(#[from] edmpose_refine::RefineError),
    /// An image (RGB or mask) that cannot be read or has the wrong size.
    #[error("{path}: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A mask with no robot pixel, or no background pixel.
    #[error("{path}: mask {problem}")]
    DegenerateMask {
        /// The mask file (empty for an in-memory mask).
        path: PathBuf,
        /// `has no robot pixel` or `has no background pixel`.
        problem: &'static str,
    },
    /// A keypoint pixel that is NaN or infinite.
    #[error("keypoint `{name}` has a non-finite pixel ({u}, {v})")]
    NonFiniteKeypoint {
        /// The keypoint's name in the robot's keypoint map.
        name: String,
        /// Its column.
        u: f64,
        /// Its row.
        v: f64,
    },
    /// An observation's keypoint list does not match the robot's keypoint map.
    #[error("{got} keypoints given, {robot}'s keypoint map has {expected}")]
    KeypointCount {
        /// How many were given.
        got: usize,
        /// How many the map has.
        expected: usize,
        /// The robot's name.
        robot: String,
    },
    /// A frame names a keypoint the robot's keypoint map does not have.
    #[error("{path}: keypoint `{name}` is not in {robot}'s keypoint map (it has {known})")]
    UnknownKeypoint {
        /// The frame file.
        path: PathBuf,
        /// The keypoint it names.
        name: String,
        /// The robot's name.
        robot: String,
        /// The map's keypoint names, comma-separated.
        known: String,
    },
    /// Any other bad input, with a message naming it.
    #[error("{0}")]
    Input(String),
}

/// Whose fault an error is: what a caller (and the CLI's exit code) does about it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorClass {
    /// The input is wrong (a file, a field, a value): fix the input. CLI exit code 2.
    Input,
    /// The machine lacks something (no usable GPU adapter): install it or choose the CPU
    /// rasterizer. CLI exit code 3.
    Environment,
    /// edmpose failed on valid input (a render or solver failure, a bug). CLI exit code 3.
    Internal,
}

impl Error {
    /// Whose fault this error is.
    pub fn class(&self) -> ErrorClass {
        match self {
            Self::Render(e) => render_error_class(e),
            Self::Refine(e) => refine_error_class(e),
            _ => ErrorClass::Input,
        }
    }
}

/// [`Error::class`] of a renderer error.
pub fn render_error_class(e: &edmpose_render::RenderError) -> ErrorClass {
    use edmpose_render::RenderError as R;
    match e {
        R::NoAdapter | R::UnsupportedAdapter { .. } | R::Device { .. } => ErrorClass::Environment,
        R::TooManyLinks { .. } | R::NoGeometry | R::Robot(_) | R::EmptySize { .. } => {
            ErrorClass::Input
        }
        _ => ErrorClass::Internal,
    }
}

/// [`Error::class`] of a refiner error.
pub fn refine_error_class(e: &edmpose_refine::RefineError) -> ErrorClass {
    use edmpose_refine::RefineError as R;
    match e {
        R::Render(r) => render_error_class(r),
        R::OutsideLimits { .. } => ErrorClass::Internal,
        _ => ErrorClass::Input,
    }
}

/// A robot as every stage sees it: the kinematic model, its keypoint map (keypoint → link
/// index), and its distance-geometric point set.
#[derive(Debug, Clone)]
pub struct Robot {
    /// The serial chain, its held joints and links.
    pub model: RobotModel,
    /// Which link each keypoint sits on, in the order images list them.
    pub keypoints: KeypointMap,
    /// Link index of each keypoint, in the map's order.
    pub keypoint_links: Vec<usize>,
    /// The distance-geometric point set the regressor predicts the EDM of.
    pub point_set: PointSetModel,
    /// Its visual meshes, read and simplified at the first call that needs them and shared
    /// by every clone (an estimator builds two refiners; `eval` one estimator per worker).
    meshes: Arc<MeshCache>,
}

/// Share of the visual meshes' triangles the refinement renders ([`Robot::refinement_meshes`]).
pub const REFINEMENT_MESH_RATIO: f32 = 0.15;

/// The visual meshes as the files give them and simplified for the refinement, each made once.
#[derive(Default)]
struct MeshCache {
    full: OnceLock<Arc<Vec<LinkMesh>>>,
    simplified: OnceLock<Arc<Vec<LinkMesh>>>,
}

impl std::fmt::Debug for MeshCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let count = |m: &OnceLock<Arc<Vec<LinkMesh>>>| {
            m.get()
                .map(|m| m.iter().map(LinkMesh::triangle_count).sum::<usize>())
        };
        f.debug_struct("MeshCache")
            .field("full_triangles", &count(&self.full))
            .field("simplified_triangles", &count(&self.simplified))
            .finish()
    }
}

impl Robot {
    /// Load a robot from its URDF; the keypoint map defaults to `<stem>.keypoints.json` beside
    /// it.
    ///
    /// ```
    /// let robot = edmpose::Robot::load(&edmpose::default_robot_urdf(), None)?;
    /// assert_eq!(robot.model.dof(), 7);
    /// assert_eq!(robot.keypoint_names()[0], "panda_link0");
    /// assert!(edmpose::Robot::load(std::path::Path::new("no/such.urdf"), None).is_err());
    /// # Ok::<(), edmpose::Error>(())
    /// ```
    pub fn load(urdf: &Path, keypoints: Option<&Path>) -> Result<Self, Error> {
        if !urdf.is_file() {
            return Err(RobotError::UrdfRead {
                path: urdf.to_path_buf(),
                message: "no such file".into(),
            }
            .into());
        }
        let map_path = keypoints
            .map(Path::to_path_buf)
            .unwrap_or_else(|| KeypointMap::default_path_for(urdf));
        let keypoints = KeypointMap::read_file(&map_path)?;
        let model = RobotModel::from_urdf_file(urdf, &keypoints.chain_spec())?;
        let keypoint_links = keypoints.link_indices(&model)?;
        let point_set = PointSetModel::new(&model, &keypoint_links)?;
        Ok(Self {
            model,
            keypoints,
            keypoint_links,
            point_set,
            meshes: Arc::default(),
        })
    }

    /// The visual meshes as the URDF's files give them (one per link with geometry, link
    /// frame), parsed at the first call and shared by this robot's clones after it: parsing
    /// the Panda's OBJ files takes about 0.1 s, which every refiner, overlay and `eval
    /// --mask-iou` oracle used to pay again. The cache belongs to the model the robot was
    /// loaded with: for another URDF load another `Robot` rather than replacing `model`.
    pub fn visual_meshes(&self) -> Result<Arc<Vec<LinkMesh>>, Error> {
        if let Some(m) = self.meshes.full.get() {
            return Ok(Arc::clone(m));
        }
        let full = Arc::new(edmpose_robot::load_visual_meshes(&self.model)?);
        // Another thread may have set it meanwhile: the same files, the same meshes.
        Ok(Arc::clone(self.meshes.full.get_or_init(|| full)))
    }

    /// [`Self::visual_meshes`] simplified to [`REFINEMENT_MESH_RATIO`] of their triangles
    /// (meshoptimizer, deterministic), made once: what the refiners render.
    pub fn refinement_meshes(&self) -> Result<Arc<Vec<LinkMesh>>, Error> {
        if let Some(m) = self.meshes.simplified.get() {
            return Ok(Arc::clone(m));
        }
        let full = self.visual_meshes()?;
        let simplified = Arc::new(edmpose_render::simplify_meshes(
            &full,
            REFINEMENT_MESH_RATIO,
        ));
        Ok(Arc::clone(
            self.meshes.simplified.get_or_init(|| simplified),
        ))
    }

    /// The regressor weights beside the URDF by the naming convention
    /// `<urdf stem>.<features>.safetensors` (e.g. `panda.chiral.safetensors`).
    pub fn default_weights(&self, features: edmpose_regress::FeatureKind) -> Option<PathBuf> {
        let urdf = self.model.source()?;
        let stem = urdf.file_stem()?.to_str()?;
        Some(urdf.with_file_name(format!("{stem}.{}.safetensors", features.as_str())))
    }

    /// The keypoint initializer with the given weights (default: the chiral model beside the
    /// URDF).
    pub fn initializer(
        &self,
        weights: Option<&Path>,
        config: edmpose_regress::InitializerConfig,
    ) -> Result<edmpose_regress::Initializer, Error> {
        let path = match weights {
            Some(p) => p.to_path_buf(),
            None => self
                .default_weights(edmpose_regress::FeatureKind::Chiral)
                .ok_or_else(|| {
                    Error::Input("no URDF path to find default weights beside".into())
                })?,
        };
        let mlp = edmpose_regress::Mlp::load(&path)?;
        let names = self.keypoint_names();
        Ok(edmpose_regress::Initializer::new(
            self.model.clone(),
            &names,
            self.keypoint_links.clone(),
            self.point_set.clone(),
            mlp,
            config,
        )?)
    }

    /// The render-and-compare refiner for this robot ([`Self::refinement_meshes`]), with the
    /// initializer's aliases and observed joints.
    pub fn refiner(
        &self,
        init: &edmpose_regress::Initializer,
        config: edmpose_refine::RefineConfig,
    ) -> Result<edmpose_refine::Refiner, Error> {
        // The mesh files parsed and simplified once per robot (an estimator builds a second
        // refiner for the polish): the simplified ones for the refinement, the full ones for
        // the decisions at the image's resolution.
        let full = self.visual_meshes()?;
        let meshes = self.refinement_meshes()?;
        let backend = edmpose_render::RenderBackend::open(config.renderer)?;
        Ok(edmpose_refine::Refiner::with_full_meshes(
            backend,
            &self.model,
            &meshes,
            full,
            self.keypoint_links.clone(),
            init.observability(),
            config,
        )?)
    }

    /// Keypoint names in the map's (the regressor's input) order.
    pub fn keypoint_names(&self) -> Vec<String> {
        self.keypoints
            .keypoints
            .iter()
            .map(|k| k.name.clone())
            .collect()
    }

    /// Names of the joints the keypoints determine.
    pub fn observable_joint_names(&self) -> Vec<&str> {
        self.model
            .joints()
            .iter()
            .zip(self.point_set.observable())
            .filter(|(_, &o)| o)
            .map(|(j, _)| j.name.as_str())
            .collect()
    }
}

/// The folder of shipped assets (robots, regressor weights, the example frame), the first of:
/// 1. `$EDMPOSE_ASSETS`, if set;
/// 2. `./assets`, if it holds the default robot;
/// 3. beside the running executable: `<exe dir>/../share/edmpose/assets` (the install layout
///    `PREFIX/bin/edmpose` + `PREFIX/share/edmpose/assets`), then `<exe dir>/assets`, each if it
///    holds the default robot;
/// 4. the `assets/` of the source tree this crate was built from.
pub fn assets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("EDMPOSE_ASSETS") {
        return PathBuf::from(dir);
    }
    let holds_robot = |dir: &Path| dir.join("panda/panda.urdf").is_file();
    let local = PathBuf::from("assets");
    if holds_robot(&local) {
        return local;
    }
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_path_buf))
    {
        for dir in [
            exe_dir.join("../share/edmpose/assets"),
            exe_dir.join("assets"),
        ] {
            if holds_robot(&dir) {
                return dir;
            }
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets")
}

/// The shipped default robot's URDF (the Franka Panda).
pub fn default_robot_urdf() -> PathBuf {
    assets_dir().join("panda/panda.urdf")
}
