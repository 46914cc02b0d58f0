//! The environment rung on the GPU: the whole map on a direction grid with
//! visibility traced once per texel and direction on the CPU (the object
//! is rigid and the light distant, so the bits never change), uploaded as
//! each texel's runs of visible directions; per frame only the grid's
//! running sums of direction × radiance × solid angle go up (as two f32
//! each, see the shader). The runs and the bounces' links are split into
//! buffers that each fit one storage binding, a dispatch per buffer
//! (issue 11): never refused for their size, the same E as one buffer.

use super::resources::{
    Chunks, bind_group, chunked_storage, compute_pipeline, compute_pipeline_with,
    max_storage_chunk, storage_buffer, storage_buffer_init, uniform_buffer, view,
};
use super::{GpuContext, GpuError, shaders};
use crate::lighting::Environment;
use crate::lighting::transfer::{Interreflection, Transfer};
use std::sync::Arc;

#[derive(Debug)]
pub struct EnvironmentPass {
    transfer: Arc<Transfer>,
    pipeline: wgpu::ComputePipeline,
    /// One per chunk of the runs.
    binds: Vec<wgpu::BindGroup>,
    /// The frame's running sums (6 vec4 per direction and one more).
    prefix: wgpu::Buffer,
    size: u32,
    /// What the pass needs again to add bounces later.
    inputs: Inputs,
    bounces: Option<Bounces>,
}

#[derive(Debug)]
struct Inputs {
    position: wgpu::TextureView,
    normal: wgpu::TextureView,
    observation: wgpu::TextureView,
    irradiance: wgpu::Buffer,
    rows: wgpu::Buffer,
    /// The runs, split where they are over one binding: each chunk's
    /// params (which traced rows it holds), row offsets and runs.
    runs: Vec<RunChunk>,
}

#[derive(Debug)]
struct RunChunk {
    params: wgpu::Buffer,
    offsets: wgpu::Buffer,
    runs: wgpu::Buffer,
}

/// The bounce passes: direct light at every covered texel, radiosity,
/// gather.
#[derive(Debug)]
struct Bounces {
    all_pipeline: wgpu::ComputePipeline,
    /// One per chunk of the runs.
    all_binds: Vec<wgpu::BindGroup>,
    direct: wgpu::Buffer,
    radiosity_pipeline: wgpu::ComputePipeline,
    radiosity_bind: wgpu::BindGroup,
    gather_pipeline: wgpu::ComputePipeline,
    /// One per chunk of the entries, dispatched in order (each adds its
    /// entries to what the one before left), over the gathering rows.
    gather_binds: Vec<wgpu::BindGroup>,
    /// The grid of workgroups that covers the rows.
    gather_groups: (u32, u32),
    /// Direct light plus each texel's gathering row's sums.
    spread_pipeline: wgpu::ComputePipeline,
    spread_bind: wgpu::BindGroup,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BounceParams {
    prior: [f32; 4],
    width: u32,
    height: u32,
    _pad: [u32; 2],
}

const _: () = assert!(std::mem::size_of::<BounceParams>() == 32);

/// The albedo of texels never estimated, for their reflected light.
const PRIOR_ALBEDO: f32 = 0.5;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EnvParams {
    directions: u32,
    /// The traced rows this dispatch's chunk holds.
    first_row: u32,
    chunk_rows: u32,
    _pad: u32,
}

const _: () = assert!(std::mem::size_of::<EnvParams>() == 16);

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GatherParams {
    /// The atlas side (spread), the width of the grid of rows (gather).
    width: u32,
    height: u32,
    /// The entries this dispatch's chunk holds.
    first_entry: u32,
    chunk_entries: u32,
    /// How many gathering rows there are.
    rows: u32,
    _pad: [u32; 3],
}

const _: () = assert!(std::mem::size_of::<GatherParams>() == 32);

impl EnvironmentPass {
    /// Uploads `transfer`, the visibility of a grid of directions from
    /// every texel of the atlas `textures` cover, whose E the pass writes
    /// into `irradiance`.
    pub fn new(
        ctx: &GpuContext,
        transfer: Arc<Transfer>,
        textures: &super::irradiance::AtlasInputs<'_>,
        irradiance: &wgpu::Buffer,
    ) -> Result<Self, GpuError> {
        let size = textures.size;
        let views = (
            view(textures.position),
            view(textures.normal),
            view(textures.observation),
        );
        let rows: Vec<u32> = (0..(size as usize * size as usize))
            .map(|i| transfer.row(i).map_or(u32::MAX, |r| r as u32))
            .collect();
        let directions = transfer.directions().len();
        let runs = run_chunks(ctx, &transfer, max_storage_chunk(ctx))?;
        let rows = storage_buffer_init(ctx, "environment rows", bytemuck::cast_slice(&rows));
        let prefix = storage_buffer(
            ctx,
            "environment running sums",
            (directions as u64 + 1) * PREFIX_VEC4S * 16,
        );
        let pipeline = compute_pipeline(
            ctx,
            "irradiance (environment)",
            shaders::IRRADIANCE_ENV,
            "cs_environment",
        );
        let inputs = Inputs {
            position: views.0,
            normal: views.1,
            observation: views.2,
            irradiance: irradiance.clone(),
            rows,
            runs,
        };
        let binds = Self::env_binds(ctx, &pipeline, &inputs, &prefix, irradiance);
        Ok(Self {
            transfer,
            pipeline,
            binds,
            prefix,
            size,
            inputs,
            bounces: None,
        })
    }

    /// One bind group per chunk of the runs.
    fn env_binds(
        ctx: &GpuContext,
        pipeline: &wgpu::ComputePipeline,
        i: &Inputs,
        prefix: &wgpu::Buffer,
        out: &wgpu::Buffer,
    ) -> Vec<wgpu::BindGroup> {
        let layout = pipeline.get_bind_group_layout(0);
        i.runs
            .iter()
            .map(|chunk| {
                bind_group(
                    ctx,
                    "irradiance (environment)",
                    &layout,
                    &[
                        wgpu::BindingResource::TextureView(&i.position),
                        wgpu::BindingResource::TextureView(&i.normal),
                        wgpu::BindingResource::TextureView(&i.observation),
                        out.as_entire_binding(),
                        chunk.params.as_entire_binding(),
                        i.rows.as_entire_binding(),
                        chunk.offsets.as_entire_binding(),
                        chunk.runs.as_entire_binding(),
                        prefix.as_entire_binding(),
                    ],
                )
            })
            .collect()
    }

    /// Sets up the bounce passes (once): which texel each texel sees, and
    /// the fused estimate's buffers for the albedo that reflects.
    pub fn enable_bounces(
        &mut self,
        ctx: &GpuContext,
        ir: &Interreflection,
        fused_mean: &wgpu::Buffer,
        fused_count: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        if self.bounces.is_some() {
            return Ok(());
        }
        let n = self.size;
        let entries: Vec<[u32; 2]> = ir
            .entries()
            .iter()
            .map(|(seen, w)| [*seen, w.to_bits()])
            .collect();
        let offsets =
            storage_buffer_init(ctx, "bounce offsets", bytemuck::cast_slice(ir.offsets()));
        // Per atlas texel, the gathering texel whose sums it takes.
        let gatherers =
            storage_buffer_init(ctx, "bounce gatherers", bytemuck::cast_slice(ir.rows()));
        let rows = ir.gathering_texels() as u32;
        // The rows as a grid n wide (at most the atlas's texels).
        let gather_height = rows.div_ceil(n).max(1);
        let gathered = storage_buffer(ctx, "gathered", u64::from(rows.max(1)) * 16);
        let entries = bounce_entries(ctx, n, rows, &entries)?;
        let texels = n as u64 * n as u64;
        let direct = storage_buffer(ctx, "direct irradiance", texels * 16);
        let radiosity = storage_buffer(ctx, "radiosity", texels * 16);
        let params = uniform_buffer(ctx, "bounce params", 32);
        let p = BounceParams {
            prior: [PRIOR_ALBEDO, PRIOR_ALBEDO, PRIOR_ALBEDO, 0.0],
            width: n,
            height: n,
            _pad: [0; 2],
        };
        ctx.queue.write_buffer(&params, 0, bytemuck::bytes_of(&p));
        let all_pipeline = compute_pipeline_with(
            ctx,
            "irradiance (environment, every texel)",
            shaders::IRRADIANCE_ENV,
            "cs_environment",
            &[("ALL_TEXELS", 1.0)],
        );
        let all_binds = Self::env_binds(ctx, &all_pipeline, &self.inputs, &self.prefix, &direct);
        let radiosity_pipeline =
            compute_pipeline(ctx, "radiosity", shaders::BOUNCE, "cs_radiosity");
        let radiosity_bind = bind_group(
            ctx,
            "radiosity",
            &radiosity_pipeline.get_bind_group_layout(0),
            &[
                params.as_entire_binding(),
                self.inputs.irradiance.as_entire_binding(),
                fused_mean.as_entire_binding(),
                fused_count.as_entire_binding(),
                wgpu::BindingResource::TextureView(&self.inputs.observation),
                radiosity.as_entire_binding(),
            ],
        );
        let gather_pipeline = compute_pipeline(ctx, "gather", shaders::GATHER, "cs_gather");
        let gather_layout = gather_pipeline.get_bind_group_layout(0);
        let gather_binds = entries
            .iter()
            .map(|(params, entries)| {
                bind_group(
                    ctx,
                    "gather",
                    &gather_layout,
                    &[
                        params.as_entire_binding(),
                        offsets.as_entire_binding(),
                        entries.as_entire_binding(),
                        radiosity.as_entire_binding(),
                        gathered.as_entire_binding(),
                    ],
                )
            })
            .collect();
        let spread_params = uniform_buffer(ctx, "spread params", 32);
        let sp = GatherParams {
            width: n,
            height: n,
            first_entry: 0,
            chunk_entries: 0,
            rows,
            _pad: [0; 3],
        };
        ctx.queue
            .write_buffer(&spread_params, 0, bytemuck::bytes_of(&sp));
        let spread_pipeline = compute_pipeline(ctx, "spread", shaders::SPREAD, "cs_spread");
        let spread_bind = bind_group(
            ctx,
            "spread",
            &spread_pipeline.get_bind_group_layout(0),
            &[
                spread_params.as_entire_binding(),
                gatherers.as_entire_binding(),
                gathered.as_entire_binding(),
                direct.as_entire_binding(),
                self.inputs.irradiance.as_entire_binding(),
            ],
        );
        self.bounces = Some(Bounces {
            all_pipeline,
            all_binds,
            direct,
            radiosity_pipeline,
            radiosity_bind,
            gather_pipeline,
            gather_binds,
            gather_groups: (n.div_ceil(8), gather_height.div_ceil(8)),
            spread_pipeline,
            spread_bind,
        });
        Ok(())
    }

    /// The frame's running sums of direction × grid radiance × solid
    /// angle, and the radiance × solid angle's sum as the frame's largest
    /// possible irradiance.
    pub fn upload(&self, ctx: &GpuContext, env: &Environment, light_total: &wgpu::Buffer) {
        let light = self.transfer.grid_light(&self.transfer.grid_radiance(env));
        let mut total = [0f64; 3];
        for w in &light.weights {
            for c in 0..3 {
                total[c] += w[c];
            }
        }
        let total = [total[0] as f32, total[1] as f32, total[2] as f32, 0.0];
        ctx.queue.write_buffer(
            &self.prefix,
            0,
            bytemuck::cast_slice(&prefix_hi_lo(light.prefix())),
        );
        ctx.queue
            .write_buffer(light_total, 0, bytemuck::cast_slice(&total));
    }

    /// Direct light at the observed texels; with `bounces` (once enabled),
    /// direct light everywhere and that many radiosity-and-gather steps.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder, bounces: u32) {
        let groups = self.size.div_ceil(8);
        let dispatch =
            |enc: &mut wgpu::CommandEncoder, p: &wgpu::ComputePipeline, b: &wgpu::BindGroup| {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(p);
                pass.set_bind_group(0, b, &[]);
                pass.dispatch_workgroups(groups, groups, 1);
            };
        // A chunk's dispatch writes the texels whose data it holds (the
        // first also those with none); a gather chunk adds to the last's.
        match (&self.bounces, bounces) {
            (Some(b), n) if n > 0 => {
                for bind in &b.all_binds {
                    dispatch(enc, &b.all_pipeline, bind);
                }
                let bytes = self.size as u64 * self.size as u64 * 16;
                enc.copy_buffer_to_buffer(&b.direct, 0, &self.inputs.irradiance, 0, bytes);
                for _ in 0..n {
                    dispatch(enc, &b.radiosity_pipeline, &b.radiosity_bind);
                    for bind in &b.gather_binds {
                        let mut pass = enc.begin_compute_pass(&Default::default());
                        pass.set_pipeline(&b.gather_pipeline);
                        pass.set_bind_group(0, bind, &[]);
                        pass.dispatch_workgroups(b.gather_groups.0, b.gather_groups.1, 1);
                    }
                    dispatch(enc, &b.spread_pipeline, &b.spread_bind);
                }
            }
            _ => {
                for bind in &self.binds {
                    dispatch(enc, &self.pipeline, bind);
                }
            }
        }
    }
}

/// vec4s of running sums per direction: hi of R, G, B, then lo.
const PREFIX_VEC4S: u64 = 6;

/// Each running sum as hi = f32(P) and lo = f32(P − hi), per channel's
/// three components (see the shader).
fn prefix_hi_lo(prefix: &[[f64; 9]]) -> Vec<[f32; 4]> {
    let mut out = Vec::with_capacity(prefix.len() * PREFIX_VEC4S as usize);
    for p in prefix {
        let hi = p.map(|v| v as f32);
        let lo: Vec<f32> = p
            .iter()
            .zip(&hi)
            .map(|(v, h)| (v - f64::from(*h)) as f32)
            .collect();
        for c in 0..3 {
            out.push([hi[3 * c], hi[3 * c + 1], hi[3 * c + 2], 0.0]);
        }
        for c in 0..3 {
            out.push([lo[3 * c], lo[3 * c + 1], lo[3 * c + 2], 0.0]);
        }
    }
    out
}

/// The texels' runs in chunks of whole rows whose runs and row offsets
/// each fit `max_chunk` bytes, each with its params. Refused only where
/// one row's runs are over it (never: a row has at most half the grid's
/// directions as runs, 4 bytes each).
fn run_chunks(
    ctx: &GpuContext,
    transfer: &Transfer,
    max_chunk: u64,
) -> Result<Vec<RunChunk>, GpuError> {
    let offsets = transfer.run_offsets();
    let runs = transfer.runs();
    let rows = offsets.len().saturating_sub(1);
    let mut chunks = Vec::new();
    let mut first = 0;
    while first < rows || chunks.is_empty() {
        // As many rows as keep both the chunk's runs and its offsets under
        // the limit.
        let mut end = first;
        while end < rows {
            let run_bytes = u64::from(offsets[end + 1] - offsets[first]) * 4;
            let offset_bytes = (end + 2 - first) as u64 * 4;
            if run_bytes.max(offset_bytes) > max_chunk {
                break;
            }
            end += 1;
        }
        if end == first && first < rows {
            return Err(GpuError::Unsupported(format!(
                "environment runs: one texel's {} runs are over this adapter's {max_chunk}-byte storage binding",
                offsets[first + 1] - offsets[first]
            )));
        }
        let base = offsets.get(first).copied().unwrap_or(0);
        let local: Vec<u32> = offsets[first.min(offsets.len())..=end.min(rows)]
            .iter()
            .map(|o| o - base)
            .chain(std::iter::repeat_n(0, usize::from(rows == 0)))
            .collect();
        let packed: Vec<u32> = runs[base as usize..offsets.get(end).copied().unwrap_or(0) as usize]
            .iter()
            .map(|&(s, e)| u32::from(s) | u32::from(e) << 16)
            .collect();
        let params = uniform_buffer(ctx, "environment params", 16);
        let p = EnvParams {
            directions: transfer.directions().len() as u32,
            first_row: first as u32,
            chunk_rows: (end - first) as u32,
            _pad: 0,
        };
        ctx.queue.write_buffer(&params, 0, bytemuck::bytes_of(&p));
        chunks.push(RunChunk {
            params,
            offsets: storage_buffer_init(
                ctx,
                "environment run offsets",
                bytemuck::cast_slice(&non_empty(local)),
            ),
            runs: storage_buffer_init(
                ctx,
                "environment runs",
                bytemuck::cast_slice(&non_empty(packed)),
            ),
        });
        first = end;
        if rows == 0 {
            break;
        }
    }
    Ok(chunks)
}

/// A storage binding may not be empty: one zero word where there is nothing.
fn non_empty(mut v: Vec<u32>) -> Vec<u32> {
    if v.is_empty() {
        v.push(0);
    }
    v
}

/// The bounces' entries in chunks that each fit one storage binding, each
/// with its params.
fn bounce_entries(
    ctx: &GpuContext,
    size: u32,
    rows: u32,
    entries: &[[u32; 2]],
) -> Result<Vec<(wgpu::Buffer, wgpu::Buffer)>, GpuError> {
    let chunks = chunked_storage(
        ctx,
        "bounce entries",
        bytemuck::cast_slice(entries),
        8,
        max_storage_chunk(ctx),
    )?;
    Ok(with_params(
        ctx,
        "gather params",
        chunks,
        entries.len(),
        |first, count| GatherParams {
            width: size,
            height: rows.div_ceil(size).max(1),
            first_entry: first,
            chunk_entries: count,
            rows,
            _pad: [0; 3],
        },
    ))
}

/// Each chunk of `records` with its uniform, made from (the chunk's first
/// record, how many it holds).
fn with_params<P: bytemuck::Pod>(
    ctx: &GpuContext,
    label: &str,
    chunks: Chunks,
    records: usize,
    params: impl Fn(u32, u32) -> P,
) -> Vec<(wgpu::Buffer, wgpu::Buffer)> {
    let spans: Vec<(u64, u64)> = (0..chunks.buffers.len())
        .map(|c| chunks.span(c, records as u64))
        .collect();
    spans
        .into_iter()
        .zip(chunks.buffers)
        .map(|((first, count), data)| {
            let p = params(first as u32, count as u32);
            let uniform = uniform_buffer(ctx, label, std::mem::size_of::<P>() as u64);
            ctx.queue.write_buffer(&uniform, 0, bytemuck::bytes_of(&p));
            (uniform, data)
        })
        .collect()
}
