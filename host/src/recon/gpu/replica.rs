//! Replica pass: the mesh with the estimated albedo under the irradiance
//! the frame was estimated with (the frame's lights and packed shadow maps
//! where the rung left a visible texel without one), composited over the
//! observation frame.

use super::resources::{
    PipelineSpec, VERTEX_LAYOUT, clearing_pass, read_texture, render_pipeline, target, texture,
    uniform_buffer, view,
};
use super::{GpuContext, GpuError, shaders};
use crate::image::RgbImage;

const TARGET: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;
const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// GPU layout of `Replica` in replica.wgsl (80 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReplicaUniform {
    pub view_proj: [[f32; 4]; 4],
    pub atlas_size: u32,
    pub radiance_scale: f32,
    /// 1: the rung wrote E for every layout texel this frame; 0: for the
    /// observed texels only.
    pub every_texel: u32,
    pub _pad: u32,
}

const _: () = assert!(std::mem::size_of::<ReplicaUniform>() == 80);

/// The buffers the replica reads, owned by the other passes.
#[derive(Debug)]
pub struct ReplicaInputs<'a> {
    pub observation: &'a wgpu::Texture,
    pub fused_mean: &'a wgpu::Buffer,
    pub fused_count: &'a wgpu::Buffer,
    pub lights_uniform: &'a wgpu::Buffer,
    pub frames_uniform: &'a wgpu::Buffer,
    pub light_count: &'a wgpu::Buffer,
    pub shadow_params: &'a wgpu::Buffer,
    pub shadow_depths: &'a wgpu::Buffer,
    pub cap_lut: &'a wgpu::Buffer,
    /// The rung's per-texel E (vec4, w > 0 where written).
    pub irradiance: &'a wgpu::Buffer,
    /// This frame's observation atlas (A = confidence).
    pub observation_atlas: &'a wgpu::Texture,
}

#[derive(Debug)]
pub struct ReplicaPass {
    background: wgpu::RenderPipeline,
    mesh: wgpu::RenderPipeline,
    background_bind: wgpu::BindGroup,
    mesh_bind: wgpu::BindGroup,
    uniform: wgpu::Buffer,
    target: wgpu::Texture,
    depth: wgpu::Texture,
}

fn entry(binding: u32, resource: wgpu::BindingResource<'_>) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource }
}

impl ReplicaPass {
    pub fn new(ctx: &GpuContext, width: u32, height: u32, inputs: &ReplicaInputs<'_>) -> Self {
        let module = ctx.shader("replica", shaders::REPLICA);
        let targets = [target(TARGET)];
        let spec = |vertex, fragment, buffers, depth| PipelineSpec {
            label: "replica",
            module: &module,
            vertex,
            fragment: Some(fragment),
            buffers,
            targets: &targets,
            depth: Some(depth),
            cull: None,
        };
        let background = render_pipeline(
            ctx,
            &spec(
                "vs_background",
                "fs_background",
                &[],
                (false, wgpu::CompareFunction::Always),
            ),
        );
        let mesh = render_pipeline(
            ctx,
            &spec(
                "vs_mesh",
                "fs_mesh",
                &[Some(VERTEX_LAYOUT)],
                (true, wgpu::CompareFunction::Less),
            ),
        );
        let uniform = uniform_buffer(ctx, "replica", std::mem::size_of::<ReplicaUniform>() as u64);
        let obs_view = view(inputs.observation);
        let atlas_view = view(inputs.observation_atlas);
        let background_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("replica background"),
            layout: &background.get_bind_group_layout(0),
            entries: &[
                entry(0, uniform.as_entire_binding()),
                entry(1, wgpu::BindingResource::TextureView(&obs_view)),
            ],
        });
        let mesh_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("replica mesh"),
            layout: &mesh.get_bind_group_layout(0),
            entries: &[
                entry(0, uniform.as_entire_binding()),
                entry(2, inputs.fused_mean.as_entire_binding()),
                entry(3, inputs.lights_uniform.as_entire_binding()),
                entry(4, inputs.frames_uniform.as_entire_binding()),
                entry(5, inputs.light_count.as_entire_binding()),
                entry(6, inputs.shadow_params.as_entire_binding()),
                entry(7, inputs.shadow_depths.as_entire_binding()),
                entry(8, inputs.fused_count.as_entire_binding()),
                entry(9, inputs.cap_lut.as_entire_binding()),
                entry(10, inputs.irradiance.as_entire_binding()),
                entry(11, wgpu::BindingResource::TextureView(&atlas_view)),
            ],
        });
        let usage = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        let target = texture(ctx, "replica", width, height, TARGET, usage, 1);
        let depth = texture(ctx, "replica depth", width, height, DEPTH, usage, 1);
        Self {
            background,
            mesh,
            background_bind,
            mesh_bind,
            uniform,
            target,
            depth,
        }
    }

    /// Renders and reads back the HDR replica (a readback: call when it is
    /// written out, not every frame).
    pub fn render(
        &self,
        ctx: &GpuContext,
        uniform: &ReplicaUniform,
        vertices: &wgpu::Buffer,
        vertex_count: u32,
    ) -> Result<RgbImage, GpuError> {
        ctx.queue
            .write_buffer(&self.uniform, 0, bytemuck::bytes_of(uniform));
        let (tv, dv) = (view(&self.target), view(&self.depth));
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = clearing_pass(&mut enc, "replica", &[&tv], Some(&dv));
            pass.set_pipeline(&self.background);
            pass.set_bind_group(0, &self.background_bind, &[]);
            pass.draw(0..3, 0..1);
            pass.set_pipeline(&self.mesh);
            pass.set_bind_group(0, &self.mesh_bind, &[]);
            pass.set_vertex_buffer(0, vertices.slice(..));
            pass.draw(0..vertex_count, 0..1);
        }
        ctx.queue.submit([enc.finish()]);
        let bytes = read_texture(ctx, &self.target, 16)?;
        let px: &[[f32; 4]] = bytemuck::cast_slice(&bytes);
        Ok(RgbImage {
            width: self.target.width(),
            height: self.target.height(),
            pixels: px.iter().map(|p| [p[0], p[1], p[2]]).collect(),
        })
    }
}
