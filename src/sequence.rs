//! Synthetic video sequences in DREAM format, for tracking: a smooth joint trajectory seen by
//! a fixed camera, each frame's mask rendered by this project's renderer (full meshes) and
//! its keypoints projected exactly. A tracking test or benchmark needs consecutive frames,
//! which the shared dev sets (independent poses) do not have.

use std::path::Path;

use edmpose_geometry::PinholeIntrinsics;
use edmpose_render::{
    BackendKind, Hypothesis, Readback, RenderBackend, RenderOutput, SilhouetteRenderer,
};
use edmpose_robot::{forward_kinematics, load_visual_meshes, KinematicsData};
use nalgebra::Isometry3;

use crate::frame::matrix_rows;
use crate::{Error, Robot};

/// What to generate.
#[derive(Debug, Clone)]
pub struct SequenceConfig {
    pub frames: usize,
    /// Joint motion: each joint swings by up to this much (radians) about its start…
    pub amplitude_rad: f64,
    /// …with this period in frames (each joint at its own phase).
    pub period_frames: f64,
    pub intrinsics: PinholeIntrinsics,
    pub camera_from_base: Isometry3<f64>,
    /// Joints of frame 0 (clamped into the limits with a margin for the swing).
    pub start: Vec<f64>,
    /// Held (off-chain) joints, fixed over the sequence, in the model's order (empty: their
    /// defaults); written into every frame's `sim_state`.
    pub held: Vec<f64>,
    /// The camera settings' `name`.
    pub camera_name: String,
}

/// The joints of frame `k`.
pub fn trajectory(robot: &Robot, config: &SequenceConfig, k: usize) -> Vec<f64> {
    let t = k as f64 / config.period_frames * std::f64::consts::TAU;
    robot
        .model
        .joints()
        .iter()
        .zip(&config.start)
        .enumerate()
        .map(|(i, (j, &q0))| {
            let l = j.limits;
            let (lo, hi) = if l.is_bounded() {
                (l.lower_rad, l.upper_rad)
            } else {
                (-std::f64::consts::PI, std::f64::consts::PI)
            };
            let a = config.amplitude_rad.min(0.45 * (hi - lo));
            let centre = q0.clamp(lo + a, hi - a);
            centre + a * (t + 1.3 * i as f64).sin()
        })
        .collect()
}

/// Write `config.frames` frames (`NNNNNN.json`, `.mask.png`, `.rgb.png`) and
/// `_camera_settings.json` into `out`.
pub fn write_sequence(robot: &Robot, config: &SequenceConfig, out: &Path) -> Result<(), Error> {
    let io = |e: std::io::Error| Error::Input(format!("{}: {e}", out.display()));
    std::fs::create_dir_all(out).map_err(io)?;
    let intr = config.intrinsics;
    let settings = serde_json::json!({
        "camera_settings": [{
            "name": config.camera_name,
            "intrinsic_settings": {
                "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "s": 0,
                "resolution": {"width": intr.width, "height": intr.height},
            },
            "captured_image_size": {"width": intr.width, "height": intr.height},
        }]
    });
    std::fs::write(
        out.join("_camera_settings.json"),
        serde_json::to_string_pretty(&settings).expect("json") + "\n",
    )
    .map_err(io)?;
    let meshes = load_visual_meshes(&robot.model)?;
    let mut renderer = SilhouetteRenderer::with_backend(
        RenderBackend::open(BackendKind::Auto)?,
        &robot.model,
        &meshes,
        intr.width,
        intr.height,
        1,
    )?;
    let mut render = vec![RenderOutput::new(intr.width, intr.height)];
    let mut data = KinematicsData::new(&robot.model);
    let names = robot.model.joint_names();
    for k in 0..config.frames {
        let q = trajectory(robot, config, k);
        data.set_held(&robot.model, &config.held)?;
        forward_kinematics(&robot.model, &mut data, &q)?;
        let keypoints: Vec<_> = robot
            .keypoints
            .keypoints
            .iter()
            .zip(&robot.keypoint_links)
            .map(|(kp, &l)| {
                let c = config.camera_from_base * data.link_origin(l);
                let px = intr.project(&c);
                serde_json::json!({
                    "name": kp.name,
                    "location": [c.x, c.y, c.z],
                    "projected_location": [px.x, px.y],
                })
            })
            .collect();
        let base = config.camera_from_base.translation.vector;
        let frame = serde_json::json!({
            "objects": [{
                "class": robot.model.name(),
                "name": robot.model.name(),
                "location": [base.x, base.y, base.z],
                "keypoints": keypoints,
                "camera_from_base": matrix_rows(&config.camera_from_base),
            }],
            "sim_state": {
                "joints": names
                    .iter()
                    .zip(&q)
                    .map(|(n, v)| serde_json::json!({"name": n, "position": v}))
                    .chain(
                        robot
                            .model
                            .held_joints()
                            .iter()
                            .zip(&data.held)
                            .map(|(h, v)| serde_json::json!({"name": h.name, "position": v})),
                    )
                    .collect::<Vec<_>>(),
            },
        });
        let stem = out.join(format!("{k:06}"));
        std::fs::write(
            stem.with_extension("json"),
            serde_json::to_string(&frame).expect("json") + "\n",
        )
        .map_err(io)?;
        renderer.render(
            &intr,
            &[Hypothesis::new(&q, config.camera_from_base).with_held(&config.held)],
            &mut render,
            Readback::Silhouette,
        )?;
        let mask = crate::overlay::mask_image(&render[0]);
        crate::overlay::save_png(
            &image::DynamicImage::ImageLuma8(mask.clone()),
            &stem.with_extension("mask.png"),
        )?;
        let rgb = image::RgbImage::from_fn(intr.width, intr.height, |x, y| {
            if mask.get_pixel(x, y).0[0] != 0 {
                image::Rgb([150, 150, 155])
            } else {
                image::Rgb([255, 255, 255])
            }
        });
        crate::overlay::save_png(
            &image::DynamicImage::ImageRgb8(rgb),
            &stem.with_extension("rgb.png"),
        )?;
    }
    Ok(())
}
