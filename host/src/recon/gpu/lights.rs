//! Light extraction on the GPU: the CPU extractors of
//! [`crate::lighting::extract`] as compute passes, leaving the lights and
//! their count in storage buffers for the passes that follow (no readback).
//!
//! One extraction, recorded into the frame's encoder:
//! 1. `prepare`: per texel radiance × solid angle and its luminance (the
//!    importance), sanitised as on the CPU; `reduce_total`: Σ importance.
//! 2. Placing the lights:
//!    - inversion: `row_scan` (each row's conditional CDF), then `draw`,
//!      one workgroup for all 8 rounds of (the marginal CDF and the
//!      `count − found` missing Hammersley points, each claiming its texel
//!      with an atomicMin of (round, index), the winners appended in index
//!      order; the rows with newly claimed texels rescanned), then
//!      `sort_seeds` (by y) and `label`: each texel's nearest seed,
//!      searched outwards in y;
//!    - median cut: an exact summed-area table of importance quantised to
//!      2^-52 of the total, as u64 (`sat_rows`, `sat_columns`), then the
//!      CPU's split loop in one workgroup (`split_regions`): exact energy
//!      comparisons, so exact ties split in the CPU's order.
//! 3. `reduce_regions`: one workgroup per region, its power and first
//!    moments, and its light (direction, irradiance, cap size), rotated
//!    into the world.
//! 4. `compact`: the regions that made a light, in order, and their count.
//!
//! The GPU works in f32; sums are hierarchical (strided per invocation,
//! then trees or short serial scans over chunk totals). The sines and
//! cosines of texel centres come from tables computed in f64, so the
//! directions do not depend on the GPU's trigonometry.
//!
//! The map is uploaded with `queue.write_buffer`, which takes effect at the
//! next submission: record at most one extraction per extractor and
//! submission.

use super::{GpuContext, GpuError};
use crate::lighting::{DirectionalLight, Environment, Extractor};
use glam::DVec3;
use rhocap_shared::envmap;

/// GPU layout of one light: 32 bytes, explicitly padded, matching WGSL
/// `struct Light { direction: vec3<f32>, sin2_half_angle: f32, irradiance: vec3<f32>, _pad: f32 }`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuLight {
    pub direction: [f32; 3],
    pub sin2_half_angle: f32,
    pub irradiance: [f32; 3],
    pub _pad: f32,
}

const _: () = assert!(std::mem::size_of::<GpuLight>() == 32);

impl GpuLight {
    pub fn to_directional(&self) -> DirectionalLight {
        DirectionalLight {
            direction_world: DVec3::from_array(self.direction.map(f64::from)),
            irradiance: self.irradiance.map(f64::from),
            sin2_half_angle: f64::from(self.sin2_half_angle),
        }
    }
}

pub const MAX_LIGHTS: usize = 1024;

/// The uniform every pass reads.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    width: u32,
    height: u32,
    count: u32,
    /// 0: inversion, 1: median cut.
    extractor: u32,
    /// Columns of world_from_environment (w unused).
    rot: [[f32; 4]; 3],
}

const _: () = assert!(std::mem::size_of::<Params>() == 64);

const SHADER_PREPARE: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_prepare.wgsl")
);
const SHADER_INVERSION: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_inversion.wgsl")
);
const SHADER_VORONOI: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_voronoi.wgsl")
);
const SHADER_MEDIAN_CUT: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_median_cut.wgsl")
);
const SHADER_REDUCE: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_reduce.wgsl")
);
const SHADER_COMPACT: &str = concat!(
    include_str!("shaders/lights_common.wgsl"),
    "\n",
    include_str!("shaders/lights_compact.wgsl")
);

/// Every module, by name (the naga test validates each).
pub const SHADERS: &[(&str, &str)] = &[
    ("lights_prepare", SHADER_PREPARE),
    ("lights_inversion", SHADER_INVERSION),
    ("lights_voronoi", SHADER_VORONOI),
    ("lights_median_cut", SHADER_MEDIAN_CUT),
    ("lights_reduce", SHADER_REDUCE),
    ("lights_compact", SHADER_COMPACT),
];

/// Binding kinds, in binding order, of each module's bind group.
#[derive(Clone, Copy)]
enum Binding {
    Uniform,
    Read,
    ReadWrite,
}

use Binding::{Read, ReadWrite, Uniform};

const LAYOUT_PREPARE: &[Binding] = &[
    Uniform, Read, Read, ReadWrite, ReadWrite, ReadWrite, ReadWrite,
];
const LAYOUT_INVERSION: &[Binding] = &[
    Uniform, Read, Read, ReadWrite, ReadWrite, ReadWrite, ReadWrite, ReadWrite, ReadWrite,
];
const LAYOUT_VORONOI: &[Binding] = &[
    Uniform, Read, Read, ReadWrite, ReadWrite, ReadWrite, ReadWrite, Uniform,
];
const LAYOUT_MEDIAN_CUT: &[Binding] = &[Uniform, Read, Read, ReadWrite, ReadWrite, ReadWrite];
const LAYOUT_REDUCE: &[Binding] = &[Uniform, Read, Read, Read, Read, Read, ReadWrite];
const LAYOUT_COMPACT: &[Binding] = &[Uniform, Read, ReadWrite, ReadWrite];

struct Stage {
    layout: wgpu::BindGroupLayout,
    pipelines: Vec<wgpu::ComputePipeline>,
}

impl Stage {
    fn new(
        ctx: &GpuContext,
        name: &str,
        source: &str,
        bindings: &[Binding],
        entries: &[&str],
    ) -> Self {
        let layout_entries: Vec<wgpu::BindGroupLayoutEntry> = bindings
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match b {
                        Uniform => wgpu::BufferBindingType::Uniform,
                        Read => wgpu::BufferBindingType::Storage { read_only: true },
                        ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(name),
                entries: &layout_entries,
            });
        let pipeline_layout = ctx
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(name),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let module = ctx.shader(name, source);
        let pipelines = entries
            .iter()
            .map(|entry| {
                ctx.device
                    .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(entry),
                        layout: Some(&pipeline_layout),
                        module: &module,
                        entry_point: Some(entry),
                        compilation_options: Default::default(),
                        cache: None,
                    })
            })
            .collect();
        Self { layout, pipelines }
    }

    fn bind(&self, ctx: &GpuContext, name: &str, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(name),
            layout: &self.layout,
            entries: &entries,
        })
    }
}

fn storage(ctx: &GpuContext, label: &str, size: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size.max(16),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// The buffers and bind groups that depend on the map's size.
struct MapBuffers {
    width: u32,
    height: u32,
    pixels: wgpu::Buffer,
    prepare: wgpu::BindGroup,
    inversion: wgpu::BindGroup,
    voronoi: wgpu::BindGroup,
    median_cut: wgpu::BindGroup,
    reduce: wgpu::BindGroup,
}

/// The storage buffers sized by the map, before they are bound.
struct MapStorage {
    pixels: wgpu::Buffer,
    tables: wgpu::Buffer,
    texel_data: wgpu::Buffer,
    claim: wgpu::Buffer,
    labels: wgpu::Buffer,
    row_cdf: wgpu::Buffer,
    dirty_rows: wgpu::Buffer,
    marginal: wgpu::Buffer,
    sat: wgpu::Buffer,
}

impl MapStorage {
    fn new(ctx: &GpuContext, w: u32, h: u32) -> Self {
        let texels = u64::from(w) * u64::from(h);
        Self {
            pixels: storage(ctx, "environment pixels", texels * 12),
            tables: storage(ctx, "environment tables", u64::from(3 * h + w + 1) * 16),
            texel_data: storage(ctx, "environment texels", texels * 16),
            claim: storage(ctx, "texel claims", texels * 4),
            labels: storage(ctx, "texel regions", texels * 4),
            row_cdf: storage(ctx, "row cdf", texels * 4),
            dirty_rows: storage(ctx, "rows to rescan", u64::from(h) * 4),
            marginal: storage(ctx, "marginal cdf", u64::from(h) * 4),
            sat: storage(
                ctx,
                "summed-area table",
                u64::from(w + 1) * u64::from(h + 1) * 8,
            ),
        }
    }
}

/// The texel-centre geometry of a `w` × `h` map, in f64 rounded once: per
/// row sin θ, cos θ and the solid angle; per column sin φ, cos φ; and
/// median cut's latitude scale for r0 + r1 = k, as the CPU computes it.
fn texel_tables(w: u32, h: u32) -> Vec<[f32; 4]> {
    let mut table = Vec::with_capacity((3 * h + w + 1) as usize);
    for row in 0..h {
        let theta = std::f64::consts::PI * (f64::from(row) + 0.5) / f64::from(h);
        let omega = envmap::texel_solid_angle(row, w, h);
        table.push([theta.sin() as f32, theta.cos() as f32, omega as f32, 0.0]);
    }
    for col in 0..w {
        let phi = 2.0 * std::f64::consts::PI * (f64::from(col) + 0.5) / f64::from(w);
        table.push([phi.sin() as f32, phi.cos() as f32, 0.0, 0.0]);
    }
    for k in 0..=2 * h {
        let mid_row = f64::from(k) * 0.5 / f64::from(h);
        let lat = (std::f64::consts::PI * mid_row).sin().max(1e-3);
        table.push([lat as f32, 0.0, 0.0, 0.0]);
    }
    table
}

/// Extracts directional lights from an environment map on the GPU.
pub struct GpuLightExtractor {
    prepare: Stage,
    inversion: Stage,
    voronoi: Stage,
    median_cut: Stage,
    reduce: Stage,
    compact: Stage,
    params: wgpu::Buffer,
    seeds: wgpu::Buffer,
    sorted_seeds: wgpu::Buffer,
    /// `sorted_seeds` copied for `label`, which reads it as a uniform.
    sorted_seeds_uniform: wgpu::Buffer,
    bounds: wgpu::Buffer,
    state: wgpu::Buffer,
    region_lights: wgpu::Buffer,
    lights: wgpu::Buffer,
    count: wgpu::Buffer,
    compact_group: wgpu::BindGroup,
    sized: Option<MapBuffers>,
}

impl std::fmt::Debug for GpuLightExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuLightExtractor")
            .field("size", &self.sized.as_ref().map(|s| (s.width, s.height)))
            .finish_non_exhaustive()
    }
}

const WORKGROUP: u32 = 256;

impl GpuLightExtractor {
    pub fn new(ctx: &GpuContext) -> Self {
        let prepare = Stage::new(
            ctx,
            "lights_prepare",
            SHADER_PREPARE,
            LAYOUT_PREPARE,
            &["prepare", "reduce_total"],
        );
        let inversion = Stage::new(
            ctx,
            "lights_inversion",
            SHADER_INVERSION,
            LAYOUT_INVERSION,
            &["row_scan", "draw"],
        );
        let voronoi = Stage::new(
            ctx,
            "lights_voronoi",
            SHADER_VORONOI,
            LAYOUT_VORONOI,
            &["sort_seeds", "label"],
        );
        let median_cut = Stage::new(
            ctx,
            "lights_median_cut",
            SHADER_MEDIAN_CUT,
            LAYOUT_MEDIAN_CUT,
            &["sat_rows", "sat_columns", "split_regions"],
        );
        let reduce = Stage::new(
            ctx,
            "lights_reduce",
            SHADER_REDUCE,
            LAYOUT_REDUCE,
            &["reduce_regions"],
        );
        let compact = Stage::new(
            ctx,
            "lights_compact",
            SHADER_COMPACT,
            LAYOUT_COMPACT,
            &["compact"],
        );
        let params = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("light extraction params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let light_bytes = (MAX_LIGHTS * std::mem::size_of::<GpuLight>()) as u64;
        let seeds = storage(ctx, "light seeds", (MAX_LIGHTS * 16) as u64);
        let sorted_seeds = storage(ctx, "sorted light seeds", (MAX_LIGHTS * 16) as u64);
        let sorted_seeds_uniform = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("sorted light seeds (uniform)"),
            size: (MAX_LIGHTS * 16) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bounds = storage(ctx, "light region bounds", (MAX_LIGHTS * 16) as u64);
        let state = storage(ctx, "light extraction state", 16);
        let region_lights = storage(ctx, "region lights", light_bytes);
        let lights = storage(ctx, "extracted lights", light_bytes);
        let count = storage(ctx, "extracted light count", 16);
        let compact_group = compact.bind(
            ctx,
            "lights_compact",
            &[&params, &region_lights, &lights, &count],
        );
        Self {
            prepare,
            inversion,
            voronoi,
            median_cut,
            reduce,
            compact,
            params,
            seeds,
            sorted_seeds,
            sorted_seeds_uniform,
            bounds,
            state,
            region_lights,
            lights,
            count,
            compact_group,
            sized: None,
        }
    }

    /// (Re)allocates the per-map buffers for a `w` × `h` map.
    fn ensure_size(&mut self, ctx: &GpuContext, w: u32, h: u32) {
        if self
            .sized
            .as_ref()
            .is_some_and(|s| s.width == w && s.height == h)
        {
            return;
        }
        let map = MapStorage::new(ctx, w, h);
        ctx.queue
            .write_buffer(&map.tables, 0, bytemuck::cast_slice(&texel_tables(w, h)));
        self.sized = Some(self.bind_map(ctx, w, h, map));
    }

    /// The stages' bind groups over the per-map buffers and the extractor's
    /// own.
    fn bind_map(&self, ctx: &GpuContext, w: u32, h: u32, map: MapStorage) -> MapBuffers {
        let MapStorage {
            pixels,
            tables,
            texel_data,
            claim,
            labels,
            row_cdf,
            dirty_rows,
            marginal,
            sat,
        } = map;
        let prepare = self.prepare.bind(
            ctx,
            "lights_prepare",
            &[
                &self.params,
                &pixels,
                &tables,
                &texel_data,
                &claim,
                &self.bounds,
                &self.state,
            ],
        );
        let inversion = self.inversion.bind(
            ctx,
            "lights_inversion",
            &[
                &self.params,
                &tables,
                &texel_data,
                &claim,
                &row_cdf,
                &marginal,
                &self.seeds,
                &self.state,
                &dirty_rows,
            ],
        );
        let voronoi = self.voronoi.bind(
            ctx,
            "lights_voronoi",
            &[
                &self.params,
                &tables,
                &self.seeds,
                &self.state,
                &labels,
                &self.bounds,
                &self.sorted_seeds,
                &self.sorted_seeds_uniform,
            ],
        );
        let median_cut = self.median_cut.bind(
            ctx,
            "lights_median_cut",
            &[
                &self.params,
                &tables,
                &texel_data,
                &sat,
                &self.bounds,
                &self.state,
            ],
        );
        let reduce = self.reduce.bind(
            ctx,
            "lights_reduce",
            &[
                &self.params,
                &tables,
                &texel_data,
                &labels,
                &self.bounds,
                &self.state,
                &self.region_lights,
            ],
        );
        MapBuffers {
            width: w,
            height: h,
            pixels,
            prepare,
            inversion,
            voronoi,
            median_cut,
            reduce,
        }
    }

    /// Records the extraction of `count` (1..=MAX_LIGHTS) lights from `env`
    /// (already downsampled by the caller to ≤ 256 wide with
    /// `Environment::downsampled(EXTRACTION_MAX_WIDTH)`) into `encoder`.
    /// Directions are rotated into the world with
    /// `env.world_from_environment`. No CPU readback: the count stays on
    /// the GPU ([`Self::count_buffer`]). The map is uploaded with
    /// `queue.write_buffer`: one extraction per submission.
    pub fn encode(
        &mut self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        env: &Environment,
        count: usize,
        extractor: Extractor,
    ) {
        assert!(
            (1..=MAX_LIGHTS).contains(&count),
            "light count {count} outside 1..={MAX_LIGHTS}"
        );
        let img = &env.image;
        let (w, h) = (img.width, img.height);
        assert!(w > 0 && h > 0, "empty environment map");
        let texels = w * h;
        let groups = texels.max(MAX_LIGHTS as u32).div_ceil(WORKGROUP);
        assert!(
            groups.max(h) <= ctx.limits.max_compute_workgroups_per_dimension,
            "environment map {w}×{h} too large for light extraction; downsample it first"
        );
        self.ensure_size(ctx, w, h);
        let m = env.world_from_environment;
        let col = |v: DVec3| [v.x as f32, v.y as f32, v.z as f32, 0.0];
        let params = Params {
            width: w,
            height: h,
            count: count as u32,
            extractor: match extractor {
                Extractor::Inversion => 0,
                Extractor::MedianCut => 1,
            },
            rot: [col(m.x_axis), col(m.y_axis), col(m.z_axis)],
        };
        ctx.queue
            .write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        let sized = self.sized.as_ref().expect("sized above");
        ctx.queue
            .write_buffer(&sized.pixels, 0, bytemuck::cast_slice(&img.pixels));

        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("light extraction"),
            timestamp_writes: None,
        });
        pass.set_bind_group(0, &sized.prepare, &[]);
        pass.set_pipeline(&self.prepare.pipelines[0]);
        pass.dispatch_workgroups(groups, 1, 1);
        pass.set_pipeline(&self.prepare.pipelines[1]);
        pass.dispatch_workgroups(1, 1, 1);
        match extractor {
            Extractor::Inversion => {
                // Every row's CDF, then all the rounds in one workgroup.
                pass.set_bind_group(0, &sized.inversion, &[]);
                pass.set_pipeline(&self.inversion.pipelines[0]);
                pass.dispatch_workgroups(h, 1, 1);
                pass.set_pipeline(&self.inversion.pipelines[1]);
                pass.dispatch_workgroups(1, 1, 1);
                pass.set_bind_group(0, &sized.voronoi, &[]);
                pass.set_pipeline(&self.voronoi.pipelines[0]);
                pass.dispatch_workgroups((count as u32).div_ceil(64), 1, 1);
                // Copies happen between passes.
                drop(pass);
                encoder.copy_buffer_to_buffer(
                    &self.sorted_seeds,
                    0,
                    &self.sorted_seeds_uniform,
                    0,
                    (MAX_LIGHTS * 16) as u64,
                );
                pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("light extraction (regions)"),
                    timestamp_writes: None,
                });
                pass.set_bind_group(0, &sized.voronoi, &[]);
                pass.set_pipeline(&self.voronoi.pipelines[1]);
                pass.dispatch_workgroups(texels.div_ceil(WORKGROUP), 1, 1);
            }
            Extractor::MedianCut => {
                pass.set_bind_group(0, &sized.median_cut, &[]);
                pass.set_pipeline(&self.median_cut.pipelines[0]);
                pass.dispatch_workgroups((h + 1).div_ceil(64), 1, 1);
                pass.set_pipeline(&self.median_cut.pipelines[1]);
                pass.dispatch_workgroups((w + 1).div_ceil(64), 1, 1);
                pass.set_pipeline(&self.median_cut.pipelines[2]);
                pass.dispatch_workgroups(1, 1, 1);
            }
        }
        pass.set_bind_group(0, &sized.reduce, &[]);
        pass.set_pipeline(&self.reduce.pipelines[0]);
        pass.dispatch_workgroups(count as u32, 1, 1);
        pass.set_bind_group(0, &self.compact_group, &[]);
        pass.set_pipeline(&self.compact.pipelines[0]);
        pass.dispatch_workgroups(1, 1, 1);
    }

    /// Storage buffer: array<GpuLight, MAX_LIGHTS> (unused entries zero).
    pub fn lights_buffer(&self) -> &wgpu::Buffer {
        &self.lights
    }

    /// Storage buffer holding one u32 (16 bytes, the rest zero): the number
    /// of valid lights.
    pub fn count_buffer(&self) -> &wgpu::Buffer {
        &self.count
    }

    /// Reads the lights back (tests, debugging).
    pub fn read_lights(&self, ctx: &GpuContext) -> Result<Vec<DirectionalLight>, GpuError> {
        let count = ctx.read_buffer(&self.count, 4)?;
        let n =
            (u32::from_le_bytes([count[0], count[1], count[2], count[3]]) as usize).min(MAX_LIGHTS);
        if n == 0 {
            return Ok(Vec::new());
        }
        let bytes = ctx.read_buffer(&self.lights, (n * std::mem::size_of::<GpuLight>()) as u64)?;
        let lights: Vec<GpuLight> = bytemuck::pod_collect_to_vec(&bytes);
        Ok(lights.iter().map(GpuLight::to_directional).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use crate::lighting::extract::EXTRACTION_MAX_WIDTH;
    use crate::lighting::extract_lights;
    use glam::DMat3;
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    /// Every WGSL file parses and validates with naga, no device needed.
    #[test]
    fn light_shaders_validate_with_naga() {
        for (name, source) in SHADERS {
            let module = naga::front::wgsl::parse_str(source)
                .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(source)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::all(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(source)));
        }
    }

    #[test]
    fn gpu_light_layout_is_32_bytes() {
        assert_eq!(std::mem::size_of::<GpuLight>(), 32);
        assert_eq!(std::mem::size_of::<Params>(), 64);
    }

    fn gpu() -> Option<GpuContext> {
        match GpuContext::new() {
            Ok(ctx) => Some(ctx),
            Err(e) => {
                eprintln!("SKIPPED (no GPU adapter): {e}");
                None
            }
        }
    }

    fn extract_gpu(
        ctx: &GpuContext,
        ex: &mut GpuLightExtractor,
        env: &Environment,
        count: usize,
        extractor: Extractor,
    ) -> (Vec<DirectionalLight>, Duration) {
        let t0 = Instant::now();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        ex.encode(ctx, &mut enc, env, count, extractor);
        ctx.queue.submit([enc.finish()]);
        ctx.wait();
        let elapsed = t0.elapsed();
        (ex.read_lights(ctx).unwrap(), elapsed)
    }

    fn env_from(w: u32, f: impl Fn(DVec3) -> [f32; 3]) -> Environment {
        let img = RgbImage::from_fn(w, w / 2, |c, r| f(envmap::texel_direction(c, r, w, w / 2)));
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    fn sun_and_sky() -> Environment {
        let sun = DVec3::new(0.3, 0.8, -0.5).normalize();
        env_from(256, |d| {
            let s = 1.0 + 2.0 * d.y.max(0.0) as f32;
            if d.dot(sun) > 0.9995 {
                [20000.0, 18000.0, 16000.0]
            } else if d.y >= 0.0 {
                [s, s * 0.9, s * 1.2]
            } else {
                [0.3, 0.25, 0.2]
            }
        })
    }

    fn real_map(name: &str) -> Environment {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../data/envmaps")
            .join(name);
        let img = RgbImage::read_exr(&path).unwrap();
        Environment::new(Arc::new(img), DMat3::IDENTITY).downsampled(EXTRACTION_MAX_WIDTH)
    }

    /// 20 well-spread normals (a Fibonacci sphere).
    fn normals() -> Vec<DVec3> {
        let n = 20;
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let phi = i as f64 * 2.399_963_229_728_653;
                DVec3::new(r * phi.cos(), y, r * phi.sin())
            })
            .collect()
    }

    fn lights_irradiance(lights: &[DirectionalLight], n: DVec3) -> [f64; 3] {
        let mut e = [0.0; 3];
        for l in lights {
            let cos = l.cosine_factor(n.dot(l.direction_world));
            for (e, i) in e.iter_mut().zip(l.irradiance) {
                *e += i * cos;
            }
        }
        e
    }

    fn total(lights: &[DirectionalLight]) -> [f64; 3] {
        let mut t = [0.0; 3];
        for l in lights {
            for (t, i) in t.iter_mut().zip(l.irradiance) {
                *t += i;
            }
        }
        t
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    /// GPU against CPU on one map: light count, Σ irradiance per channel,
    /// and the irradiance the lights give on 20 normals.
    fn compare(
        ctx: &GpuContext,
        ex: &mut GpuLightExtractor,
        name: &str,
        env: &Environment,
        count: usize,
        extractor: Extractor,
    ) {
        let cpu = extract_lights(env, count, extractor);
        let (gpu, time) = extract_gpu(ctx, ex, env, count, extractor);
        assert!(!cpu.is_empty());
        let count_tolerance = match extractor {
            Extractor::Inversion => (cpu.len() as f64 * 0.02).ceil() as usize,
            Extractor::MedianCut => 0,
        };
        let (tc, tg) = (total(&cpu), total(&gpu));
        let total_err = (0..3).map(|c| rel(tg[c], tc[c])).fold(0.0, f64::max);
        let mut normal_err = 0.0f64;
        for n in normals() {
            let (ec, eg) = (lights_irradiance(&cpu, n), lights_irradiance(&gpu, n));
            for c in 0..3 {
                normal_err = normal_err.max(rel(eg[c], ec[c]));
            }
        }
        println!(
            "{name:>14} {extractor:?} N={count:<5} lights cpu {:>4} gpu {:>4} | Σ irradiance rel err {total_err:.2e} | normals max rel err {normal_err:.2e} | {:.1} ms",
            cpu.len(),
            gpu.len(),
            time.as_secs_f64() * 1e3
        );
        assert!(
            cpu.len().abs_diff(gpu.len()) <= count_tolerance,
            "{name} {extractor:?} N={count}: {} CPU lights, {} GPU lights",
            cpu.len(),
            gpu.len()
        );
        assert!(
            total_err < 1e-3,
            "{name} {extractor:?} N={count}: Σ irradiance CPU {tc:?} GPU {tg:?}"
        );
        assert!(
            normal_err < 0.01,
            "{name} {extractor:?} N={count}: irradiance on normals differs by {normal_err}"
        );
        for l in &gpu {
            assert!((l.direction_world.length() - 1.0).abs() < 1e-5, "{l:?}");
            assert!((0.0..=1.0).contains(&l.sin2_half_angle), "{l:?}");
            assert!(
                l.irradiance.iter().all(|&v| v >= 0.0 && v.is_finite()),
                "{l:?}"
            );
        }
    }

    fn compare_all(name: &str, env: &Environment) {
        let Some(ctx) = gpu() else { return };
        let mut ex = GpuLightExtractor::new(&ctx);
        for n in [16, 64, 1024] {
            compare(&ctx, &mut ex, name, env, n, Extractor::Inversion);
        }
        for n in [16, 64] {
            compare(&ctx, &mut ex, name, env, n, Extractor::MedianCut);
        }
    }

    #[test]
    fn gpu_matches_cpu_on_a_sun_and_sky() {
        compare_all("sun and sky", &sun_and_sky());
    }

    #[test]
    fn gpu_matches_cpu_on_pmndrs_sky() {
        compare_all("pmndrs_sky", &real_map("pmndrs_sky.exr"));
    }

    #[test]
    fn gpu_matches_cpu_on_pmndrs_lab() {
        compare_all("pmndrs_lab", &real_map("pmndrs_lab.exr"));
    }

    #[test]
    fn gpu_lights_are_rotated_into_the_world() {
        let Some(ctx) = gpu() else { return };
        let mut ex = GpuLightExtractor::new(&ctx);
        let base = sun_and_sky();
        let mut rotated = base.clone();
        // Environment +y becomes world +x, and a turn about the vertical.
        rotated.world_from_environment =
            DMat3::from_cols(-DVec3::Y, DVec3::X, DVec3::Z) * DMat3::from_rotation_y(0.7);
        for extractor in [Extractor::Inversion, Extractor::MedianCut] {
            compare(&ctx, &mut ex, "rotated", &rotated, 64, extractor);
            let (plain, _) = extract_gpu(&ctx, &mut ex, &base, 64, extractor);
            let (turned, _) = extract_gpu(&ctx, &mut ex, &rotated, 64, extractor);
            assert_eq!(plain.len(), turned.len());
            for (a, b) in plain.iter().zip(&turned) {
                let expected = rotated.world_from_environment * a.direction_world;
                assert!(
                    (expected - b.direction_world).length() < 1e-5,
                    "{extractor:?}: {a:?} rotated is not {b:?}"
                );
                assert_eq!(a.irradiance, b.irradiance);
            }
        }
    }

    #[test]
    fn gpu_black_and_small_maps() {
        let Some(ctx) = gpu() else { return };
        let mut ex = GpuLightExtractor::new(&ctx);
        let black = env_from(64, |_| [0.0; 3]);
        for extractor in [Extractor::Inversion, Extractor::MedianCut] {
            let (lights, _) = extract_gpu(&ctx, &mut ex, &black, 8, extractor);
            assert!(lights.is_empty(), "{extractor:?}: {lights:?}");
        }
        // A lone sun on a small map (fewer useful regions than asked for),
        // with a non-finite texel that must count zero, as on the CPU.
        let sun = DVec3::new(0.3, 0.8, -0.5).normalize();
        let mut img = RgbImage::from_fn(64, 32, |c, r| {
            if envmap::texel_direction(c, r, 64, 32).dot(sun) > 0.99 {
                [1000.0, 900.0, 800.0]
            } else {
                [0.0; 3]
            }
        });
        img.pixels[5] = [f32::INFINITY, 1.0, 1.0];
        img.pixels[6] = [f32::NAN, 1.0, 1.0];
        let env = Environment::new(Arc::new(img), DMat3::IDENTITY);
        for extractor in [Extractor::Inversion, Extractor::MedianCut] {
            compare(&ctx, &mut ex, "small sun", &env, 16, extractor);
        }
    }

    /// Wall-clock of one extraction (encode, submit, wait), best of 5.
    #[test]
    fn gpu_extraction_timing() {
        let Some(ctx) = gpu() else { return };
        let mut ex = GpuLightExtractor::new(&ctx);
        let env = real_map("pmndrs_sky.exr");
        for extractor in [Extractor::Inversion, Extractor::MedianCut] {
            for n in [64, 1024] {
                let best = (0..5)
                    .map(|_| extract_gpu(&ctx, &mut ex, &env, n, extractor).1)
                    .min()
                    .unwrap();
                let t0 = Instant::now();
                let _ = extract_lights(&env, n, extractor);
                let cpu = t0.elapsed();
                println!(
                    "timing {} {}×{} {extractor:?} N={n}: GPU {:.1} ms, CPU {:.1} ms",
                    ctx.adapter_name(),
                    env.image.width,
                    env.image.height,
                    best.as_secs_f64() * 1e3,
                    cpu.as_secs_f64() * 1e3
                );
            }
        }
    }
}
