//! Lights computed elsewhere (the CPU extractor) written into the buffers
//! the GPU extractor fills: for comparing the GPU passes with the CPU
//! reference under identical lights.

use super::GpuContext;
use super::lights::{GpuLight, MAX_LIGHTS};
use crate::lighting::DirectionalLight;

/// Writes `lights` (at most MAX_LIGHTS) and their count.
pub fn upload(
    ctx: &GpuContext,
    lights_buffer: &wgpu::Buffer,
    count_buffer: &wgpu::Buffer,
    lights: &[DirectionalLight],
) {
    let n = lights.len().min(MAX_LIGHTS);
    let data: Vec<GpuLight> = lights[..n]
        .iter()
        .map(|l| {
            let d = l.direction_world;
            GpuLight {
                direction: [d.x as f32, d.y as f32, d.z as f32],
                sin2_half_angle: l.sin2_half_angle as f32,
                irradiance: l.irradiance.map(|v| v as f32),
                _pad: 0.0,
            }
        })
        .collect();
    if !data.is_empty() {
        ctx.queue
            .write_buffer(lights_buffer, 0, bytemuck::cast_slice(&data));
    }
    ctx.queue
        .write_buffer(count_buffer, 0, bytemuck::cast_slice(&[n as u32, 0, 0, 0]));
}
