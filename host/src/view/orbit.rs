//! The orbit panel: the mesh with the current albedo, drawn by wgpu on the
//! window's device into an offscreen target that egui shows as an image.
//! The albedo texture is written once per snapshot (uploaded from the CPU
//! picture on the window's own device; by `albedo::AlbedoPass` on a device
//! shared with the GPU backend); the pass runs only when the picture or the
//! camera changed.

use crate::scene::Mesh;
use glam::{DMat4, DVec3};

pub const SHADER: &str = include_str!("shaders/object.wgsl");

/// The panel's pixels (square).
pub const TARGET_SIZE: u32 = 512;

const TARGET_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// The view uniform (`View` in object.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ViewUniform {
    pub clip_from_local: [[f32; 4]; 4],
    pub eye_local: [f32; 4],
    /// x: shading strength; yzw padding.
    pub params: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<ViewUniform>() == 96);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    position_local: [f32; 3],
    uv: [f32; 2],
    normal: [f32; 3],
}
const _: () = assert!(std::mem::size_of::<Vertex>() == 32);

/// An orbiting camera around the object's bounding sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrbitCamera {
    /// Azimuth about +y and elevation, radians.
    pub yaw: f64,
    pub pitch: f64,
    /// Distance from the centre in bounding-sphere radii.
    pub distance_radii: f64,
}

impl OrbitCamera {
    /// Looking at the centre from `direction` (centre → eye).
    pub fn from_direction(direction: DVec3) -> Self {
        let d = direction.normalize_or(DVec3::Z);
        Self {
            yaw: d.x.atan2(d.z),
            pitch: d.y.clamp(-1.0, 1.0).asin(),
            distance_radii: 2.6,
        }
    }

    /// Unit direction centre → eye.
    pub fn direction(&self) -> DVec3 {
        DVec3::new(
            self.pitch.cos() * self.yaw.sin(),
            self.pitch.sin(),
            self.pitch.cos() * self.yaw.cos(),
        )
    }

    /// Drag by (dx, dy) pixels of a panel `size` pixels wide.
    pub fn drag(&mut self, dx: f64, dy: f64, size: f64) {
        let k = std::f64::consts::PI / size.max(1.0);
        self.yaw -= dx * k;
        self.pitch = (self.pitch + dy * k).clamp(-1.5, 1.5);
    }

    pub fn zoom(&mut self, scroll: f64) {
        self.distance_radii = (self.distance_radii * (-scroll * 0.002).exp()).clamp(1.2, 20.0);
    }

    /// Clip from world for an object of bounding sphere (`centre`,
    /// `radius`), relative to `centre` (the vertex buffer's origin).
    pub fn clip_from_local(&self, radius: f64) -> (DMat4, DVec3) {
        let r = radius.max(f64::MIN_POSITIVE);
        let eye = self.direction() * self.distance_radii * r;
        let up = if self.pitch.abs() > 1.49 {
            DVec3::Z
        } else {
            DVec3::Y
        };
        let view = look_at(eye, DVec3::ZERO, up);
        let near = (self.distance_radii - 1.05).max(0.05) * r;
        let far = (self.distance_radii + 1.05) * r;
        // Half-angle so the sphere fills ~90 % of the panel.
        let fov = 2.0 * (1.0 / self.distance_radii / 0.9).clamp(0.05, 0.99).asin();
        (perspective(fov, 1.0, near, far) * view, eye)
    }
}

/// View from world, right-handed (the camera looks along −z, y up).
fn look_at(eye: DVec3, target: DVec3, up: DVec3) -> DMat4 {
    let f = (target - eye).normalize();
    let s = f.cross(up).normalize();
    let u = s.cross(f);
    DMat4::from_cols(
        glam::DVec4::new(s.x, u.x, -f.x, 0.0),
        glam::DVec4::new(s.y, u.y, -f.y, 0.0),
        glam::DVec4::new(s.z, u.z, -f.z, 0.0),
        glam::DVec4::new(-s.dot(eye), -u.dot(eye), f.dot(eye), 1.0),
    )
}

/// Clip from view, right-handed, depth in [0, 1] as wgpu has it.
fn perspective(fov_y: f64, aspect: f64, near: f64, far: f64) -> DMat4 {
    let h = 1.0 / (0.5 * fov_y).tan();
    let r = far / (near - far);
    DMat4::from_cols(
        glam::DVec4::new(h / aspect, 0.0, 0.0, 0.0),
        glam::DVec4::new(0.0, h, 0.0, 0.0),
        glam::DVec4::new(0.0, 0.0, r, -1.0),
        glam::DVec4::new(0.0, 0.0, r * near, 0.0),
    )
}

/// Where a world point lands in the panel, in [0, 1]² (y down), if in
/// front of the camera.
pub fn panel_point(clip_from_local: DMat4, centre: DVec3, point_world: DVec3) -> Option<[f32; 2]> {
    let c = clip_from_local * (point_world - centre).extend(1.0);
    (c.w > 0.0).then(|| {
        let ndc = c.truncate() / c.w;
        [(ndc.x * 0.5 + 0.5) as f32, (0.5 - ndc.y * 0.5) as f32]
    })
}

/// The GPU side of the panel.
#[derive(Debug)]
pub struct ObjectView {
    pipeline: wgpu::RenderPipeline,
    vertices: wgpu::Buffer,
    vertex_count: u32,
    uniform: wgpu::Buffer,
    sampler: wgpu::Sampler,
    bind_group: Option<wgpu::BindGroup>,
    albedo: Option<(wgpu::Texture, u32, u32)>,
    pub target: wgpu::Texture,
    target_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    pub centre: DVec3,
    pub radius: f64,
}

impl ObjectView {
    pub fn new(device: &wgpu::Device, mesh: &Mesh) -> Self {
        let (centre, radius) = mesh.bounding_sphere();
        let mut vertices = Vec::with_capacity(mesh.triangles.len() * 3);
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let face = mesh.face_normal(t).unwrap_or(DVec3::Y);
            for &i in tri {
                let p = mesh.positions[i as usize] - centre;
                let uv = mesh.uvs[i as usize];
                let n = mesh.normals.get(i as usize).copied().unwrap_or(face);
                vertices.push(Vertex {
                    position_local: p.as_vec3().to_array(),
                    // Atlas row 0 is v = 1 (OBJ); a texture's row 0 is y = 0.
                    uv: [uv.x as f32, 1.0 - uv.y as f32],
                    normal: n.as_vec3().to_array(),
                });
            }
        }
        use wgpu::util::DeviceExt as _;
        let vertex_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("view object vertices"),
            contents: bytemuck::cast_slice(&vertices),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let uniform = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view object uniform"),
            size: std::mem::size_of::<ViewUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("object.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x2, 2 => Float32x3];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("view object"),
            layout: None,
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<Vertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            // Both faces: a mesh's winding is not promised, depth decides.
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: TARGET_FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let texture = |label, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d {
                    width: TARGET_SIZE,
                    height: TARGET_SIZE,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let target = texture(
            "view object target",
            TARGET_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
        );
        let depth = texture(
            "view object depth",
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        Self {
            // Texels as squares: the panel shows the atlas's resolution.
            sampler: device.create_sampler(&wgpu::SamplerDescriptor {
                label: Some("view albedo"),
                ..Default::default()
            }),
            pipeline,
            vertices: vertex_buffer,
            vertex_count: vertices.len() as u32,
            uniform,
            bind_group: None,
            albedo: None,
            target_view: target.create_view(&Default::default()),
            depth_view: depth.create_view(&Default::default()),
            target,
            centre,
            radius,
        }
    }

    /// Uploads the albedo picture (RGBA, sRGB-encoded).
    pub fn set_albedo(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        width: u32,
        height: u32,
        rgba: &[u8],
    ) {
        let texture = self.albedo_texture(device, width, height);
        queue.write_texture(
            texture.as_image_copy(),
            rgba,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(width * 4),
                rows_per_image: Some(height),
            },
            wgpu::Extent3d {
                width,
                height,
                depth_or_array_layers: 1,
            },
        );
    }

    /// The albedo texture the object is drawn with (RGBA8, sRGB-encoded
    /// values; a storage texture too, for `albedo::AlbedoPass`), made anew
    /// when the size changes.
    pub fn albedo_texture(
        &mut self,
        device: &wgpu::Device,
        width: u32,
        height: u32,
    ) -> &wgpu::Texture {
        if self
            .albedo
            .as_ref()
            .is_none_or(|a| (a.1, a.2) != (width, height))
        {
            let texture = super::albedo::panel_texture(device, "view albedo", width, height);
            self.bind_group = Some(device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("view object"),
                layout: &self.pipeline.get_bind_group_layout(0),
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: self.uniform.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: wgpu::BindingResource::TextureView(
                            &texture.create_view(&Default::default()),
                        ),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wgpu::BindingResource::Sampler(&self.sampler),
                    },
                ],
            }));
            self.albedo = Some((texture, width, height));
        }
        &self.albedo.as_ref().expect("made above").0
    }

    /// Draws the object seen from `camera` into the target; returns the
    /// clip-from-local matrix used (for marks over the panel).
    pub fn render(
        &self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        camera: &OrbitCamera,
        shading: f32,
    ) -> DMat4 {
        let (clip_from_local, eye) = camera.clip_from_local(self.radius);
        let u = ViewUniform {
            clip_from_local: clip_from_local.as_mat4().to_cols_array_2d(),
            eye_local: eye.as_vec3().extend(1.0).to_array(),
            params: [shading, 0.0, 0.0, 0.0],
        };
        queue.write_buffer(&self.uniform, 0, bytemuck::bytes_of(&u));
        let mut enc = device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("view object"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &self.target_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color {
                            r: super::images::OUTSIDE[0] as f64 / 255.0,
                            g: super::images::OUTSIDE[1] as f64 / 255.0,
                            b: super::images::OUTSIDE[2] as f64 / 255.0,
                            a: 1.0,
                        }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(bind_group) = &self.bind_group {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, bind_group, &[]);
                pass.set_vertex_buffer(0, self.vertices.slice(..));
                pass.draw(0..self.vertex_count, 0..1);
            }
        }
        queue.submit([enc.finish()]);
        clip_from_local
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_object_shader_validates() {
        crate::view::assert_wgsl_validates("object.wgsl", SHADER);
    }

    #[test]
    fn the_orbit_looks_at_the_centre_from_its_direction() {
        let d = DVec3::new(1.0, 0.5, -2.0).normalize();
        let cam = OrbitCamera::from_direction(d);
        assert!((cam.direction() - d).length() < 1e-12);
        let (m, eye) = cam.clip_from_local(2.0);
        assert!((eye.normalize() - d).length() < 1e-12);
        // The centre lands in the middle, a point on the sphere facing the
        // camera inside the panel.
        let c = panel_point(m, DVec3::ZERO, DVec3::ZERO).unwrap();
        assert!((c[0] - 0.5).abs() < 1e-6 && (c[1] - 0.5).abs() < 1e-6);
        let side = d.cross(DVec3::Y).normalize() * 2.0;
        let s = panel_point(m, DVec3::ZERO, side).unwrap();
        assert!(s[0] > 0.0 && s[0] < 1.0 && (s[0] - 0.5).abs() > 0.2);
        // Behind the camera: nowhere.
        assert!(panel_point(m, DVec3::ZERO, eye * 2.0).is_none());
        // Depth runs 0 (near) … 1 (far) over the bounding sphere.
        let depth = |p: DVec3| {
            let c = m * p.extend(1.0);
            c.z / c.w
        };
        let (front, back) = (depth(d * 2.0), depth(-d * 2.0));
        assert!(0.0 < front && front < back && back < 1.0, "{front} {back}");
    }
}
