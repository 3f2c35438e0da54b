//! `edmpose inspect` (the robot's chain, links, point set, observability) and `edmpose fk`.

use anyhow::{Context, Result};
use edmpose::robot::{forward_kinematics, load_visual_meshes, KinematicsData};
use edmpose::Robot;

pub fn fmt_limit(v: f64) -> String {
    if v.is_finite() {
        format!("{v:+.4}")
    } else {
        "∞".into()
    }
}

pub fn inspect(robot: &Robot) -> Result<()> {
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

pub fn fk(robot: &Robot, joints: &[f64], json: bool) -> Result<()> {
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
