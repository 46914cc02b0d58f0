//! Irradiance atlas pass: E per texel from the lights and the packed shadow
//! maps; and the lights' total (the frame's largest possible E).

use super::resources::{bind_group, compute_pipeline, storage_buffer, view};
use super::{GpuContext, shaders};

#[derive(Debug)]
pub struct Irradiance {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    total_pipeline: wgpu::ComputePipeline,
    total_bind: wgpu::BindGroup,
    /// vec4 per texel (E rgb, 1 inside the layout).
    pub irradiance: wgpu::Buffer,
    /// One vec4: Σ_j I_j (rgb) and the light count.
    pub light_total: wgpu::Buffer,
    lights: wgpu::Buffer,
    light_frames: wgpu::Buffer,
    pub lights_uniform: wgpu::Buffer,
    pub frames_uniform: wgpu::Buffer,
    /// Per light: sin α and the cap factor sampled across the horizon band.
    pub cap_lut: wgpu::Buffer,
    size: u32,
}

impl Irradiance {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        ctx: &GpuContext,
        lights: &wgpu::Buffer,
        light_count: &wgpu::Buffer,
        shadow_params: &wgpu::Buffer,
        shadow_depths: &wgpu::Buffer,
        position: &wgpu::Texture,
        normal: &wgpu::Texture,
        observation_atlas: &wgpu::Texture,
        size: u32,
    ) -> Self {
        let pipeline = compute_pipeline(ctx, "irradiance", shaders::IRRADIANCE, "cs_irradiance");
        let irradiance = storage_buffer(ctx, "irradiance", size as u64 * size as u64 * 16);
        let uniform = |label: &str, bytes: u64| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let lights_uniform = uniform("lights (uniform)", (super::lights::MAX_LIGHTS * 32) as u64);
        let frames_uniform = uniform(
            "light frames (uniform)",
            (super::lights::MAX_LIGHTS * 48) as u64,
        );
        // mat3x3<f32> is 48 bytes in storage.
        let cap_lut = storage_buffer(
            ctx,
            "cap factor tables",
            (super::lights::MAX_LIGHTS * 34 * 4) as u64,
        );
        let light_frames =
            storage_buffer(ctx, "light frames", (super::lights::MAX_LIGHTS * 48) as u64);
        let bind = bind_group(
            ctx,
            "irradiance",
            &pipeline.get_bind_group_layout(0),
            &[
                lights_uniform.as_entire_binding(),
                light_count.as_entire_binding(),
                shadow_params.as_entire_binding(),
                shadow_depths.as_entire_binding(),
                wgpu::BindingResource::TextureView(&view(position)),
                wgpu::BindingResource::TextureView(&view(normal)),
                irradiance.as_entire_binding(),
                wgpu::BindingResource::TextureView(&view(observation_atlas)),
                frames_uniform.as_entire_binding(),
                cap_lut.as_entire_binding(),
            ],
        );
        let total_pipeline =
            compute_pipeline(ctx, "light total", shaders::LIGHT_TOTAL, "cs_light_total");
        let light_total = storage_buffer(ctx, "light total", 16);
        let total_bind = bind_group(
            ctx,
            "light total",
            &total_pipeline.get_bind_group_layout(0),
            &[
                lights.as_entire_binding(),
                light_count.as_entire_binding(),
                light_total.as_entire_binding(),
                light_frames.as_entire_binding(),
                cap_lut.as_entire_binding(),
            ],
        );
        Self {
            pipeline,
            bind,
            total_pipeline,
            total_bind,
            irradiance,
            light_total,
            lights: lights.clone(),
            light_frames,
            lights_uniform,
            frames_uniform,
            cap_lut,
            size,
        }
    }

    pub fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.total_pipeline);
        pass.set_bind_group(0, &self.total_bind, &[]);
        pass.dispatch_workgroups(1, 1, 1);
        drop(pass);
        let bytes = (super::lights::MAX_LIGHTS * 32) as u64;
        enc.copy_buffer_to_buffer(&self.lights, 0, &self.lights_uniform, 0, bytes);
        enc.copy_buffer_to_buffer(
            &self.light_frames,
            0,
            &self.frames_uniform,
            0,
            bytes / 32 * 48,
        );
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        let groups = self.size.div_ceil(8);
        pass.dispatch_workgroups(groups, groups, 1);
    }
}
