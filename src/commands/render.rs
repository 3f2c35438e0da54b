//! `edmpose render`: a silhouette mask of a frame's ground truth or of given joints and pose.

use anyhow::Result;
use edmpose::frame::{isometry_from_matrix, LoadedFrame};
use edmpose::Robot;

pub struct RenderRequest<'a> {
    pub frame: Option<&'a std::path::Path>,
    pub truth: bool,
    pub joints: Option<&'a [f64]>,
    pub held: &'a [(String, f64)],
    pub camera: Option<&'a std::path::Path>,
    pub pose: Option<&'a std::path::Path>,
    pub out: &'a std::path::Path,
    pub overlay: Option<&'a std::path::Path>,
    pub renderer: edmpose::render::BackendKind,
}

pub fn render(robot: &Robot, req: RenderRequest) -> Result<()> {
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
    let (out, adapter) = crate::overlay::render_silhouette(
        robot,
        &intrinsics,
        &q,
        &held,
        &camera_from_base,
        req.renderer,
    )?;
    crate::overlay::save_png(
        &image::DynamicImage::ImageLuma8(crate::overlay::mask_image(&out)),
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
        let silhouette: Vec<bool> = out.link.iter().map(|&l| l != 0).collect();
        println!(
            "IoU with {}: {:.4}",
            f.frame.mask_path().display(),
            edmpose::render::metrics::iou(&silhouette, &mask)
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
        let mut img = crate::overlay::load_rgb(&rgb_path)?;
        let model_px = crate::overlay::model_keypoints(robot, &intrinsics, &q, &camera_from_base)?;
        crate::overlay::draw_overlay(&mut img, &out, &frame.pixels, &model_px, &[]);
        crate::overlay::save_png(&image::DynamicImage::ImageRgb8(img), path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
