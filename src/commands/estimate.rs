//! `edmpose estimate`: one frame, printed as text or one JSON object, optionally drawn over
//! its image.

use super::{estimate_frame, observation};
use crate::args::InitArgs;
use anyhow::{Context, Result};
use edmpose::frame::{matrix_rows, LoadedFrame};
use edmpose::Robot;

pub struct EstimateRequest<'a> {
    pub frame: &'a std::path::Path,
    pub camera: Option<&'a std::path::Path>,
    pub json: bool,
    pub overlay: Option<&'a std::path::Path>,
}

pub fn estimate(robot: &Robot, args: &InitArgs, req: EstimateRequest) -> Result<()> {
    let started = std::time::Instant::now();
    let iterations = args.iterations(&[3]);
    let [n_iter] = iterations[..] else {
        return Err(edmpose::Error::Input(format!(
            "estimate takes one --iterations count, got {:?}",
            iterations
        ))
        .into());
    };
    let inits = args.inits();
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
        let mut record = edmpose::EstimateRecord::new(&estimator, &est);
        record.timing_ms.overlay = Some(overlay_ms);
        record.timing_ms.total = total_ms;
        println!("{}", serde_json::to_string(&record)?);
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
                args.solver.as_str(),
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

/// Render the estimate at the image's full resolution (full meshes) and draw its outline
/// (links an unobserved joint moves in orange), the observed keypoints and the estimate's
/// keypoints over the frame's RGB image.
pub fn draw_estimate_overlay(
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
    let mut img = crate::overlay::load_rgb(&rgb_path)?;
    let (out, _) =
        crate::overlay::render_silhouette(robot, &intrinsics, q, held, camera_from_base, renderer)?;
    let model_px = crate::overlay::model_keypoints(robot, &intrinsics, q, camera_from_base)?;
    let uncertain = crate::overlay::uncertain_links(&robot.model, observed);
    crate::overlay::draw_overlay(&mut img, &out, &frame.pixels, &model_px, &uncertain);
    crate::overlay::save_png(&image::DynamicImage::ImageRgb8(img), path)?;
    Ok(())
}
