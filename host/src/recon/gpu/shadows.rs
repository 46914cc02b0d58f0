//! Packed shadow maps: every light's orthographic depth map in one tile of
//! one depth texture (8×8 tiles of 128² for 64 lights, as in the paper).

use super::resources::{
    PipelineSpec, VERTEX_LAYOUT, bind_group, clearing_pass, render_pipeline, texture,
    uniform_buffer, view,
};
use super::{GpuContext, GpuError, shaders};

pub const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// GPU layout of `ShadowParams` in common.wgsl (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ShadowParams {
    pub tiles_x: u32,
    pub tile_size: u32,
    pub pcf: u32,
    pub light_count_max: u32,
    pub radius: f32,
    pub normal_offset: f32,
    pub depth_bias: f32,
    pub row_pitch: u32,
}

const _: () = assert!(std::mem::size_of::<ShadowParams>() == 32);

/// The shadow atlas's size and lookups.
#[derive(Clone, Copy, Debug)]
pub struct ShadowSettings {
    /// Tiles: one per light slot.
    pub max_lights: u32,
    /// Texels per tile side.
    pub tile_size: u32,
    /// The mesh's bounding sphere (metres, at the mesh centre).
    pub radius: f64,
    /// Percentage-closer filtering of the lookups.
    pub pcf: bool,
    /// Which way a closed mesh's triangles face (back faces culled).
    pub closure: Option<crate::scene::Closure>,
}

#[derive(Debug)]
pub struct ShadowAtlas {
    pipeline: wgpu::RenderPipeline,
    bind: wgpu::BindGroup,
    pub params: ShadowParams,
    pub params_buffer: wgpu::Buffer,
    pub depth: wgpu::Texture,
    depth_view: wgpu::TextureView,
    pub max_lights: u32,
    /// The depth atlas copied row by row (row_pitch texels), f32.
    pub depth_buffer: wgpu::Buffer,
}

impl ShadowAtlas {
    /// Room for `max_lights` tiles of `tile_size`², around a bounding
    /// sphere of `radius` (metres) at the mesh centre, for the `lights`
    /// and `light_count` the extractor leaves.
    pub fn new(
        ctx: &GpuContext,
        lights: &wgpu::Buffer,
        light_count: &wgpu::Buffer,
        settings: &ShadowSettings,
    ) -> Result<Self, GpuError> {
        let ShadowSettings {
            max_lights,
            tile_size,
            radius,
            pcf,
            closure,
        } = *settings;
        let tiles_x = (max_lights as f64).sqrt().ceil() as u32;
        let tiles_y = max_lights.div_ceil(tiles_x);
        let (w, h) = (tiles_x * tile_size, tiles_y * tile_size);
        if w.max(h) > ctx.limits.max_texture_dimension_2d {
            return Err(GpuError::Unsupported(format!(
                "a shadow atlas of {max_lights} tiles of {tile_size}² needs {w}×{h} texels, over this adapter's {} limit",
                ctx.limits.max_texture_dimension_2d
            )));
        }
        let radius = radius * 1.01;
        let texel = 2.0 * radius / tile_size as f64;
        let params = ShadowParams {
            tiles_x,
            tile_size,
            pcf: pcf as u32,
            light_count_max: max_lights,
            radius: radius as f32,
            // Lift the lookup off the surface by 1.5 map texels and allow one
            // texel of depth: enough against acne on slopes up to ~55°.
            normal_offset: (1.5 * texel) as f32,
            depth_bias: (1.0 / tile_size as f64) as f32,
            // Buffer copies need rows of a multiple of 256 bytes.
            row_pitch: (w * 4).div_ceil(256) * 64,
        };
        let params_buffer = uniform_buffer(ctx, "shadow params", 32);
        ctx.queue
            .write_buffer(&params_buffer, 0, bytemuck::bytes_of(&params));
        let module = ctx.shader("shadow", shaders::SHADOW);
        let pipeline = render_pipeline(
            ctx,
            &PipelineSpec {
                label: "shadow atlas",
                module: &module,
                vertex: "vs_shadow",
                fragment: None,
                buffers: &[Some(VERTEX_LAYOUT)],
                targets: &[],
                depth: Some((true, wgpu::CompareFunction::Less)),
                // A closed mesh's nearest surface along any ray from the
                // light faces the light: the faces turned away cannot set
                // a depth and are not drawn (half the fragments).
                cull: closure.map(|c| match c {
                    crate::scene::Closure::Outward => wgpu::Face::Back,
                    crate::scene::Closure::Inward => wgpu::Face::Front,
                }),
            },
        );
        let bind = bind_group(
            ctx,
            "shadow",
            &pipeline.get_bind_group_layout(0),
            &[
                lights.as_entire_binding(),
                light_count.as_entire_binding(),
                params_buffer.as_entire_binding(),
            ],
        );
        let depth = texture(
            ctx,
            "shadow atlas",
            w,
            h,
            FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT
                | wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::COPY_SRC,
            1,
        );
        let depth_buffer = super::resources::storage_buffer(
            ctx,
            "shadow depths",
            params.row_pitch as u64 * 4 * h as u64,
        );
        Ok(Self {
            depth_view: view(&depth),
            pipeline,
            bind,
            params,
            params_buffer,
            depth,
            max_lights,
            depth_buffer,
        })
    }

    pub fn view(&self) -> &wgpu::TextureView {
        &self.depth_view
    }

    /// Draws the mesh once per light slot (slots past the frame's light
    /// count draw nothing: the count stays on the GPU).
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        vertices: &wgpu::Buffer,
        vertex_count: u32,
        lights: u32,
    ) {
        let mut pass = clearing_pass(enc, "shadow atlas", &[], Some(&self.depth_view));
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        pass.set_vertex_buffer(0, vertices.slice(..));
        let t = self.params.tile_size as f32;
        for j in 0..lights.min(self.max_lights) {
            let (x, y) = (
                (j % self.params.tiles_x) as f32 * t,
                (j / self.params.tiles_x) as f32 * t,
            );
            pass.set_viewport(x, y, t, t, 0.0, 1.0);
            pass.draw(0..vertex_count, j..j + 1);
        }
        drop(pass);
        let (w, h) = (self.depth.width(), self.depth.height());
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.depth,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::DepthOnly,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.depth_buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.params.row_pitch * 4),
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
