//! Irradiance atlas pass: E per observed texel from the lights and the
//! packed shadow maps; and the lights' total (the frame's largest possible
//! E).

use super::resources::{bind_group, compute_pipeline, compute_pipeline_with, storage_buffer, view};
use super::{GpuContext, shaders};

/// Which irradiance this pass computes (the GPU's rungs of the ladder).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Sh9,
    SunSh9,
    Lights,
    ShadowMaps,
    RayTraced,
}

#[derive(Debug)]
pub struct Irradiance {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    unshadowed_pipeline: wgpu::ComputePipeline,
    unshadowed_bind: wgpu::BindGroup,
    ray_pipeline: wgpu::ComputePipeline,
    ray_bind: wgpu::BindGroup,
    sun_sky_pipeline: wgpu::ComputePipeline,
    sun_sky_bind: wgpu::BindGroup,
    /// Irradiance the lights do not carry, added to their total.
    extra_total: wgpu::Buffer,
    sh9_pipeline: wgpu::ComputePipeline,
    sh9_bind: wgpu::BindGroup,
    /// Nine vec4: the SH9 coefficients convolved with the clamped cosine.
    pub sh9_uniform: wgpu::Buffer,
    total_pipeline: wgpu::ComputePipeline,
    total_bind: wgpu::BindGroup,
    /// vec4 per texel (E rgb, 1 inside the layout) where observed this
    /// frame (SH9 and the environment: every texel); elsewhere what an
    /// earlier frame left.
    pub irradiance: wgpu::Buffer,
    /// One vec4: Σ_j I_j (rgb) and the light count.
    pub light_total: wgpu::Buffer,
    lights: wgpu::Buffer,
    light_frames: wgpu::Buffer,
    pub lights_uniform: wgpu::Buffer,
    pub frames_uniform: wgpu::Buffer,
    /// Per light: sin α and the cap factor sampled across the horizon band.
    pub cap_lut: wgpu::Buffer,
    /// Per light: the four vec4 of irradiance.wgsl's LightRecord, written
    /// by the lights' total pass and copied into `records_uniform`.
    records: wgpu::Buffer,
    records_uniform: wgpu::Buffer,
    /// The cap tables as neighbour pairs, and the uniform copy of the
    /// first 128 lights' (read instead where the frame's slots fit).
    cap_pairs: wgpu::Buffer,
    cap_pairs_uniform: wgpu::Buffer,
    size: u32,
}

/// Bytes of one light's record (four vec4).
const RECORD_BYTES: u64 = 64;
/// Intervals of a light's cap table (CAP_LUT_STEPS in common.wgsl).
const CAP_LUT_STEPS: u64 = 32;
/// The uniform copy of the cap tables (irradiance.wgsl's array of 4096
/// vec4): the first 128 lights.
const CAP_PAIRS_UNIFORM_BYTES: u64 = 4096 * 16;
/// Facets per row of the cone texture (irradiance.wgsl's CONE_ROW).
const CONE_ROW: u32 = 4096;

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
        texel_list: &super::texels::TexelList,
        size: u32,
        pcf: bool,
        light_slots: u32,
        bvh: &super::bvh::GpuBvh,
        cones: &[crate::scene::UnoccludedCone],
    ) -> Self {
        // With subgroups, lights are culled and loaded per subgroup.
        let source = if ctx.subgroups {
            shaders::IRRADIANCE_SUBGROUPS
        } else {
            shaders::IRRADIANCE
        };
        let flag = |on: bool| if on { 1.0 } else { 0.0 };
        // The tables of the frame's light slots fit the uniform copy (128).
        let cap_uniform = light_slots as u64 * CAP_LUT_STEPS * 16 <= CAP_PAIRS_UNIFORM_BYTES;
        let constants = |mode: &[(&'static str, f64)]| {
            let mut all = vec![("PCF", flag(pcf)), ("CAP_PAIRS_UNIFORM", flag(cap_uniform))];
            all.extend_from_slice(mode);
            all
        };
        let pipeline =
            compute_pipeline_with(ctx, "irradiance", source, "cs_irradiance", &constants(&[]));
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
        let record_bytes = super::lights::MAX_LIGHTS as u64 * RECORD_BYTES;
        let records = storage_buffer(ctx, "light records", record_bytes);
        let records_uniform = uniform("light records (uniform)", record_bytes);
        let cap_pairs = storage_buffer(
            ctx,
            "cap table pairs",
            super::lights::MAX_LIGHTS as u64 * CAP_LUT_STEPS * 16,
        );
        let cap_pairs_uniform = uniform("cap table pairs (uniform)", CAP_PAIRS_UNIFORM_BYTES);
        let sh9_uniform = uniform("sh9 coefficients", 9 * 16);
        let bvh_nodes = super::resources::storage_buffer_init(
            ctx,
            "bvh nodes",
            bytemuck::cast_slice(&bvh.nodes),
        );
        let bvh_triangles = super::resources::storage_buffer_init(
            ctx,
            "bvh triangles",
            bytemuck::cast_slice(&bvh.triangles),
        );
        // Per facet: normal and cos of the half-angle.
        let mut cone_data: Vec<[f32; 4]> = cones
            .iter()
            .map(|c| {
                let n = c.normal.as_vec3();
                // w: cos of the half-angle, + 4 where the mesh's inside
                // lies below the facet (irradiance.wgsl's texel_cone).
                let inside = if c.inside_below { 4.0 } else { 0.0 };
                [n.x, n.y, n.z, c.half_angle.cos() as f32 + inside]
            })
            .collect();
        // A texture, rows of CONE_ROW facets, one texel at least: the pass
        // has all the storage buffers every adapter must support.
        let width = (cone_data.len() as u32).clamp(1, CONE_ROW);
        let height = (cone_data.len() as u32).div_ceil(CONE_ROW).max(1);
        cone_data.resize((width * height) as usize, [0.0, 0.0, 1.0, 1.0]);
        let facet_cones = super::resources::texture(
            ctx,
            "facet cones",
            width,
            height,
            wgpu::TextureFormat::Rgba32Float,
            wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            1,
        );
        super::resources::write_texture(ctx, &facet_cones, 16, bytemuck::cast_slice(&cone_data));
        let cones_view = view(&facet_cones);
        let extra_total = uniform("extra light total", 16);
        let (position_view, normal_view, observation_view) =
            (view(position), view(normal), view(observation_atlas));
        let entries = [
            records_uniform.as_entire_binding(),
            light_count.as_entire_binding(),
            shadow_params.as_entire_binding(),
            shadow_depths.as_entire_binding(),
            wgpu::BindingResource::TextureView(&position_view),
            wgpu::BindingResource::TextureView(&normal_view),
            irradiance.as_entire_binding(),
            texel_list.texels.as_entire_binding(),
            texel_list.header.as_entire_binding(),
            cap_pairs.as_entire_binding(),
            sh9_uniform.as_entire_binding(),
            bvh_nodes.as_entire_binding(),
            bvh_triangles.as_entire_binding(),
            cap_pairs_uniform.as_entire_binding(),
            wgpu::BindingResource::TextureView(&cones_view),
        ];
        let bind = bind_group(
            ctx,
            "irradiance",
            &pipeline.get_bind_group_layout(0),
            &entries,
        );
        // An auto layout belongs to its pipeline: the variant gets its own
        // bind group over the same resources.
        let unshadowed_pipeline = compute_pipeline_with(
            ctx,
            "irradiance (no shadows)",
            source,
            "cs_irradiance",
            &constants(&[("SHADOWS", 0.0)]),
        );
        let unshadowed_bind = bind_group(
            ctx,
            "irradiance (no shadows)",
            &unshadowed_pipeline.get_bind_group_layout(0),
            &entries,
        );
        let ray_pipeline = compute_pipeline_with(
            ctx,
            "irradiance (ray-traced)",
            source,
            "cs_irradiance",
            &constants(&[("RAY_TRACED", 1.0)]),
        );
        let ray_bind = bind_group(
            ctx,
            "irradiance (ray-traced)",
            &ray_pipeline.get_bind_group_layout(0),
            &entries,
        );
        let sun_sky_pipeline = compute_pipeline_with(
            ctx,
            "irradiance (sun + sh9 sky)",
            source,
            "cs_irradiance",
            &constants(&[("SKY_SH9", 1.0)]),
        );
        let sun_sky_bind = bind_group(
            ctx,
            "irradiance (sun + sh9 sky)",
            &sun_sky_pipeline.get_bind_group_layout(0),
            &entries,
        );
        let sh9_pipeline =
            compute_pipeline(ctx, "irradiance sh9", shaders::IRRADIANCE_SH9, "cs_sh9");
        let sh9_bind = bind_group(
            ctx,
            "irradiance sh9",
            &sh9_pipeline.get_bind_group_layout(0),
            &[
                wgpu::BindingResource::TextureView(&position_view),
                wgpu::BindingResource::TextureView(&normal_view),
                wgpu::BindingResource::TextureView(&observation_view),
                irradiance.as_entire_binding(),
                sh9_uniform.as_entire_binding(),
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
                extra_total.as_entire_binding(),
                shadow_params.as_entire_binding(),
                records.as_entire_binding(),
                cap_pairs.as_entire_binding(),
            ],
        );
        Self {
            ray_pipeline,
            ray_bind,
            sun_sky_pipeline,
            sun_sky_bind,
            extra_total,
            pipeline,
            bind,
            unshadowed_pipeline,
            unshadowed_bind,
            sh9_pipeline,
            sh9_bind,
            sh9_uniform,
            total_pipeline,
            total_bind,
            irradiance,
            light_total,
            lights: lights.clone(),
            light_frames,
            lights_uniform,
            frames_uniform,
            cap_lut,
            records,
            records_uniform,
            cap_pairs,
            cap_pairs_uniform,
            size,
        }
    }

    /// SH9 mode: the frame's coefficients, and the frame's largest
    /// possible irradiance ∫L dΩ in place of the lights' total.
    pub fn upload_sh9(&self, ctx: &GpuContext, sh: &crate::lighting::sh::Sh9) {
        let mut data = [0f32; 36];
        for (k, c) in sh.convolved().iter().enumerate() {
            data[k * 4..k * 4 + 3].copy_from_slice(&c.map(|v| v as f32));
        }
        ctx.queue
            .write_buffer(&self.sh9_uniform, 0, bytemuck::cast_slice(&data));
        let total = sh.coefficients[0].map(|v| (v / 0.282_094_791_773_878_1) as f32);
        ctx.queue.write_buffer(
            &self.light_total,
            0,
            bytemuck::cast_slice(&[total[0], total[1], total[2], 0.0]),
        );
    }

    /// Sun + SH9 mode: the sky's coefficients and its ∫L dΩ (added to the
    /// sun's irradiance as the frame's largest possible E). Other modes
    /// with lights: `None` (nothing added).
    pub fn upload_sky(&self, ctx: &GpuContext, sky: Option<&crate::lighting::sh::Sh9>) {
        let mut extra = [0f32; 4];
        if let Some(sky) = sky {
            let mut data = [0f32; 36];
            for (k, c) in sky.convolved().iter().enumerate() {
                data[k * 4..k * 4 + 3].copy_from_slice(&c.map(|v| v as f32));
            }
            ctx.queue
                .write_buffer(&self.sh9_uniform, 0, bytemuck::cast_slice(&data));
            for c in 0..3 {
                extra[c] = (sky.coefficients[0][c] / 0.282_094_791_773_878_1) as f32;
            }
        }
        ctx.queue
            .write_buffer(&self.extra_total, 0, bytemuck::cast_slice(&extra));
    }

    /// Records the pass; the modes with lights run over `texel_list` (this
    /// frame's, already encoded) and leave the other texels at zero.
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        mode: Mode,
        texel_list: &super::texels::TexelList,
    ) {
        if mode == Mode::Sh9 {
            let groups = self.size.div_ceil(8);
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.sh9_pipeline);
            pass.set_bind_group(0, &self.sh9_bind, &[]);
            pass.dispatch_workgroups(groups, groups, 1);
            return;
        }
        self.encode_light_total(enc);
        let mut pass = enc.begin_compute_pass(&Default::default());
        let (pipeline, bind) = match mode {
            Mode::ShadowMaps => (&self.pipeline, &self.bind),
            Mode::SunSh9 => (&self.sun_sky_pipeline, &self.sun_sky_bind),
            Mode::RayTraced => (&self.ray_pipeline, &self.ray_bind),
            _ => (&self.unshadowed_pipeline, &self.unshadowed_bind),
        };
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, bind, &[]);
        texel_list.dispatch(&mut pass);
    }

    /// The lights' total, light frames and cap tables, and the copies of
    /// lights and frames into the uniforms the texel passes read.
    pub fn encode_light_total(&self, enc: &mut wgpu::CommandEncoder) {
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
        enc.copy_buffer_to_buffer(
            &self.records,
            0,
            &self.records_uniform,
            0,
            bytes / 32 * RECORD_BYTES,
        );
        enc.copy_buffer_to_buffer(
            &self.cap_pairs,
            0,
            &self.cap_pairs_uniform,
            0,
            CAP_PAIRS_UNIFORM_BYTES,
        );
    }
}
