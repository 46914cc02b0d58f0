//! Ratio and fusion pass: ρ_t = πL/E with the reference's rules, fused into
//! per-texel f32 accumulators on the GPU. Read back only when written out.

use super::resources::{bind_group, compute_pipeline_with, storage_buffer, uniform_buffer, view};
use super::texels::TexelList;
use super::{GpuContext, GpuError, shaders};
use crate::recon::fusion::TexelAccumulator;
use crate::recon::{FrameStats, FusionRule, ReflectanceRules};

/// GPU layout of `Fusion` in fusion.wgsl (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FusionUniform {
    pub rule: u32,
    pub lambda: f32,
    pub min_irradiance_fraction: f32,
    pub reject_above: f32,
    pub width: u32,
    pub height: u32,
    pub _pad: [u32; 2],
}

const _: () = assert!(std::mem::size_of::<FusionUniform>() == 32);

/// What the fusion pass reads: this frame's observation and irradiance.
#[derive(Clone, Copy, Debug)]
pub struct FusionInputs<'a> {
    pub observation_atlas: &'a wgpu::Texture,
    pub irradiance: &'a wgpu::Buffer,
    /// The frame's largest possible E (the small-E rule's scale).
    pub light_total: &'a wgpu::Buffer,
    /// This frame's observed texels, the ones fused.
    pub texel_list: &'a TexelList,
}

/// How the fusion pass fuses, and over how many texels.
#[derive(Clone, Copy, Debug)]
pub struct FusionSettings {
    /// Atlas texels per side.
    pub size: u32,
    pub rule: FusionRule,
    pub reflectance: ReflectanceRules,
    /// Accumulators stored as half floats (`--precision f16`).
    pub storage_f16: bool,
}

#[derive(Debug)]
pub struct Fusion {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    /// Per texel: mean (rgb) and summed confidence.
    pub mean: wgpu::Buffer,
    /// Per texel: spread (rgb) and summed squared confidence.
    pub spread: wgpu::Buffer,
    /// Per texel: observations fused.
    pub count: wgpu::Buffer,
    pub stats: wgpu::Buffer,
    size: u32,
}

impl Fusion {
    pub fn new(ctx: &GpuContext, inputs: &FusionInputs<'_>, settings: &FusionSettings) -> Self {
        let FusionInputs {
            observation_atlas,
            irradiance,
            light_total,
            texel_list,
        } = *inputs;
        let FusionSettings {
            size,
            rule,
            reflectance: rules,
            storage_f16,
        } = *settings;
        // With subgroups, counts by ballot instead of a workgroup barrier.
        let (source, entry) = if ctx.subgroups {
            (shaders::FUSION_SUBGROUPS, "cs_fusion_subgroups")
        } else {
            (shaders::FUSION, "cs_fusion")
        };
        let pipeline = compute_pipeline_with(
            ctx,
            "fusion",
            source,
            entry,
            &[("STORAGE_F16", if storage_f16 { 1.0 } else { 0.0 })],
        );
        let uniform = uniform_buffer(ctx, "fusion", 32);
        let (rule_id, lambda) = match rule {
            FusionRule::Mean => (0, 0.0),
            FusionRule::Exponential { lambda } => (1, lambda as f32),
        };
        let u = FusionUniform {
            rule: rule_id,
            lambda,
            min_irradiance_fraction: rules.min_irradiance_fraction as f32,
            reject_above: rules.reject_above as f32,
            width: size,
            height: size,
            _pad: [0; 2],
        };
        ctx.queue.write_buffer(&uniform, 0, bytemuck::bytes_of(&u));
        let texels = size as u64 * size as u64;
        let mean = storage_buffer(ctx, "fused mean", texels * 16);
        let spread = storage_buffer(ctx, "fused spread", texels * 16);
        let count = storage_buffer(ctx, "fused count", texels * 4);
        let stats = storage_buffer(ctx, "stats", 32);
        let bind = bind_group(
            ctx,
            "fusion",
            &pipeline.get_bind_group_layout(0),
            &[
                uniform.as_entire_binding(),
                wgpu::BindingResource::TextureView(&view(observation_atlas)),
                irradiance.as_entire_binding(),
                light_total.as_entire_binding(),
                mean.as_entire_binding(),
                stats.as_entire_binding(),
                spread.as_entire_binding(),
                count.as_entire_binding(),
                texel_list.texels.as_entire_binding(),
                texel_list.header.as_entire_binding(),
            ],
        );
        Self {
            pipeline,
            bind,
            mean,
            spread,
            count,
            stats,
            size,
        }
    }

    /// Fuses this frame's observed texels (`texel_list`, already encoded).
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder, texel_list: &TexelList) {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        texel_list.dispatch(&mut pass);
    }

    pub fn read(&self, ctx: &GpuContext) -> Result<Vec<TexelAccumulator>, GpuError> {
        let texels = self.size as u64 * self.size as u64;
        let mean = ctx.read_buffer(&self.mean, texels * 16)?;
        let spread = ctx.read_buffer(&self.spread, texels * 16)?;
        let count = ctx.read_buffer(&self.count, texels * 4)?;
        let mean: &[[f32; 4]] = bytemuck::cast_slice(&mean);
        let spread: &[[f32; 4]] = bytemuck::cast_slice(&spread);
        let count: &[u32] = bytemuck::cast_slice(&count);
        Ok((0..texels as usize)
            .map(|i| TexelAccumulator {
                weight: mean[i][3] as f64,
                weight_squared: spread[i][3] as f64,
                count: count[i],
                mean: [0, 1, 2].map(|c| mean[i][c] as f64),
                spread: [0, 1, 2].map(|c| spread[i][c] as f64),
            })
            .collect())
    }

    /// Replaces the fused estimate (a re-lit one, in `read`'s layout).
    pub fn write(&self, ctx: &GpuContext, accumulators: &[TexelAccumulator]) {
        let mean: Vec<[f32; 4]> = accumulators
            .iter()
            .map(|a| [a.mean[0], a.mean[1], a.mean[2], a.weight].map(|v| v as f32))
            .collect();
        let spread: Vec<[f32; 4]> = accumulators
            .iter()
            .map(|a| [a.spread[0], a.spread[1], a.spread[2], a.weight_squared].map(|v| v as f32))
            .collect();
        let count: Vec<u32> = accumulators.iter().map(|a| a.count).collect();
        ctx.queue
            .write_buffer(&self.mean, 0, bytemuck::cast_slice(&mean));
        ctx.queue
            .write_buffer(&self.spread, 0, bytemuck::cast_slice(&spread));
        ctx.queue
            .write_buffer(&self.count, 0, bytemuck::cast_slice(&count));
    }

    /// Texel counts summed over every frame so far.
    pub fn read_stats(&self, ctx: &GpuContext) -> Result<FrameStats, GpuError> {
        let bytes = ctx.read_buffer(&self.stats, 32)?;
        let c: &[u32] = bytemuck::cast_slice(&bytes);
        Ok(FrameStats {
            observed: c[0] as usize,
            fused: c[1] as usize,
            withheld_low_irradiance: c[2] as usize,
            withheld_implausible: c[3] as usize,
            clamped: c[4] as usize,
            lights: 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recon::gpu::resources::{storage_buffer_init, texture, write_texture};

    /// 10⁵ frames of fusion in f32 on the device: the running mean stays
    /// where it belongs (no drift), the counts are exact.
    #[test]
    fn hundred_thousand_gpu_frames_do_not_drift() {
        let ctx = GpuContext::new().expect("a GPU adapter (lavapipe in CI)");
        let size = 8u32;
        let n = (size * size) as usize;
        // L = 0.4·E/π everywhere with confidence 0.37: ρ_t = 0.4 each frame.
        let e = 3.0f32;
        let l = 0.4 * e / std::f32::consts::PI;
        let obs = texture(
            &ctx,
            "obs",
            size,
            size,
            wgpu::TextureFormat::Rgba32Float,
            wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            1,
        );
        let texels: Vec<[f32; 4]> = vec![[l, l, l, 0.37]; n];
        write_texture(&ctx, &obs, 16, bytemuck::cast_slice(&texels));
        let irr = storage_buffer_init(&ctx, "e", bytemuck::cast_slice(&vec![[e, e, e, 1.0f32]; n]));
        let total = storage_buffer_init(
            &ctx,
            "total",
            bytemuck::cast_slice(&[[10.0f32, 10.0, 10.0, 1.0]]),
        );
        for (rule, f16) in [
            (FusionRule::Mean, false),
            (FusionRule::Exponential { lambda: 0.02 }, false),
            (FusionRule::Mean, true),
            (FusionRule::Exponential { lambda: 0.02 }, true),
        ] {
            // f16 storage: 0.4 is kept as the nearest half, 0.39990234.
            let tol = if f16 { 3e-4 } else { 1e-5 };
            let list = TexelList::new(&ctx, &obs, size);
            let f = Fusion::new(
                &ctx,
                &FusionInputs {
                    observation_atlas: &obs,
                    irradiance: &irr,
                    light_total: &total,
                    texel_list: &list,
                },
                &FusionSettings {
                    size,
                    rule,
                    reflectance: ReflectanceRules::default(),
                    storage_f16: f16,
                },
            );
            const FRAMES: usize = 100_000;
            for _ in 0..FRAMES / 5000 {
                let mut enc = ctx.device.create_command_encoder(&Default::default());
                list.encode(&mut enc);
                for _ in 0..5000 {
                    f.encode(&mut enc, &list);
                }
                ctx.queue.submit([enc.finish()]);
            }
            let acc = f.read(&ctx).unwrap();
            for a in &acc {
                assert_eq!(a.count, FRAMES as u32, "{rule:?}");
                for c in 0..3 {
                    assert!(
                        (a.mean[c] - 0.4).abs() < tol,
                        "{rule:?} f16 {f16}: mean {:?}",
                        a.mean
                    );
                    assert!(a.spread[c].abs() < 1e-6, "{rule:?}: spread {:?}", a.spread);
                }
            }
            assert_eq!(f.read_stats(&ctx).unwrap().fused, FRAMES * n);
        }
    }
}
