//! Irradiance atlas pass: E per observed texel from the lights and the
//! packed shadow maps; and the lights' total (the frame's largest possible
//! E).

use super::resources::{
    bind_group, compute_pipeline, compute_pipeline_with, storage_buffer, storage_buffer_init,
    texture, uniform_buffer, view, write_texture,
};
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
    /// The texel pass by mode, one pipeline per set of overrides.
    texel_passes: TexelPasses,
    sh9_pass: Pass,
    total_pass: Pass,
    /// Irradiance the lights do not carry, added to their total.
    extra_total: wgpu::Buffer,
    /// Nine vec4: the SH9 coefficients convolved with the clamped cosine.
    pub sh9_uniform: wgpu::Buffer,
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

/// What the irradiance passes read: made by the passes before them, and
/// grouped by where it comes from.
#[derive(Clone, Copy, Debug)]
pub struct IrradianceInputs<'a> {
    pub atlas: AtlasInputs<'a>,
    /// This frame's observed texels: the modes with lights run over them.
    pub texel_list: &'a super::texels::TexelList,
    pub lights: LightInputs<'a>,
    pub occluders: Occluders<'a>,
}

/// The atlas a pass writes E over (this one and the environment's): its
/// size, the mesh rasterized in UV space, and this frame's observation.
#[derive(Clone, Copy, Debug)]
pub struct AtlasInputs<'a> {
    /// Texels per side.
    pub size: u32,
    pub position: &'a wgpu::Texture,
    pub normal: &'a wgpu::Texture,
    /// The observation atlas (alpha: observed this frame).
    pub observation: &'a wgpu::Texture,
}

/// The lighting model's inputs: the frame's lights and their shadow maps.
#[derive(Clone, Copy, Debug)]
pub struct LightInputs<'a> {
    pub lights: &'a wgpu::Buffer,
    pub count: &'a wgpu::Buffer,
    pub shadow_params: &'a wgpu::Buffer,
    pub shadow_depths: &'a wgpu::Buffer,
    /// The most lights a frame has: whether their cap tables fit the
    /// uniform copy.
    pub slots: u32,
    /// Percentage-closer filtering of the shadow lookups.
    pub pcf: bool,
}

/// What may shadow a texel: the mesh's tree for shadow rays, and per facet
/// the cone of directions nothing of the mesh can shadow.
#[derive(Clone, Copy, Debug)]
pub struct Occluders<'a> {
    pub bvh: &'a super::bvh::GpuBvh,
    pub cones: &'a [crate::scene::UnoccludedCone],
}

/// A compute pipeline and its bind group: an auto layout belongs to its
/// pipeline, so each variant gets its own bind group over the same
/// resources.
#[derive(Debug)]
struct Pass {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
}

impl Pass {
    fn new(
        ctx: &GpuContext,
        label: &str,
        pipeline: wgpu::ComputePipeline,
        entries: &[wgpu::BindingResource<'_>],
    ) -> Self {
        let bind = bind_group(ctx, label, &pipeline.get_bind_group_layout(0), entries);
        Self { pipeline, bind }
    }

    fn set(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
    }
}

/// irradiance.wgsl's `cs_irradiance` per mode with lights.
#[derive(Debug)]
struct TexelPasses {
    shadow_maps: Pass,
    unshadowed: Pass,
    ray_traced: Pass,
    sun_sky: Pass,
}

/// The per-light tables the lights' total pass writes and the texel passes
/// read, their uniform copies, and the totals.
struct LightBuffers {
    lights_uniform: wgpu::Buffer,
    frames_uniform: wgpu::Buffer,
    cap_lut: wgpu::Buffer,
    light_frames: wgpu::Buffer,
    records: wgpu::Buffer,
    records_uniform: wgpu::Buffer,
    cap_pairs: wgpu::Buffer,
    cap_pairs_uniform: wgpu::Buffer,
    sh9_uniform: wgpu::Buffer,
    extra_total: wgpu::Buffer,
    light_total: wgpu::Buffer,
}

impl LightBuffers {
    fn new(ctx: &GpuContext) -> Self {
        let max_lights = super::lights::MAX_LIGHTS as u64;
        let record_bytes = max_lights * RECORD_BYTES;
        Self {
            lights_uniform: uniform_buffer(ctx, "lights (uniform)", max_lights * 32),
            // mat3x3<f32> is 48 bytes in storage.
            frames_uniform: uniform_buffer(ctx, "light frames (uniform)", max_lights * 48),
            cap_lut: storage_buffer(ctx, "cap factor tables", max_lights * 34 * 4),
            light_frames: storage_buffer(ctx, "light frames", max_lights * 48),
            records: storage_buffer(ctx, "light records", record_bytes),
            records_uniform: uniform_buffer(ctx, "light records (uniform)", record_bytes),
            cap_pairs: storage_buffer(ctx, "cap table pairs", max_lights * CAP_LUT_STEPS * 16),
            cap_pairs_uniform: uniform_buffer(
                ctx,
                "cap table pairs (uniform)",
                CAP_PAIRS_UNIFORM_BYTES,
            ),
            sh9_uniform: uniform_buffer(ctx, "sh9 coefficients", 9 * 16),
            extra_total: uniform_buffer(ctx, "extra light total", 16),
            light_total: storage_buffer(ctx, "light total", 16),
        }
    }
}

/// The occluders on the device: the tree's nodes and triangles, and the
/// facet cones as a texture.
struct OccluderResources {
    bvh_nodes: wgpu::Buffer,
    bvh_triangles: wgpu::Buffer,
    cones: wgpu::TextureView,
}

impl OccluderResources {
    fn upload(ctx: &GpuContext, occluders: &Occluders<'_>) -> Self {
        let bvh_nodes =
            storage_buffer_init(ctx, "bvh nodes", bytemuck::cast_slice(&occluders.bvh.nodes));
        let bvh_triangles = storage_buffer_init(
            ctx,
            "bvh triangles",
            bytemuck::cast_slice(&occluders.bvh.triangles),
        );
        let (width, height, cone_data) = cone_texels(occluders.cones);
        let facet_cones = texture(
            ctx,
            "facet cones",
            width,
            height,
            wgpu::TextureFormat::Rgba32Float,
            wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            1,
        );
        write_texture(ctx, &facet_cones, 16, bytemuck::cast_slice(&cone_data));
        Self {
            bvh_nodes,
            bvh_triangles,
            cones: view(&facet_cones),
        }
    }
}

/// Per facet its cone's normal and, in w, the cos of its half-angle, + 4
/// where the mesh's inside lies below the facet (irradiance.wgsl's
/// texel_cone); as rows of CONE_ROW facets, one texel at least, so the
/// pass stays within the storage buffers every adapter must support.
fn cone_texels(cones: &[crate::scene::UnoccludedCone]) -> (u32, u32, Vec<[f32; 4]>) {
    let mut data: Vec<[f32; 4]> = cones
        .iter()
        .map(|c| {
            let n = c.normal.as_vec3();
            let inside = if c.inside_below { 4.0 } else { 0.0 };
            [n.x, n.y, n.z, c.half_angle.cos() as f32 + inside]
        })
        .collect();
    let width = (data.len() as u32).clamp(1, CONE_ROW);
    let height = (data.len() as u32).div_ceil(CONE_ROW).max(1);
    data.resize((width * height) as usize, [0.0, 0.0, 1.0, 1.0]);
    (width, height, data)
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
    pub fn new(ctx: &GpuContext, inputs: &IrradianceInputs<'_>) -> Self {
        let size = inputs.atlas.size;
        let buffers = LightBuffers::new(ctx);
        let irradiance = storage_buffer(ctx, "irradiance", size as u64 * size as u64 * 16);
        let occluders = OccluderResources::upload(ctx, &inputs.occluders);
        let texel_passes = Self::texel_passes(ctx, inputs, &buffers, &irradiance, &occluders);
        let sh9_pass = Self::sh9_pass(ctx, &inputs.atlas, &buffers, &irradiance);
        let total_pass = Self::total_pass(ctx, &inputs.lights, &buffers);
        let LightBuffers {
            lights_uniform,
            frames_uniform,
            cap_lut,
            light_frames,
            records,
            records_uniform,
            cap_pairs,
            cap_pairs_uniform,
            sh9_uniform,
            extra_total,
            light_total,
        } = buffers;
        Self {
            texel_passes,
            sh9_pass,
            total_pass,
            extra_total,
            sh9_uniform,
            irradiance,
            light_total,
            lights: inputs.lights.lights.clone(),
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

    /// The texel pass's variants, by pipeline overrides over one source and
    /// one set of resources.
    fn texel_passes(
        ctx: &GpuContext,
        inputs: &IrradianceInputs<'_>,
        buffers: &LightBuffers,
        irradiance: &wgpu::Buffer,
        occluders: &OccluderResources,
    ) -> TexelPasses {
        let (atlas, lights) = (&inputs.atlas, &inputs.lights);
        // With subgroups, lights are culled and loaded per subgroup.
        let source = if ctx.subgroups {
            shaders::IRRADIANCE_SUBGROUPS
        } else {
            shaders::IRRADIANCE
        };
        let flag = |on: bool| if on { 1.0 } else { 0.0 };
        // The tables of the frame's light slots fit the uniform copy (128).
        let cap_uniform = lights.slots as u64 * CAP_LUT_STEPS * 16 <= CAP_PAIRS_UNIFORM_BYTES;
        let (position_view, normal_view) = (view(atlas.position), view(atlas.normal));
        let entries = [
            buffers.records_uniform.as_entire_binding(),
            lights.count.as_entire_binding(),
            lights.shadow_params.as_entire_binding(),
            lights.shadow_depths.as_entire_binding(),
            wgpu::BindingResource::TextureView(&position_view),
            wgpu::BindingResource::TextureView(&normal_view),
            irradiance.as_entire_binding(),
            inputs.texel_list.texels.as_entire_binding(),
            inputs.texel_list.header.as_entire_binding(),
            buffers.cap_pairs.as_entire_binding(),
            buffers.sh9_uniform.as_entire_binding(),
            occluders.bvh_nodes.as_entire_binding(),
            occluders.bvh_triangles.as_entire_binding(),
            buffers.cap_pairs_uniform.as_entire_binding(),
            wgpu::BindingResource::TextureView(&occluders.cones),
        ];
        let variant = |label: &str, mode: &[(&'static str, f64)]| {
            let mut constants = vec![
                ("PCF", flag(lights.pcf)),
                ("CAP_PAIRS_UNIFORM", flag(cap_uniform)),
            ];
            constants.extend_from_slice(mode);
            let pipeline = compute_pipeline_with(ctx, label, source, "cs_irradiance", &constants);
            Pass::new(ctx, label, pipeline, &entries)
        };
        TexelPasses {
            shadow_maps: variant("irradiance", &[]),
            unshadowed: variant("irradiance (no shadows)", &[("SHADOWS", 0.0)]),
            ray_traced: variant("irradiance (ray-traced)", &[("RAY_TRACED", 1.0)]),
            sun_sky: variant("irradiance (sun + sh9 sky)", &[("SKY_SH9", 1.0)]),
        }
    }

    /// SH9 alone, over every texel of the atlas.
    fn sh9_pass(
        ctx: &GpuContext,
        atlas: &AtlasInputs<'_>,
        buffers: &LightBuffers,
        irradiance: &wgpu::Buffer,
    ) -> Pass {
        let label = "irradiance sh9";
        let pipeline = compute_pipeline(ctx, label, shaders::IRRADIANCE_SH9, "cs_sh9");
        let (position, normal, observation) = (
            view(atlas.position),
            view(atlas.normal),
            view(atlas.observation),
        );
        Pass::new(
            ctx,
            label,
            pipeline,
            &[
                wgpu::BindingResource::TextureView(&position),
                wgpu::BindingResource::TextureView(&normal),
                wgpu::BindingResource::TextureView(&observation),
                irradiance.as_entire_binding(),
                buffers.sh9_uniform.as_entire_binding(),
            ],
        )
    }

    /// The lights' total and their per-light tables.
    fn total_pass(ctx: &GpuContext, lights: &LightInputs<'_>, buffers: &LightBuffers) -> Pass {
        let label = "light total";
        let pipeline = compute_pipeline(ctx, label, shaders::LIGHT_TOTAL, "cs_light_total");
        Pass::new(
            ctx,
            label,
            pipeline,
            &[
                lights.lights.as_entire_binding(),
                lights.count.as_entire_binding(),
                buffers.light_total.as_entire_binding(),
                buffers.light_frames.as_entire_binding(),
                buffers.cap_lut.as_entire_binding(),
                buffers.extra_total.as_entire_binding(),
                lights.shadow_params.as_entire_binding(),
                buffers.records.as_entire_binding(),
                buffers.cap_pairs.as_entire_binding(),
            ],
        )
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
            self.sh9_pass.set(&mut pass);
            pass.dispatch_workgroups(groups, groups, 1);
            return;
        }
        self.encode_light_total(enc);
        let mut pass = enc.begin_compute_pass(&Default::default());
        let passes = &self.texel_passes;
        match mode {
            Mode::ShadowMaps => &passes.shadow_maps,
            Mode::SunSh9 => &passes.sun_sky,
            Mode::RayTraced => &passes.ray_traced,
            _ => &passes.unshadowed,
        }
        .set(&mut pass);
        texel_list.dispatch(&mut pass);
    }

    /// The lights' total, light frames and cap tables, and the copies of
    /// lights and frames into the uniforms the texel passes read.
    pub fn encode_light_total(&self, enc: &mut wgpu::CommandEncoder) {
        let mut pass = enc.begin_compute_pass(&Default::default());
        self.total_pass.set(&mut pass);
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
