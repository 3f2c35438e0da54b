//! The refiner's renderer: every render goes through it, checked against the limits and
//! counted, in batches that live on the stack.

use super::*;

pub(super) const BATCH: u32 = 8;

/// What a refinement cost in renders: whole-robot renders, layered ones (only the links that
/// move across their batch, drawn over a layer of the still ones rendered once per batch:
/// the CPU rasterizer's [`RenderTally`]), and the pixels they could touch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderCount {
    pub full: usize,
    pub partial: usize,
    pub pixels: u64,
}

/// The refiner's renderer, counting what it renders.
#[derive(Debug)]
pub(super) struct CountingRenderer {
    renderer: SilhouetteRenderer,
    /// The renderer's tally at the last reset.
    since: RenderTally,
}

impl CountingRenderer {
    pub(super) fn new(renderer: SilhouetteRenderer) -> Self {
        Self {
            renderer,
            since: RenderTally::default(),
        }
    }

    pub(super) fn adapter(&self) -> String {
        self.renderer.adapter()
    }

    /// The renders since the last [`Self::reset`] (or since built).
    pub(super) fn count(&self) -> RenderCount {
        let (now, since) = (self.renderer.tally(), self.since);
        RenderCount {
            full: (now.full - since.full) as usize,
            partial: (now.partial - since.partial) as usize,
            pixels: now.pixels - since.pixels,
        }
    }

    pub(super) fn reset(&mut self) {
        self.since = self.renderer.tally();
    }

    /// Render `hypotheses` after checking that each is a configuration the robot can take:
    /// every chain and held joint within its URDF limits. The searches build their candidates
    /// inside the limits; a candidate outside them is a bug in a search, reported rather than
    /// scored.
    pub(super) fn render_checked(
        &mut self,
        model: &RobotModel,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RefineError> {
        for h in hypotheses {
            let chain = model
                .joints()
                .iter()
                .zip(h.joints)
                .map(|(j, v)| (&j.name, j.limits, *v));
            let held = model
                .held_joints()
                .iter()
                .zip(h.held)
                .map(|(j, v)| (&j.name, j.limits, *v));
            if let Some((joint, limits, value)) =
                chain.chain(held).find(|(_, l, v)| !l.contains(*v))
            {
                return Err(RefineError::OutsideLimits {
                    joint: joint.clone(),
                    value,
                    lower: limits.lower_rad,
                    upper: limits.upper_rad,
                });
            }
        }
        self.render(intrinsics, hypotheses, outputs, readback)
    }

    /// Render `hypotheses` as given, counted.
    pub(super) fn render(
        &mut self,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RefineError> {
        self.renderer
            .render(intrinsics, hypotheses, outputs, readback)?;
        Ok(())
    }
}

/// Entries `range` (at most [`BATCH`]) of `states` as render hypotheses, the held joints at
/// `held`.
pub(super) fn hypotheses<'a>(
    states: &'a States,
    range: std::ops::Range<usize>,
    held: &'a [f64],
) -> Batch<'a> {
    let mut b = Batch::default();
    for k in range {
        b.push(Hypothesis::new(states.joints(k), states.pose(k)).with_held(held));
    }
    b
}

/// Up to [`BATCH`] hypotheses on the stack.
pub(super) struct Batch<'a> {
    hyps: [Hypothesis<'a>; BATCH as usize],
    len: usize,
}

impl Default for Batch<'_> {
    fn default() -> Self {
        Self {
            hyps: [Hypothesis {
                joints: &[],
                held: &[],
                camera_from_base: Isometry3::identity(),
            }; BATCH as usize],
            len: 0,
        }
    }
}

impl<'a> Batch<'a> {
    pub(super) fn push(&mut self, hypothesis: Hypothesis<'a>) {
        self.hyps[self.len] = hypothesis;
        self.len += 1;
    }

    pub(super) fn as_slice(&self) -> &[Hypothesis<'a>] {
        &self.hyps[..self.len]
    }
}
