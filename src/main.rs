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
    /// Render-and-compare iterations (0: the initializer only); eval takes a list (`0,1,3`).
    #[arg(long, default_value = "0")]
    iterations: String,
    /// Observed robot mask (PNG, nonzero = robot; default `NNNNNN.mask.png` beside the frame
    /// when it exists; without one the refinement fits the keypoints alone).
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Move the mask down by this many pixel rows before use. The shared dev sets' pybullet
    /// masks sit one row above the exact pinhole: pass 1 for them.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    mask_row_offset: i32,
}

impl InitArgs {
    fn iterations(&self) -> Result<Vec<usize>> {
        let v: Vec<usize> = self
            .iterations
            .split(',')
            .map(|s| s.trim().parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|e| edmpose::Error::Input(format!("--iterations {}: {e}", self.iterations)))?;
        Ok(v)
    }

    fn initializer(&self, robot: &Robot) -> Result<edmpose::regress::Initializer> {
        let config = edmpose::regress::InitializerConfig {
            keypoint_fit: self.keypoint_fit == "on",
            ..Default::default()
        };
        Ok(robot.initializer(self.weights.as_deref(), config)?)
    }

    /// The refiner, when any iteration count is positive.
    fn refiner(
        &self,
        robot: &Robot,
        init: &edmpose::regress::Initializer,
        iterations: &[usize],
    ) -> Result<Option<edmpose::refine::Refiner>> {
        if iterations.iter().all(|&k| k == 0) {
            return Ok(None);
        }
        Ok(Some(robot.refiner(init, Default::default())?))
    }

    /// The frame's mask: `--mask`, else the one beside the frame if it exists.
    fn mask(&self, frame: &LoadedFrame) -> Result<Option<Vec<bool>>> {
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
        Ok(Some(edmpose::frame::read_mask(
            &path,
            &frame.intrinsics,
            self.mask_row_offset,
        )?))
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

/// An error caused by the user's input (exit code 2) rather than by edmpose (exit code 3).
fn is_input_error(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.is::<edmpose::Error>()
            || c.is::<edmpose::robot::RobotError>()
            || c.is::<edmpose::dataset::DatasetError>()
            || c.is::<edmpose::geometry::PoseError>()
            || c.is::<edmpose::geometry::point_set::PointSetError>()
            || c.is::<edmpose::render::RenderError>()
            || c.is::<edmpose::regress::InitError>()
            || c.is::<edmpose::regress::MlpError>()
            || c.is::<edmpose::refine::RefineError>()
    })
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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(if is_input_error(&e) { 2 } else { 3 })
        }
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
        } => estimate(&robot.load()?, &init, &frame, camera.as_deref(), json),
        Command::Eval {
            robot,
            init,
            dataset,
            json,
        } => eval(&robot.load()?, &init, &dataset, json.as_deref()),
        Command::Render {
            robot,
            frame,
            truth,
            joints,
            camera,
            pose,
            out,
            overlay,
        } => render(
            &robot.load()?,
            RenderRequest {
                frame: frame.as_deref(),
                truth,
                joints: joints.as_deref(),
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
        for (name, v) in model.held_joints() {
            println!("  {name:<28} {v}");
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

/// Joints, pose, the refiner's report (None for 0 iterations) and the refinement's ms.
type IterationResult = (
    Vec<f64>,
    nalgebra::Isometry3<f64>,
    Option<edmpose::refine::RefineReport>,
    f64,
);

/// One frame through the initializer and, for each positive iteration count, the refiner.
struct FrameRun {
    init: edmpose::regress::InitialEstimate,
    init_ms: f64,
    /// Per requested iteration count: joints, pose, report (None for 0), refine ms.
    results: Vec<IterationResult>,
}

fn run_frame(
    robot: &Robot,
    args: &InitArgs,
    init: &mut edmpose::regress::Initializer,
    refiner: &mut Option<edmpose::refine::Refiner>,
    frame: &LoadedFrame,
    iterations: &[usize],
) -> Result<FrameRun> {
    let camera_from_base = args.camera_pose(robot, frame)?;
    let t0 = std::time::Instant::now();
    let est = init
        .estimate(&edmpose::regress::KeypointInput {
            pixels: &frame.pixels,
            intrinsics: &frame.intrinsics,
            camera_from_base,
        })
        .with_context(|| format!("estimating {}", frame.frame.path.display()))?;
    let init_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mask = if iterations.iter().any(|&k| k > 0) {
        args.mask(frame)?
    } else {
        None
    };
    let mut results = Vec::with_capacity(iterations.len());
    for &k in iterations {
        if k == 0 {
            results.push((est.joints.clone(), est.camera_from_base, None, 0.0));
            continue;
        }
        let r = refiner
            .as_mut()
            .expect("built when an iteration count is positive");
        let t1 = std::time::Instant::now();
        let report = r.refine(
            &edmpose::refine::Observation {
                mask: mask.as_deref(),
                pixels: &frame.pixels,
                intrinsics: &frame.intrinsics,
                camera_known: camera_from_base.is_some(),
            },
            &est.joints,
            &est.camera_from_base,
            k,
        )?;
        let ms = t1.elapsed().as_secs_f64() * 1e3;
        results.push((
            report.joints.clone(),
            report.camera_from_base,
            Some(report),
            ms,
        ));
    }
    Ok(FrameRun {
        init: est,
        init_ms,
        results,
    })
}

fn estimate(
    robot: &Robot,
    args: &InitArgs,
    frame_path: &std::path::Path,
    camera: Option<&std::path::Path>,
    json: bool,
) -> Result<()> {
    let started = std::time::Instant::now();
    let iterations = args.iterations()?;
    let n_iter = iterations.iter().max().copied().unwrap_or(0);
    let mut init = args.initializer(robot)?;
    let mut refiner = args.refiner(robot, &init, &[n_iter])?;
    let frame = LoadedFrame::read(robot, frame_path, camera)?;
    let run = run_frame(robot, args, &mut init, &mut refiner, &frame, &[n_iter])?;
    let (joints, pose, report, refine_ms) = &run.results[0];
    let total_ms = started.elapsed().as_secs_f64() * 1e3;
    let names = robot.model.joint_names();
    // After refinement every chain joint is estimated from the silhouette too.
    let observed_flags: Vec<bool> = match report {
        Some(r) if r.used_mask => vec![true; names.len()],
        _ => run.init.observed.clone(),
    };
    if json {
        let mut jmap = serde_json::Map::new();
        for (n, v) in names.iter().zip(joints) {
            jmap.insert(n.to_string(), serde_json::json!(v));
        }
        let observed: Vec<&str> = names
            .iter()
            .zip(&observed_flags)
            .filter(|(_, &o)| o)
            .map(|(n, _)| *n)
            .collect();
        let mut out = serde_json::json!({
            "joints": jmap,
            "camera_from_base": matrix_rows(pose),
            "observed_joints": observed,
            "iterations": n_iter,
            "timing_ms": {"initializer": run.init_ms, "refine": refine_ms, "total": total_ms},
        });
        if let Some(r) = report {
            out["objective"] = serde_json::json!(r.objective);
            out["iou"] = serde_json::json!({"initial": r.iou_initial, "final": r.iou_final});
            out["refined_on"] = serde_json::json!(if r.used_mask {
                "mask+keypoints"
            } else {
                "keypoints only (no mask)"
            });
        }
        println!("{out}");
    } else {
        println!("frame      {}", frame_path.display());
        println!(
            "camera     {}",
            if args.camera_pose.is_some() {
                "calibrated (given)"
            } else {
                "unknown (estimated)"
            }
        );
        println!("joint                      rad        deg   ");
        for ((n, v), o) in names.iter().zip(joints).zip(&observed_flags) {
            println!(
                "  {n:<22} {v:+9.4} {:+9.2}   {}",
                v.to_degrees(),
                if *o {
                    "observed"
                } else {
                    "not observed (default)"
                }
            );
        }
        println!("camera_from_base");
        for row in matrix_rows(pose) {
            println!(
                "  [{:+.6}, {:+.6}, {:+.6}, {:+.6}]",
                row[0], row[1], row[2], row[3]
            );
        }
        println!(
            "initializer: keypoint reprojection {:.2} px over {} hypotheses, {:.2} ms",
            run.init.reprojection_rms_px, run.init.hypotheses, run.init_ms
        );
        if let Some(r) = report {
            println!(
                "refinement:  {n_iter} iterations on {}, objective {:.1} → {:.1}, IoU {:.3} → {:.3}, {:.1} ms",
                if r.used_mask { "mask + keypoints" } else { "keypoints only (no mask)" },
                r.objective[0],
                r.objective.last().copied().unwrap_or(f64::NAN),
                r.iou_initial,
                r.iou_final,
                refine_ms
            );
        }
        println!("total {total_ms:.1} ms");
    }
    Ok(())
}

fn eval(
    robot: &Robot,
    args: &InitArgs,
    datasets: &[PathBuf],
    json_out: Option<&std::path::Path>,
) -> Result<()> {
    let iterations = args.iterations()?;
    let mut init = args.initializer(robot)?;
    let mut refiner = args.refiner(robot, &init, &iterations)?;
    let mut out_sets = Vec::new();
    for dir in datasets {
        let frames = edmpose::dataset::list_frames(dir)?;
        let mut scores: Vec<Vec<edmpose::eval::FrameScore>> = vec![Vec::new(); iterations.len()];
        let mut skipped = 0;
        for path in &frames {
            let result = (|| -> Result<Vec<edmpose::eval::FrameScore>> {
                let frame = LoadedFrame::read(robot, path, None)?;
                let run = run_frame(robot, args, &mut init, &mut refiner, &frame, &iterations)?;
                let mut out = Vec::with_capacity(iterations.len());
                for (joints, pose, report, ms) in &run.results {
                    let aliases: Vec<Vec<f64>> = init
                        .aliases()
                        .iter()
                        .map(|&a| init.apply_alias(joints, a))
                        .collect();
                    let observed = match report {
                        Some(r) if r.used_mask => vec![true; robot.model.dof()],
                        _ => run.init.observed.clone(),
                    };
                    out.push(edmpose::eval::score_frame(
                        robot,
                        &frame,
                        joints,
                        &aliases,
                        pose,
                        &observed,
                        run.init_ms + ms,
                    )?);
                }
                Ok(out)
            })();
            match result {
                Ok(s) => {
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
        let observed = init.observed_joints(args.camera_pose.is_some());
        let rows: Vec<_> = iterations
            .iter()
            .zip(&scores)
            .map(|(&k, s)| edmpose::eval::aggregate(robot, k, s))
            .collect();
        print_table(robot, dir, scores[0].len(), skipped, &observed, &rows);
        out_sets.push(serde_json::json!({
            "path": dir.display().to_string(),
            "frames": scores[0].len(),
            "skipped": skipped,
            "results": rows,
        }));
    }
    if let Some(path) = json_out {
        let doc = serde_json::json!({ "datasets": out_sets });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn print_table(
    robot: &Robot,
    dir: &std::path::Path,
    frames: usize,
    skipped: usize,
    observed: &[bool],
    rows: &[edmpose::eval::ResultRow],
) {
    println!("\n{}: {frames} frames ({skipped} skipped)", dir.display());
    let names = robot.model.joint_names();
    let short: Vec<String> = names
        .iter()
        .zip(observed)
        .map(|(n, o)| {
            format!(
                "{}{}",
                n.rsplit('_').next().unwrap_or(n),
                if *o { "" } else { "*" }
            )
        })
        .collect();
    print!("{:>5}", "iter");
    for s in &short {
        print!(" {s:>8}");
    }
    println!(
        " {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "observed", "all", "top50", "alias", "ADD mm", "ms"
    );
    for r in rows {
        print!("{:>5}", r.iterations);
        for n in &names {
            print!(" {:>8.2}", r.mae_deg[*n].as_f64().unwrap_or(f64::NAN));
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
    println!(
        "(mean absolute error, degrees; * = not observed by the input; alias = observed error \
         up to the exact keypoint aliases)"
    );
}

struct RenderRequest<'a> {
    frame: Option<&'a std::path::Path>,
    truth: bool,
    joints: Option<&'a [f64]>,
    camera: Option<&'a std::path::Path>,
    pose: Option<&'a std::path::Path>,
    out: &'a std::path::Path,
    overlay: Option<&'a std::path::Path>,
}

fn render(robot: &Robot, req: RenderRequest) -> Result<()> {
    let (q, camera_from_base, intrinsics, frame) = match req.frame {
        Some(path) => {
            if !req.truth {
                return Err(edmpose::Error::Input(
                    "--frame needs --truth (render the frame's ground truth)".into(),
                )
                .into());
            }
            if req.joints.is_some() || req.pose.is_some() {
                return Err(edmpose::Error::Input(
                    "--frame --truth takes no --joints or --pose".into(),
                )
                .into());
            }
            let f = LoadedFrame::read(robot, path, req.camera)?;
            (
                f.true_joints(robot)?,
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
            (joints.to_vec(), isometry_from_matrix(&m), intrinsics, None)
        }
    };
    let meshes = load_visual_meshes(&robot.model)?;
    let ctx = edmpose::render::GpuContext::new()?;
    let mut renderer = edmpose::render::SilhouetteRenderer::new(
        ctx,
        &robot.model,
        &meshes,
        intrinsics.width,
        intrinsics.height,
        1,
    )?;
    let mut out = vec![edmpose::render::RenderOutput::new(
        intrinsics.width,
        intrinsics.height,
    )];
    renderer.render(
        &intrinsics,
        &[edmpose::render::Hypothesis {
            joints: &q,
            camera_from_base,
        }],
        &mut out,
        edmpose::render::Readback::Silhouette,
    )?;
    edmpose::overlay::save_png(
        &image::DynamicImage::ImageLuma8(edmpose::overlay::mask_image(&out[0])),
        req.out,
    )?;
    eprintln!(
        "wrote {} ({} robot pixels, {})",
        req.out.display(),
        out[0].area(),
        renderer.adapter()
    );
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
        let mut data = KinematicsData::new(&robot.model);
        forward_kinematics(&robot.model, &mut data, &q)?;
        let model_px: Vec<_> = robot
            .keypoint_links
            .iter()
            .map(|&l| intrinsics.project(&(camera_from_base * data.link_origin(l))))
            .collect();
        edmpose::overlay::draw_overlay(&mut img, &out[0], &frame.pixels, &model_px);
        edmpose::overlay::save_png(&image::DynamicImage::ImageRgb8(img), path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
