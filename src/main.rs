//! The `edmpose` command line. Exit codes: 0 ok, 2 bad input, 3 internal error.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use edmpose::frame::{isometry_from_matrix, matrix_rows, LoadedFrame};
use edmpose::robot::{forward_kinematics, load_visual_meshes, KinematicsData};
use edmpose::{default_robot_urdf, Robot};

#[derive(Parser)]
#[command(
    name = "edmpose",
    version,
    about = "Robot joint angles and camera pose from one RGB image"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct RobotArgs {
    /// Robot URDF (default: the shipped Franka Panda).
    #[arg(long)]
    robot: Option<PathBuf>,
    /// Keypoint map (default: `<urdf stem>.keypoints.json` beside the URDF).
    #[arg(long)]
    keypoints: Option<PathBuf>,
}

impl RobotArgs {
    fn load(&self) -> Result<Robot> {
        let urdf = self.robot.clone().unwrap_or_else(default_robot_urdf);
        Robot::load(&urdf, self.keypoints.as_deref())
            .with_context(|| format!("loading robot {}", urdf.display()))
    }
}

#[derive(Subcommand)]
enum Command {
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
        #[arg(long, default_value = "auto", value_parser = ["auto", "gpu", "cpu"])]
        renderer: String,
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
        #[arg(long, default_value = "chiral", value_parser = ["paper", "chiral"])]
        features: String,
    },
}

#[derive(clap::Args)]
struct InitArgs {
    /// Regressor weights (default: `<urdf stem>.chiral.safetensors` beside the URDF).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// A calibrated camera: a JSON 4×4 `camera_from_base` file, or `truth` for the frame's
    /// ground truth (evaluation).
    #[arg(long)]
    camera_pose: Option<String>,
    /// `off`: the paper's regressor alone; `on`: plus the multi-hypothesis keypoint fit.
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    keypoint_fit: String,
    /// Render-and-compare iterations (0: the initializer only; estimate's default 3); eval
    /// takes a list (default `0,3`).
    #[arg(long)]
    iterations: Option<String>,
    /// Where the refinement starts: `regressor` (the keypoint initializer), `mid-range`
    /// (joints at the middle of their limits), `random` (seeded by `--seed` and the
    /// keypoints) or `truth` (a diagnostic: the frame's ground-truth joints, finger opening
    /// and, with an unknown camera, camera pose, which is still estimated); eval takes a list
    /// (`regressor,truth`).
    #[arg(long, default_value = "regressor")]
    init: String,
    /// Seed of `--init random`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// `gn`: Gauss–Newton with analytic Jacobians; `fd`: finite differences (the baseline).
    #[arg(long, default_value = "gn", value_parser = ["gn", "fd"])]
    solver: String,
    /// Where the refinement rasterizes: `auto` (wgpu on a hardware GPU; the CPU rasterizer
    /// where the only adapter is a software one, which is slower, or there is none), `gpu`
    /// (wgpu: a GPU, or Mesa's software Vulkan) or `cpu` (edmpose's own rasterizer: no driver,
    /// no allocation per render).
    #[arg(long, default_value = "auto", value_parser = ["auto", "gpu", "cpu"])]
    renderer: String,
    /// Observed robot mask (PNG, nonzero = robot; default `NNNNNN.mask.png` beside the frame
    /// when it exists; without one the refinement fits the keypoints alone).
    #[arg(long, conflicts_with = "background")]
    mask: Option<PathBuf>,
    /// A picture of the scene without the robot (same camera and size): the mask is the
    /// colour difference of the frame's RGB image from it, cleaned up morphologically.
    #[arg(long)]
    background: Option<PathBuf>,
    /// Colour difference (0–255, largest channel) above which `--background` calls a pixel
    /// robot.
    #[arg(long, default_value_t = 30)]
    background_threshold: u8,
    /// A held (off-chain) joint whose value you know, `NAME=VALUE` (metres for prismatic,
    /// radians for revolute), e.g. `panda_finger_joint1=0.03`: fixed at it instead of
    /// estimated. Repeatable.
    #[arg(long = "held-joint", value_name = "NAME=VALUE", value_parser = parse_held_joint)]
    held_joint: Vec<(String, f64)>,
    /// The refinement's render resolution, `WIDTHxHEIGHT` (the mask is resampled to it; at
    /// least 16x16).
    #[arg(long, value_name = "WxH", default_value = "320x240", value_parser = parse_size)]
    refine_size: (u32, u32),
    /// `on`: after the last iteration, decide the tip joint's twins (the Panda hand's half and
    /// quarter turns) at the image's own resolution when the keypoints do not observe it;
    /// `off` skips that (faster, less accurate on joint 7).
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    native_twins: String,
}

impl InitArgs {
    fn iterations(&self, default: &str) -> Result<Vec<usize>> {
        let text = self.iterations.as_deref().unwrap_or(default);
        let v: Vec<usize> = text
            .split(',')
            .map(|s| s.trim().parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|e| edmpose::Error::Input(format!("--iterations {text}: {e}")))?;
        Ok(v)
    }

    fn inits(&self) -> Result<Vec<edmpose::InitMode>> {
        self.init
            .split(',')
            .map(|s| {
                let mode = edmpose::InitMode::parse(s.trim()).ok_or_else(|| {
                    edmpose::Error::Input(format!(
                        "--init {s}: expected regressor, mid-range, random or truth"
                    ))
                })?;
                Ok(match mode {
                    edmpose::InitMode::Random { .. } => {
                        edmpose::InitMode::Random { seed: self.seed }
                    }
                    m => m,
                })
            })
            .collect()
    }

    /// An estimator for `robot` starting from `init`; the refiner is built when an
    /// iteration count is positive.
    fn estimator(
        &self,
        robot: &Robot,
        init: edmpose::InitMode,
        iterations: &[usize],
    ) -> Result<edmpose::Estimator> {
        let mut config = edmpose::EstimatorConfig::new(
            robot
                .model
                .source()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_default(),
        );
        config.weights = self.weights.clone();
        config.keypoint_fit = self.keypoint_fit == "on";
        config.init = init;
        config.iterations = iterations.iter().copied().max().unwrap_or(0);
        config.refine.solver = edmpose::refine::Solver::parse(&self.solver).expect("clap checked");
        config.refine.renderer = self.backend();
        config.refine.known_held = self.held_joint.clone();
        (config.refine.width, config.refine.height) = self.refine_size;
        config.refine.native_twins = self.native_twins == "on";
        Ok(edmpose::Estimator::with_robot(robot.clone(), config)?)
    }

    fn backend(&self) -> edmpose::render::BackendKind {
        self.renderer.parse().expect("clap checked")
    }

    /// The frame's mask: `--mask`, `--background` differencing, else the one beside the frame
    /// if it exists.
    fn mask(&self, frame: &LoadedFrame) -> Result<Option<Vec<bool>>> {
        if let Some(bg) = &self.background {
            let rgb_path = frame.frame.rgb_path().ok_or_else(|| {
                edmpose::Error::Input(format!(
                    "{}: --background needs the frame's NNNNNN.rgb.jpg/png beside it",
                    frame.frame.path.display()
                ))
            })?;
            let rgb = edmpose::overlay::load_rgb(&rgb_path)?;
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
            let background = edmpose::overlay::load_rgb(bg)?;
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
    fn camera_pose(
        &self,
        robot: &Robot,
        frame: &LoadedFrame,
    ) -> Result<Option<nalgebra::Isometry3<f64>>> {
        match self.camera_pose.as_deref() {
            None => Ok(None),
            Some("truth") => Ok(Some(frame.true_camera_from_base(robot)?)),
            Some(file) => {
                let m = edmpose::dataset::read_camera_pose(std::path::Path::new(file))?;
                Ok(Some(isometry_from_matrix(&m)))
            }
        }
    }
}

/// `WIDTHxHEIGHT` of `--refine-size`.
fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected WIDTHxHEIGHT"))?;
    let parse = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("`{s}`: {e}"));
    Ok((parse(w)?, parse(h)?))
}

/// `NAME=VALUE` of `--held-joint`.
fn parse_held_joint(s: &str) -> Result<(String, f64), String> {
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

/// Whose fault an error is, from the first edmpose error in its chain: input (exit code 2),
/// environment or internal (exit code 3). An error with none (an output file that cannot be
/// written, say) is the environment's.
fn error_class(e: &anyhow::Error) -> edmpose::ErrorClass {
    use edmpose::ErrorClass;
    for c in e.chain() {
        if let Some(e) = c.downcast_ref::<edmpose::Error>() {
            return e.class();
        }
        if let Some(e) = c.downcast_ref::<edmpose::render::RenderError>() {
            return edmpose::render_error_class(e);
        }
        if let Some(e) = c.downcast_ref::<edmpose::refine::RefineError>() {
            return edmpose::refine_error_class(e);
        }
        if let Some(e) = c.downcast_ref::<edmpose::regress::train::TrainError>() {
            return match e {
                edmpose::regress::train::TrainError::Config(_)
                | edmpose::regress::train::TrainError::Mlp(_) => ErrorClass::Input,
                _ => ErrorClass::Internal,
            };
        }
        if c.is::<edmpose::robot::RobotError>()
            || c.is::<edmpose::dataset::DatasetError>()
            || c.is::<edmpose::geometry::PoseError>()
            || c.is::<edmpose::geometry::point_set::PointSetError>()
            || c.is::<edmpose::regress::InitError>()
            || c.is::<edmpose::regress::MlpError>()
        {
            return ErrorClass::Input;
        }
    }
    ErrorClass::Environment
}

fn main() -> ExitCode {
    // Die quietly on a closed pipe (`edmpose … | head`) like other Unix tools, instead of
    // panicking in println!.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    // A panic is a bug: say so, and exit 3 like any internal failure (not Rust's 101).
    std::panic::set_hook(Box::new(|info| {
        eprintln!(
            "error: internal error (a bug in edmpose, please report it with the command and \
             its input): {info}"
        );
    }));
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            match error_class(&e) {
                edmpose::ErrorClass::Input => ExitCode::from(2),
                edmpose::ErrorClass::Environment => ExitCode::from(3),
                edmpose::ErrorClass::Internal => {
                    eprintln!(
                        "  (this is edmpose's failure, not the input's: please report it with \
                         the command and its input)"
                    );
                    ExitCode::from(3)
                }
            }
        }
        Err(_) => ExitCode::from(3),
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Inspect { robot } => inspect(&robot.load()?),
        Command::Fk {
            robot,
            joints,
            json,
        } => fk(&robot.load()?, &joints, json),
        Command::Estimate {
            robot,
            init,
            frame,
            camera,
            json,
            overlay,
        } => estimate(
            &robot.load()?,
            &init,
            EstimateRequest {
                frame: &frame,
                camera: camera.as_deref(),
                json,
                overlay: overlay.as_deref(),
            },
        ),
        Command::Eval {
            robot,
            init,
            dataset,
            json,
            plot,
            plot_calibration,
            max_frames,
            jobs,
        } => eval(
            &robot.load()?,
            &init,
            &dataset,
            EvalOutputs {
                json: json.as_deref(),
                plot: plot.as_deref(),
                plot_calibration: plot_calibration.as_deref(),
                max_frames,
                jobs,
            },
        ),
        Command::Track {
            robot,
            init,
            dataset,
            track_iterations,
            json,
        } => track(
            &robot.load()?,
            &init,
            &dataset,
            track_iterations,
            json.as_deref(),
        ),
        Command::SynthSequence {
            robot,
            like,
            out,
            frames,
            amplitude_deg,
            period,
            noisy,
            seed,
        } => {
            let robot = robot.load()?;
            let f = LoadedFrame::read(&robot, &like, None)?;
            if frames == 0 || period.is_nan() || period <= 0.0 || !amplitude_deg.is_finite() {
                return Err(edmpose::Error::Input(
                    "--frames must be positive, --period positive, --amplitude-deg finite".into(),
                )
                .into());
            }
            let config = edmpose::sequence::SequenceConfig {
                frames,
                amplitude_rad: amplitude_deg.to_radians(),
                period_frames: period,
                intrinsics: f.intrinsics,
                camera_from_base: f.true_camera_from_base(&robot)?,
                start: f.true_joints(&robot)?,
                held: f.true_held(&robot),
                camera_name: "synthetic".into(),
                noise: noisy.then(|| edmpose::sequence::SequenceNoise {
                    seed,
                    ..Default::default()
                }),
            };
            edmpose::sequence::write_sequence(&robot, &config, &out)?;
            eprintln!("wrote {frames} frames to {}", out.display());
            Ok(())
        }
        Command::Render {
            robot,
            frame,
            truth,
            joints,
            held_joint,
            camera,
            pose,
            out,
            overlay,
            renderer,
        } => render(
            &robot.load()?,
            RenderRequest {
                renderer: renderer.parse().expect("clap checked"),
                frame: frame.as_deref(),
                truth,
                joints: joints.as_deref(),
                held: &held_joint,
                camera: camera.as_deref(),
                pose: pose.as_deref(),
                out: &out,
                overlay: overlay.as_deref(),
            },
        ),
        Command::Train {
            robot,
            out,
            samples,
            epochs,
            seed,
            features,
        } => {
            let cfg = edmpose::regress::train::TrainConfig {
                features: edmpose::regress::FeatureKind::parse(&features).expect("clap checked"),
                samples,
                epochs,
                seed,
                progress: true,
                ..Default::default()
            };
            train(&robot.load()?, &cfg, &out)
        }
    }
}

fn fmt_limit(v: f64) -> String {
    if v.is_finite() {
        format!("{v:+.4}")
    } else {
        "∞".into()
    }
}

fn inspect(robot: &Robot) -> Result<()> {
    let model = &robot.model;
    let meshes = load_visual_meshes(model)?;
    println!("robot      {}", model.name());
    if let Some(src) = model.source() {
        println!("urdf       {}", src.display());
    }
    let links = model.links();
    println!(
        "chain      {} → {} ({} revolute joints)",
        links[model.base_link()].name,
        links[model.tip_link()].name,
        model.dof()
    );
    println!("\njoints (rad)");
    for (i, j) in model.joints().iter().enumerate() {
        println!(
            "  {:>2} {:<24} {:<10} [{}, {}]  {}",
            i + 1,
            j.name,
            if j.continuous {
                "continuous"
            } else {
                "revolute"
            },
            fmt_limit(j.limits.lower_rad),
            fmt_limit(j.limits.upper_rad),
            if robot.point_set.observable()[i] {
                "observable"
            } else {
                "not observable from keypoints"
            }
        );
    }
    if !model.held_joints().is_empty() {
        println!("\nheld joints (off the chain)");
        for h in model.held_joints() {
            let unit = if h.prismatic { "m" } else { "rad" };
            println!(
                "  {:<28} [{}, {}] {unit}, default {}{}",
                h.name,
                h.limits.lower_rad,
                h.limits.upper_rad,
                h.default,
                if h.followers.len() > 1 {
                    format!(" (moves {})", h.followers.join(", "))
                } else {
                    String::new()
                }
            );
        }
    }
    println!("\nlinks");
    let mut total = 0;
    for (l, (link, mesh)) in links.iter().zip(&meshes).enumerate() {
        total += mesh.triangle_count();
        println!(
            "  {:<24} moved by {} joint(s)  {:>7} triangles in {} part(s){}",
            link.name,
            link.moved_by,
            mesh.triangle_count(),
            mesh.parts,
            if model.is_on_chain(l) {
                ""
            } else {
                "  (off chain)"
            }
        );
    }
    println!("  total {total} triangles");
    let ps = &robot.point_set;
    println!(
        "\npoint set  {} points (m = {} joints), {} distances",
        ps.num_points(),
        ps.joints_in_set(),
        ps.num_distances()
    );
    println!("observable {}", robot.observable_joint_names().join(", "));
    println!(
        "keypoints  {}",
        robot
            .keypoints
            .keypoints
            .iter()
            .map(|k| if k.name == k.link {
                k.name.clone()
            } else {
                format!("{} ({})", k.name, k.link)
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn fk(robot: &Robot, joints: &[f64], json: bool) -> Result<()> {
    let model = &robot.model;
    let mut data = KinematicsData::new(model);
    forward_kinematics(model, &mut data, joints).context("--joints")?;
    if json {
        let mut links = serde_json::Map::new();
        for (l, link) in model.links().iter().enumerate() {
            let p = data.link_origin(l);
            links.insert(link.name.clone(), serde_json::json!([p.x, p.y, p.z]));
        }
        println!("{}", serde_json::json!({ "links": links }));
    } else {
        for (l, link) in model.links().iter().enumerate() {
            let p = data.link_origin(l);
            println!("{:<24} {:+.6} {:+.6} {:+.6}", link.name, p.x, p.y, p.z);
        }
    }
    Ok(())
}

fn train(
    robot: &Robot,
    cfg: &edmpose::regress::train::TrainConfig,
    out: &std::path::Path,
) -> Result<()> {
    let names = robot.keypoint_names();
    eprintln!(
        "training a {} regressor for {}: {} samples, {} epochs, seed {}",
        cfg.features.as_str(),
        robot.model.name(),
        cfg.samples,
        cfg.epochs,
        cfg.seed
    );
    let report = edmpose::regress::train::train(
        &robot.model,
        &names,
        &robot.keypoint_links,
        &robot.point_set,
        cfg,
        out,
    )
    .context("training")?;
    let command: Vec<String> = std::env::args().collect();
    let revision = std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let record = serde_json::json!({
        "command": command.join(" "),
        "git_revision": revision,
        "robot": robot.model.name(),
        "weights": out.file_name().map(|n| n.to_string_lossy().to_string()),
        "report": report,
    });
    let sidecar = out.with_extension("json");
    std::fs::write(&sidecar, serde_json::to_string_pretty(&record)? + "\n")
        .with_context(|| format!("writing {}", sidecar.display()))?;
    eprintln!(
        "wrote {} and {}: final loss {:.4} (angle {:.4}, EDM {:.4}), validation error {:.2}° in {:.0} s",
        out.display(),
        sidecar.display(),
        report.final_loss,
        report.final_angle_loss,
        report.final_edm_loss,
        report.validation_mae_deg,
        report.seconds
    );
    Ok(())
}

/// A frame as the estimator sees it (the camera pose only when `--camera-pose` asks).
fn observation<'a>(
    frame: &'a LoadedFrame,
    mask: Option<&'a [bool]>,
    camera_from_base: Option<nalgebra::Isometry3<f64>>,
) -> edmpose::Observation<'a> {
    edmpose::Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask,
        camera_from_base,
    }
}

/// One estimate per iteration count of `frame`: from the estimator's start, or from the
/// frame's ground truth for `--init truth` (an error naming the frame when it has none).
fn estimate_frame(
    robot: &Robot,
    estimator: &mut edmpose::Estimator,
    frame: &LoadedFrame,
    obs: &edmpose::Observation,
    iterations: &[usize],
) -> Result<Vec<edmpose::Estimate>> {
    if estimator.config().init != edmpose::InitMode::Truth {
        return Ok(estimator.estimate_at(obs, iterations)?);
    }
    let joints = frame.true_joints(robot)?;
    let held = frame.true_held(robot);
    let camera_from_base = Some(frame.true_camera_from_base(robot)?);
    let given = edmpose::GivenStart {
        joints: &joints,
        camera_from_base,
        held: &held,
    };
    Ok(estimator.estimate_from_at(obs, &given, iterations)?)
}

struct EstimateRequest<'a> {
    frame: &'a std::path::Path,
    camera: Option<&'a std::path::Path>,
    json: bool,
    overlay: Option<&'a std::path::Path>,
}

fn estimate(robot: &Robot, args: &InitArgs, req: EstimateRequest) -> Result<()> {
    let started = std::time::Instant::now();
    let iterations = args.iterations("3")?;
    let [n_iter] = iterations[..] else {
        return Err(edmpose::Error::Input(format!(
            "estimate takes one --iterations count, got {:?}",
            iterations
        ))
        .into());
    };
    let inits = args.inits()?;
    let [init] = inits[..] else {
        return Err(edmpose::Error::Input("estimate takes one --init".into()).into());
    };
    let mut estimator = args.estimator(robot, init, &iterations)?;
    let frame = LoadedFrame::read(robot, req.frame, req.camera)?;
    let camera_from_base = args.camera_pose(robot, &frame)?;
    let mask = if n_iter > 0 { args.mask(&frame)? } else { None };
    let obs = observation(&frame, mask.as_deref(), camera_from_base);
    let est = estimate_frame(robot, &mut estimator, &frame, &obs, &iterations)
        .with_context(|| format!("estimating {}", req.frame.display()))?
        .pop()
        .expect("one iteration count");
    let mut overlay_ms = 0.0;
    if let Some(path) = req.overlay {
        let t = std::time::Instant::now();
        draw_estimate_overlay(robot, &frame, &est, path, args.backend())?;
        overlay_ms = t.elapsed().as_secs_f64() * 1e3;
    }
    let total_ms = started.elapsed().as_secs_f64() * 1e3;
    let names = robot.model.joint_names();
    if req.json {
        let mut jmap = serde_json::Map::new();
        for (n, v) in names.iter().zip(&est.joints) {
            jmap.insert(n.to_string(), serde_json::json!(v));
        }
        let observed: Vec<&str> = names
            .iter()
            .zip(&est.observed)
            .filter(|(_, &o)| o)
            .map(|(n, _)| *n)
            .collect();
        let mut held = serde_json::Map::new();
        for (h, v) in robot.model.held_joints().iter().zip(&est.held) {
            held.insert(h.name.clone(), serde_json::json!(v));
        }
        let (unc_deg, unc_mm) = uncertainty_maps(robot, &est);
        let ambiguities: Vec<_> = est
            .ambiguities
            .iter()
            .map(|a| {
                let mut alt = serde_json::Map::new();
                for &i in &a.joints {
                    alt.insert(names[i].to_string(), serde_json::json!(a.alternative[i]));
                }
                serde_json::json!({
                    "joints": a.joints.iter().map(|&i| names[i]).collect::<Vec<_>>(),
                    "alternative": alt,
                    "objective_gap": a.objective_gap,
                })
            })
            .collect();
        let mut out = serde_json::json!({
            "joints": jmap,
            "held_joints": held,
            "camera_from_base": matrix_rows(&est.camera_from_base),
            "observed_joints": observed,
            "uncertainty_deg": unc_deg,
            "uncertainty_mm": unc_mm,
            "ambiguities": ambiguities,
            "iterations": n_iter,
            "init": init.as_str(),
            "solver": args.solver,
            "timing_ms": {
                "initializer": est.timing.initializer_ms,
                "refine": est.timing.refine_ms,
                "overlay": overlay_ms,
                "total": total_ms,
            },
        });
        if let Some((r, t)) = est.camera_sigma {
            out["camera_uncertainty"] = serde_json::json!({
                "rotation_deg": r.to_degrees(),
                "translation_mm": t * 1000.0,
            });
        }
        if n_iter > 0 {
            out["renders"] = serde_json::json!({
                "full": est.renders.full,
                "partial": est.renders.partial,
                "pixels": est.renders.pixels,
            });
            out["renderer"] = serde_json::json!(estimator.adapter());
            out["objective"] = serde_json::json!(est.objective);
            out["refined_on"] = serde_json::json!(est.refined_on.as_str());
            if let (Some(a), Some(b)) = (est.iou_initial, est.iou_final) {
                out["iou"] = serde_json::json!({"initial": a, "final": b});
            }
        }
        println!("{out}");
    } else {
        println!("frame      {}", req.frame.display());
        println!(
            "camera     {}",
            if args.camera_pose.is_some() {
                "calibrated (given)"
            } else {
                "unknown (estimated)"
            }
        );
        println!("joint                      rad        deg     ±1σ deg");
        for (i, ((n, v), o)) in names.iter().zip(&est.joints).zip(&est.observed).enumerate() {
            let sigma = est.joint_sigma.get(i).copied().unwrap_or(f64::NAN);
            let ambiguous = est.ambiguities.iter().any(|a| a.joints.contains(&i));
            println!(
                "  {n:<22} {v:+9.4} {:+9.2}  {:7.2}   {}",
                v.to_degrees(),
                sigma.to_degrees(),
                if *o {
                    "observed"
                } else if ambiguous {
                    "ambiguous"
                } else {
                    "not determined"
                }
            );
        }
        for a in &est.ambiguities {
            let alt: Vec<String> = a
                .joints
                .iter()
                .map(|&i| format!("{} {:+.1}°", names[i], a.alternative[i].to_degrees()))
                .collect();
            println!(
                "  ambiguous: {} ({:.2} noise σ worse)",
                alt.join(", "),
                a.objective_gap
            );
        }
        for (h, v) in robot.model.held_joints().iter().zip(&est.held) {
            let known = args
                .held_joint
                .iter()
                .any(|(n, _)| robot.model.held_index(n) == robot.model.held_index(&h.name));
            let how = if known {
                "given"
            } else if n_iter > 0 && mask.is_some() {
                "estimated"
            } else {
                "default"
            };
            if h.prismatic {
                println!("  {:<22} {:+9.4} m   {how} (held joint)", h.name, v);
            } else {
                println!(
                    "  {:<22} {v:+9.4} {:+9.2}   {how} (held joint)",
                    h.name,
                    v.to_degrees()
                );
            }
        }
        println!("camera_from_base");
        for row in matrix_rows(&est.camera_from_base) {
            println!(
                "  [{:+.6}, {:+.6}, {:+.6}, {:+.6}]",
                row[0], row[1], row[2], row[3]
            );
        }
        if init == edmpose::InitMode::Regressor {
            println!(
                "initializer: keypoint reprojection {:.2} px over {} hypotheses, {:.2} ms",
                est.reprojection_rms_px, est.hypotheses, est.timing.initializer_ms
            );
        } else {
            let what = if init == edmpose::InitMode::Truth {
                " (a diagnostic: the frame's ground truth)"
            } else {
                ""
            };
            println!(
                "start:       {}{what} ({:.2} ms)",
                init.as_str(),
                est.timing.initializer_ms
            );
        }
        if n_iter > 0 {
            let iou = match (est.iou_initial, est.iou_final) {
                (Some(a), Some(b)) => format!(", IoU {a:.3} → {b:.3}"),
                _ => String::new(),
            };
            println!(
                "refinement:  {n_iter} {} iterations on {}, objective {:.1} → {:.1}{iou}, {:.1} ms",
                args.solver,
                est.refined_on.as_str(),
                est.objective[0],
                est.objective.last().copied().unwrap_or(f64::NAN),
                est.timing.refine_ms
            );
        }
        if let Some(p) = req.overlay {
            println!("overlay     {}", p.display());
        }
        println!("total {total_ms:.1} ms");
    }
    Ok(())
}

/// The estimate's 1σ's as the JSON's `uncertainty_deg` (chain joints and revolute held
/// joints, degrees) and `uncertainty_mm` (prismatic held joints, millimetres).
fn uncertainty_maps(
    robot: &Robot,
    est: &edmpose::Estimate,
) -> (
    serde_json::Map<String, serde_json::Value>,
    serde_json::Map<String, serde_json::Value>,
) {
    let (mut deg, mut mm) = (serde_json::Map::new(), serde_json::Map::new());
    for (j, s) in robot.model.joints().iter().zip(&est.joint_sigma) {
        deg.insert(j.name.clone(), serde_json::json!(s.to_degrees()));
    }
    for (h, s) in robot.model.held_joints().iter().zip(&est.held_sigma) {
        if h.prismatic {
            mm.insert(h.name.clone(), serde_json::json!(s * 1000.0));
        } else {
            deg.insert(h.name.clone(), serde_json::json!(s.to_degrees()));
        }
    }
    (deg, mm)
}

/// Render the estimate at the image's full resolution (full meshes) and draw its outline
/// (links an unobserved joint moves in orange), the observed keypoints and the estimate's
/// keypoints over the frame's RGB image.
fn draw_estimate_overlay(
    robot: &Robot,
    frame: &LoadedFrame,
    est: &edmpose::Estimate,
    path: &std::path::Path,
    renderer: edmpose::render::BackendKind,
) -> Result<()> {
    let (q, held, camera_from_base, observed) =
        (&est.joints, &est.held, &est.camera_from_base, &est.observed);
    let intrinsics = frame.intrinsics;
    let rgb_path = frame.frame.rgb_path().ok_or_else(|| {
        edmpose::Error::Input(format!(
            "{}: --overlay needs the frame's NNNNNN.rgb.png/jpg beside it",
            frame.frame.path.display()
        ))
    })?;
    let mut img = edmpose::overlay::load_rgb(&rgb_path)?;
    let (out, _) = edmpose::overlay::render_silhouette(
        robot,
        &intrinsics,
        q,
        held,
        camera_from_base,
        renderer,
    )?;
    let model_px = edmpose::overlay::model_keypoints(robot, &intrinsics, q, camera_from_base)?;
    let uncertain = edmpose::overlay::uncertain_links(&robot.model, observed);
    edmpose::overlay::draw_overlay(&mut img, &out, &frame.pixels, &model_px, &uncertain);
    edmpose::overlay::save_png(&image::DynamicImage::ImageRgb8(img), path)?;
    Ok(())
}

/// One dataset × start's scores per iteration count.
struct EvalRun {
    dataset: PathBuf,
    init: edmpose::InitMode,
    frames: usize,
    skipped: usize,
    rows: Vec<edmpose::eval::ResultRow>,
    /// The scored frames' names, and per iteration count their scores (same order).
    frame_names: Vec<String>,
    scores: Vec<Vec<edmpose::eval::FrameScore>>,
}

struct EvalOutputs<'a> {
    json: Option<&'a std::path::Path>,
    plot: Option<&'a std::path::Path>,
    plot_calibration: Option<&'a std::path::Path>,
    max_frames: Option<usize>,
    jobs: Option<usize>,
}

fn eval(robot: &Robot, args: &InitArgs, datasets: &[PathBuf], outs: EvalOutputs) -> Result<()> {
    let (json_out, plot) = (outs.json, outs.plot);
    let iterations = args.iterations("0,3")?;
    let mut runs = Vec::new();
    let jobs = outs
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    for init in args.inits()? {
        // One estimator per worker, built once and reused over the datasets.
        let mut estimators = (0..jobs)
            .map(|_| args.estimator(robot, init, &iterations))
            .collect::<Result<Vec<_>>>()?;
        for dir in datasets {
            let mut frames = edmpose::dataset::list_frames(dir)?;
            frames.truncate(outs.max_frames.unwrap_or(usize::MAX));
            let score = |estimator: &mut edmpose::Estimator, path: &PathBuf| {
                let frame = LoadedFrame::read(robot, path, None)?;
                let camera_from_base = args.camera_pose(robot, &frame)?;
                let mask = if iterations.iter().any(|&k| k > 0) {
                    args.mask(&frame)?
                } else {
                    None
                };
                let obs = observation(&frame, mask.as_deref(), camera_from_base);
                let ests = estimate_frame(robot, estimator, &frame, &obs, &iterations)
                    .with_context(|| format!("estimating {}", path.display()))?;
                ests.iter()
                    .map(|e| {
                        Ok(edmpose::eval::score_frame(
                            robot,
                            &frame,
                            e,
                            &estimator.aliases_of(&e.joints),
                            e.timing.initializer_ms + e.timing.refine_ms,
                        )?)
                    })
                    .collect::<Result<Vec<edmpose::eval::FrameScore>>>()
            };
            // Worker w takes frames w, w + jobs, …; the results go back in frame order.
            let mut results: Vec<Option<Result<Vec<edmpose::eval::FrameScore>>>> =
                (0..frames.len()).map(|_| None).collect();
            std::thread::scope(|scope| {
                let handles: Vec<_> = estimators
                    .iter_mut()
                    .enumerate()
                    .map(|(w, estimator)| {
                        let (frames, score) = (&frames, &score);
                        scope.spawn(move || {
                            (w..frames.len())
                                .step_by(jobs)
                                .map(|i| (i, score(estimator, &frames[i])))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                for h in handles {
                    for (i, r) in h.join().expect("an eval worker panicked") {
                        results[i] = Some(r);
                    }
                }
            });
            let mut scores: Vec<Vec<edmpose::eval::FrameScore>> =
                vec![Vec::new(); iterations.len()];
            let mut frame_names = Vec::new();
            let mut skipped = 0;
            for (path, result) in frames.iter().zip(results) {
                match result.expect("every frame was scored") {
                    Ok(s) => {
                        frame_names.push(
                            path.file_name()
                                .map(|n| n.to_string_lossy().to_string())
                                .unwrap_or_default(),
                        );
                        for (k, sc) in s.into_iter().enumerate() {
                            scores[k].push(sc);
                        }
                    }
                    Err(e) => {
                        skipped += 1;
                        eprintln!("warning: skipping {}: {e:#}", path.display());
                    }
                }
            }
            let estimator = &estimators[0];
            let observed = estimator.keypoint_observed(args.camera_pose.is_some());
            let rows: Vec<_> = iterations
                .iter()
                .zip(&scores)
                .map(|(&k, s)| edmpose::eval::aggregate(robot, k, s))
                .collect();
            let title = format!(
                "{} (init {}, solver {}, camera {})",
                dir.display(),
                init.as_str(),
                args.solver,
                if args.camera_pose.is_some() {
                    "known"
                } else {
                    "unknown"
                }
            );
            print_table(robot, &title, scores[0].len(), skipped, &observed, &rows);
            runs.push(EvalRun {
                dataset: dir.clone(),
                init,
                frames: scores[0].len(),
                skipped,
                rows,
                frame_names,
                scores,
            });
        }
    }
    if let Some(path) = json_out {
        let sets: Vec<_> = runs
            .iter()
            .map(|r| {
                serde_json::json!({
                    "path": r.dataset.display().to_string(),
                    "init": r.init.as_str(),
                    "solver": args.solver,
                    "camera": if args.camera_pose.is_some() { "known" } else { "unknown" },
                    "frames": r.frames,
                    "skipped": r.skipped,
                    "results": r.rows,
                    "per_frame": iterations.iter().zip(&r.scores).map(|(k, fs)| {
                        serde_json::json!({
                            "iterations": k,
                            "frames": r.frame_names.iter().zip(fs).map(|(name, s)| serde_json::json!({
                                "frame": name,
                                "error_deg": s.joint_error_deg,
                                "sigma_deg": s.sigma_deg,
                                "observed": s.observed,
                                "ambiguous": s.ambiguous,
                                "noise": {
                                    "silhouette_px": s.noise.silhouette_px,
                                    "inflation": s.noise.inflation,
                                    "keypoint_px": s.noise.keypoint_px,
                                    "contour_pixels": s.noise.contour_pixels,
                                },
                            })).collect::<Vec<_>>(),
                        })
                    }).collect::<Vec<_>>(),
                })
            })
            .collect();
        let doc = serde_json::json!({ "datasets": sets });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = outs.plot_calibration {
        let last = iterations.len() - 1;
        let names = robot.model.joint_names();
        let short = short_joint_names(&names);
        let series: Vec<edmpose::plot::Series> = short
            .iter()
            .enumerate()
            .map(|(i, label)| edmpose::plot::Series {
                label: label.clone(),
                points: runs
                    .iter()
                    .flat_map(|r| r.scores[last].iter())
                    .map(|s| (s.sigma_deg[i], s.joint_error_deg[i]))
                    .collect(),
            })
            .collect();
        let title = format!(
            "error vs reported σ ({} iterations, camera {})",
            iterations[last],
            if args.camera_pose.is_some() {
                "known"
            } else {
                "unknown"
            }
        );
        edmpose::plot::calibration_plot(
            path,
            &title,
            "reported 1σ (°)",
            "absolute error (°)",
            &series,
            (0.01, 360.0),
        )?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = plot {
        let series: Vec<edmpose::plot::Series> = runs
            .iter()
            .map(|r| edmpose::plot::Series {
                label: format!(
                    "{} · {}",
                    r.dataset
                        .file_name()
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default(),
                    r.init.as_str()
                ),
                points: r
                    .rows
                    .iter()
                    .map(|row| (row.iterations as f64, row.mae_deg_all))
                    .collect(),
            })
            .collect();
        let title = format!(
            "mean joint error vs iterations ({}, camera {})",
            args.solver,
            if args.camera_pose.is_some() {
                "known"
            } else {
                "unknown"
            }
        );
        edmpose::plot::line_plot(
            path,
            &title,
            "iterations",
            "mean error, all joints (°)",
            &series,
        )?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// Column headers for joints: the names without their common `prefix_` and a `_joint`
/// suffix (`panda_joint1` → `joint1`, `shoulder_pan_joint` → `shoulder_pan`).
fn short_joint_names(names: &[&str]) -> Vec<String> {
    let stripped: Vec<&str> = names
        .iter()
        .map(|n| n.strip_suffix("_joint").unwrap_or(n))
        .collect();
    let first = stripped.first().copied().unwrap_or("");
    let mut prefix = first.len();
    for n in &stripped[1..] {
        prefix = prefix.min(
            first
                .bytes()
                .zip(n.bytes())
                .take_while(|(a, b)| a == b)
                .count(),
        );
    }
    // Cut only at an underscore, and never the whole name.
    let cut = first[..prefix].rfind('_').map_or(0, |i| i + 1);
    stripped
        .iter()
        .map(|n| {
            let s = &n[cut.min(n.len())..];
            if s.is_empty() { n } else { s }.to_string()
        })
        .collect()
}

fn print_table(
    robot: &Robot,
    title: &str,
    frames: usize,
    skipped: usize,
    observed: &[bool],
    rows: &[edmpose::eval::ResultRow],
) {
    println!("\n{title}: {frames} frames ({skipped} skipped)");
    let names = robot.model.joint_names();
    let short: Vec<String> = short_joint_names(&names)
        .into_iter()
        .zip(observed)
        .map(|(n, o)| format!("{n}{}", if *o { "" } else { "*" }))
        .collect();
    print!("{:>5}", "iter");
    let width: Vec<usize> = short.iter().map(|s| s.chars().count().max(8)).collect();
    for (s, w) in short.iter().zip(&width) {
        print!(" {s:>w$}");
    }
    println!(
        " {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "observed", "all", "top50", "alias", "ADD mm", "ms"
    );
    for r in rows {
        print!("{:>5}", r.iterations);
        for (n, w) in names.iter().zip(&width) {
            print!(" {:>w$.2}", r.mae_deg[*n].as_f64().unwrap_or(f64::NAN));
        }
        println!(
            " {:>9.2} {:>8.2} {:>8.2} {:>8.2} {:>8.1} {:>8.2}",
            r.mae_deg_observed,
            r.mae_deg_all,
            r.top50_mae_deg_observed,
            r.alias_mae_deg_observed,
            r.add_mm,
            r.ms_per_frame
        );
    }
    println!("(fraction of frames within 2σ per joint; the confidence's summary)");
    for r in rows {
        print!("{:>5}", r.iterations);
        for (n, w) in names.iter().zip(&width) {
            print!(" {:>w$.2}", r.calibration[*n].as_f64().unwrap_or(f64::NAN));
        }
        println!(
            "  observed {:.0} %, unobserved mean {:.1}°, >{:.0}° off flagged {:.0} %",
            r.observed_fraction * 100.0,
            r.mae_deg_unobserved,
            edmpose::eval::WRONG_DEG,
            r.wrong_flagged_fraction * 100.0
        );
    }
    for h in robot.model.held_joints() {
        let values: Vec<String> = rows
            .iter()
            .filter_map(|r| {
                let v = r.held_joint_mae.get(&h.name)?.as_f64()?;
                Some(format!("{v:.2} (iter {})", r.iterations))
            })
            .collect();
        if !values.is_empty() {
            println!(
                "held joint {}: mean error {} {}",
                h.name,
                if h.prismatic { "mm" } else { "deg" },
                values.join(", ")
            );
        }
    }
    println!(
        "(mean absolute error, degrees; * = not observed by the input; alias = observed error \
         up to the exact keypoint aliases)"
    );
}

/// Percentile `p` (0–100) of `v` (sorted in place; nearest rank).
fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

fn track(
    robot: &Robot,
    args: &InitArgs,
    dir: &std::path::Path,
    track_iterations: usize,
    json_out: Option<&std::path::Path>,
) -> Result<()> {
    let iterations = args.iterations("3")?;
    let inits = args.inits()?;
    let [init] = inits[..] else {
        return Err(edmpose::Error::Input("track takes one --init".into()).into());
    };
    let mut estimator = {
        let mut e = args.estimator(robot, init, &iterations)?;
        e.config_mut().track_iterations = track_iterations;
        e
    };
    let frames = edmpose::dataset::list_frames(dir)?;
    let mut previous: Option<edmpose::Estimate> = None;
    let (mut rows, mut skipped, mut ms, mut errs) = (Vec::new(), 0usize, Vec::new(), Vec::new());
    let mut reinit = 0usize;
    println!(
        "{:>8} {:>14} {:>9} {:>10} {:>7}",
        "frame", "source", "ms", "error °", "IoU"
    );
    for path in &frames {
        let result = (|| -> Result<(edmpose::Estimate, f64, Vec<f64>)> {
            let frame = LoadedFrame::read(robot, path, None)?;
            let camera_from_base = args.camera_pose(robot, &frame)?;
            let mask = args.mask(&frame)?;
            let obs = observation(&frame, mask.as_deref(), camera_from_base);
            let t = std::time::Instant::now();
            let est = match &previous {
                Some(p) => estimator.track(&obs, p),
                None => estimator.estimate(&obs),
            }
            .with_context(|| format!("estimating {}", path.display()))?;
            let elapsed = t.elapsed().as_secs_f64() * 1e3;
            let score = edmpose::eval::score_frame(
                robot,
                &frame,
                &est,
                &estimator.aliases_of(&est.joints),
                elapsed,
            )?;
            Ok((est, elapsed, score.joint_error_deg))
        })();
        match result {
            Ok((est, elapsed, joint_err)) => {
                let err = joint_err.iter().sum::<f64>() / joint_err.len().max(1) as f64;
                let name = path
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                println!(
                    "{name:>8} {:>14} {elapsed:>9.1} {err:>10.2} {:>7.3}",
                    est.source.as_str(),
                    est.iou_final.unwrap_or(f64::NAN)
                );
                if est.source == edmpose::Source::Reinitialized {
                    reinit += 1;
                }
                rows.push(serde_json::json!({
                    "frame": name,
                    "source": est.source.as_str(),
                    "ms": elapsed,
                    "mae_deg_all": err,
                    "joint_error_deg": joint_err,
                    "iou": est.iou_final,
                }));
                ms.push(elapsed);
                errs.push(err);
                previous = Some(est);
            }
            Err(e) => {
                skipped += 1;
                eprintln!("warning: skipping {}: {e:#}", path.display());
            }
        }
    }
    let tracked_ms: Vec<f64> = rows
        .iter()
        .filter(|r| r["source"] == "tracked")
        .filter_map(|r| r["ms"].as_f64())
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let summary = serde_json::json!({
        "frames": rows.len(),
        "skipped": skipped,
        "reinitialized": reinit,
        "mae_deg_all": mean(&errs),
        "ms_mean": mean(&ms),
        "ms_p50": percentile(&mut ms.clone(), 50.0),
        "ms_p99": percentile(&mut ms.clone(), 99.0),
        "tracked_ms_mean": mean(&tracked_ms),
    });
    println!(
        "{} frames ({skipped} skipped, {reinit} re-initialized): mean error {:.2}°, {:.1} ms per frame (p50 {:.1}, p99 {:.1}; tracked frames {:.1})",
        rows.len(),
        mean(&errs),
        mean(&ms),
        summary["ms_p50"].as_f64().unwrap_or(f64::NAN),
        summary["ms_p99"].as_f64().unwrap_or(f64::NAN),
        mean(&tracked_ms)
    );
    if let Some(path) = json_out {
        let doc = serde_json::json!({"dataset": dir.display().to_string(), "summary": summary, "frames": rows});
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

struct RenderRequest<'a> {
    frame: Option<&'a std::path::Path>,
    truth: bool,
    joints: Option<&'a [f64]>,
    held: &'a [(String, f64)],
    camera: Option<&'a std::path::Path>,
    pose: Option<&'a std::path::Path>,
    out: &'a std::path::Path,
    overlay: Option<&'a std::path::Path>,
    renderer: edmpose::render::BackendKind,
}

fn render(robot: &Robot, req: RenderRequest) -> Result<()> {
    let (q, held, camera_from_base, intrinsics, frame) = match req.frame {
        Some(path) => {
            if !req.truth {
                return Err(edmpose::Error::Input(
                    "--frame needs --truth (render the frame's ground truth)".into(),
                )
                .into());
            }
            if req.joints.is_some() || req.pose.is_some() || !req.held.is_empty() {
                return Err(edmpose::Error::Input(
                    "--frame --truth takes no --joints, --held-joint or --pose".into(),
                )
                .into());
            }
            let f = LoadedFrame::read(robot, path, req.camera)?;
            (
                f.true_joints(robot)?,
                f.true_held(robot),
                f.true_camera_from_base(robot)?,
                f.intrinsics,
                Some(f),
            )
        }
        None => {
            let (Some(joints), Some(camera), Some(pose)) = (req.joints, req.camera, req.pose)
            else {
                return Err(edmpose::Error::Input(
                    "give --frame F --truth, or --joints, --camera and --pose".into(),
                )
                .into());
            };
            let c = edmpose::dataset::read_camera_settings(camera)?;
            let m = edmpose::dataset::read_camera_pose(pose)?;
            robot.model.check_joints(joints)?;
            let intrinsics = edmpose::frame::intrinsics_from(&c);
            let mut held = robot.model.held_defaults();
            for (name, value) in req.held {
                let k = robot.model.held_index(name).ok_or_else(|| {
                    edmpose::robot::RobotError::UnknownHeldJoint {
                        joint: name.clone(),
                    }
                })?;
                held[k] = *value;
            }
            (
                joints.to_vec(),
                held,
                isometry_from_matrix(&m),
                intrinsics,
                None,
            )
        }
    };
    let (out, adapter) = edmpose::overlay::render_silhouette(
        robot,
        &intrinsics,
        &q,
        &held,
        &camera_from_base,
        req.renderer,
    )?;
    edmpose::overlay::save_png(
        &image::DynamicImage::ImageLuma8(edmpose::overlay::mask_image(&out)),
        req.out,
    )?;
    eprintln!(
        "wrote {} ({} robot pixels, {})",
        req.out.display(),
        out.area(),
        adapter
    );
    // A ground-truth render beside the frame's own mask: how well the model matches it.
    if let Some(f) = frame.as_ref().filter(|f| f.frame.mask_path().exists()) {
        let mask = edmpose::frame::read_mask(&f.frame.mask_path(), &f.intrinsics)?;
        let (mut inter, mut union) = (0usize, 0usize);
        for (&l, &m) in out.link.iter().zip(&mask) {
            inter += usize::from(l != 0 && m);
            union += usize::from(l != 0 || m);
        }
        println!(
            "IoU with {}: {:.4}",
            f.frame.mask_path().display(),
            inter as f64 / union.max(1) as f64
        );
    }
    if let Some(path) = req.overlay {
        let frame = frame.as_ref().ok_or_else(|| {
            edmpose::Error::Input("--overlay draws over a frame's RGB image: give --frame".into())
        })?;
        let rgb_path = frame.frame.rgb_path().ok_or_else(|| {
            edmpose::Error::Input(format!(
                "{}: no NNNNNN.rgb.png/jpg beside the frame",
                frame.frame.path.display()
            ))
        })?;
        let mut img = edmpose::overlay::load_rgb(&rgb_path)?;
        let model_px =
            edmpose::overlay::model_keypoints(robot, &intrinsics, &q, &camera_from_base)?;
        edmpose::overlay::draw_overlay(&mut img, &out, &frame.pixels, &model_px, &[]);
        edmpose::overlay::save_png(&image::DynamicImage::ImageRgb8(img), path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
