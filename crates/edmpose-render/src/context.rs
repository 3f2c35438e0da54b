//! Headless device set-up.

/// Errors of the renderer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    #[error(
        "no GPU adapter found (tried Vulkan and OpenGL). On a machine without a GPU install \
         Mesa's software drivers: `sudo apt-get install mesa-vulkan-drivers libvulkan1` \
         (or `libegl1 libgl1-mesa-dri` for OpenGL), or run scripts/setup.sh"
    )]
    NoAdapter,
    #[error(
        "the only GPU adapter, {adapter}, cannot render the {format} target the renderer needs; \
         install Mesa's software Vulkan (`sudo apt-get install mesa-vulkan-drivers \
         libvulkan1`, or scripts/setup.sh), or use the CPU rasterizer (`--renderer cpu`)"
    )]
    UnsupportedAdapter { adapter: String, format: String },
    #[error("GPU device request failed on {adapter}: {message}")]
    Device { adapter: String, message: String },
    #[error("the robot has {links} links; the renderer supports at most {max}")]
    TooManyLinks { links: usize, max: usize },
    #[error("render size {width}×{height} does not match the renderer's {expected_width}×{expected_height}")]
    SizeMismatch {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("render size {width}×{height} with batches of {batch}: nothing to render into")]
    EmptySize { width: u32, height: u32, batch: u32 },
    #[error("batch of {got} hypotheses exceeds the renderer's capacity of {max}")]
    BatchTooLarge { got: usize, max: usize },
    #[error("{got} outputs for {expected} hypotheses")]
    OutputCount { got: usize, expected: usize },
    #[error("an output's buffers hold {got} pixels; the render size needs {expected} (make outputs with RenderOutput::new)")]
    OutputBuffers { got: usize, expected: usize },
    #[error("link {link}'s mesh has a triangle on vertex {index}, but only {vertices} vertices")]
    BadMesh {
        link: usize,
        index: usize,
        vertices: usize,
    },
    #[error("the robot has no visual triangles to render")]
    NoGeometry,
    #[error(transparent)]
    Robot(#[from] edmpose_robot::RobotError),
    #[error("GPU readback failed: {0}")]
    Readback(String),
    #[error("CPU rasterizer: {0}")]
    Worker(String),
}

/// A headless wgpu device and queue.
#[derive(Debug)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
}

impl GpuContext {
    /// Open the best adapter: a hardware GPU if any, else a software one (lavapipe, llvmpipe).
    /// Vulkan is tried first and OpenGL only when Vulkan has no adapter (so a normal run does
    /// not probe EGL's display platforms); `WGPU_BACKEND` (`vulkan`, `gl`) restricts the
    /// backends. An adapter that cannot render the renderer's targets (llvmpipe's GL has no
    /// renderable `R32Float`) is refused with what to install.
    ///
    /// On a headless machine (no `XDG_RUNTIME_DIR`: no display session) Mesa's Vulkan
    /// device-selection layer, whose job is to pick the display's GPU, only prints
    /// `XDG_RUNTIME_DIR is invalid` twice while looking for a display; it is switched off
    /// there (`NODEVICE_SELECT=1`, unless the variable is already set). This is the one
    /// environment variable edmpose writes, before the Vulkan instance exists.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] (with what to install) when there is none;
    /// [`RenderError::UnsupportedAdapter`] when the only one cannot render the targets.
    pub fn new() -> Result<Self, RenderError> {
        Ok(Self::select(false)?.expect("a device for every adapter"))
    }

    /// The adapter [`Self::new`] would open, with its device only when it is not a software
    /// one (`Ok(None)`: the best adapter is lavapipe or llvmpipe, which `BackendKind::Auto`
    /// passes over for the CPU rasterizer, so no device is made for it).
    pub fn hardware() -> Result<Option<Self>, RenderError> {
        Self::select(true)
    }

    fn select(hardware_only: bool) -> Result<Option<Self>, RenderError> {
        if std::env::var_os("XDG_RUNTIME_DIR").is_none()
            && std::env::var_os("NODEVICE_SELECT").is_none()
        {
            std::env::set_var("NODEVICE_SELECT", "1");
        }
        let order = match wgpu::Backends::from_env() {
            Some(b) => [b, wgpu::Backends::empty()],
            None => [wgpu::Backends::VULKAN, wgpu::Backends::GL],
        };
        let mut refused = None;
        for backends in order.into_iter().filter(|b| !b.is_empty()) {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = backends;
            desc.flags = wgpu::InstanceFlags::empty();
            let instance = wgpu::Instance::new(desc);
            let Ok(adapter) =
                pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::HighPerformance,
                    force_fallback_adapter: false,
                    compatible_surface: None,
                    apply_limit_buckets: false,
                }))
            else {
                continue;
            };
            if let Some(format) = unrenderable_target(&adapter) {
                refused.get_or_insert(RenderError::UnsupportedAdapter {
                    adapter: describe(&adapter.get_info()),
                    format: format!("{format:?}"),
                });
                continue;
            }
            let adapter_info = adapter.get_info();
            if hardware_only && adapter_info.device_type == wgpu::DeviceType::Cpu {
                return Ok(None);
            }
            let (device, queue) =
                pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                    label: Some("edmpose"),
                    required_features: wgpu::Features::empty(),
                    required_limits: adapter.limits(),
                    ..Default::default()
                }))
                .map_err(|e| RenderError::Device {
                    adapter: adapter_info.name.clone(),
                    message: e.to_string(),
                })?;
            return Ok(Some(Self {
                device,
                queue,
                adapter_info,
            }));
        }
        Err(refused.unwrap_or(RenderError::NoAdapter))
    }

    /// "name (backend, device type)" for reports.
    pub fn describe(&self) -> String {
        describe(&self.adapter_info)
    }
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// The first of the renderer's target formats that `adapter` cannot render to, if any.
fn unrenderable_target(adapter: &wgpu::Adapter) -> Option<wgpu::TextureFormat> {
    [
        wgpu::TextureFormat::R32Uint,
        wgpu::TextureFormat::R32Float,
        wgpu::TextureFormat::Rgba32Float,
        wgpu::TextureFormat::Depth32Float,
    ]
    .into_iter()
    .find(|&f| {
        !adapter
            .get_texture_format_features(f)
            .allowed_usages
            .contains(wgpu::TextureUsages::RENDER_ATTACHMENT)
    })
}
