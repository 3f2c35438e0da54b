//! The batched silhouette renderer: meshes and pipelines built once, per call only uniforms
//! written, passes recorded, one submission, readback into preallocated outputs. The
//! [`SilhouetteRenderer`] front renders on wgpu ([`GpuRenderer`]) or on the CPU
//! ([`CpuRasterizer`]) behind one call.

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{forward_kinematics, KinematicsData, LinkMesh, RobotModel};
use nalgebra::Isometry3;

use crate::cpu::CpuRasterizer;
use crate::{GpuContext, RenderError};

/// One pose to render.
#[derive(Debug, Clone, Copy)]
pub struct Hypothesis<'a> {
    /// Chain joints, radians.
    pub joints: &'a [f64],
    /// Held (off-chain) joint values in [`RobotModel::held_joints`] order, or empty for their
    /// defaults.
    pub held: &'a [f64],
    pub camera_from_base: Isometry3<f64>,
}

impl<'a> Hypothesis<'a> {
    /// `joints` seen from `camera_from_base`, the held joints at their defaults.
    pub fn new(joints: &'a [f64], camera_from_base: Isometry3<f64>) -> Self {
        Self {
            joints,
            held: &[],
            camera_from_base,
        }
    }

    /// The same with the held joints at `held`.
    pub fn with_held(self, held: &'a [f64]) -> Self {
        Self { held, ..self }
    }
}

/// What a render reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readback {
    /// The link index only, from a pipeline that writes nothing else (fastest).
    Silhouette,
    /// Link index and depth.
    Depth,
    /// Link index, depth and the surface point in its link's frame.
    All,
}

/// A rendered image, row-major, `width × height`.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Link index + 1 per pixel; 0 = background.
    pub link: Vec<u32>,
    /// Camera-frame depth, metres (0 on background).
    pub depth_m: Vec<f32>,
    /// Surface point in its link's frame, metres (0 on background).
    pub point_in_link: Vec<[f32; 3]>,
}

impl RenderOutput {
    /// Buffers sized for `width × height`.
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width * height) as usize;
        Self {
            width,
            height,
            link: vec![0; n],
            depth_m: vec![0.0; n],
            point_in_link: vec![[0.0; 3]; n],
        }
    }

    /// Whether pixel `(x, y)` shows the robot.
    pub fn is_robot(&self, x: u32, y: u32) -> bool {
        self.link[(y * self.width + x) as usize] != 0
    }

    /// Number of robot pixels.
    pub fn area(&self) -> usize {
        self.link.iter().filter(|&&l| l != 0).count()
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    position: [f32; 3],
    link: u32,
}

const HEADER_BYTES: u64 = 32;
pub(crate) const NEAR_M: f32 = 0.05;
pub(crate) const FAR_M: f32 = 50.0;
const COLOR_FORMATS: [wgpu::TextureFormat; 3] = [
    wgpu::TextureFormat::R32Uint,
    wgpu::TextureFormat::R32Float,
    wgpu::TextureFormat::Rgba32Float,
];
const BYTES_PER_PIXEL: [u32; 3] = [4, 4, 16];

struct Targets {
    width: u32,
    height: u32,
    layers: u32,
    /// Per target kind, per layer: a 2D view.
    color_views: Vec<Vec<wgpu::TextureView>>,
    color_textures: Vec<wgpu::Texture>,
    depth_views: Vec<wgpu::TextureView>,
    _depth: wgpu::Texture,
    /// Per target kind: readback buffer for all layers.
    readback: Vec<wgpu::Buffer>,
    padded_row: [u32; 3],
}

/// Where a [`SilhouetteRenderer`] rasterizes.
#[derive(Debug)]
pub enum RenderBackend {
    /// wgpu on the given device (a GPU, or Mesa's software Vulkan / GL).
    Gpu(Box<GpuContext>),
    /// [`CpuRasterizer`]: no driver, no per-call allocation, one thread.
    Cpu,
}

impl RenderBackend {
    /// `gpu` opens the best adapter ([`GpuContext::new`]); `cpu` needs nothing; `auto` opens
    /// the best adapter and keeps it if it is a hardware GPU, else (a software adapter such as
    /// lavapipe, which is slower than the CPU rasterizer, or none at all) takes the CPU
    /// rasterizer.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] (or `UnsupportedAdapter`) for `gpu` on a machine without a
    /// usable one.
    pub fn open(kind: BackendKind) -> Result<Self, RenderError> {
        Ok(match kind {
            BackendKind::Gpu => Self::Gpu(Box::new(GpuContext::new()?)),
            BackendKind::Cpu => Self::Cpu,
            BackendKind::Auto => match GpuContext::new() {
                Ok(ctx) if ctx.adapter_info.device_type != wgpu::DeviceType::Cpu => {
                    Self::Gpu(Box::new(ctx))
                }
                _ => Self::Cpu,
            },
        })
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
            RenderBackend::Cpu => Backend::Cpu(Box::new(CpuRasterizer::new(
                model, meshes, width, height, max_batch,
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

/// What a renderer has rendered: full renders (every link rasterized), layered ones (only the
/// links that move across their batch, over a layer of the still ones drawn once per batch)
/// and the pixels they could touch (the whole image for a full render and for each batch's
/// layer, the moving links' rectangle for a layered one).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderTally {
    pub full: u64,
    pub partial: u64,
    pub pixels: u64,
}

/// All links' meshes in one vertex list (link frame) with each vertex's link and the
/// triangles' indices into it: what either backend draws.
pub(crate) struct MergedMesh {
    pub positions: Vec<[f32; 3]>,
    pub links: Vec<u32>,
    pub indices: Vec<u32>,
}

impl MergedMesh {
    /// # Errors
    /// [`RenderError::NoGeometry`] when there is no triangle.
    pub fn new(meshes: &[LinkMesh]) -> Result<Self, RenderError> {
        let (mut positions, mut links, mut indices) = (Vec::new(), Vec::new(), Vec::new());
        // Ordered by link (stably): the draw order that decides equal-depth ties, so that a
        // layered render (the still links first) keeps what a full render keeps.
        let mut ordered: Vec<&LinkMesh> = meshes.iter().collect();
        ordered.sort_by_key(|m| m.link);
        for m in ordered {
            let base = positions.len() as u32;
            positions.extend_from_slice(&m.positions);
            links.extend(std::iter::repeat_n(m.link as u32, m.positions.len()));
            indices.extend(m.indices.iter().map(|i| base + i));
        }
        if indices.is_empty() {
            return Err(RenderError::NoGeometry);
        }
        Ok(Self {
            positions,
            links,
            indices,
        })
    }
}

/// The checks every render call makes, on either backend.
pub(crate) fn check_call(
    intrinsics: &PinholeIntrinsics,
    (w, h): (u32, u32),
    max_batch: u32,
    hypotheses: &[Hypothesis],
    outputs: &[RenderOutput],
) -> Result<(), RenderError> {
    if intrinsics.width != w || intrinsics.height != h {
        return Err(RenderError::SizeMismatch {
            width: intrinsics.width,
            height: intrinsics.height,
            expected_width: w,
            expected_height: h,
        });
    }
    if hypotheses.len() > max_batch as usize {
        return Err(RenderError::BatchTooLarge {
            got: hypotheses.len(),
            max: max_batch as usize,
        });
    }
    if outputs.len() != hypotheses.len() {
        return Err(RenderError::OutputCount {
            got: outputs.len(),
            expected: hypotheses.len(),
        });
    }
    if let Some(o) = outputs.iter().find(|o| o.width != w || o.height != h) {
        return Err(RenderError::SizeMismatch {
            width: o.width,
            height: o.height,
            expected_width: w,
            expected_height: h,
        });
    }
    Ok(())
}

/// Renders a robot's silhouettes with wgpu; built once per robot, resolution and batch
/// capacity.
pub struct GpuRenderer {
    ctx: GpuContext,
    model: RobotModel,
    data: KinematicsData,
    num_links: usize,
    triangle_count: usize,
    pipeline: wgpu::RenderPipeline,
    /// Writes the link index only.
    pipeline_link: wgpu::RenderPipeline,
    bind_group: wgpu::BindGroup,
    uniforms: wgpu::Buffer,
    block: u64,
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
    targets: Targets,
    staging: Vec<u8>,
    tally: RenderTally,
}

impl std::fmt::Debug for GpuRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuRenderer")
            .field("adapter", &self.ctx.describe())
            .field("size", &(self.targets.width, self.targets.height))
            .field("batch", &self.targets.layers)
            .field("triangles", &self.triangle_count)
            .finish()
    }
}

impl GpuRenderer {
    /// Upload `meshes` (one per link of `model`, link frame) and build pipelines and targets
    /// for `width × height` images, up to `max_batch` hypotheses per call.
    pub fn new(
        ctx: GpuContext,
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
    ) -> Result<Self, RenderError> {
        let num_links = model.links().len();
        let max_links =
            ((ctx.device.limits().max_uniform_buffer_binding_size - HEADER_BYTES) / 64) as usize;
        if num_links > max_links.min(1024) {
            return Err(RenderError::TooManyLinks {
                links: num_links,
                max: max_links.min(1024),
            });
        }
        let merged = MergedMesh::new(meshes)?;
        let verts: Vec<Vertex> = merged
            .positions
            .iter()
            .zip(&merged.links)
            .map(|(&position, &link)| Vertex { position, link })
            .collect();
        let idx = merged.indices;
        let device = &ctx.device;
        use wgpu::util::DeviceExt;
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("robot vertices"),
            contents: bytemuck::cast_slice(&verts),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let indices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("robot indices"),
            contents: bytemuck::cast_slice(&idx),
            usage: wgpu::BufferUsages::INDEX,
        });
        let source = crate::SILHOUETTE_WGSL.replace("MAX_LINKS", &num_links.to_string());
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("silhouette.wgsl"),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let binding_size = HEADER_BYTES + 64 * num_links as u64;
        let align = device.limits().min_uniform_buffer_offset_alignment as u64;
        let block = binding_size.div_ceil(align) * align;
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("views"),
            size: block * max_batch as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view layout"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: wgpu::BufferSize::new(binding_size),
                },
                count: None,
            }],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniforms,
                    offset: 0,
                    size: wgpu::BufferSize::new(binding_size),
                }),
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("silhouette"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let targets_state: Vec<Option<wgpu::ColorTargetState>> = COLOR_FORMATS
            .iter()
            .map(|&format| {
                Some(wgpu::ColorTargetState {
                    format,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })
            })
            .collect();
        let pipeline = make_pipeline(device, &pipeline_layout, &shader, "fs_main", &targets_state);
        let pipeline_link = make_pipeline(
            device,
            &pipeline_layout,
            &shader,
            "fs_link",
            &targets_state[..1],
        );
        let targets = Targets::new(device, width, height, max_batch);
        let triangle_count = idx.len() / 3;
        Ok(Self {
            data: KinematicsData::new(model),
            model: model.clone(),
            num_links,
            triangle_count,
            pipeline,
            pipeline_link,
            bind_group,
            uniforms,
            block,
            vertices,
            indices,
            index_count: idx.len() as u32,
            staging: vec![0; (block * max_batch as u64) as usize],
            tally: RenderTally::default(),
            targets,
            ctx,
        })
    }

    /// The adapter, for reports.
    pub fn adapter(&self) -> String {
        self.ctx.describe()
    }

    pub fn size(&self) -> (u32, u32) {
        (self.targets.width, self.targets.height)
    }

    pub fn max_batch(&self) -> u32 {
        self.targets.layers
    }

    pub fn triangle_count(&self) -> usize {
        self.triangle_count
    }

    /// Render `hypotheses` (at most [`Self::max_batch`]) under `intrinsics` (whose size must be
    /// the renderer's: scale it with [`PinholeIntrinsics::scaled`]) in one submission, into
    /// `outputs` (one per hypothesis, sized like the renderer); `readback` says which targets
    /// are filled (the others keep their previous contents).
    pub fn render(
        &mut self,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RenderError> {
        let link_only = readback == Readback::Silhouette;
        let (w, h) = (self.targets.width, self.targets.height);
        check_call(intrinsics, (w, h), self.targets.layers, hypotheses, outputs)?;
        self.tally.full += hypotheses.len() as u64;
        self.tally.pixels += hypotheses.len() as u64 * u64::from(w) * u64::from(h);
        // Uniforms: intrinsics, clip range, camera_from_link per link.
        for (b, hyp) in hypotheses.iter().enumerate() {
            self.data.set_held(&self.model, hyp.held)?;
            forward_kinematics(&self.model, &mut self.data, hyp.joints)?;
            let off = b * self.block as usize;
            let header: [f32; 8] = [
                intrinsics.fx as f32,
                intrinsics.fy as f32,
                intrinsics.cx as f32,
                intrinsics.cy as f32,
                w as f32,
                h as f32,
                NEAR_M,
                FAR_M,
            ];
            self.staging[off..off + 32].copy_from_slice(bytemuck::cast_slice(&header));
            for l in 0..self.num_links {
                // f64 → f32 here: the WGSL `mat4x4<f32>`, column-major, as glam's `Mat4`.
                let m = (hyp.camera_from_base * self.data.base_from_link[l]).to_homogeneous();
                let cols =
                    glam::Mat4::from_cols_array(&std::array::from_fn(|i| m[(i % 4, i / 4)] as f32));
                let o = off + HEADER_BYTES as usize + 64 * l;
                self.staging[o..o + 64].copy_from_slice(bytemuck::bytes_of(&cols));
            }
        }
        let used = self.block as usize * hypotheses.len();
        self.ctx
            .queue
            .write_buffer(&self.uniforms, 0, &self.staging[..used]);
        let mut encoder = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("render"),
            });
        for b in 0..hypotheses.len() {
            let attachments: [Option<wgpu::RenderPassColorAttachment>; 3] = [0, 1, 2].map(|k| {
                Some(wgpu::RenderPassColorAttachment {
                    view: &self.targets.color_views[k][b],
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                        store: wgpu::StoreOp::Store,
                    },
                })
            });
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("silhouette"),
                color_attachments: &attachments[..if link_only { 1 } else { 3 }],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.targets.depth_views[b],
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(if link_only {
                &self.pipeline_link
            } else {
                &self.pipeline
            });
            pass.set_bind_group(0, &self.bind_group, &[(b as u64 * self.block) as u32]);
            pass.set_vertex_buffer(0, self.vertices.slice(..));
            pass.set_index_buffer(self.indices.slice(..), wgpu::IndexFormat::Uint32);
            pass.draw_indexed(0..self.index_count, 0, 0..1);
        }
        let kinds = match readback {
            Readback::Silhouette => 1,
            Readback::Depth => 2,
            Readback::All => 3,
        };
        for k in 0..kinds {
            let row = self.targets.padded_row[k];
            for b in 0..hypotheses.len() {
                encoder.copy_texture_to_buffer(
                    wgpu::TexelCopyTextureInfo {
                        texture: &self.targets.color_textures[k],
                        mip_level: 0,
                        origin: wgpu::Origin3d {
                            x: 0,
                            y: 0,
                            z: b as u32,
                        },
                        aspect: wgpu::TextureAspect::All,
                    },
                    wgpu::TexelCopyBufferInfo {
                        buffer: &self.targets.readback[k],
                        layout: wgpu::TexelCopyBufferLayout {
                            offset: b as u64 * row as u64 * h as u64,
                            bytes_per_row: Some(row),
                            rows_per_image: Some(h),
                        },
                    },
                    wgpu::Extent3d {
                        width: w,
                        height: h,
                        depth_or_array_layers: 1,
                    },
                );
            }
        }
        self.ctx.queue.submit(Some(encoder.finish()));
        #[allow(clippy::needless_range_loop)]
        for k in 0..kinds {
            let row = self.targets.padded_row[k] as u64;
            let bytes = row * h as u64 * hypotheses.len() as u64;
            let slice = self.targets.readback[k].slice(..bytes);
            slice.map_async(wgpu::MapMode::Read, |_| {});
            self.ctx
                .device
                .poll(wgpu::PollType::Wait {
                    submission_index: None,
                    timeout: None,
                })
                .map_err(|e| RenderError::Readback(e.to_string()))?;
            {
                let view = slice
                    .get_mapped_range()
                    .map_err(|e| RenderError::Readback(e.to_string()))?;
                let bpp = BYTES_PER_PIXEL[k] as usize;
                for (b, out) in outputs.iter_mut().enumerate() {
                    let base = b * (row as usize) * h as usize;
                    for y in 0..h as usize {
                        let src = &view[base + y * row as usize..][..w as usize * bpp];
                        let dst = y * w as usize..(y + 1) * w as usize;
                        match k {
                            0 => out.link[dst].copy_from_slice(bytemuck::cast_slice(src)),
                            1 => out.depth_m[dst].copy_from_slice(bytemuck::cast_slice(src)),
                            _ => {
                                let px: &[[f32; 4]] = bytemuck::cast_slice(src);
                                for (d, s) in out.point_in_link[dst].iter_mut().zip(px) {
                                    *d = [s[0], s[1], s[2]];
                                }
                            }
                        }
                    }
                }
            }
            self.targets.readback[k].unmap();
        }
        Ok(())
    }
}

impl Targets {
    fn new(device: &wgpu::Device, width: u32, height: u32, layers: u32) -> Self {
        let size = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: layers,
        };
        let mut color_textures = Vec::new();
        let mut color_views = Vec::new();
        let mut readback = Vec::new();
        let mut padded_row = [0u32; 3];
        for (k, format) in COLOR_FORMATS.iter().enumerate() {
            let tex = device.create_texture(&wgpu::TextureDescriptor {
                label: Some("target"),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: *format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            });
            let views = (0..layers)
                .map(|l| {
                    tex.create_view(&wgpu::TextureViewDescriptor {
                        dimension: Some(wgpu::TextureViewDimension::D2),
                        base_array_layer: l,
                        array_layer_count: Some(1),
                        ..Default::default()
                    })
                })
                .collect();
            let row = (width * BYTES_PER_PIXEL[k]).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
                * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
            padded_row[k] = row;
            readback.push(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: row as u64 * height as u64 * layers as u64,
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            }));
            color_textures.push(tex);
            color_views.push(views);
        }
        let depth = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("depth"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Depth32Float,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let depth_views = (0..layers)
            .map(|l| {
                depth.create_view(&wgpu::TextureViewDescriptor {
                    dimension: Some(wgpu::TextureViewDimension::D2),
                    base_array_layer: l,
                    array_layer_count: Some(1),
                    ..Default::default()
                })
            })
            .collect();
        Self {
            width,
            height,
            layers,
            color_views,
            color_textures,
            depth_views,
            _depth: depth,
            readback,
            padded_row,
        }
    }
}

/// The silhouette pipeline with fragment entry point `fragment` writing `targets`.
fn make_pipeline(
    device: &wgpu::Device,
    layout: &wgpu::PipelineLayout,
    shader: &wgpu::ShaderModule,
    fragment: &str,
    targets: &[Option<wgpu::ColorTargetState>],
) -> wgpu::RenderPipeline {
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some(fragment),
        layout: Some(layout),
        vertex: wgpu::VertexState {
            module: shader,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: &[Some(wgpu::VertexBufferLayout {
                array_stride: std::mem::size_of::<Vertex>() as u64,
                step_mode: wgpu::VertexStepMode::Vertex,
                attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Uint32],
            })],
        },
        primitive: wgpu::PrimitiveState {
            topology: wgpu::PrimitiveTopology::TriangleList,
            cull_mode: None,
            ..Default::default()
        },
        depth_stencil: Some(wgpu::DepthStencilState {
            format: wgpu::TextureFormat::Depth32Float,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: Default::default(),
            bias: Default::default(),
        }),
        multisample: Default::default(),
        fragment: Some(wgpu::FragmentState {
            module: shader,
            entry_point: Some(fragment),
            compilation_options: Default::default(),
            targets,
        }),
        multiview_mask: None,
        cache: None,
    })
}
