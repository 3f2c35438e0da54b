//! Where the paper path's time per frame goes on a dataset (issue 13: its bench reads less than
//! `eval --iterations 0 --keypoint-fit off` does): every frame loaded first, then per frame
//! the initializer run twice in a row, the first time after 16 MB of other memory traffic
//! (cold caches, as after a refinement or an image load in a real loop), the second with
//! everything still cached. `cargo run --release --example paper_path_report -- DIR`.

use edmpose::frame::LoadedFrame;
use edmpose::regress::{InitializerConfig, KeypointInput};
use edmpose::{default_robot_urdf, Robot};

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .expect("usage: paper_path_report DIR");
    let robot = Robot::load(&default_robot_urdf(), None)?;
    let frames = edmpose::dataset::list_frames(std::path::Path::new(&dir))?
        .iter()
        .map(|p| LoadedFrame::read(&robot, p, None))
        .collect::<Result<Vec<_>, _>>()?;
    let mut paper = robot.initializer(
        None,
        InitializerConfig {
            keypoint_fit: false,
            ..Default::default()
        },
    )?;
    let mut traffic = vec![0u8; 16 << 20];
    let (mut cold, mut hot) = (Vec::new(), Vec::new());
    for (k, f) in frames.iter().enumerate() {
        let input = KeypointInput {
            pixels: &f.pixels,
            intrinsics: &f.intrinsics,
            camera_from_base: None,
        };
        for (i, b) in traffic.iter_mut().enumerate() {
            *b = b.wrapping_add((i ^ k) as u8);
        }
        for times in [&mut cold, &mut hot] {
            let t = std::time::Instant::now();
            paper.estimate(std::hint::black_box(&input))?;
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    std::hint::black_box(&traffic);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    hot.sort_by(f64::total_cmp);
    let at = |q: f64| hot[((hot.len() - 1) as f64 * q) as usize];
    // The frames that take PnP's multi-start fallback stand out at several times the median.
    let slow = hot.iter().filter(|&&t| t > 2.0 * at(0.5)).count();
    println!(
        "{} frames: cold {:.1} µs, hot {:.1} µs (hot p50 {:.1}, p90 {:.1}, max {:.1}; {} over \
         twice the median)",
        frames.len(),
        mean(&cold),
        mean(&hot),
        at(0.5),
        at(0.9),
        at(1.0),
        slow
    );
    Ok(())
}
