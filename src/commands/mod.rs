//! One module per command; [`run`] dispatches a parsed command line to them, and
//! [`error_class`] maps an error to the exit code's class.

pub mod estimate;
pub mod eval;
pub mod inspect;
pub mod render;
pub mod synth;
pub mod track;
pub mod train;

use crate::args::{Cli, Command};
use anyhow::Result;
use edmpose::frame::LoadedFrame;
use edmpose::Robot;

/// Whose fault an error is, from the first edmpose error in its chain: input (exit code 2),
/// environment or internal (exit code 3). An error with none (an output file that cannot be
/// written, say) is the environment's.
pub fn error_class(e: &anyhow::Error) -> edmpose::ErrorClass {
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

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Inspect { robot } => inspect::inspect(&robot.load()?),
        Command::Fk {
            robot,
            joints,
            json,
        } => inspect::fk(&robot.load()?, &joints, json),
        Command::Estimate {
            robot,
            init,
            frame,
            camera,
            json,
            overlay,
        } => estimate::estimate(
            &robot.load()?,
            &init,
            estimate::EstimateRequest {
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
            mask_iou,
        } => eval::eval(
            &robot.load()?,
            &init,
            &dataset,
            eval::EvalOutputs {
                json: json.as_deref(),
                plot: plot.as_deref(),
                plot_calibration: plot_calibration.as_deref(),
                max_frames,
                jobs,
                mask_iou,
            },
        ),
        Command::Track {
            robot,
            init,
            dataset,
            track_iterations,
            json,
        } => track::track(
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
        } => synth::synth_sequence(
            &robot.load()?,
            synth::SynthRequest {
                like: &like,
                out: &out,
                frames,
                amplitude_deg,
                period,
                noise_seed: noisy.then_some(seed),
            },
        ),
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
        } => render::render(
            &robot.load()?,
            render::RenderRequest {
                renderer: renderer.into(),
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
                features: features.into(),
                samples,
                epochs,
                seed,
                progress: true,
                ..Default::default()
            };
            train::train(&robot.load()?, &cfg, &out)
        }
    }
}

/// A frame as the estimator sees it (the camera pose only when `--camera-pose` asks).
pub fn observation<'a>(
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
pub fn estimate_frame(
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
