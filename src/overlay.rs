//! Mask PNGs and overlays (silhouette outline and keypoints drawn over the RGB image).

use std::path::Path;

use image::{GrayImage, Luma, Rgb, RgbImage};
use nalgebra::Vector2;

use edmpose::render::RenderOutput;
use edmpose::Error;

/// The rendered silhouette as a binary mask (0 / 255).
pub fn mask_image(out: &RenderOutput) -> GrayImage {
    GrayImage::from_fn(out.width, out.height, |x, y| {
        Luma([if out.is_robot(x, y) { 255 } else { 0 }])
    })
}

/// Write a PNG, naming the file in errors.
pub fn save_png(img: &image::DynamicImage, path: &Path) -> Result<(), Error> {
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

/// Read an RGB image, naming the file in errors.
pub fn load_rgb(path: &Path) -> Result<RgbImage, Error> {
    Ok(image::open(path)
        .map_err(|e| Error::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .to_rgb8())
}

/// The outline colour of links an unobserved joint moves (orange).
pub const UNCERTAIN_OUTLINE: Rgb<u8> = Rgb([255, 140, 0]);

/// Per link (model order): whether a joint that moves it is not observed (its place in the
/// image is then uncertain), for [`draw_overlay`].
pub fn uncertain_links(model: &edmpose::robot::RobotModel, observed: &[bool]) -> Vec<bool> {
    model
        .links()
        .iter()
        .map(|l| observed.iter().take(l.moved_by).any(|&o| !o))
        .collect()
}

/// Draw the silhouette's outline (green) and keypoints: `observed` as red crosses, `model`
/// (projected FK keypoints) as blue dots.
/// Links marked in `uncertain` (model order; empty: none) are outlined in
/// [`UNCERTAIN_OUTLINE`].
pub fn draw_overlay(
    base: &mut RgbImage,
    out: &RenderOutput,
    observed: &[Option<Vector2<f64>>],
    model: &[Vector2<f64>],
    uncertain: &[bool],
) {
    let (w, h) = (out.width.min(base.width()), out.height.min(base.height()));
    for y in 0..h {
        for x in 0..w {
            if !out.is_robot(x, y) {
                continue;
            }
            let edge = [(-1i32, 0i32), (1, 0), (0, -1), (0, 1)]
                .iter()
                .any(|(dx, dy)| {
                    let (nx, ny) = (x as i32 + dx, y as i32 + dy);
                    nx < 0
                        || ny < 0
                        || nx >= w as i32
                        || ny >= h as i32
                        || !out.is_robot(nx as u32, ny as u32)
                });
            if edge {
                let link = out.link[(y * out.width + x) as usize] as usize;
                let unsure = link > 0 && uncertain.get(link - 1).copied().unwrap_or(false);
                base.put_pixel(
                    x,
                    y,
                    if unsure {
                        UNCERTAIN_OUTLINE
                    } else {
                        Rgb([0, 255, 0])
                    },
                );
            }
        }
    }
    let mut put = |x: i64, y: i64, c: Rgb<u8>| {
        if x >= 0 && y >= 0 && (x as u32) < base.width() && (y as u32) < base.height() {
            base.put_pixel(x as u32, y as u32, c);
        }
    };
    for p in observed.iter().flatten() {
        let (x, y) = (p.x.round() as i64, p.y.round() as i64);
        for d in -4..=4 {
            put(x + d, y, Rgb([255, 0, 0]));
            put(x, y + d, Rgb([255, 0, 0]));
        }
    }
    for p in model {
        let (x, y) = (p.x.round() as i64, p.y.round() as i64);
        for dy in -2..=2 {
            for dx in -2..=2 {
                put(x + dx, y + dy, Rgb([0, 80, 255]));
            }
        }
    }
}

/// Render one configuration's silhouette at the camera's full resolution with the full
/// meshes on `renderer` (for masks and overlays; builds a renderer, so not for loops).
pub fn render_silhouette(
    robot: &edmpose::Robot,
    intrinsics: &edmpose::geometry::PinholeIntrinsics,
    q: &[f64],
    held: &[f64],
    camera_from_base: &nalgebra::Isometry3<f64>,
    renderer: edmpose::render::BackendKind,
) -> Result<(RenderOutput, String), Error> {
    let meshes = robot.visual_meshes()?;
    let mut renderer = edmpose::render::SilhouetteRenderer::with_backend(
        edmpose::render::RenderBackend::open(renderer)?,
        &robot.model,
        &meshes,
        intrinsics.width,
        intrinsics.height,
        1,
    )?;
    let mut out = vec![RenderOutput::new(intrinsics.width, intrinsics.height)];
    renderer.render(
        intrinsics,
        &[edmpose::render::Hypothesis::new(q, *camera_from_base).with_held(held)],
        &mut out,
        edmpose::render::Readback::Silhouette,
    )?;
    Ok((out.pop().expect("one output"), renderer.adapter()))
}

/// The keypoints of configuration `q` projected into the image.
pub fn model_keypoints(
    robot: &edmpose::Robot,
    intrinsics: &edmpose::geometry::PinholeIntrinsics,
    q: &[f64],
    camera_from_base: &nalgebra::Isometry3<f64>,
) -> Result<Vec<Vector2<f64>>, Error> {
    let mut data = edmpose::robot::KinematicsData::new(&robot.model);
    edmpose::robot::forward_kinematics(&robot.model, &mut data, q)?;
    Ok(robot
        .keypoint_links
        .iter()
        .map(|&l| intrinsics.project(&(camera_from_base * data.link_origin(l))))
        .collect())
}
