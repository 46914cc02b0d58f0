//! The wgpu device the GPU backend runs on.
//!
//! Backends come from `WGPU_BACKEND` when set (CI sets `vulkan`, so that a
//! lavapipe run can never silently become a GL run), else Vulkan, Metal
//! or DX12: this build has no GL backend at all. No adapter is an error
//! the caller turns into a message and the CPU backend, never a panic.

use std::fmt;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found ({0}); use --backend cpu, or install a Vulkan driver (Mesa's lavapipe: apt install mesa-vulkan-drivers)"
    )]
    NoAdapter(String),
    #[error("the GPU adapter {adapter} refused a device: {reason}")]
    Device { adapter: String, reason: String },
    #[error("GPU: {0}")]
    Unsupported(String),
    #[error("GPU readback failed: {0}")]
    Readback(String),
}

/// A device and queue with the adapter's description (clones share them).
/// The instance and adapter are kept so that the operator's window can run
/// on this same device (`--view`: the atlas reaches its textures by a
/// GPU-side copy, never through the CPU).
#[derive(Clone)]
pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// The device has subgroup operations, with subgroups of at least 4
    /// invocations (the irradiance pass then culls lights per subgroup).
    pub subgroups: bool,
}

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_name())
            .finish_non_exhaustive()
    }
}

/// Keeps the Vulkan driver loaded until the process ends. The loader
/// unloads the driver when the last instance is destroyed, and lavapipe
/// leaves an exit handler behind in it: `rhocap live --view` crashed at
/// exit (SIGSEGV calling into the unmapped library, after every output was
/// written) in 3 of 12 runs of the live window test, three at a time. One
/// instance that is never destroyed keeps the library mapped.
pub fn keep_driver_loaded() {
    static KEPT: std::sync::Once = std::sync::Once::new();
    KEPT.call_once(|| {
        let desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        std::mem::forget(wgpu::Instance::new(desc));
    });
}

impl GpuContext {
    pub fn new() -> Result<Self, GpuError> {
        Self::open(true)
    }

    /// A device without subgroup operations even where the adapter has
    /// them: the passes' portable variants (tests compare the two).
    pub fn without_subgroups() -> Result<Self, GpuError> {
        Self::open(false)
    }

    fn open(want_subgroups: bool) -> Result<Self, GpuError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
        }
        keep_driver_loaded();
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
        let adapter_info = adapter.get_info();
        let name = format!("{} ({:?})", adapter_info.name, adapter_info.backend);
        let supported = adapter.limits();
        // Ask for what the adapter has: big atlases need big textures and
        // storage buffers.
        let limits = wgpu::Limits {
            max_texture_dimension_2d: supported.max_texture_dimension_2d,
            max_storage_buffer_binding_size: supported.max_storage_buffer_binding_size,
            max_buffer_size: supported.max_buffer_size,
            max_storage_textures_per_shader_stage: supported
                .max_storage_textures_per_shader_stage
                .min(8),
            max_color_attachments: supported.max_color_attachments.min(8),
            max_compute_workgroup_storage_size: supported.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: supported.max_compute_invocations_per_workgroup,
            max_compute_workgroup_size_x: supported.max_compute_workgroup_size_x,
            ..wgpu::Limits::default()
        };
        let subgroups = want_subgroups
            && adapter.features().contains(wgpu::Features::SUBGROUP)
            && adapter_info.subgroup_min_size >= 4;
        let required_features = if subgroups {
            wgpu::Features::SUBGROUP
        } else {
            wgpu::Features::empty()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("rhocap"),
            required_features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::Device {
            adapter: name.clone(),
            reason: e.to_string(),
        })?;
        // Errors outside an error scope are logged, never a panic of the host.
        device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| {
            tracing::error!("GPU: {}", error_chain(&e));
        }));
        Ok(Self {
            instance,
            adapter,
            device,
            queue,
            adapter_info,
            limits,
            subgroups,
        })
    }

    /// "name (backend)", for reports and the benchmark table.
    /// The adapter rasterizes on the host's CPU (lavapipe, llvmpipe,
    /// SwiftShader): its "GPU" work shares the host's cores.
    pub fn is_cpu_rasterizer(&self) -> bool {
        self.adapter_info.device_type == wgpu::DeviceType::Cpu
    }

    pub fn adapter_name(&self) -> String {
        format!(
            "{} ({:?})",
            self.adapter_info.name, self.adapter_info.backend
        )
    }

    /// Blocks until the GPU has finished everything submitted.
    pub fn wait(&self) {
        let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
    }

    pub fn shader(&self, label: &str, source: &str) -> wgpu::ShaderModule {
        self.device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            })
    }

    /// Reads a buffer back to the CPU (a copy through a mappable buffer).
    /// Only used when results are written out: the frame loop never waits.
    pub fn read_buffer(&self, buffer: &wgpu::Buffer, size: u64) -> Result<Vec<u8>, GpuError> {
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait();
        rx.recv()
            .map_err(|e| GpuError::Readback(e.to_string()))?
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Readback(e.to_string()))?
            .to_vec();
        staging.unmap();
        Ok(data)
    }
}

/// A wgpu error with its whole `source()` chain (its Display alone can be
/// just "Validation Error").
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}
