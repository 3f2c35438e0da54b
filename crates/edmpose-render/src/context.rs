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
    #[error("batch of {got} hypotheses exceeds the renderer's capacity of {max}")]
    BatchTooLarge { got: usize, max: usize },
    #[error("{got} outputs for {expected} hypotheses")]
    OutputCount { got: usize, expected: usize },
    #[error("the robot has no visual triangles to render")]
    NoGeometry,
    #[error(transparent)]
    Robot(#[from] edmpose_robot::RobotError),
    #[error("GPU readback failed: {0}")]
    Readback(String),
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
    /// `WGPU_BACKEND` (`vulkan`, `gl`) restricts the backends.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] (with what to install) when there is none.
    pub fn new() -> Result<Self, RenderError> {
        let backends =
            wgpu::Backends::from_env().unwrap_or(wgpu::Backends::VULKAN | wgpu::Backends::GL);
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = backends;
        desc.flags = wgpu::InstanceFlags::empty();
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|_| RenderError::NoAdapter)?;
        let adapter_info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("edmpose"),
            required_features: wgpu::Features::empty(),
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device {
            adapter: adapter_info.name.clone(),
            message: e.to_string(),
        })?;
        Ok(Self {
            device,
            queue,
            adapter_info,
        })
    }

    /// "name (backend, device type)" for reports.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.adapter_info.name, self.adapter_info.backend, self.adapter_info.device_type
        )
    }
}
