//! The environment rung on the GPU: the whole map on a direction grid with
//! visibility traced once per texel and direction on the CPU (the object
//! is rigid and the light distant, so the bits never change), uploaded as
//! bit masks; per frame only the grid's radiance × solid angle goes up.

use super::resources::{
    bind_group, compute_pipeline, storage_buffer, storage_buffer_init, uniform_buffer, view,
};
use super::{GpuContext, GpuError, shaders};
use crate::lighting::Environment;
use crate::lighting::transfer::Transfer;
use crate::scene::{GeometryAtlas, Mesh, RayCaster};

#[derive(Debug)]
pub struct EnvironmentPass {
    transfer: Transfer,
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    weights: wgpu::Buffer,
    size: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EnvParams {
    directions: u32,
    words_per_texel: u32,
    _pad: [u32; 2],
}

impl EnvironmentPass {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        ctx: &GpuContext,
        mesh: &Mesh,
        grid: u32,
        size: u32,
        position: &wgpu::Texture,
        normal: &wgpu::Texture,
        observation_atlas: &wgpu::Texture,
        irradiance: &wgpu::Buffer,
    ) -> Result<Self, GpuError> {
        let atlas = GeometryAtlas::build(mesh, size, size);
        let transfer = Transfer::trace(&atlas, &RayCaster::new(mesh), grid.max(4));
        let mask_bytes = (transfer.mask_bytes() as u64).max(16);
        if mask_bytes > ctx.limits.max_storage_buffer_binding_size as u64 {
            return Err(GpuError::Unsupported(format!(
                "the environment model's visibility masks need {} MiB, over this adapter's {} MiB storage binding; use a smaller --env-grid or --atlas-size, or --backend cpu",
                mask_bytes >> 20,
                ctx.limits.max_storage_buffer_binding_size >> 20
            )));
        }
        let words: Vec<u32> = transfer
            .masks()
            .iter()
            .flat_map(|w| [*w as u32, (*w >> 32) as u32])
            .collect();
        let rows: Vec<u32> = (0..atlas.texels.len())
            .map(|i| transfer.row(i).map_or(u32::MAX, |r| r as u32))
            .collect();
        let directions: Vec<[f32; 4]> = transfer
            .directions()
            .iter()
            .map(|d| [d.x as f32, d.y as f32, d.z as f32, 0.0])
            .collect();
        let params = EnvParams {
            directions: directions.len() as u32,
            words_per_texel: (transfer.words_per_texel() * 2) as u32,
            _pad: [0; 2],
        };
        let params_buffer = uniform_buffer(ctx, "environment params", 16);
        ctx.queue
            .write_buffer(&params_buffer, 0, bytemuck::bytes_of(&params));
        let masks = storage_buffer_init(ctx, "environment masks", bytemuck::cast_slice(&words));
        let rows = storage_buffer_init(ctx, "environment rows", bytemuck::cast_slice(&rows));
        let dirs = storage_buffer_init(
            ctx,
            "environment directions",
            bytemuck::cast_slice(&directions),
        );
        let weights = storage_buffer(ctx, "environment weights", directions.len() as u64 * 16);
        let pipeline = compute_pipeline(
            ctx,
            "irradiance (environment)",
            shaders::IRRADIANCE_ENV,
            "cs_environment",
        );
        let bind = bind_group(
            ctx,
            "irradiance (environment)",
            &pipeline.get_bind_group_layout(0),
            &[
                wgpu::BindingResource::TextureView(&view(position)),
                wgpu::BindingResource::TextureView(&view(normal)),
                wgpu::BindingResource::TextureView(&view(observation_atlas)),
                irradiance.as_entire_binding(),
                params_buffer.as_entire_binding(),
                rows.as_entire_binding(),
                masks.as_entire_binding(),
                dirs.as_entire_binding(),
                weights.as_entire_binding(),
            ],
        );
        Ok(Self {
            transfer,
            pipeline,
            bind,
            weights,
            size,
        })
    }

    /// The frame's grid radiance × solid angle, and its sum as the frame's
    /// largest possible irradiance.
    pub fn upload(&self, ctx: &GpuContext, env: &Environment, light_total: &wgpu::Buffer) {
        let w = self.transfer.weights(&self.transfer.grid_radiance(env));
        let mut total = [0f32; 4];
        let data: Vec<[f32; 4]> = w
            .iter()
            .map(|v| {
                for c in 0..3 {
                    total[c] += v[c] as f32;
                }
                [v[0] as f32, v[1] as f32, v[2] as f32, 0.0]
            })
            .collect();
        ctx.queue
            .write_buffer(&self.weights, 0, bytemuck::cast_slice(&data));
        ctx.queue
            .write_buffer(light_total, 0, bytemuck::cast_slice(&total));
    }

    pub fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        let groups = self.size.div_ceil(8);
        pass.dispatch_workgroups(groups, groups, 1);
    }
}
