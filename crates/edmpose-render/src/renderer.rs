//! The batched silhouette renderer's front: [`SilhouetteRenderer`] renders on wgpu
//! ([`GpuRenderer`]) or on the CPU ([`CpuRasterizer`]) behind one call, the backend chosen by
//! [`BackendKind`] ([`RenderBackend::open`]).

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{LinkMesh, RobotModel};

use crate::cpu::CpuRasterizer;
use crate::gpu::GpuRenderer;
use crate::types::{Hypothesis, Readback, RenderOutput, RenderTally};
use crate::{GpuContext, RenderError};

/// Set when `BackendKind::Auto` found no hardware adapter (none, a software one, or one that
/// failed to open): later `Auto` opens take the CPU rasterizer without probing.
static NO_HARDWARE_ADAPTER: std::sync::OnceLock<()> = std::sync::OnceLock::new();

/// Where a [`SilhouetteRenderer`] rasterizes.
#[derive(Debug)]
pub enum RenderBackend {
    /// wgpu on the given device (a GPU, or Mesa's software Vulkan / GL).
    Gpu(Box<GpuContext>),
    /// [`CpuRasterizer`]: no driver, no per-call allocation, on `threads` threads (0: one
    /// per core, at most 8).
    Cpu { threads: usize },
}

impl RenderBackend {
    /// `gpu` opens the best adapter ([`GpuContext::new`]); `cpu` needs nothing; `auto` opens
    /// the best adapter if it is a hardware GPU ([`GpuContext::hardware`]), else (a software
    /// adapter such as lavapipe, which is slower than the CPU rasterizer, or none at all)
    /// takes the CPU rasterizer, without making a device for the software adapter, and
    /// without probing again in this process.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] (or `UnsupportedAdapter`) for `gpu` on a machine without a
    /// usable one.
    pub fn open(kind: BackendKind) -> Result<Self, RenderError> {
        Ok(match kind {
            BackendKind::Gpu => Self::Gpu(Box::new(GpuContext::new()?)),
            BackendKind::Cpu => Self::Cpu { threads: 0 },
            // Once a process has found no hardware adapter it does not look again (an
            // estimator opens two refiners, `eval` two per worker; each probe took 10–50 ms
            // on lavapipe): adapters do not appear while it runs.
            BackendKind::Auto if NO_HARDWARE_ADAPTER.get().is_some() => Self::Cpu { threads: 0 },
            BackendKind::Auto => match GpuContext::hardware() {
                Ok(Some(ctx)) => Self::Gpu(Box::new(ctx)),
                _ => {
                    let _ = NO_HARDWARE_ADAPTER.set(());
                    Self::Cpu { threads: 0 }
                }
            },
        })
    }

    /// The CPU rasterizer on `threads` threads (0: one per core) if that is the backend; a
    /// GPU as it is. For callers that run several renderers at once (one per worker), so that
    /// together they use the machine's cores once.
    pub fn with_cpu_threads(self, threads: usize) -> Self {
        match self {
            Self::Cpu { .. } => Self::Cpu { threads },
            gpu => gpu,
        }
    }
}

/// Which backend to open, as a setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendKind {
    /// wgpu on a hardware GPU, else the CPU rasterizer (see [`RenderBackend::open`]).
    #[default]
    Auto,
    Gpu,
    Cpu,
}

impl std::str::FromStr for BackendKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            other => Err(format!(
                "unknown renderer `{other}` (expected auto, gpu or cpu)"
            )),
        }
    }
}

/// Renders a robot's silhouettes on either backend; built once per robot, resolution and
/// batch capacity.
#[derive(Debug)]
pub struct SilhouetteRenderer {
    backend: Backend,
}

#[derive(Debug)]
enum Backend {
    Gpu(Box<GpuRenderer>),
    Cpu(Box<CpuRasterizer>),
}

impl SilhouetteRenderer {
    /// The wgpu renderer on `ctx` (see [`GpuRenderer::new`]).
    pub fn new(
        ctx: GpuContext,
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
    ) -> Result<Self, RenderError> {
        Self::with_backend(
            RenderBackend::Gpu(Box::new(ctx)),
            model,
            meshes,
            width,
            height,
            max_batch,
        )
    }

    /// A renderer on `backend` for `meshes` (one per link of `model`, link frame),
    /// `width × height` images, up to `max_batch` hypotheses per call.
    pub fn with_backend(
        backend: RenderBackend,
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
    ) -> Result<Self, RenderError> {
        if width == 0 || height == 0 || max_batch == 0 {
            return Err(RenderError::EmptySize {
                width,
                height,
                batch: max_batch,
            });
        }
        let backend = match backend {
            RenderBackend::Gpu(ctx) => Backend::Gpu(Box::new(GpuRenderer::new(
                *ctx, model, meshes, width, height, max_batch,
            )?)),
            RenderBackend::Cpu { threads } => Backend::Cpu(Box::new(CpuRasterizer::with_options(
                model, meshes, width, height, max_batch, threads, true,
            )?)),
        };
        Ok(Self { backend })
    }

    /// The adapter (or "CPU rasterizer"), for reports.
    pub fn adapter(&self) -> String {
        match &self.backend {
            Backend::Gpu(r) => r.adapter(),
            Backend::Cpu(r) => match r.threads() {
                1 => "CPU rasterizer (edmpose, one thread)".to_string(),
                n => format!("CPU rasterizer (edmpose, {n} threads)"),
            },
        }
    }

    pub fn size(&self) -> (u32, u32) {
        match &self.backend {
            Backend::Gpu(r) => r.size(),
            Backend::Cpu(r) => r.size(),
        }
    }

    pub fn max_batch(&self) -> u32 {
        match &self.backend {
            Backend::Gpu(r) => r.max_batch(),
            Backend::Cpu(r) => r.max_batch(),
        }
    }

    pub fn triangle_count(&self) -> usize {
        match &self.backend {
            Backend::Gpu(r) => r.triangle_count(),
            Backend::Cpu(r) => r.triangle_count(),
        }
    }

    /// What this renderer has rendered since it was built (the GPU path renders every
    /// hypothesis fully).
    pub fn tally(&self) -> RenderTally {
        match &self.backend {
            Backend::Gpu(r) => r.tally,
            Backend::Cpu(r) => r.tally(),
        }
    }

    /// Whether this renderer is the CPU rasterizer.
    pub fn is_cpu(&self) -> bool {
        matches!(self.backend, Backend::Cpu(_))
    }

    /// Render `hypotheses` (at most [`Self::max_batch`]) under `intrinsics` (whose size must be
    /// the renderer's: scale it with [`PinholeIntrinsics::scaled`]), into `outputs` (one per
    /// hypothesis, sized like the renderer); `readback` says which targets are filled (the
    /// others keep their previous contents).
    pub fn render(
        &mut self,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RenderError> {
        match &mut self.backend {
            Backend::Gpu(r) => r.render(intrinsics, hypotheses, outputs, readback),
            Backend::Cpu(r) => r.render(intrinsics, hypotheses, outputs, readback),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `auto` keeps exactly the adapters `gpu` would open that are not software ones, and
    /// `GpuContext::hardware` makes no device for a software adapter (on CI: lavapipe).
    #[test]
    fn auto_takes_a_hardware_adapter_and_passes_over_a_software_one() {
        let best = GpuContext::new();
        let hardware = GpuContext::hardware();
        let expect_gpu = match &best {
            Ok(ctx) if ctx.adapter_info.device_type == wgpu::DeviceType::Cpu => {
                assert!(matches!(hardware, Ok(None)), "{:?}", ctx.adapter_info);
                false
            }
            Ok(ctx) => {
                let h = hardware
                    .as_ref()
                    .expect("opens")
                    .as_ref()
                    .expect("hardware");
                assert_eq!(h.adapter_info.name, ctx.adapter_info.name);
                true
            }
            Err(_) => {
                assert!(hardware.is_err());
                false
            }
        };
        // Twice: the second from the remembered outcome where there is no hardware adapter.
        for _ in 0..2 {
            let auto = RenderBackend::open(BackendKind::Auto).unwrap();
            assert_eq!(matches!(auto, RenderBackend::Gpu(_)), expect_gpu);
        }
        assert_eq!(NO_HARDWARE_ADAPTER.get().is_some(), !expect_gpu);
    }
}
