//! `edmpose synth-sequence`: a synthetic DREAM-format video for tracking.

use anyhow::Result;
use edmpose::frame::LoadedFrame;
use edmpose::Robot;

/// What `synth-sequence` was asked for.
pub struct SynthRequest<'a> {
    pub like: &'a std::path::Path,
    pub out: &'a std::path::Path,
    pub frames: usize,
    pub amplitude_deg: f64,
    pub period: f64,
    /// The noise's seed with `--noisy`.
    pub noise_seed: Option<u64>,
}

/// Write the sequence `req` asks for.
pub fn synth_sequence(robot: &Robot, req: SynthRequest) -> Result<()> {
    let SynthRequest {
        frames,
        amplitude_deg,
        period,
        ..
    } = req;

    let f = LoadedFrame::read(robot, req.like, None)?;
    if frames == 0 || period.is_nan() || period <= 0.0 || !amplitude_deg.is_finite() {
        return Err(edmpose::Error::Input(
            "--frames must be positive, --period positive, --amplitude-deg finite".into(),
        )
        .into());
    }
    let config = crate::sequence::SequenceConfig {
        frames,
        amplitude_rad: amplitude_deg.to_radians(),
        period_frames: period,
        intrinsics: f.intrinsics,
        camera_from_base: f.true_camera_from_base(robot)?,
        start: f.true_joints(robot)?,
        held: f.true_held(robot),
        camera_name: "synthetic".into(),
        noise: req.noise_seed.map(|seed| crate::sequence::SequenceNoise {
            seed,
            ..Default::default()
        }),
    };
    crate::sequence::write_sequence(robot, &config, req.out)?;
    eprintln!("wrote {frames} frames to {}", req.out.display());
    Ok(())
}
