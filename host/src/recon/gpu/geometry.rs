//! Geometry atlas pass: the mesh rasterized in UV space, once per mesh:
//! position (relative to the mesh centre) and normal per texel, and the
//! facet id (+1; 0 outside the layout) in the position's w.

use super::resources::{
    PipelineSpec, VERTEX_LAYOUT, clearing_pass, render_pipeline, target, texture, view,
};
use super::{GpuContext, GpuError, shaders};

pub const POSITION_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;
pub const NORMAL_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;

#[derive(Debug)]
pub struct GeometryTextures {
    pub position: wgpu::Texture,
    pub normal: wgpu::Texture,
    pub size: u32,
}

/// Rasterizes `vertices` (an expanded, non-indexed vertex buffer of
/// `vertex_count` vertices) into `size`² textures.
pub fn build(
    ctx: &GpuContext,
    vertices: &wgpu::Buffer,
    vertex_count: u32,
    size: u32,
) -> GeometryTextures {
    let usage = wgpu::TextureUsages::RENDER_ATTACHMENT
        | wgpu::TextureUsages::TEXTURE_BINDING
        | wgpu::TextureUsages::COPY_SRC;
    let position = texture(
        ctx,
        "geometry position",
        size,
        size,
        POSITION_FORMAT,
        usage,
        1,
    );
    let normal = texture(ctx, "geometry normal", size, size, NORMAL_FORMAT, usage, 1);
    let module = ctx.shader("geometry", shaders::GEOMETRY);
    let pipeline = render_pipeline(
        ctx,
        &PipelineSpec {
            label: "geometry atlas",
            module: &module,
            vertex: "vs_uv",
            fragment: Some("fs_geometry"),
            buffers: &[Some(VERTEX_LAYOUT)],
            targets: &[target(POSITION_FORMAT), target(NORMAL_FORMAT)],
            depth: None,
            cull: None,
        },
    );
    let (pv, nv) = (view(&position), view(&normal));
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = clearing_pass(&mut enc, "geometry atlas", &[&pv, &nv], None);
        pass.set_pipeline(&pipeline);
        pass.set_vertex_buffer(0, vertices.slice(..));
        pass.draw(0..vertex_count, 0..1);
    }
    ctx.queue.submit([enc.finish()]);
    GeometryTextures {
        position,
        normal,
        size,
    }
}

impl GeometryTextures {
    /// Facet ids per texel (0 outside the layout), row 0 at the top.
    pub fn read_facets(&self, ctx: &GpuContext) -> Result<Vec<u32>, GpuError> {
        Ok(self
            .read_positions(ctx)?
            .iter()
            .map(|p| p[3] as u32)
            .collect())
    }

    /// Positions (relative to the mesh centre; w = facet id + 1, 0 outside).
    pub fn read_positions(&self, ctx: &GpuContext) -> Result<Vec<[f32; 4]>, GpuError> {
        let bytes = super::resources::read_texture(ctx, &self.position, 16)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }
}
