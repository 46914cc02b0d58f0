//! Inverse texturing pass and the observation image it samples: uploaded
//! as half floats with a per-frame power-of-two scale (so that 10⁹ never
//! overflows f16's 65504), mip-mapped so that atlas triangles covering few
//! pixels are averaged rather than aliased.

use super::resources::{
    PipelineSpec, VERTEX_LAYOUT, bind_group, clearing_pass, render_pipeline, target, texture,
    uniform_buffer, view,
};
use super::{GpuContext, shaders};
use crate::image::RgbImage;

pub const OBSERVATION_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba16Float;
pub const ATLAS_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;

/// GPU layout of `Frame` in texturing.wgsl (176 bytes, explicitly padded).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FrameUniform {
    pub camera_from_world: [[f32; 4]; 4],
    pub camera_position: [f32; 3],
    pub near: f32,
    pub intrinsics: [f32; 4],
    pub distortion: [f32; 4],
    pub image_size: [f32; 2],
    pub far: f32,
    pub speed_term: f32,
    pub weights: [f32; 4],
    pub grazing_cosine: f32,
    pub radiance_scale: f32,
    pub same_surface_cosine: f32,
    pub depth_tolerance: f32,
    /// The pixels sent: x0, y0, x1, y1 (the whole image when it all was).
    pub region: [f32; 4],
}

const _: () = assert!(std::mem::size_of::<FrameUniform>() == 176);

#[derive(Debug)]
pub struct InverseTexturing {
    pipeline: wgpu::RenderPipeline,
    uniform: wgpu::Buffer,
    bind: wgpu::BindGroup,
    mip_chain: MipChain,
    pub observation: wgpu::Texture,
    pub atlas: wgpu::Texture,
    atlas_view: wgpu::TextureView,
}

/// What inverse texturing is sized for and reads.
#[derive(Clone, Copy, Debug)]
pub struct TexturingInputs<'a> {
    /// The observation image's size in pixels.
    pub image_width: u32,
    pub image_height: u32,
    /// Atlas texels per side.
    pub atlas_size: u32,
    /// Mip-map the observation.
    pub mipmaps: bool,
    /// The id buffer's facet ids (the tap test).
    pub ids: &'a wgpu::Texture,
    /// Per triangle its face normal, and the mesh's vertices (whole
    /// triangles are tested).
    pub face_normals: &'a wgpu::Buffer,
    pub vertices: &'a wgpu::Buffer,
}

/// The observation's mip chain: level k is drawn from level k−1.
#[derive(Debug)]
struct MipChain {
    pipeline: wgpu::RenderPipeline,
    /// Per level from 1: the bind group over the level before it.
    binds: Vec<wgpu::BindGroup>,
    /// One view per level.
    views: Vec<wgpu::TextureView>,
}

impl MipChain {
    fn new(ctx: &GpuContext, observation: &wgpu::Texture) -> Self {
        let mips = observation.mip_level_count();
        let module = ctx.shader("mip", shaders::MIP);
        let pipeline = render_pipeline(
            ctx,
            &PipelineSpec {
                label: "observation mips",
                module: &module,
                vertex: "vs_fullscreen",
                fragment: Some("fs_downsample"),
                buffers: &[],
                targets: &[target(OBSERVATION_FORMAT)],
                depth: None,
                cull: None,
            },
        );
        let level_view = |level: u32| {
            observation.create_view(&wgpu::TextureViewDescriptor {
                base_mip_level: level,
                mip_level_count: Some(1),
                ..Default::default()
            })
        };
        let views: Vec<_> = (0..mips).map(level_view).collect();
        let sampler = ctx.device.create_sampler(&wgpu::SamplerDescriptor {
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let binds = (1..mips)
            .map(|k| {
                bind_group(
                    ctx,
                    "mip",
                    &pipeline.get_bind_group_layout(0),
                    &[
                        wgpu::BindingResource::TextureView(&views[k as usize - 1]),
                        wgpu::BindingResource::Sampler(&sampler),
                    ],
                )
            })
            .collect();
        Self {
            pipeline,
            binds,
            views,
        }
    }

    /// Records levels 1.. from level 0.
    fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        for k in 1..self.views.len() {
            let mut pass = clearing_pass(enc, "mip", &[&self.views[k]], None);
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.binds[k - 1], &[]);
            pass.draw(0..3, 0..1);
        }
    }
}

impl InverseTexturing {
    pub fn new(ctx: &GpuContext, inputs: &TexturingInputs<'_>) -> Self {
        let mips = if inputs.mipmaps {
            32 - inputs.image_width.max(inputs.image_height).leading_zeros()
        } else {
            1
        };
        let observation = texture(
            ctx,
            "observation",
            inputs.image_width,
            inputs.image_height,
            OBSERVATION_FORMAT,
            wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::COPY_DST
                | wgpu::TextureUsages::RENDER_ATTACHMENT,
            mips,
        );
        let atlas = texture(
            ctx,
            "observation atlas",
            inputs.atlas_size,
            inputs.atlas_size,
            ATLAS_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT
                | wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::COPY_SRC,
            1,
        );
        let uniform = uniform_buffer(ctx, "frame", std::mem::size_of::<FrameUniform>() as u64);
        let (pipeline, bind) = Self::texturing_pass(ctx, inputs, &uniform, &observation);
        Self {
            atlas_view: view(&atlas),
            pipeline,
            uniform,
            bind,
            mip_chain: MipChain::new(ctx, &observation),
            observation,
            atlas,
        }
    }

    /// The triangles drawn at their UVs, sampling the observation.
    fn texturing_pass(
        ctx: &GpuContext,
        inputs: &TexturingInputs<'_>,
        uniform: &wgpu::Buffer,
        observation: &wgpu::Texture,
    ) -> (wgpu::RenderPipeline, wgpu::BindGroup) {
        let module = ctx.shader("texturing", shaders::TEXTURING);
        let pipeline = render_pipeline(
            ctx,
            &PipelineSpec {
                label: "inverse texturing",
                module: &module,
                vertex: "vs_texturing",
                fragment: Some("fs_texturing"),
                buffers: &[Some(VERTEX_LAYOUT)],
                targets: &[target(ATLAS_FORMAT)],
                depth: None,
                cull: None,
            },
        );
        let sampler = ctx.device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("observation"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Linear,
            ..Default::default()
        });
        let obs_view = view(observation);
        let bind = bind_group(
            ctx,
            "inverse texturing",
            &pipeline.get_bind_group_layout(0),
            &[
                uniform.as_entire_binding(),
                wgpu::BindingResource::TextureView(&obs_view),
                wgpu::BindingResource::Sampler(&sampler),
                wgpu::BindingResource::TextureView(&view(inputs.ids)),
                inputs.face_normals.as_entire_binding(),
                inputs.vertices.as_entire_binding(),
            ],
        );
        (pipeline, bind)
    }

    /// Uploads the observation (scaled half floats) and records its mips.
    /// Returns the scale that turns texture values back into radiance.
    pub fn upload(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        image: &RgbImage,
    ) -> f32 {
        let (rgba, exposure_scale) = observation_texels(image);
        super::resources::write_texture(ctx, &self.observation, 8, bytemuck::cast_slice(&rgba));
        self.mip_chain.encode(enc);
        exposure_scale
    }

    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        frame: &FrameUniform,
        vertices: &wgpu::Buffer,
        vertex_count: u32,
    ) {
        ctx.queue
            .write_buffer(&self.uniform, 0, bytemuck::bytes_of(frame));
        let mut pass = clearing_pass(enc, "inverse texturing", &[&self.atlas_view], None);
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        pass.set_vertex_buffer(0, vertices.slice(..));
        pass.draw(0..vertex_count, 0..1);
    }
}

/// The observation as the texture holds it: RGBA half floats (bits) with
/// a power-of-two scale, and the scale. Invalid pixels (NaN, ±∞, negative)
/// go up as 0 with alpha 0, so that no filtered tap mixes them in (NaN × 0
/// is still NaN). The values are rhocap_shared::radiance::encode_f16_scaled
/// of the valid pixels, converted in one pass (slice conversion: SIMD
/// where the CPU has it).
fn observation_texels(image: &RgbImage) -> (Vec<u16>, f32) {
    let valid = |p: &[f32; 3]| {
        (p[0] >= 0.0 && p[1] >= 0.0 && p[2] >= 0.0)
            && (p[0].is_finite() && p[1].is_finite() && p[2].is_finite())
    };
    let mut max = 0.0f32;
    for p in &image.pixels {
        if valid(p) {
            max = max.max(p[0].max(p[1]).max(p[2]));
        }
    }
    let exposure_scale = rhocap_shared::radiance::f16_exposure_scale(max);
    // A power of two: multiplying by its inverse is exact, as dividing.
    let inverse = 1.0 / exposure_scale;
    use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
    let mut rgba = vec![0u16; image.pixels.len() * 4];
    let mut scaled = [0.0f32; 4 * 256];
    for (pixels, out) in image.pixels.chunks(256).zip(rgba.chunks_mut(4 * 256)) {
        for (p, s) in pixels.iter().zip(scaled.chunks_exact_mut(4)) {
            s.copy_from_slice(&if valid(p) {
                [p[0] * inverse, p[1] * inverse, p[2] * inverse, 1.0]
            } else {
                [0.0; 4]
            });
        }
        let n = out.len();
        out.reinterpret_cast_mut::<half::f16>()
            .convert_from_f32_slice(&scaled[..n]);
    }
    (rgba, exposure_scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass upload holds what encoding the valid pixels with
    /// encode_f16_scaled does, with alpha 1, and 0 with alpha 0 elsewhere.
    #[test]
    fn observation_texels_are_the_shared_f16_encoding() {
        let mut k = 0u32;
        let image = RgbImage::from_fn(37, 11, |c, r| {
            k = k.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let v = (k >> 8) as f32 / (1 << 24) as f32 * 3e4 * (c + r) as f32;
            match (c * 7 + r) % 23 {
                0 => [f32::NAN, v, v],
                1 => [v, -1.0, v],
                2 => [v, v, f32::INFINITY],
                3 => [-0.0, 1e-30, v],
                _ => [v, v * 0.5, v * 1e-6],
            }
        });
        let (rgba, scale) = observation_texels(&image);
        let valid: Vec<bool> = image
            .pixels
            .iter()
            .map(|p| p.iter().all(|v| v.is_finite() && *v >= 0.0))
            .collect();
        let flat: Vec<f32> = image
            .pixels
            .iter()
            .zip(&valid)
            .flat_map(|(p, &ok)| if ok { *p } else { [0.0; 3] })
            .collect();
        let (values, expected_scale) = rhocap_shared::radiance::encode_f16_scaled(&flat);
        assert_eq!(scale, expected_scale);
        for (i, ok) in valid.iter().enumerate() {
            for c in 0..3 {
                assert_eq!(rgba[4 * i + c], values[3 * i + c].to_bits(), "pixel {i}");
            }
            let alpha = if *ok { half::f16::ONE } else { half::f16::ZERO };
            assert_eq!(rgba[4 * i + 3], alpha.to_bits());
        }
    }
}
