//! # edmpose-render: the wgpu silhouette renderer
//!
//! This crate owns the render half of render-and-compare: a headless wgpu device
//! ([`GpuContext`]: a real GPU when there is one, Mesa's software Vulkan (lavapipe) or GL
//! (llvmpipe) otherwise, and a clear error naming what to install when there is none), and a
//! [`SilhouetteRenderer`] built once over a robot's meshes that renders, for a batch of
//! hypotheses (joints + `camera_from_base`) in one submission, each pixel's link index
//! (0 = background), camera-frame depth and surface point in its link's frame, read back into
//! preallocated [`RenderOutput`]s. The same renderer runs on the CPU instead
//! ([`RenderBackend::Cpu`], [`CpuRasterizer`]: the same projection and depth rule, no driver,
//! no per-call allocation; the links that hold still across a batch drawn once, links off
//! the image skipped) where a controller needs that or there is no adapter. Projection
//! is DREAM's exact pinhole (pixel centres at integer coordinates, y down). It also builds simplified meshes for the refinement
//! ([`simplify_meshes`], meshoptimizer). The shader lives in `shaders/silhouette.wgsl`.

mod context;
mod cpu;
mod gpu;
mod lod;
pub mod metrics;
mod renderer;
mod types;

pub use context::{GpuContext, RenderError};
pub use cpu::CpuRasterizer;
pub use gpu::GpuRenderer;
pub use lod::simplify_meshes;
pub use renderer::{BackendKind, RenderBackend, SilhouetteRenderer};
pub use types::{Hypothesis, Readback, RenderOutput, RenderTally};

/// The WGSL source of the silhouette shader (`MAX_LINKS` not yet substituted).
pub const SILHOUETTE_WGSL: &str = include_str!("../../../shaders/silhouette.wgsl");
