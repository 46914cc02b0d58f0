//! Small helpers for creating and filling GPU resources.

use super::{GpuContext, GpuError};
use glam::{DMat4, DVec3};
use wgpu::util::DeviceExt as _;

/// One mesh vertex as the passes read it: 32 bytes, no padding needed.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    /// Relative to the mesh's bounding-box centre (f32 keeps its relative
    /// precision for 1 mm and 100 m objects alike).
    pub position: [f32; 3],
    pub normal: [f32; 3],
    pub uv: [f32; 2],
}

const _: () = assert!(std::mem::size_of::<Vertex>() == 32);

pub const VERTEX_LAYOUT: wgpu::VertexBufferLayout<'static> = wgpu::VertexBufferLayout {
    array_stride: 32,
    step_mode: wgpu::VertexStepMode::Vertex,
    attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2],
};

pub fn mat4_f32(m: &DMat4) -> [[f32; 4]; 4] {
    m.to_cols_array_2d().map(|c| c.map(|v| v as f32))
}

pub fn vec3_f32(v: DVec3) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

pub fn storage_buffer(ctx: &GpuContext, label: &str, size: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size.max(16),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

pub fn storage_buffer_init(ctx: &GpuContext, label: &str, data: &[u8]) -> wgpu::Buffer {
    ctx.device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: data,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
        })
}

/// A storage array split into buffers that each fit one binding (and one
/// buffer) of the adapter: a pass binds one chunk per dispatch.
#[derive(Debug)]
pub struct Chunks {
    /// At least one buffer; every one but the last holds `per_chunk`
    /// records.
    pub buffers: Vec<wgpu::Buffer>,
    /// Records per buffer.
    pub per_chunk: u64,
}

impl Chunks {
    /// The records chunk `c` holds: (index of its first, how many).
    pub fn span(&self, c: usize, records: u64) -> (u64, u64) {
        let first = c as u64 * self.per_chunk;
        (first, self.per_chunk.min(records.saturating_sub(first)))
    }
}

/// The most bytes one storage buffer bound whole may hold on this device.
pub fn max_storage_chunk(ctx: &GpuContext) -> u64 {
    ctx.limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size)
}

/// `data`, records of `record` bytes each, in as few buffers of at most
/// `max_chunk` bytes as whole records allow (one 16-byte buffer of zeros
/// where `data` is empty). Refused only where a single record is over
/// `max_chunk`.
pub fn chunked_storage(
    ctx: &GpuContext,
    label: &str,
    data: &[u8],
    record: usize,
    max_chunk: u64,
) -> Result<Chunks, GpuError> {
    assert!(record > 0 && data.len().is_multiple_of(record), "{label}");
    let per_chunk = max_chunk / record as u64;
    if per_chunk == 0 {
        return Err(GpuError::Unsupported(format!(
            "{label}: one record is {record} bytes, over this adapter's {max_chunk}-byte storage binding"
        )));
    }
    if data.is_empty() {
        return Ok(Chunks {
            buffers: vec![storage_buffer(ctx, label, 16)],
            per_chunk,
        });
    }
    let buffers = data
        .chunks((per_chunk * record as u64).min(data.len() as u64) as usize)
        .enumerate()
        .map(|(c, bytes)| storage_buffer_init(ctx, &format!("{label} {c}"), bytes))
        .collect();
    Ok(Chunks { buffers, per_chunk })
}

pub fn uniform_buffer(ctx: &GpuContext, label: &str, size: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

pub fn texture(
    ctx: &GpuContext,
    label: &str,
    width: u32,
    height: u32,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
    mips: u32,
) -> wgpu::Texture {
    ctx.device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        },
        mip_level_count: mips,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        view_formats: &[],
    })
}

pub fn view(t: &wgpu::Texture) -> wgpu::TextureView {
    t.create_view(&wgpu::TextureViewDescriptor::default())
}

pub fn bind_group(
    ctx: &GpuContext,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    entries: &[wgpu::BindingResource<'_>],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = entries
        .iter()
        .enumerate()
        .map(|(i, r)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: r.clone(),
        })
        .collect();
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

pub fn compute_pipeline(
    ctx: &GpuContext,
    label: &str,
    source: &str,
    entry: &str,
) -> wgpu::ComputePipeline {
    compute_pipeline_with(ctx, label, source, entry, &[])
}

/// As [`compute_pipeline`], with values for the module's `override`s.
pub fn compute_pipeline_with(
    ctx: &GpuContext,
    label: &str,
    source: &str,
    entry: &str,
    constants: &[(&str, f64)],
) -> wgpu::ComputePipeline {
    let module = ctx.shader(label, source);
    ctx.device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants,
                ..Default::default()
            },
            cache: None,
        })
}

/// Writes `data` over the whole of mip level 0 of `texture`, whose texels
/// are `texel_bytes` wide (rows tightly packed).
pub fn write_texture(ctx: &GpuContext, texture: &wgpu::Texture, texel_bytes: u32, data: &[u8]) {
    let (width, height) = (texture.width(), texture.height());
    ctx.queue.write_texture(
        texture.as_image_copy(),
        data,
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(width * texel_bytes),
            rows_per_image: Some(height),
        },
        wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        },
    );
}

/// Reads a whole single-level texture whose texels are `texel_bytes` wide
/// (rows padded to 256 bytes on the way, unpadded here).
pub fn read_texture(
    ctx: &GpuContext,
    texture: &wgpu::Texture,
    texel_bytes: u32,
) -> Result<Vec<u8>, super::GpuError> {
    let (w, h) = (texture.width(), texture.height());
    let row = w * texel_bytes;
    let padded = row.div_ceil(256) * 256;
    let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("texture readback"),
        size: (padded * h) as u64,
        usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    enc.copy_texture_to_buffer(
        texture.as_image_copy(),
        wgpu::TexelCopyBufferInfo {
            buffer: &buffer,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(padded),
                rows_per_image: Some(h),
            },
        },
        wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
    );
    ctx.queue.submit([enc.finish()]);
    let data = ctx.read_buffer(&buffer, (padded * h) as u64)?;
    let mut out = Vec::with_capacity((row * h) as usize);
    for r in 0..h {
        let start = (r * padded) as usize;
        out.extend_from_slice(&data[start..start + row as usize]);
    }
    Ok(out)
}

/// A colour target written as is (no blending).
pub fn target(format: wgpu::TextureFormat) -> Option<wgpu::ColorTargetState> {
    Some(wgpu::ColorTargetState {
        format,
        blend: None,
        write_mask: wgpu::ColorWrites::ALL,
    })
}

/// What differs between the passes' render pipelines.
#[derive(Debug)]
pub struct PipelineSpec<'a> {
    pub label: &'a str,
    pub module: &'a wgpu::ShaderModule,
    pub vertex: &'a str,
    pub fragment: Option<&'a str>,
    pub buffers: &'a [Option<wgpu::VertexBufferLayout<'a>>],
    pub targets: &'a [Option<wgpu::ColorTargetState>],
    /// Depth32Float with (write, compare), or no depth.
    pub depth: Option<(bool, wgpu::CompareFunction)>,
    /// Faces not drawn: none but where a pass knows the winding means
    /// something (winding in UV space is arbitrary; depth decides
    /// visibility elsewhere).
    pub cull: Option<wgpu::Face>,
}

/// A render pipeline with an automatic layout.
pub fn render_pipeline(ctx: &GpuContext, spec: &PipelineSpec<'_>) -> wgpu::RenderPipeline {
    ctx.device
        .create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some(spec.label),
            layout: None,
            vertex: wgpu::VertexState {
                module: spec.module,
                entry_point: Some(spec.vertex),
                compilation_options: Default::default(),
                buffers: spec.buffers,
            },
            primitive: wgpu::PrimitiveState {
                cull_mode: spec.cull,
                ..Default::default()
            },
            depth_stencil: spec.depth.map(|(write, compare)| wgpu::DepthStencilState {
                format: wgpu::TextureFormat::Depth32Float,
                depth_write_enabled: Some(write),
                depth_compare: Some(compare),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: spec.fragment.map(|fs| wgpu::FragmentState {
                module: spec.module,
                entry_point: Some(fs),
                compilation_options: Default::default(),
                targets: spec.targets,
            }),
            multiview_mask: None,
            cache: None,
        })
}

/// A render pass that clears its colour targets (transparent black) and its
/// depth (to the far plane) and stores them.
pub fn clearing_pass<'e>(
    enc: &'e mut wgpu::CommandEncoder,
    label: &str,
    colors: &[&wgpu::TextureView],
    depth: Option<&wgpu::TextureView>,
) -> wgpu::RenderPass<'e> {
    let color_attachments: Vec<Option<wgpu::RenderPassColorAttachment<'_>>> = colors
        .iter()
        .map(|v| {
            Some(wgpu::RenderPassColorAttachment {
                view: v,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                    store: wgpu::StoreOp::Store,
                },
            })
        })
        .collect();
    enc.begin_render_pass(&wgpu::RenderPassDescriptor {
        label: Some(label),
        color_attachments: &color_attachments,
        depth_stencil_attachment: depth.map(|view| wgpu::RenderPassDepthStencilAttachment {
            view,
            depth_ops: Some(wgpu::Operations {
                load: wgpu::LoadOp::Clear(1.0),
                store: wgpu::StoreOp::Store,
            }),
            stencil_ops: None,
        }),
        timestamp_writes: None,
        occlusion_query_set: None,
        multiview_mask: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records split into buffers of whole records within the limit, in
    /// order, nothing lost; an empty array is one small buffer; a record
    /// over the limit is refused naming both sizes.
    #[test]
    fn chunked_storage_splits_into_whole_records_within_the_limit() {
        let ctx = GpuContext::new().expect("a GPU adapter (lavapipe in CI)");
        let words: Vec<u32> = (0..999).collect();
        let data: &[u8] = bytemuck::cast_slice(&words);
        // 333 records of 12 bytes, 83 to a 1000-byte chunk: 4 full and 1.
        let chunks = chunked_storage(&ctx, "test", data, 12, 1000).unwrap();
        assert_eq!(chunks.per_chunk, 83);
        assert_eq!(chunks.buffers.len(), 5);
        let mut back = Vec::new();
        for (c, b) in chunks.buffers.iter().enumerate() {
            let (first, count) = chunks.span(c, 333);
            assert_eq!(first, c as u64 * 83);
            assert_eq!(b.size(), count * 12, "chunk {c}");
            assert!(b.size() <= 1000);
            back.extend(ctx.read_buffer(b, b.size()).unwrap());
        }
        assert_eq!(back, data);
        assert_eq!(chunks.span(4, 333), (332, 1));
        let one = chunked_storage(&ctx, "test", data, 12, 1 << 20).unwrap();
        assert_eq!(one.buffers.len(), 1);
        let empty = chunked_storage(&ctx, "test", &[], 8, 1000).unwrap();
        assert_eq!(empty.buffers.len(), 1);
        assert_eq!(empty.span(0, 0), (0, 0));
        let err = chunked_storage(&ctx, "test", data, 12, 8).unwrap_err();
        assert!(err.to_string().contains("12 bytes"), "{err}");
        assert!(err.to_string().contains("8-byte"), "{err}");
    }
}
