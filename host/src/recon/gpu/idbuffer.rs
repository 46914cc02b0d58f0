//! Id buffer pass: facet ids and depth seen from the observation camera
//! (the id target holds each pixel's id and view depth).

use super::resources::{
    PipelineSpec, VERTEX_LAYOUT, bind_group, clearing_pass, render_pipeline, target, texture,
    uniform_buffer, view,
};
use super::{GpuContext, shaders};

/// Facet id (+1) and the bits of the view depth (−z in camera space).
pub const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rg32Uint;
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
        let pipeline = render_pipeline(
            ctx,
            &PipelineSpec {
                label: "id buffer",
                module: &module,
                vertex: "vs_id",
                fragment: Some("fs_id"),
                buffers: &[Some(VERTEX_LAYOUT)],
                targets: &[target(ID_FORMAT)],
                depth: Some((true, wgpu::CompareFunction::Less)),
                cull: None,
            },
        );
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
        let mut pass = clearing_pass(enc, "id buffer", &[&self.ids_view], Some(&self.depth_view));
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        pass.set_vertex_buffer(0, vertices.slice(..));
        pass.draw(0..vertex_count, 0..1);
    }
}
