//! The command line's arguments (clap): the commands, the robot and estimator options shared by
//! `estimate`, `eval` and `track`, and their parsers.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use edmpose::frame::{isometry_from_matrix, LoadedFrame};
use edmpose::{default_robot_urdf, Robot};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "edmpose",
    version,
    about = "Robot joint angles and camera pose from one RGB image"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(clap::Args)]
pub struct RobotArgs {
    /// Robot URDF (default: the shipped Franka Panda).
    #[arg(long)]
    pub robot: Option<PathBuf>,
    /// Keypoint map (default: `<urdf stem>.keypoints.json` beside the URDF).
    #[arg(long)]
    pub keypoints: Option<PathBuf>,
}

impl RobotArgs {
    pub fn load(&self) -> Result<Robot> {
        let urdf = self.robot.clone().unwrap_or_else(default_robot_urdf);
        Robot::load(&urdf, self.keypoints.as_deref())
            .with_context(|| format!("loading robot {}", urdf.display()))
    }
}

#[derive(Subcommand)]
pub enum Command {
    /// Summarise the robot's chain: joints, limits, links and meshes, point set, observability.
    Inspect {
        #[command(flatten)]
        robot: RobotArgs,
    },
    /// Forward kinematics: every link origin in the base frame, metres.
    Fk {
        #[command(flatten)]
        robot: RobotArgs,
        /// Joint angles in radians, chain order, comma-separated.
        #[arg(
            long,
            value_delimiter = ',',
            allow_hyphen_values = true,
            required = true
        )]
        joints: Vec<f64>,
        /// Print exactly `{"links": {"<link>": [x, y, z], ...}}`.
        #[arg(long)]
        json: bool,
    },
    /// Estimate joints and camera pose of one DREAM frame.
    Estimate {
        #[command(flatten)]
        robot: RobotArgs,
        #[command(flatten)]
        init: InitArgs,
        /// The frame's JSON (`DIR/NNNNNN.json`).
        #[arg(long)]
        frame: PathBuf,
        /// Camera settings (default: `_camera_settings.json` beside the frame).
        #[arg(long)]
        camera: Option<PathBuf>,
        /// Print exactly one JSON object on stdout.
        #[arg(long)]
        json: bool,
        /// Draw the estimate (silhouette outline, keypoints) over the frame's RGB image.
        #[arg(long)]
        overlay: Option<PathBuf>,
    },
    /// Evaluate on every frame of DREAM-format folders.
    Eval {
        #[command(flatten)]
        robot: RobotArgs,
        #[command(flatten)]
        init: InitArgs,
        /// A DREAM-format folder (repeatable).
        #[arg(long, required = true)]
        dataset: Vec<PathBuf>,
        /// Write the results as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Plot mean error vs iterations (one line per dataset and start) to this PNG.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Plot each joint estimate's error against its reported σ (log–log, the last
        /// iteration count, every dataset; one colour per joint) to this PNG.
        #[arg(long)]
        plot_calibration: Option<PathBuf>,
        /// Evaluate only the first N frames of each dataset (in name order).
        #[arg(long)]
        max_frames: Option<usize>,
        /// Frames estimated in parallel, one estimator per worker (default: one per core).
        /// Each frame's ms is still its own estimate's wall time, which sharing the cores can
        /// raise; results do not depend on it.
        #[arg(long)]
        jobs: Option<usize>,
        /// Also score each estimate's silhouette and the ground truth's against the observed
        /// mask at the mask's own resolution (full meshes): per frame `mask_iou`, and per
        /// result the failures (a joint before the last more than 10° off, or the last more
        /// than 30°) split by what the mask prefers where the two silhouettes differ: the
        /// truth (the search lost it), the estimate (the evidence prefers the wrong answer) or
        /// neither beyond the pixels' noise. A diagnostic: the truth only scores.
        #[arg(long)]
        mask_iou: bool,
    },
    /// Track through a folder's frames in order: the first estimated, each next one refined
    /// from the previous estimate (re-initialized when the fit is lost).
    Track {
        #[command(flatten)]
        robot: RobotArgs,
        #[command(flatten)]
        init: InitArgs,
        /// A DREAM-format folder of consecutive frames.
        #[arg(long)]
        dataset: PathBuf,
        /// Local iterations per tracked frame.
        #[arg(long, default_value_t = 1)]
        track_iterations: usize,
        /// Write per-frame results and the summary as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Write a synthetic DREAM-format sequence (smooth joint motion, fixed camera; masks
    /// rendered, keypoints projected) starting from a frame's joints and camera.
    SynthSequence {
        #[command(flatten)]
        robot: RobotArgs,
        /// The frame whose ground-truth joints, camera pose and camera settings to start from.
        #[arg(long)]
        like: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Swing of each joint about its start, degrees.
        #[arg(long, default_value_t = 15.0)]
        amplitude_deg: f64,
        /// Period of the swing, frames.
        #[arg(long, default_value_t = 60.0)]
        period: f64,
        /// Corrupt the evidence like the noisy dev sets: keypoints with 2.5 px Gaussian
        /// noise, mask boundaries eroded or dilated by up to 2 px with 30 % of their pixels
        /// dropped, a box occluder in 20 % of the frames.
        #[arg(long)]
        noisy: bool,
        /// Seed of the noise (`--noisy`).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Render a silhouette mask: of a frame's ground truth (`--frame F --truth`), or of given
    /// joints, camera and pose (`--joints … --camera FILE --pose FILE`).
    Render {
        #[command(flatten)]
        robot: RobotArgs,
        /// A DREAM frame whose ground truth to render (with `--truth`).
        #[arg(long)]
        frame: Option<PathBuf>,
        /// Render the frame's ground truth (its joints and camera_from_base, or the rigid fit
        /// of its 3D keypoints).
        #[arg(long)]
        truth: bool,
        /// Joint angles, radians, chain order (without `--frame`).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        joints: Option<Vec<f64>>,
        /// A held joint's value with `--joints`, `NAME=VALUE` (default: its range midpoint).
        /// Repeatable.
        #[arg(long = "held-joint", value_name = "NAME=VALUE", value_parser = parse_held_joint)]
        held_joint: Vec<(String, f64)>,
        /// Camera settings (`_camera_settings.json` format); default beside the frame.
        #[arg(long)]
        camera: Option<PathBuf>,
        /// Camera pose file: a JSON 4×4 `camera_from_base` (without `--frame`).
        #[arg(long)]
        pose: Option<PathBuf>,
        /// Output mask PNG (0 background / 255 robot), the image's size.
        #[arg(long)]
        out: PathBuf,
        /// Also draw the silhouette outline and keypoints over the frame's RGB image.
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// `auto` (wgpu on a hardware GPU, else edmpose's rasterizer), `gpu` (wgpu) or `cpu`
        /// (edmpose's rasterizer).
        #[arg(long, value_enum, default_value_t = RendererArg::Auto)]
        renderer: RendererArg,
    },
    /// Train the EDM regressor on synthetic data generated from the URDF.
    Train {
        #[command(flatten)]
        robot: RobotArgs,
        /// Output weights (safetensors); a JSON record of the run is written beside it.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 200_000)]
        samples: usize,
        #[arg(long, default_value_t = 100)]
        epochs: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// `chiral` (2D EDM + signed triangle areas) or `paper` (2D EDM only).
        #[arg(long, value_enum, default_value_t = FeaturesArg::Chiral)]
        features: FeaturesArg,
    },
}

#[derive(clap::Args)]
pub struct InitArgs {
    /// Regressor weights (default: `<urdf stem>.chiral.safetensors` beside the URDF).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// A calibrated camera: a JSON 4×4 `camera_from_base` file, or `truth` for the frame's
    /// ground truth (evaluation).
    #[arg(long, value_name = "FILE|truth", value_parser = parse_camera_pose)]
    pub camera_pose: Option<CameraPoseArg>,
    /// `off`: the paper's regressor alone; `on`: plus the multi-hypothesis keypoint fit.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub keypoint_fit: Switch,
    /// Render-and-compare iterations (0: the initializer only; estimate's default 3); eval
    /// takes a list (default `0,3`).
    #[arg(long, value_delimiter = ',')]
    pub iterations: Option<Vec<usize>>,
    /// Where the refinement starts: `regressor` (the keypoint initializer), `mid-range`
    /// (joints at the middle of their limits), `random` (seeded by `--seed` and the
    /// keypoints) or `truth` (a diagnostic: the frame's ground-truth joints, finger opening
    /// and, with an unknown camera, camera pose, which is still estimated); eval takes a list
    /// (`regressor,truth`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "regressor")]
    pub init: Vec<InitArg>,
    /// Seed of `--init random`.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `gn`: Gauss–Newton with analytic Jacobians; `fd`: finite differences (the baseline).
    #[arg(long, value_enum, default_value_t = SolverArg::Gn)]
    pub solver: SolverArg,
    /// Where the refinement rasterizes: `auto` (wgpu on a hardware GPU; the CPU rasterizer
    /// where the only adapter is a software one, which is slower, or there is none), `gpu`
    /// (wgpu: a GPU, or Mesa's software Vulkan) or `cpu` (edmpose's own rasterizer: no driver,
    /// no allocation per render).
    #[arg(long, value_enum, default_value_t = RendererArg::Auto)]
    pub renderer: RendererArg,
    /// Observed robot mask (PNG, nonzero = robot; default `NNNNNN.mask.png` beside the frame
    /// when it exists; without one the refinement fits the keypoints alone).
    #[arg(long, conflicts_with = "background")]
    pub mask: Option<PathBuf>,
    /// A picture of the scene without the robot (same camera and size): the mask is the
    /// colour difference of the frame's RGB image from it, cleaned up morphologically.
    #[arg(long)]
    pub background: Option<PathBuf>,
    /// Colour difference (0–255, largest channel) above which `--background` calls a pixel
    /// robot.
    #[arg(long, default_value_t = 30)]
    pub background_threshold: u8,
    /// A held (off-chain) joint whose value you know, `NAME=VALUE` (metres for prismatic,
    /// radians for revolute), e.g. `panda_finger_joint1=0.03`: fixed at it instead of
    /// estimated. Repeatable.
    #[arg(long = "held-joint", value_name = "NAME=VALUE", value_parser = parse_held_joint)]
    pub held_joint: Vec<(String, f64)>,
    /// The refinement's render resolution, `WIDTHxHEIGHT` (the mask is resampled to it; at
    /// least 16x16).
    #[arg(long, value_name = "WxH", default_value = "320x240", value_parser = parse_size)]
    pub refine_size: (u32, u32),
    /// Local iterations of the finished estimate at the image's own resolution (the searches
    /// ran at `--refine-size`; 0: none). Not in `track`.
    #[arg(long, value_name = "N", default_value_t = edmpose::POLISH_ITERATIONS)]
    pub polish: usize,
    /// `on`: with the polish, the estimate's listed ambiguities (the hand's twin, the
    /// shoulder's other elbow or split, the gauge's turn) and the estimates its challenges
    /// replaced polished too, and the best taken where the objective at the image's
    /// resolution prefers it by more than the frame's noise; then the walks by half sweep steps (`--walk-steps`: with an unknown
    /// camera the gauge's, then each singular split's), and the hand's turns by eighths of a
    /// turn (when the keypoints do not observe it), each
    /// weighed the same way; `off`: the estimate alone is polished.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub polish_rivals: Switch,
    /// How many half steps of the sweeps (11.25°) each walk may take, each kept only where it
    /// wins by the frame's noise: with `--polish-rivals on` the polish's walks of the gauge
    /// joint (an unknown camera: the camera turned back) and of each singular pair's split;
    /// with a calibrated camera also the estimate's walk of the split after its challenges
    /// (0: no walks).
    #[arg(long, value_name = "N", default_value_t = edmpose::refine::RefineConfig::default().walk_steps)]
    pub walk_steps: usize,
    /// `on`: after the last iteration, decide the tip joint's twins (the Panda hand's half and
    /// quarter turns) at the image's own resolution when the keypoints do not observe it;
    /// `off` skips that (faster, less accurate on joint 7).
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub native_twins: Switch,
    /// `on`: after the last iteration, challenge the wrist's first joint (the Panda's joint 5,
    /// the UR5's wrist 1) by its turns in sixteenths of a turn, the best stepped and kept
    /// where the objective prefers it by more than the frame's noise; `off` skips that
    /// (faster, less accurate on noisy wrist keypoints).
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub wrist_turns: Switch,
    /// `on`: after the last iteration, challenge the estimate by the initializer's other
    /// starts (other basins its keypoint fit could not rule out, each at its best gauge
    /// turn), the best stepped and kept where the objective prefers it by more than the
    /// frame's noise; `off` refines the chosen start alone.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub starts_challenge: Switch,
    /// `on`: estimate per frame how far the observed mask's boundary is off all round (drawn
    /// too wide or too thin, as a segmentation network does) and take that out of the
    /// silhouette term when it is significant; `off` reads the mask as it is.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub boundary_offset: Switch,
    /// `on`: weight the keypoints by their noise, measured per frame from the initializer's
    /// fit (its residual over its degrees of freedom): as configured for keypoints as precise
    /// as annotations get (0.5 px), `(0.5 px / σ)²` of that for noisier ones; `off`: the same
    /// weight whatever their noise.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub keypoint_noise: Switch,
    /// With an unknown camera: `on` keeps only camera poses on the robot's side of its base's
    /// mounting plane (base `z ≥ 0`, as for a robot bolted to a floor, table, wall or
    /// ceiling), which rules out the keypoints' depth reflection (the camera looking up from
    /// under the table); `off` for a robot seen from below its base.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub camera_above_base: Switch,
    /// `on`: the objective counts, besides the contour's distances, the pixels where the
    /// render and the observed mask disagree (a boundary's ragged dropouts hardly move it);
    /// `off`: the contour alone.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub region_term: Switch,
}

impl InitArgs {
    /// `--iterations`, or `default` when it is not given.
    pub fn iterations(&self, default: &[usize]) -> Vec<usize> {
        self.iterations.clone().unwrap_or_else(|| default.to_vec())
    }

    /// `--init`'s starts (`random` seeded by `--seed`).
    pub fn inits(&self) -> Vec<edmpose::InitMode> {
        self.init.iter().map(|i| i.mode(self.seed)).collect()
    }

    /// An estimator for `robot` starting from `init`; the refiner is built when an
    /// iteration count is positive.
    pub fn estimator(
        &self,
        robot: &Robot,
        init: edmpose::InitMode,
        iterations: &[usize],
    ) -> Result<edmpose::Estimator> {
        self.estimator_with_threads(robot, init, iterations, 0)
    }

    /// [`Self::estimator`] whose CPU rasterizer renders on `cpu_threads` threads (0: one per
    /// core).
    pub fn estimator_with_threads(
        &self,
        robot: &Robot,
        init: edmpose::InitMode,
        iterations: &[usize],
        cpu_threads: usize,
    ) -> Result<edmpose::Estimator> {
        let mut config = edmpose::EstimatorConfig::new(
            robot
                .model
                .source()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_default(),
        );
        config.weights = self.weights.clone();
        config.keypoint_fit = self.keypoint_fit.on();
        config.camera_above_base = self.camera_above_base.on();
        config.init = init;
        config.iterations = iterations.iter().copied().max().unwrap_or(0);
        config.refine.solver = self.solver.into();
        config.refine.renderer = self.backend();
        config.refine.cpu_threads = cpu_threads;
        config.refine.known_held = self.held_joint.clone();
        (config.refine.width, config.refine.height) = self.refine_size;
        config.refine.native_twins = self.native_twins.on();
        config.refine.wrist_turns = self.wrist_turns.on();
        config.refine.starts_challenge = self.starts_challenge.on();
        config.refine.walk_steps = self.walk_steps;
        config.polish_iterations = self.polish;
        config.polish_rivals = self.polish_rivals.on();
        config.refine.boundary_offset = self.boundary_offset.on();
        config.refine.keypoint_noise_weight = self.keypoint_noise.on();
        if !self.region_term.on() {
            config.refine.region_weight = 0.0;
        }
        Ok(edmpose::Estimator::with_robot(robot.clone(), config)?)
    }

    pub fn backend(&self) -> edmpose::render::BackendKind {
        self.renderer.into()
    }

    /// The frame's mask: `--mask`, `--background` differencing, else the one beside the frame
    /// if it exists.
    pub fn mask(&self, frame: &LoadedFrame) -> Result<Option<Vec<bool>>> {
        if let Some(bg) = &self.background {
            let rgb_path = frame.frame.rgb_path().ok_or_else(|| {
                edmpose::Error::Input(format!(
                    "{}: --background needs the frame's NNNNNN.rgb.jpg/png beside it",
                    frame.frame.path.display()
                ))
            })?;
            let rgb = crate::overlay::load_rgb(&rgb_path)?;
            if rgb.dimensions() != (frame.intrinsics.width, frame.intrinsics.height) {
                return Err(edmpose::Error::Input(format!(
                    "{}: image is {}×{}, the camera {}×{}",
                    rgb_path.display(),
                    rgb.width(),
                    rgb.height(),
                    frame.intrinsics.width,
                    frame.intrinsics.height
                ))
                .into());
            }
            let background = crate::overlay::load_rgb(bg)?;
            let config = edmpose::background::BackgroundConfig {
                threshold: self.background_threshold,
                ..Default::default()
            };
            let mask = edmpose::background::mask_from_background(&rgb, &background, &config)
                .map_err(|m| edmpose::Error::Input(format!("{}: {m}", bg.display())))?;
            return Ok(Some(mask));
        }
        let path = match &self.mask {
            Some(p) => p.clone(),
            None => {
                let p = frame.frame.mask_path();
                if !p.exists() {
                    return Ok(None);
                }
                p
            }
        };
        Ok(Some(edmpose::frame::read_mask(&path, &frame.intrinsics)?))
    }

    /// The calibrated camera for a frame, if one was asked for.
    pub fn camera_pose(
        &self,
        robot: &Robot,
        frame: &LoadedFrame,
    ) -> Result<Option<nalgebra::Isometry3<f64>>> {
        match &self.camera_pose {
            None => Ok(None),
            Some(CameraPoseArg::Truth) => Ok(Some(frame.true_camera_from_base(robot)?)),
            Some(CameraPoseArg::File(file)) => {
                let m = edmpose::dataset::read_camera_pose(file)?;
                Ok(Some(isometry_from_matrix(&m)))
            }
        }
    }
}

/// `WIDTHxHEIGHT` of `--refine-size`.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected WIDTHxHEIGHT"))?;
    let parse = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("`{s}`: {e}"));
    Ok((parse(w)?, parse(h)?))
}

/// `NAME=VALUE` of `--held-joint`.
pub fn parse_held_joint(s: &str) -> Result<(String, f64), String> {
    let (name, value) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=VALUE"))?;
    let v: f64 = value
        .trim()
        .parse()
        .map_err(|e| format!("`{s}`: value is not a number ({e})"))?;
    if !v.is_finite() {
        return Err(format!("`{s}`: value is not finite"));
    }
    Ok((name.trim().to_string(), v))
}

/// `--camera-pose`: a calibrated camera from a file, or the frame's ground truth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraPoseArg {
    /// The frame's ground-truth `camera_from_base` (evaluation).
    Truth,
    /// A JSON 4×4 `camera_from_base` file.
    File(PathBuf),
}

/// `truth` or a file path, for `--camera-pose`.
pub fn parse_camera_pose(s: &str) -> Result<CameraPoseArg, String> {
    match s.trim() {
        "" => Err("expected a camera pose file or `truth`".into()),
        "truth" => Ok(CameraPoseArg::Truth),
        file => Ok(CameraPoseArg::File(PathBuf::from(file))),
    }
}

/// An `on`/`off` option.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Switch {
    On,
    Off,
}

impl Switch {
    /// Whether it is `on`.
    pub fn on(self) -> bool {
        self == Self::On
    }
}

/// `--init`: where the refinement starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InitArg {
    /// The keypoint initializer.
    Regressor,
    /// Joints at the middle of their limits.
    MidRange,
    /// Random joints, seeded by `--seed` and the keypoints.
    Random,
    /// The frame's ground truth (a diagnostic).
    Truth,
}

impl InitArg {
    /// The estimator's start (`random` with `seed`).
    pub fn mode(self, seed: u64) -> edmpose::InitMode {
        match self {
            Self::Regressor => edmpose::InitMode::Regressor,
            Self::MidRange => edmpose::InitMode::MidRange,
            Self::Random => edmpose::InitMode::Random { seed },
            Self::Truth => edmpose::InitMode::Truth,
        }
    }
}

/// `--solver`: how the refinement linearises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverArg {
    /// Gauss–Newton with analytic Jacobians.
    Gn,
    /// Finite differences (the baseline).
    Fd,
}

impl SolverArg {
    /// The name on the command line (`gn`, `fd`), as the outputs print it: the library's.
    pub fn as_str(self) -> &'static str {
        edmpose::refine::Solver::from(self).as_str()
    }
}

impl From<SolverArg> for edmpose::refine::Solver {
    fn from(s: SolverArg) -> Self {
        match s {
            SolverArg::Gn => Self::GaussNewton,
            SolverArg::Fd => Self::FiniteDifference,
        }
    }
}

/// `--renderer`: where silhouettes are rasterized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RendererArg {
    /// wgpu on a hardware GPU, else edmpose's CPU rasterizer.
    Auto,
    /// wgpu (a GPU, or Mesa's software Vulkan).
    Gpu,
    /// edmpose's own CPU rasterizer.
    Cpu,
}

impl From<RendererArg> for edmpose::render::BackendKind {
    fn from(r: RendererArg) -> Self {
        match r {
            RendererArg::Auto => Self::Auto,
            RendererArg::Gpu => Self::Gpu,
            RendererArg::Cpu => Self::Cpu,
        }
    }
}

/// `--features` of `train`: the regressor's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FeaturesArg {
    /// The 2D EDM only (the paper's).
    Paper,
    /// The 2D EDM plus signed triangle areas.
    Chiral,
}

impl From<FeaturesArg> for edmpose::regress::FeatureKind {
    fn from(f: FeaturesArg) -> Self {
        match f {
            FeaturesArg::Paper => Self::Paper,
            FeaturesArg::Chiral => Self::Chiral,
        }
    }
}
