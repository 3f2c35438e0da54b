//! The `edmpose` command line. Exit codes: 0 ok, 2 bad input, 3 internal error.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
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
}

/// An error caused by the user's input (exit code 2) rather than by edmpose (exit code 3).
fn is_input_error(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.is::<edmpose::Error>()
            || c.is::<edmpose::robot::RobotError>()
            || c.is::<edmpose::dataset::DatasetError>()
            || c.is::<edmpose::geometry::PoseError>()
            || c.is::<edmpose::geometry::point_set::PointSetError>()
    })
}

fn main() -> ExitCode {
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
