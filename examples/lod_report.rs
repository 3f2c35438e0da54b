//! How far the simplified meshes' silhouettes move from the full meshes' on a dataset's
//! ground-truth poses: `cargo run --release --example lod_report -- DIR [RATIO] [WIDTH HEIGHT]`.

use edmpose::frame::LoadedFrame;
use edmpose::render::metrics::{boundary_distance, iou};
use edmpose::render::{
    simplify_meshes, GpuContext, Hypothesis, Readback, RenderOutput, SilhouetteRenderer,
};
use edmpose::robot::load_visual_meshes;
use edmpose::{default_robot_urdf, Robot};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("usage: lod_report DIR [RATIO] [W H]"));
    let ratio: f32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(0.15);
    let w: u32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(320);
    let h: u32 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(240);
    let robot = Robot::load(&default_robot_urdf(), None)?;
    let full = load_visual_meshes(&robot.model)?;
    let lod = simplify_meshes(&full, ratio);
    let count =
        |m: &[edmpose::robot::LinkMesh]| m.iter().map(|x| x.triangle_count()).sum::<usize>();
    let mut rf = SilhouetteRenderer::new(GpuContext::new()?, &robot.model, &full, w, h, 1)?;
    let mut rl = SilhouetteRenderer::new(GpuContext::new()?, &robot.model, &lod, w, h, 1)?;
    let (mut a, mut b) = (vec![RenderOutput::new(w, h)], vec![RenderOutput::new(w, h)]);
    let (mut ious, mut means, mut maxes) = (Vec::new(), Vec::new(), Vec::new());
    for path in edmpose::dataset::list_frames(&dir)? {
        let f = LoadedFrame::read(&robot, &path, None)?;
        let cam = f.intrinsics.scaled(w, h);
        let q = f.true_joints(&robot)?;
        let hyp = [Hypothesis {
            joints: &q,
            held: &[],
            camera_from_base: f.true_camera_from_base(&robot)?,
        }];
        rf.render(&cam, &hyp, &mut a, Readback::Depth)?;
        rl.render(&cam, &hyp, &mut b, Readback::Depth)?;
        let ma: Vec<bool> = a[0].link.iter().map(|&l| l != 0).collect();
        let mb: Vec<bool> = b[0].link.iter().map(|&l| l != 0).collect();
        ious.push(iou(&ma, &mb));
        let (mean, max) = boundary_distance(&ma, &mb, w, h);
        means.push(mean);
        maxes.push(max);
    }
    let n = ious.len() as f64;
    println!(
        "{} frames at {w}×{h}, ratio {ratio}: {} → {} triangles; IoU mean {:.4} min {:.4}; boundary distance mean {:.3} px, worst frame max {:.1} px ({})",
        ious.len(),
        count(&full),
        count(&lod),
        ious.iter().sum::<f64>() / n,
        ious.iter().cloned().fold(1.0, f64::min),
        means.iter().sum::<f64>() / n,
        maxes.iter().cloned().fold(0.0, f64::max),
        rf.adapter()
    );
    Ok(())
}
