//! Lights computed elsewhere (the CPU extractor) uploaded into the same
//! buffers the GPU extractor fills: for comparing the GPU passes with the
//! CPU reference under identical lights.

use super::GpuContext;
use super::resources::storage_buffer;
use crate::lighting::DirectionalLight;

/// Capacity of the light buffers, whichever source fills them.
pub const MAX_LIGHTS: usize = 1024;

#[derive(Debug)]
pub struct LightBuffers {
    /// array<Light, MAX_LIGHTS> (32 bytes each, common.wgsl's layout).
    pub lights: wgpu::Buffer,
    /// One u32: the number of valid lights.
    pub count: wgpu::Buffer,
}

impl LightBuffers {
    pub fn new(ctx: &GpuContext) -> Self {
        Self {
            lights: storage_buffer(ctx, "lights", (MAX_LIGHTS * 32) as u64),
            count: storage_buffer(ctx, "light count", 16),
        }
    }

    pub fn upload(&self, ctx: &GpuContext, lights: &[DirectionalLight]) {
        let n = lights.len().min(MAX_LIGHTS);
        let mut data = Vec::with_capacity(n * 8);
        for l in &lights[..n] {
            let d = l.direction_world;
            data.extend_from_slice(&[d.x as f32, d.y as f32, d.z as f32, l.sin2_half_angle as f32]);
            data.extend_from_slice(&[
                l.irradiance[0] as f32,
                l.irradiance[1] as f32,
                l.irradiance[2] as f32,
                0.0,
            ]);
        }
        if !data.is_empty() {
            ctx.queue
                .write_buffer(&self.lights, 0, bytemuck::cast_slice(&data));
        }
        ctx.queue
            .write_buffer(&self.count, 0, bytemuck::cast_slice(&[n as u32, 0, 0, 0]));
    }
}
