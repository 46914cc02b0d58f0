//! Id buffer pass: facet ids and depth seen from the observation camera.

use super::resources::{VERTEX_LAYOUT, bind_group, texture, uniform_buffer, view};
use super::{GpuContext, shaders};

pub const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
pub const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

#[derive(Debug)]
pub struct IdBuffer {
    pipeline: wgpu::RenderPipeline,
    uniform: wgpu::Buffer,
    bind: wgpu::BindGroup,
    pub ids: wgpu::Texture,
    pub depth: wgpu::Texture,
    ids_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
}

impl IdBuffer {
    pub fn new(ctx: &GpuContext, width: u32, height: u32) -> Self {
        let module = ctx.shader("idbuffer", shaders::ID_BUFFER);
        let pipeline = ctx
            .device
            .create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("id buffer"),
                layout: None,
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some("vs_id"),
                    compilation_options: Default::default(),
                    buffers: &[Some(VERTEX_LAYOUT)],
                },
                primitive: wgpu::PrimitiveState {
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &module,
                    entry_point: Some("fs_id"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: ID_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            });
        let usage = wgpu::TextureUsages::RENDER_ATTACHMENT
            | wgpu::TextureUsages::TEXTURE_BINDING
            | wgpu::TextureUsages::COPY_SRC;
        let ids = texture(ctx, "id buffer", width, height, ID_FORMAT, usage, 1);
        let depth = texture(ctx, "id depth", width, height, DEPTH_FORMAT, usage, 1);
        let uniform = uniform_buffer(ctx, "id camera", 64);
        let bind = bind_group(
            ctx,
            "id buffer",
            &pipeline.get_bind_group_layout(0),
            &[uniform.as_entire_binding()],
        );
        Self {
            ids_view: view(&ids),
            depth_view: view(&depth),
            pipeline,
            uniform,
            bind,
            ids,
            depth,
        }
    }

    /// `view_proj`: clip from mesh-centred world coordinates.
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        view_proj: [[f32; 4]; 4],
        vertices: &wgpu::Buffer,
        vertex_count: u32,
    ) {
        ctx.queue
            .write_buffer(&self.uniform, 0, bytemuck::cast_slice(&view_proj));
        let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("id buffer"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &self.ids_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                view: &self.depth_view,
                depth_ops: Some(wgpu::Operations {
                    load: wgpu::LoadOp::Clear(1.0),
                    store: wgpu::StoreOp::Store,
                }),
                stencil_ops: None,
            }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        pass.set_vertex_buffer(0, vertices.slice(..));
        pass.draw(0..vertex_count, 0..1);
    }
}
