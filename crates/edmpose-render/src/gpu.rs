//! The wgpu backend: meshes and pipelines built once, per call only uniforms written, passes
//! recorded, one submission, readback into preallocated outputs.

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{forward_kinematics, KinematicsData, LinkMesh, RobotModel};

use crate::types::{
    check_call, Hypothesis, MergedMesh, Readback, RenderOutput, RenderTally, FAR_M, NEAR_M,
};
use crate::{GpuContext, RenderError};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    position: [f32; 3],
    link: u32,
}

const HEADER_BYTES: u64 = 32;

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
    pub(crate) tally: RenderTally,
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
        let link_only = matches!(readback, Readback::Silhouette | Readback::Coverage);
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
            Readback::Coverage | Readback::Silhouette => 1,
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
