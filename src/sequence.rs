//! Synthetic video sequences in DREAM format, for tracking: a smooth joint trajectory seen by
//! a fixed camera, each frame's mask rendered by this project's renderer (full meshes) and
//! its keypoints projected exactly. A tracking test or benchmark needs consecutive frames,
//! which the shared dev sets (independent poses) do not have.

use std::path::Path;

use edmpose::geometry::PinholeIntrinsics;
use edmpose::render::{
    BackendKind, Hypothesis, Readback, RenderBackend, RenderOutput, SilhouetteRenderer,
};
use edmpose::robot::{forward_kinematics, KinematicsData};
use nalgebra::Isometry3;

use edmpose::frame::matrix_rows;
use edmpose::rng::SplitMix64;
use edmpose::{Error, Robot};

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
    /// Corrupt the evidence like the noisy dev sets (`None`: exact keypoints and masks).
    pub noise: Option<SequenceNoise>,
}

/// Evidence corruption like a real pipeline's (and the shared `*-noisy` sets'): keypoint
/// pixels with Gaussian noise; each frame's mask boundary eroded or dilated by up to
/// `boundary_px` with `dropped` of the remaining boundary pixels removed (ragged edges); a
/// box occluder over part of the robot in `occluded` of the frames, cut from the mask and
/// drawn into the image. Seeded: the same seed writes the same sequence.
#[derive(Debug, Clone, Copy)]
pub struct SequenceNoise {
    pub seed: u64,
    pub keypoint_px: f64,
    pub boundary_px: u32,
    pub dropped: f64,
    pub occluded: f64,
}

impl Default for SequenceNoise {
    /// The noisy dev sets' settings: σ 2.5 px, up to 2 px, 30 %, 20 %.
    fn default() -> Self {
        Self {
            seed: 0,
            keypoint_px: 2.5,
            boundary_px: 2,
            dropped: 0.3,
            occluded: 0.2,
        }
    }
}

/// One 4-neighbour erosion (`grow = false`) or dilation of a `w`×`h` mask.
fn morph(mask: &mut [bool], scratch: &mut Vec<bool>, w: usize, h: usize, grow: bool) {
    scratch.clear();
    scratch.extend_from_slice(mask);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let n = [
                (x > 0).then(|| scratch[i - 1]),
                (x + 1 < w).then(|| scratch[i + 1]),
                (y > 0).then(|| scratch[i - w]),
                (y + 1 < h).then(|| scratch[i + w]),
            ];
            if grow {
                mask[i] = scratch[i] || n.iter().flatten().any(|&v| v);
            } else {
                mask[i] = scratch[i] && n.iter().flatten().all(|&v| v);
            }
        }
    }
}

/// Corrupt one frame's mask in place (see [`SequenceNoise`]); returns the occluder's box
/// `(x0, y0, x1, y1)` when there is one.
fn corrupt_mask(
    mask: &mut [bool],
    w: usize,
    h: usize,
    noise: &SequenceNoise,
    rng: &mut SplitMix64,
) -> Option<(usize, usize, usize, usize)> {
    let mut scratch = Vec::with_capacity(mask.len());
    let r = (rng.next_u64() % (2 * u64::from(noise.boundary_px) + 1)) as i64
        - i64::from(noise.boundary_px);
    for _ in 0..r.unsigned_abs() {
        morph(mask, &mut scratch, w, h, r > 0);
    }
    scratch.clear();
    scratch.extend_from_slice(mask);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let edge = scratch[i]
                && ((x > 0 && !scratch[i - 1])
                    || (x + 1 < w && !scratch[i + 1])
                    || (y > 0 && !scratch[i - w])
                    || (y + 1 < h && !scratch[i + w]));
            if edge && rng.next_f64() < noise.dropped {
                mask[i] = false;
            }
        }
    }
    if rng.next_f64() >= noise.occluded {
        return None;
    }
    // A box a fifth to two fifths of the robot's extent, somewhere over it.
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for y in 0..h {
        for x in 0..w {
            if mask[y * w + x] {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
    }
    if x1 < x0 || y1 < y0 {
        return None;
    }
    let (bw, bh) = (x1 - x0 + 1, y1 - y0 + 1);
    let (ow, oh) = (
        ((0.2 + 0.2 * rng.next_f64()) * bw as f64) as usize + 1,
        ((0.2 + 0.2 * rng.next_f64()) * bh as f64) as usize + 1,
    );
    let ox = x0 + (rng.next_f64() * (bw.saturating_sub(ow) + 1) as f64) as usize;
    let oy = y0 + (rng.next_f64() * (bh.saturating_sub(oh) + 1) as f64) as usize;
    let (ex, ey) = ((ox + ow).min(w), (oy + oh).min(h));
    for y in oy..ey {
        for x in ox..ex {
            mask[y * w + x] = false;
        }
    }
    Some((ox, oy, ex, ey))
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
    let meshes = robot.visual_meshes()?;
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
    let mut rng = SplitMix64(config.noise.map_or(0, |n| n.seed) ^ 0x5eed_5e9e_0f00_0001);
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
                let mut px = intr.project(&c);
                if let Some(n) = &config.noise {
                    px.x += n.keypoint_px * rng.normal();
                    px.y += n.keypoint_px * rng.normal();
                }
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
        let mut mask = crate::overlay::mask_image(&render[0]);
        let mut occluder = None;
        if let Some(n) = &config.noise {
            let (w, h) = (intr.width as usize, intr.height as usize);
            let mut m: Vec<bool> = mask.pixels().map(|p| p.0[0] != 0).collect();
            occluder = corrupt_mask(&mut m, w, h, n, &mut rng);
            mask = image::GrayImage::from_fn(intr.width, intr.height, |x, y| {
                image::Luma([if m[y as usize * w + x as usize] {
                    255
                } else {
                    0
                }])
            });
        }
        crate::overlay::save_png(
            &image::DynamicImage::ImageLuma8(mask.clone()),
            &stem.with_extension("mask.png"),
        )?;
        let rgb = image::RgbImage::from_fn(intr.width, intr.height, |x, y| {
            let (xu, yu) = (x as usize, y as usize);
            if occluder.is_some_and(|(x0, y0, x1, y1)| xu >= x0 && xu < x1 && yu >= y0 && yu < y1) {
                image::Rgb([90, 60, 40])
            } else if mask.get_pixel(x, y).0[0] != 0 {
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
