//! The GPU backend (wgpu, WGSL): the paper's passes on the graphics card.
//!
//! Per frame, in one submission and without waiting for the GPU:
//! lights → packed shadow maps → observation upload and mips → id buffer →
//! inverse texturing → the list of observed texels → irradiance atlas →
//! ratio and fusion (the last two over the listed texels only). The atlases are
//! read back only when [`Reconstruction::atlases`] is called (when they are
//! written out). Each pass lives in its own module and is tested against
//! the CPU reference.

pub mod bvh;
pub mod context;
pub mod environment;
pub mod fusion;
pub mod geometry;
pub mod idbuffer;
pub mod irradiance;
pub mod lights;
pub mod replica;
pub mod resources;
pub mod shaders;
pub mod shadows;
pub mod texels;
pub mod texturing;
pub mod uploaded_lights;

pub use context::{GpuContext, GpuError};

use super::confidence::speed_term;
use super::fusion::atlases_from_accumulators;
use super::{
    Atlases, Frame, FrameStats, LightExtraction, LightingModel, Reconstruction, Settings,
    Unsupported,
};
use crate::lighting::DirectionalLight;
use crate::lighting::extract::EXTRACTION_MAX_WIDTH;
use crate::scene::Mesh;
use glam::{DMat4, DVec3};
use resources::{Vertex, mat4_f32, storage_buffer_init, vec3_f32};
use rhocap_shared::camera::{Calibration, CameraModel};
use std::time::Instant;
use wgpu::util::DeviceExt as _;

/// Milliseconds per stage, summed over frames (filled when profiling:
/// each stage is then submitted and waited for on its own).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTimings {
    pub lights: f64,
    pub shadows: f64,
    pub upload: f64,
    pub id_buffer: f64,
    pub texturing: f64,
    pub irradiance: f64,
    pub fusion: f64,
    pub frames: usize,
}

#[derive(Debug)]
pub struct GpuReconstruction {
    ctx: GpuContext,
    settings: Settings,
    centre: DVec3,
    radius: f64,
    vertices: wgpu::Buffer,
    vertex_count: u32,
    /// What the shadow maps draw: the CPU's simplified caster, as triangles.
    shadow_vertices: wgpu::Buffer,
    shadow_vertex_count: u32,
    pub geometry: geometry::GeometryTextures,
    layout_texels: usize,
    lights: lights::GpuLightExtractor,
    shadows: shadows::ShadowAtlas,
    id: idbuffer::IdBuffer,
    texturing: texturing::InverseTexturing,
    texel_list: texels::TexelList,
    irradiance: irradiance::Irradiance,
    fusion: fusion::Fusion,
    previous_pose: Option<(f64, DMat4)>,
    replica: replica::ReplicaPass,
    /// The last frame's replica uniform (camera and radiance scale).
    last_replica: Option<replica::ReplicaUniform>,
    /// Lights to use instead of extracting them (tests: same lights as CPU).
    pub fixed_lights: Option<Vec<DirectionalLight>>,
    profile: bool,
    pub timings: StageTimings,
    model: LightingModel,
    /// The environment rung's traced visibility (built when first used).
    environment: Option<environment::EnvironmentPass>,
    /// Traced visibility (adopted from a background setup, or traced here).
    prepared: crate::recon::prepare::Prepared,
    /// The mean light of the frames fused so far, for re-lighting.
    environment_mean: crate::lighting::EnvironmentMean,
    /// The CPU reference on the rung in use, which re-lights the fused
    /// estimate at a switch (made at the first one).
    relighter: Option<crate::recon::relight::Relighter>,
    mesh: Mesh,
    /// The last frame's environment, and whether its lights and shadow maps
    /// are on the device (the replica needs them whatever the model).
    last_environment: Option<(crate::lighting::Environment, bool)>,
    /// The lighting term of the uncertainty, on the host (sampled frames'
    /// light; computed at readback).
    systematic: crate::recon::uncertainty::SystematicLighting,
    /// Where the frame's lights are extracted (Settings::light_extraction,
    /// resolved for this adapter).
    light_extraction: LightExtraction,
}

fn check_settings(settings: &Settings) -> Result<LightingModel, GpuError> {
    let model = settings.lighting.unwrap_or(LightingModel::ShadowMaps);
    if settings.bounces > 0 && model != LightingModel::Environment {
        return Err(GpuError::Unsupported(format!(
            "the GPU backend bounces light with the environment model only, not {model}; use --lighting environment or --backend cpu"
        )));
    }
    if settings.precision == Some(super::Precision::F64) {
        return Err(GpuError::Unsupported(
            "the GPU backend computes in f32 (and stores in f16 with --precision f16), not f64; use --backend cpu".into(),
        ));
    }
    Ok(model)
}

/// What the adapter cannot do with these settings and this camera.
fn check_fits(ctx: &GpuContext, settings: &Settings, camera: &Calibration) -> Result<(), GpuError> {
    if matches!(camera.model, CameraModel::OpenCvFisheye { .. }) {
        return Err(GpuError::Unsupported(
            "the GPU backend renders PINHOLE and OPENCV observation cameras; use --backend cpu for OPENCV_FISHEYE".into(),
        ));
    }
    let n = settings.atlas_size;
    if n > ctx.limits.max_texture_dimension_2d {
        return Err(GpuError::Unsupported(format!(
            "--atlas-size {n} is over this adapter's texture limit"
        )));
    }
    Ok(())
}

/// The mesh on the device, relative to its centre: three vertices per
/// triangle, and per triangle its face normal.
struct MeshBuffers {
    vertices: wgpu::Buffer,
    vertex_count: u32,
    face_normals: wgpu::Buffer,
}

/// The shadow maps' caster ([`crate::scene::ShadowCaster::for_shadow_maps`])
/// on the device, three vertices per triangle in the mesh's vertex layout
/// (normal and uv unused), relative to `centre`.
fn upload_shadow_caster(
    ctx: &GpuContext,
    caster: &crate::scene::ShadowCaster,
    centre: DVec3,
) -> (wgpu::Buffer, u32) {
    let verts: Vec<Vertex> = caster
        .triangles
        .iter()
        .flatten()
        .map(|&i| Vertex {
            position: vec3_f32(caster.positions[i as usize] - centre),
            normal: [0.0; 3],
            uv: [0.0; 2],
        })
        .collect();
    let count = verts.len() as u32;
    // A buffer is never empty (an empty mesh draws nothing from one vertex).
    let contents = if verts.is_empty() {
        vec![Vertex::default()]
    } else {
        verts
    };
    let buffer = ctx
        .device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("shadow caster"),
            contents: bytemuck::cast_slice(&contents),
            usage: wgpu::BufferUsages::VERTEX,
        });
    (buffer, count)
}

impl MeshBuffers {
    fn upload(ctx: &GpuContext, mesh: &Mesh, centre: DVec3) -> Self {
        let mut verts = Vec::with_capacity(mesh.triangles.len() * 3);
        let mut face_normals = Vec::with_capacity(mesh.triangles.len() * 4);
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for &i in tri {
                let i = i as usize;
                verts.push(Vertex {
                    position: vec3_f32(mesh.positions[i] - centre),
                    normal: vec3_f32(mesh.normals[i]),
                    uv: [mesh.uvs[i].x as f32, mesh.uvs[i].y as f32],
                });
            }
            let fnorm = mesh.face_normal(t).unwrap_or(DVec3::ZERO);
            face_normals.extend_from_slice(&[fnorm.x as f32, fnorm.y as f32, fnorm.z as f32, 0.0]);
        }
        let vertices = ctx
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("mesh"),
                contents: bytemuck::cast_slice(&verts),
                // Storage too: inverse texturing tests whole triangles.
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::STORAGE,
            });
        Self {
            vertices,
            vertex_count: verts.len() as u32,
            face_normals: storage_buffer_init(
                ctx,
                "face normals",
                bytemuck::cast_slice(&face_normals),
            ),
        }
    }
}

/// The layout's size in texels: read back once per mesh (setup, not the
/// frame loop).
fn count_layout_texels(
    ctx: &GpuContext,
    geometry: &geometry::GeometryTextures,
) -> Result<usize, GpuError> {
    Ok(geometry
        .read_facets(ctx)?
        .iter()
        .filter(|&&f| f != 0)
        .count())
}

/// Where the frame's lights are extracted, unless the settings say.
fn resolve_light_extraction(ctx: &GpuContext, settings: &Settings) -> LightExtraction {
    // A CPU rasterizer runs the compute passes on the host's own cores,
    // where their one-workgroup rounds cost more than the host's
    // extractor (rhocap bench, paper configuration on lavapipe, 2
    // cores: frames take 1.20–1.31× as long with them).
    settings
        .light_extraction
        .unwrap_or(if ctx.is_cpu_rasterizer() {
            LightExtraction::Host
        } else {
            LightExtraction::Compute
        })
}

/// The fusion pass over the observation, its irradiance and the texel list.
fn fusion_pass(
    ctx: &GpuContext,
    settings: &Settings,
    texturing: &texturing::InverseTexturing,
    irradiance: &irradiance::Irradiance,
    texel_list: &texels::TexelList,
) -> fusion::Fusion {
    fusion::Fusion::new(
        ctx,
        &fusion::FusionInputs {
            observation_atlas: &texturing.atlas,
            irradiance: &irradiance.irradiance,
            light_total: &irradiance.light_total,
            texel_list,
        },
        &fusion::FusionSettings {
            size: settings.atlas_size,
            rule: settings.fusion,
            reflectance: settings.reflectance,
            storage_f16: settings.precision == Some(super::Precision::F16),
        },
    )
}

/// The replica pass: the fused estimate under the frame's lights, over the
/// observation, so it reads what the other passes write.
fn replica_pass(
    ctx: &GpuContext,
    camera: &Calibration,
    lights: &lights::GpuLightExtractor,
    shadows: &shadows::ShadowAtlas,
    texturing: &texturing::InverseTexturing,
    irradiance: &irradiance::Irradiance,
    fusion: &fusion::Fusion,
) -> replica::ReplicaPass {
    replica::ReplicaPass::new(
        ctx,
        camera.width,
        camera.height,
        &replica::ReplicaInputs {
            observation: &texturing.observation,
            fused_mean: &fusion.mean,
            fused_count: &fusion.count,
            lights_uniform: &irradiance.lights_uniform,
            frames_uniform: &irradiance.frames_uniform,
            light_count: lights.count_buffer(),
            shadow_params: &shadows.params_buffer,
            shadow_depths: &shadows.depth_buffer,
            cap_lut: &irradiance.cap_lut,
            irradiance: &irradiance.irradiance,
            observation_atlas: &texturing.atlas,
        },
    )
}

impl GpuReconstruction {
    pub fn new(
        ctx: GpuContext,
        mesh: &Mesh,
        settings: Settings,
        camera: &Calibration,
    ) -> Result<Self, GpuError> {
        // Validation errors while building (limits, formats) become an
        // error the caller reports and falls back from, not a panic.
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let built = Self::build(ctx, mesh, settings, camera);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Unsupported(format!("{e}")));
        }
        built
    }

    fn build(
        ctx: GpuContext,
        mesh: &Mesh,
        settings: Settings,
        camera: &Calibration,
    ) -> Result<Self, GpuError> {
        let model = check_settings(&settings)?;
        check_fits(&ctx, &settings, camera)?;
        let n = settings.atlas_size;
        let (centre, radius) = mesh.bounding_sphere();
        let MeshBuffers {
            vertices,
            vertex_count,
            face_normals,
        } = MeshBuffers::upload(&ctx, mesh, centre);
        let geometry = geometry::build(&ctx, &vertices, vertex_count, n);
        let caster =
            crate::scene::ShadowCaster::for_shadow_maps(mesh, radius, settings.shadow_tile);
        let (shadow_vertices, shadow_vertex_count) = upload_shadow_caster(&ctx, &caster, centre);
        let layout_texels = count_layout_texels(&ctx, &geometry)?;
        let light_extraction = resolve_light_extraction(&ctx, &settings);
        // The passes in frame order, each built over what the ones before
        // it write.
        let lights = lights::GpuLightExtractor::new(&ctx);
        let max_lights = settings.lights.clamp(1, lights::MAX_LIGHTS) as u32;
        let shadows = shadows::ShadowAtlas::new(
            &ctx,
            lights.lights_buffer(),
            lights.count_buffer(),
            &shadows::ShadowSettings {
                max_lights,
                tile_size: settings.shadow_tile,
                radius,
                pcf: settings.pcf,
                // The caster's, which is what the maps draw (as the CPU's).
                closure: caster.closure,
            },
        )?;
        let id = idbuffer::IdBuffer::new(&ctx, camera.width, camera.height);
        let texturing = texturing::InverseTexturing::new(
            &ctx,
            &texturing::TexturingInputs {
                image_width: camera.width,
                image_height: camera.height,
                atlas_size: n,
                mipmaps: settings.mipmaps,
                ids: &id.ids,
                face_normals: &face_normals,
                vertices: &vertices,
            },
        );
        let texel_list = texels::TexelList::new(&ctx, &texturing.atlas, n);
        let irradiance = irradiance::Irradiance::new(
            &ctx,
            &irradiance::IrradianceInputs {
                atlas: irradiance::AtlasInputs {
                    size: n,
                    position: &geometry.position,
                    normal: &geometry.normal,
                    observation: &texturing.atlas,
                },
                texel_list: &texel_list,
                lights: irradiance::LightInputs {
                    lights: lights.lights_buffer(),
                    count: lights.count_buffer(),
                    shadow_params: &shadows.params_buffer,
                    shadow_depths: &shadows.depth_buffer,
                    slots: max_lights,
                    pcf: settings.pcf,
                },
                occluders: irradiance::Occluders {
                    // The shadow atlas's frame: radius with its 1 % margin.
                    bvh: &bvh::build(mesh, centre, radius * 1.01),
                    cones: &crate::scene::unoccluded_cones(mesh),
                },
            },
        );
        let fusion = fusion_pass(&ctx, &settings, &texturing, &irradiance, &texel_list);
        let replica = replica_pass(
            &ctx,
            camera,
            &lights,
            &shadows,
            &texturing,
            &irradiance,
            &fusion,
        );
        let mut me = Self {
            ctx,
            settings,
            centre,
            radius,
            vertices,
            vertex_count,
            shadow_vertices,
            shadow_vertex_count,
            geometry,
            layout_texels,
            lights,
            shadows,
            id,
            texturing,
            texel_list,
            irradiance,
            fusion,
            previous_pose: None,
            replica,
            last_replica: None,
            fixed_lights: None,
            profile: false,
            timings: StageTimings::default(),
            model,
            environment: None,
            prepared: Default::default(),
            environment_mean: Default::default(),
            relighter: None,
            mesh: mesh.clone(),
            systematic: crate::recon::uncertainty::SystematicLighting::new(mesh),
            last_environment: None,
            light_extraction,
        };
        me.prepare_model()?;
        Ok(me)
    }

    /// Re-lights the fused estimate from rung `from` into the one in use,
    /// with the CPU reference's E (`recon::relight`): read back, scaled on
    /// the host, written back.
    fn relight(&mut self, from: crate::recon::adaptive::Rung) -> Result<(), GpuError> {
        if self.environment_mean.frames() == 0 {
            return Ok(());
        }
        let to = crate::recon::adaptive::Rung {
            model: self.model,
            bounces: self.settings.bounces,
        };
        let (mesh, settings) = (&self.mesh, &self.settings);
        let relighter = self
            .relighter
            .get_or_insert_with(|| crate::recon::relight::Relighter::new(mesh, settings));
        let fused = self.fusion.read(&self.ctx)?;
        let relit = relighter
            .relight(
                fused,
                &self.environment_mean,
                (from, to),
                (&self.prepared, self.fixed_lights.as_deref()),
            )
            .map_err(|e| GpuError::Unsupported(e.to_string()))?;
        self.fusion.write(&self.ctx, &relit);
        Ok(())
    }

    /// Traces what the model needs and does not have yet.
    fn prepare_model(&mut self) -> Result<(), GpuError> {
        let bounces = self.settings.bounces;
        let needs = self.needs(self.model, bounces);
        if !needs.is_empty() {
            let never = std::sync::atomic::AtomicBool::new(false);
            let size = self.settings.atlas_size;
            let traced = crate::recon::prepare::Prepared::trace(&self.mesh, size, needs, &never)
                .expect("never stopped");
            self.adopt(&traced);
        }
        if self.model == LightingModel::Environment
            && self.environment.is_none()
            && let Some(transfer) = self.prepared.transfer.clone()
        {
            self.environment = Some(environment::EnvironmentPass::new(
                &self.ctx,
                transfer,
                &irradiance::AtlasInputs {
                    size: self.settings.atlas_size,
                    position: &self.geometry.position,
                    normal: &self.geometry.normal,
                    observation: &self.texturing.atlas,
                },
                &self.irradiance.irradiance,
            )?);
        }
        if bounces > 0
            && let Some(env) = self.environment.as_mut()
            && let Some(ir) = self.prepared.interreflection.as_deref()
        {
            env.enable_bounces(&self.ctx, ir, &self.fusion.mean, &self.fusion.count)?;
        }
        Ok(())
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Where this reconstruction extracts each frame's lights.
    pub fn light_extraction(&self) -> LightExtraction {
        self.light_extraction
    }

    /// Extracts the next frames' lights `on` the host or in compute
    /// (benchmarks compare the two on the same frames).
    pub fn set_light_extraction(&mut self, on: LightExtraction) {
        self.light_extraction = on;
    }

    /// The last frame's observation atlas: radiance (rgb) and confidence (a).
    pub fn read_observation_atlas(&self) -> Result<Vec<[f32; 4]>, GpuError> {
        let bytes = resources::read_texture(&self.ctx, &self.texturing.atlas, 16)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    /// The last frame's irradiance atlas (rgb; a = 1 inside the layout),
    /// zero where the frame observed nothing (the pass leaves those texels
    /// alone).
    pub fn read_irradiance(&self) -> Result<Vec<[f32; 4]>, GpuError> {
        let n = self.settings.atlas_size as u64;
        let bytes = self
            .ctx
            .read_buffer(&self.irradiance.irradiance, n * n * 16)?;
        let mut e: Vec<[f32; 4]> = bytemuck::cast_slice(&bytes).to_vec();
        for (e, o) in e.iter_mut().zip(self.read_observation_atlas()?) {
            if !(o[3] > 0.0) {
                *e = [0.0; 4];
            }
        }
        Ok(e)
    }

    /// Submit and wait after every stage, and time each (benchmarks).
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on;
    }

    /// Clip from mesh-centred world coordinates for the observation camera
    /// (pinhole part of the calibration); clip w is −z in camera space.
    fn id_view_proj(&self, camera: &Calibration, camera_from_world: &DMat4) -> DMat4 {
        let dist = (camera_from_world.inverse().w_axis.truncate()).length();
        let near = (dist - 1.05 * self.radius).max(1e-3 * self.radius);
        let far = dist + 1.05 * self.radius;
        let (w, h) = (camera.width as f64, camera.height as f64);
        let a = -far / (far - near);
        let b = -far * near / (far - near);
        let rows = [
            [
                2.0 * camera.fl_x / w,
                0.0,
                -(2.0 * camera.cx / w - 1.0),
                0.0,
            ],
            [
                0.0,
                2.0 * camera.fl_y / h,
                -(1.0 - 2.0 * camera.cy / h),
                0.0,
            ],
            [0.0, 0.0, a, b],
            [0.0, 0.0, -1.0, 0.0],
        ];
        DMat4::from_cols_array_2d(&rows).transpose() * *camera_from_world
    }

    /// Runs `f` into the frame's encoder, or (profiling) into its own
    /// submission, timed.
    fn stage(
        &mut self,
        enc: &mut Option<wgpu::CommandEncoder>,
        slot: fn(&mut StageTimings) -> &mut f64,
        f: impl FnOnce(&mut Self, &mut wgpu::CommandEncoder),
    ) {
        if self.profile {
            let t0 = Instant::now();
            let mut e = self.ctx.device.create_command_encoder(&Default::default());
            f(self, &mut e);
            self.ctx.queue.submit([e.finish()]);
            self.ctx.wait();
            *slot(&mut self.timings) += t0.elapsed().as_secs_f64() * 1e3;
        } else {
            let e = enc
                .get_or_insert_with(|| self.ctx.device.create_command_encoder(&Default::default()));
            f(self, e);
        }
    }
}

/// The irradiance pass's mode for a lighting model. The environment
/// model runs a pass of its own and falls under `ShadowMaps` here, so the
/// callers test the model too.
fn irradiance_mode(model: LightingModel) -> irradiance::Mode {
    match model {
        LightingModel::Sh9 => irradiance::Mode::Sh9,
        LightingModel::SunSh9 => irradiance::Mode::SunSh9,
        LightingModel::Lights => irradiance::Mode::Lights,
        LightingModel::RayTraced => irradiance::Mode::RayTraced,
        _ => irradiance::Mode::ShadowMaps,
    }
}

/// The observation camera in a frame, relative to the mesh centre.
struct FrameView {
    camera_from_world: DMat4,
    camera_position: DVec3,
    /// Clip from mesh-centred world (the id buffer's and the replica's).
    view_proj: DMat4,
    /// The confidence's speed term from the previous frame's pose.
    speed: f64,
}

impl GpuReconstruction {
    /// The frame's light on the device: the lights fixed, extracted on the
    /// host or in compute, the sun of sun + SH9 with its sky, SH9's
    /// coefficients, or the environment's grid radiance. Returns the light
    /// slots the shadow pass visits.
    fn light_stage(
        &mut self,
        enc: &mut Option<wgpu::CommandEncoder>,
        frame: &Frame<'_>,
        mode: irradiance::Mode,
    ) -> u32 {
        let s = self.settings.clone();
        let fixed = self.fixed_lights.take();
        let model = self.model;
        // Sun + SH9: the sun is the one light (shadow-mapped), the sky
        // nine coefficients. A black map has no sun: no light at all.
        let sun = if mode == irradiance::Mode::SunSh9 {
            crate::lighting::sun::split_sun(frame.environment)
                .map(|s| (crate::lighting::sh::Sh9::project(&s.sky), s.light))
        } else {
            None
        };
        if mode != irradiance::Mode::Sh9 {
            self.irradiance
                .upload_sky(&self.ctx, sun.as_ref().map(|s| &s.0));
        }
        self.last_environment = Some((
            frame.environment.clone(),
            mode == irradiance::Mode::ShadowMaps && model != LightingModel::Environment,
        ));
        self.stage(
            enc,
            |t| &mut t.lights,
            |me, e| match &fixed {
                _ if model == LightingModel::Environment => {
                    if let Some(env) = &me.environment {
                        env.upload(&me.ctx, frame.environment, &me.irradiance.light_total);
                    }
                }
                _ if mode == irradiance::Mode::SunSh9 => uploaded_lights::upload(
                    &me.ctx,
                    me.lights.lights_buffer(),
                    me.lights.count_buffer(),
                    sun.as_ref()
                        .map(|s| std::slice::from_ref(&s.1))
                        .unwrap_or(&[]),
                ),
                _ if mode == irradiance::Mode::Sh9 => me.irradiance.upload_sh9(
                    &me.ctx,
                    &crate::lighting::sh::Sh9::project(frame.environment),
                ),
                Some(l) => uploaded_lights::upload(
                    &me.ctx,
                    me.lights.lights_buffer(),
                    me.lights.count_buffer(),
                    l,
                ),
                None if me.light_extraction == LightExtraction::Host => uploaded_lights::upload(
                    &me.ctx,
                    me.lights.lights_buffer(),
                    me.lights.count_buffer(),
                    &crate::lighting::extract_lights(
                        frame.environment,
                        s.lights.min(lights::MAX_LIGHTS),
                        s.extractor,
                    ),
                ),
                None => {
                    let env = frame.environment.downsampled(EXTRACTION_MAX_WIDTH);
                    me.lights.encode(&me.ctx, e, &env, s.lights, s.extractor);
                }
            },
        );
        // Slots past the frame's light count draw nothing (the count stays
        // on the GPU), so the shadow pass visits every slot.
        let n_lights = match mode {
            _ if model == LightingModel::Environment => 0,
            irradiance::Mode::Sh9 => 0,
            irradiance::Mode::SunSh9 => 1,
            _ => fixed.as_ref().map_or(s.lights, Vec::len) as u32,
        };
        self.fixed_lights = fixed;
        n_lights
    }

    /// The frame's camera, and its pose kept for the next frame's speed.
    fn frame_view(&mut self, frame: &Frame<'_>) -> FrameView {
        let world_from_camera_rel = DMat4::from_translation(-self.centre) * frame.world_from_camera;
        let camera_from_world = world_from_camera_rel.inverse();
        let view_proj = self.id_view_proj(frame.camera, &camera_from_world);
        let speed = speed_term(
            self.previous_pose,
            frame.time_secs,
            &frame.world_from_camera,
            self.radius,
        );
        self.previous_pose = Some((frame.time_secs, frame.world_from_camera));
        FrameView {
            camera_from_world,
            camera_position: world_from_camera_rel.w_axis.truncate(),
            view_proj,
            speed,
        }
    }

    /// The observation's stages: upload and mips, id buffer, inverse
    /// texturing and the list of observed texels. Returns the scale that
    /// turns the uploaded values back into radiance.
    fn observation_stages(
        &mut self,
        enc: &mut Option<wgpu::CommandEncoder>,
        frame: &Frame<'_>,
        view: &FrameView,
    ) -> f32 {
        let mut radiance_scale = 1.0;
        self.stage(
            enc,
            |t| &mut t.upload,
            |me, e| radiance_scale = me.texturing.upload(&me.ctx, e, frame.observation),
        );
        self.stage(
            enc,
            |t| &mut t.id_buffer,
            |me, e| {
                me.id.encode(
                    &me.ctx,
                    e,
                    mat4_f32(&view.view_proj),
                    &me.vertices,
                    me.vertex_count,
                )
            },
        );
        let uniform = self.frame_uniform(frame, view, radiance_scale);
        self.stage(
            enc,
            |t| &mut t.texturing,
            |me, e| {
                me.texturing
                    .encode(&me.ctx, e, &uniform, &me.vertices, me.vertex_count);
                me.texel_list.encode(e);
            },
        );
        radiance_scale
    }

    /// Inverse texturing's uniform: the camera, its depth range around the
    /// mesh, the confidence's weights and the pixels sent.
    fn frame_uniform(
        &self,
        frame: &Frame<'_>,
        view: &FrameView,
        radiance_scale: f32,
    ) -> texturing::FrameUniform {
        let cam = frame.camera;
        let w = &self.settings.confidence;
        let dist = view.camera_position.length();
        let distortion = match cam.model {
            CameraModel::OpenCv { k1, k2, p1, p2 } => [k1 as f32, k2 as f32, p1 as f32, p2 as f32],
            _ => [0.0; 4],
        };
        texturing::FrameUniform {
            camera_from_world: mat4_f32(&view.camera_from_world),
            camera_position: vec3_f32(view.camera_position),
            near: (dist - self.radius).max(dist * 1e-6) as f32,
            intrinsics: [
                cam.fl_x as f32,
                cam.fl_y as f32,
                cam.cx as f32,
                cam.cy as f32,
            ],
            distortion,
            image_size: [cam.width as f32, cam.height as f32],
            far: (dist + self.radius) as f32,
            speed_term: view.speed as f32,
            weights: [
                w.distance as f32,
                w.angle as f32,
                w.centre as f32,
                w.speed as f32,
            ],
            grazing_cosine: w.grazing_cosine as f32,
            radiance_scale,
            same_surface_cosine: 0.966,
            depth_tolerance: 0.01,
            region: match frame.observed_region {
                Some(r) => [
                    r.x as f32,
                    r.y as f32,
                    (r.x + r.width) as f32,
                    (r.y + r.height) as f32,
                ],
                None => [0.0, 0.0, cam.width as f32, cam.height as f32],
            },
        }
    }
}

impl Reconstruction for GpuReconstruction {
    fn process(&mut self, frame: &Frame<'_>) -> FrameStats {
        let model = self.model;
        self.environment_mean.add(frame.environment);
        self.systematic.observe(
            frame.environment,
            crate::recon::adaptive::Rung {
                model,
                bounces: self.settings.bounces,
            },
        );
        let mode = irradiance_mode(model);
        let mut enc = None;
        let n_lights = self.light_stage(&mut enc, frame, mode);
        let view = self.frame_view(frame);
        if model != LightingModel::Environment
            && matches!(
                mode,
                irradiance::Mode::ShadowMaps | irradiance::Mode::SunSh9
            )
        {
            self.stage(
                &mut enc,
                |t| &mut t.shadows,
                |me, e| {
                    me.shadows
                        .encode(e, &me.shadow_vertices, me.shadow_vertex_count, n_lights)
                },
            );
        }
        let radiance_scale = self.observation_stages(&mut enc, frame, &view);
        self.stage(
            &mut enc,
            |t| &mut t.irradiance,
            |me, e| match &me.environment {
                Some(env) if model == LightingModel::Environment => {
                    env.encode(e, me.settings.bounces)
                }
                _ => me.irradiance.encode(e, mode, &me.texel_list),
            },
        );
        self.stage(
            &mut enc,
            |t| &mut t.fusion,
            |me, e| me.fusion.encode(e, &me.texel_list),
        );
        self.last_replica = Some(replica::ReplicaUniform {
            view_proj: mat4_f32(&view.view_proj),
            atlas_size: self.settings.atlas_size,
            radiance_scale,
            every_texel: u32::from(
                model == LightingModel::Environment || mode == irradiance::Mode::Sh9,
            ),
            _pad: 0,
        });
        if let Some(e) = enc {
            self.ctx.queue.submit([e.finish()]);
        }
        self.timings.frames += 1;
        // Texel counts stay on the GPU until the end (see `totals`); the
        // light count is the most this frame can have.
        FrameStats {
            lights: n_lights as usize,
            ..FrameStats::default()
        }
    }

    fn atlases(&self) -> Atlases {
        let n = self.settings.atlas_size;
        match self.fusion.read(&self.ctx) {
            Ok(acc) => {
                let mut atlases = atlases_from_accumulators(n, n, &acc, self.settings.fusion);
                self.systematic.add_to(&mut atlases, &self.settings);
                atlases
            }
            Err(e) => {
                tracing::error!("{e}");
                atlases_from_accumulators(n, n, &[], self.settings.fusion)
            }
        }
    }

    fn uncertainty_floor(&self) -> Option<f64> {
        let n = self.settings.atlas_size;
        match self.fusion.read(&self.ctx) {
            Ok(acc) => {
                atlases_from_accumulators(n, n, &acc, self.settings.fusion).median_uncertainty()
            }
            Err(e) => {
                tracing::error!("{e}");
                None
            }
        }
    }

    fn layout_texels(&self) -> usize {
        self.layout_texels
    }

    fn computes_on_the_cpu(&self) -> bool {
        self.ctx.is_cpu_rasterizer()
    }

    fn fused_on_gpu(&self) -> Option<super::FusedOnGpu> {
        let n = self.settings.atlas_size;
        Some(super::FusedOnGpu {
            device: self.ctx.device.clone(),
            mean: self.fusion.mean.clone(),
            width: n,
            height: n,
        })
    }

    fn sync(&mut self) {
        self.ctx.wait();
    }

    fn lighting(&self) -> LightingModel {
        self.model
    }

    fn bounces(&self) -> u32 {
        self.settings.bounces
    }

    fn supports(&self, model: LightingModel) -> bool {
        LightingModel::LADDER.contains(&model)
    }

    fn set_lighting(&mut self, model: LightingModel, bounces: u32) -> Result<(), Unsupported> {
        let unsupported = |what: String| Unsupported {
            backend: "gpu",
            what,
        };
        if bounces > 0 && model != LightingModel::Environment {
            return Err(unsupported(format!(
                "bounces with the {model} lighting model"
            )));
        }
        if !self.supports(model) {
            return Err(unsupported(format!("the {model} lighting model")));
        }
        let previous = (self.model, self.settings.bounces);
        self.model = model;
        self.settings.bounces = bounces;
        if let Err(e) = self.prepare_model() {
            (self.model, self.settings.bounces) = previous;
            return Err(unsupported(e.to_string()));
        }
        if previous != (model, bounces)
            && let Err(e) = self.relight(crate::recon::adaptive::Rung {
                model: previous.0,
                bounces: previous.1,
            })
        {
            // The switch stands; the estimate keeps the old rung's bias.
            tracing::warn!("re-lighting the fused estimate: {e}");
        }
        Ok(())
    }

    fn needs(&self, model: LightingModel, bounces: u32) -> crate::recon::prepare::Needs {
        let g = self.settings.env_grid;
        let env = model == LightingModel::Environment;
        crate::recon::prepare::Needs {
            transfer_grid: (env && self.environment.is_none() && self.prepared.transfer.is_none())
                .then_some(g.max(4)),
            links_grid: (env && bounces > 0 && self.prepared.interreflection.is_none())
                .then_some(crate::lighting::transfer::links_grid(g)),
        }
    }

    fn adopt(&mut self, prepared: &crate::recon::prepare::Prepared) {
        if let Some(t) = &prepared.transfer
            && t.width != self.settings.env_grid.max(4)
        {
            return;
        }
        self.prepared.merge(prepared);
    }

    fn replica(&mut self, observation: &crate::image::RgbImage) -> Option<crate::image::RgbImage> {
        let u = self.last_replica?;
        // The frame's image is on the device already: only its size is
        // the caller's.
        let on_device = &self.texturing.observation;
        if (observation.width, observation.height) != (on_device.width(), on_device.height()) {
            return None;
        }
        // The replica is lit by the rung's own E where it has one; visible
        // texels it has none for fall back to the lights with shadows,
        // which models without them leave to do here.
        if let Some((env, false)) = self.last_environment.clone() {
            let s = self.settings.clone();
            let mut e = self.ctx.device.create_command_encoder(&Default::default());
            let env = env.downsampled(EXTRACTION_MAX_WIDTH);
            self.lights
                .encode(&self.ctx, &mut e, &env, s.lights, s.extractor);
            self.irradiance.encode_light_total(&mut e);
            self.shadows.encode(
                &mut e,
                &self.shadow_vertices,
                self.shadow_vertex_count,
                s.lights as u32,
            );
            self.ctx.queue.submit([e.finish()]);
            self.last_environment = Some((env, true));
        }
        match self
            .replica
            .render(&self.ctx, &u, &self.vertices, self.vertex_count)
        {
            Ok(img) => Some(img),
            Err(e) => {
                tracing::error!("replica: {e}");
                None
            }
        }
    }

    fn totals(&self) -> Option<FrameStats> {
        self.fusion.read_stats(&self.ctx).ok()
    }
}
