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

impl std::ops::AddAssign for RenderCount {
    fn add_assign(&mut self, other: RenderCount) {
        self.full += other.full;
        self.partial += other.partial;
        self.pixels += other.pixels;
    }
}

impl RenderCount {
    /// The renders made between `earlier` and `self` (two readings of one counter).
    pub fn since(self, earlier: RenderCount) -> RenderCount {
        RenderCount {
            full: self.full - earlier.full,
            partial: self.partial - earlier.partial,
            pixels: self.pixels - earlier.pixels,
        }
    }
}

/// The refiner's renderers, counting what they render: the one at the refinement's
/// resolution, and one at the observed image's own (CPU, full meshes, built at the first call
/// for a window size) for the decisions taken there.
#[derive(Debug)]
pub(super) struct CountingRenderer {
    renderer: SilhouetteRenderer,
    /// The renderer's tally at the last reset.
    since: RenderTally,
    native: Option<SilhouetteRenderer>,
    native_since: RenderTally,
    native_outputs: Vec<RenderOutput>,
    /// The full meshes the native renderer is built from (shared: the caller's own, not a
    /// copy per refiner).
    meshes: std::sync::Arc<Vec<LinkMesh>>,
    /// Its threads (as [`RefineConfig::cpu_threads`]).
    native_threads: usize,
}

impl CountingRenderer {
    /// `full`: the visual meshes as they are, for the native renderer (at the image's
    /// resolution the simplified ones are off by a pixel or two where the twins differ).
    /// `native_threads`: the native renderer's CPU threads (0: one per core).
    pub(super) fn new(
        renderer: SilhouetteRenderer,
        full: std::sync::Arc<Vec<LinkMesh>>,
        native_threads: usize,
    ) -> Self {
        Self {
            renderer,
            since: RenderTally::default(),
            native: None,
            native_since: RenderTally::default(),
            native_outputs: Vec::new(),
            meshes: full,
            native_threads,
        }
    }

    pub(super) fn adapter(&self) -> String {
        self.renderer.adapter()
    }

    /// The renders since the last [`Self::reset`] (or since built).
    pub(super) fn count(&self) -> RenderCount {
        let (now, since) = (self.renderer.tally(), self.since);
        let (nat, nat_since) = match &self.native {
            Some(r) => (r.tally(), self.native_since),
            None => (RenderTally::default(), RenderTally::default()),
        };
        RenderCount {
            full: (now.full - since.full + nat.full - nat_since.full) as usize,
            partial: (now.partial - since.partial + nat.partial - nat_since.partial) as usize,
            pixels: now.pixels - since.pixels + nat.pixels - nat_since.pixels,
        }
    }

    pub(super) fn reset(&mut self) {
        self.since = self.renderer.tally();
        if let Some(r) = &self.native {
            self.native_since = r.tally();
        }
    }

    /// Render `hypotheses` (within the limits, as [`Self::render_checked`] checks) at the
    /// image's own resolution, `intrinsics` unscaled, link only; the outputs are returned.
    pub(super) fn render_native(
        &mut self,
        model: &RobotModel,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
    ) -> Result<&[RenderOutput], RefineError> {
        check_limits(model, hypotheses)?;
        let size = (intrinsics.width, intrinsics.height);
        if self.native.as_ref().is_none_or(|r| r.size() != size) {
            let r = SilhouetteRenderer::with_backend(
                RenderBackend::Cpu {
                    threads: self.native_threads,
                },
                model,
                &self.meshes,
                size.0,
                size.1,
                BATCH,
            )?;
            self.native_since = r.tally();
            self.native = Some(r);
            self.native_outputs = (0..BATCH)
                .map(|_| RenderOutput::new(size.0, size.1))
                .collect();
        }
        let n = hypotheses.len();
        let r = self.native.as_mut().expect("built above");
        r.render(
            intrinsics,
            hypotheses,
            &mut self.native_outputs[..n],
            Readback::Coverage,
        )?;
        Ok(&self.native_outputs[..n])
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
        check_limits(model, hypotheses)?;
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

/// Every hypothesis a configuration the robot can take: each chain and held joint within its
/// URDF limits.
fn check_limits(model: &RobotModel, hypotheses: &[Hypothesis]) -> Result<(), RefineError> {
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
        if let Some((joint, limits, value)) = chain.chain(held).find(|(_, l, v)| !l.contains(*v)) {
            return Err(RefineError::OutsideLimits {
                joint: joint.clone(),
                value,
                lower: limits.lower_rad,
                upper: limits.upper_rad,
            });
        }
    }
    Ok(())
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
