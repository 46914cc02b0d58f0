//! The texels observed this frame, listed after inverse texturing: the
//! irradiance and fusion passes are dispatched over the list (indirectly,
//! its size stays on the GPU) instead of over the whole atlas.

use super::resources::{bind_group, compute_pipeline, storage_buffer, view};
use super::{GpuContext, shaders};

/// Invocations per workgroup of the passes over the list (TEXEL_GROUP).
pub const TEXEL_GROUP: u32 = 64;

/// Bytes of the header: the count (then padding) and the dispatch size.
const HEADER_BYTES: u64 = 32;
/// Where the indirect dispatch arguments start in the header.
const DISPATCH_OFFSET: u64 = 16;

#[derive(Debug)]
pub struct TexelList {
    list_pipeline: wgpu::ComputePipeline,
    list_bind: wgpu::BindGroup,
    dispatch_pipeline: wgpu::ComputePipeline,
    dispatch_bind: wgpu::BindGroup,
    /// Count of listed texels (u32 at 0) and the dispatch size (3 × u32 at 16).
    pub header: wgpu::Buffer,
    /// Texel indices (row × size + column), `count` of them.
    pub texels: wgpu::Buffer,
    size: u32,
}

impl TexelList {
    pub fn new(ctx: &GpuContext, observation_atlas: &wgpu::Texture, size: u32) -> Self {
        let header = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("observed texels header"),
            size: HEADER_BYTES,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::INDIRECT
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let texels = storage_buffer(ctx, "observed texels", size as u64 * size as u64 * 4);
        let list_pipeline = if ctx.subgroups {
            compute_pipeline(
                ctx,
                "texel list",
                shaders::TEXELS_SUBGROUPS,
                "cs_list_subgroups",
            )
        } else {
            compute_pipeline(ctx, "texel list", shaders::TEXELS, "cs_list")
        };
        let list_bind = bind_group(
            ctx,
            "texel list",
            &list_pipeline.get_bind_group_layout(0),
            &[
                wgpu::BindingResource::TextureView(&view(observation_atlas)),
                header.as_entire_binding(),
                texels.as_entire_binding(),
            ],
        );
        let dispatch_pipeline = compute_pipeline(
            ctx,
            "texel list dispatch",
            shaders::TEXELS,
            "cs_list_dispatch",
        );
        let layout = dispatch_pipeline.get_bind_group_layout(0);
        let dispatch_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("texel list dispatch"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 1,
                resource: header.as_entire_binding(),
            }],
        });
        Self {
            list_pipeline,
            list_bind,
            dispatch_pipeline,
            dispatch_bind,
            header,
            texels,
            size,
        }
    }

    /// Lists this frame's observed texels and sizes the dispatch over them.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        enc.clear_buffer(&self.header, 0, None);
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.list_pipeline);
        pass.set_bind_group(0, &self.list_bind, &[]);
        let groups = self.size.div_ceil(8);
        pass.dispatch_workgroups(groups, groups, 1);
        pass.set_pipeline(&self.dispatch_pipeline);
        pass.set_bind_group(0, &self.dispatch_bind, &[]);
        pass.dispatch_workgroups(1, 1, 1);
    }

    /// Dispatches the pass's current pipeline over the listed texels.
    pub fn dispatch(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.dispatch_workgroups_indirect(&self.header, DISPATCH_OFFSET);
    }
}
