//! Geometry atlas pass: the mesh rasterized in UV space, once per mesh:
//! position (relative to the mesh centre) and normal per texel, and the
//! facet id (+1; 0 outside the layout) in the position's w.

use super::resources::{VERTEX_LAYOUT, texture, view};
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
    let targets = [
        Some(wgpu::ColorTargetState {
            format: POSITION_FORMAT,
            blend: None,
            write_mask: wgpu::ColorWrites::ALL,
        }),
        Some(wgpu::ColorTargetState {
            format: NORMAL_FORMAT,
            blend: None,
            write_mask: wgpu::ColorWrites::ALL,
        }),
    ];
    let pipeline = ctx
        .device
        .create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("geometry atlas"),
            layout: None,
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_uv"),
                compilation_options: Default::default(),
                buffers: &[Some(VERTEX_LAYOUT)],
            },
            primitive: wgpu::PrimitiveState {
                cull_mode: None,
                ..Default::default()
            },
            depth_stencil: None,
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs_geometry"),
                compilation_options: Default::default(),
                targets: &targets,
            }),
            multiview_mask: None,
            cache: None,
        });
    let views = [view(&position), view(&normal)];
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let attachments: Vec<Option<wgpu::RenderPassColorAttachment<'_>>> = views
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
        let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("geometry atlas"),
            color_attachments: &attachments,
            depth_stencil_attachment: None,
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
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
