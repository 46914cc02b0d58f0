//! The albedo panels drawn on the GPU, where the window shares the GPU
//! backend's device: the atlas panel's picture and the 3-D panel's texture
//! are made by one compute pass from a GPU-side copy of the fused estimate
//! (`feed::SharedDevice`), never from a readback. What the pass cannot know
//! on the device, which texels are unobserved or uncertain (the total σ has
//! the host's resolution and lighting terms), comes from the snapshot's CPU
//! atlases as one byte per texel.

use super::guidance::TexelNeed;
use crate::image::RgbaImage;
use wgpu::util::DeviceExt as _;

pub const SHADER: &str = include_str!("shaders/albedo.wgsl");

/// `Params` in albedo.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    width: u32,
    height: u32,
    tint: u32,
    pad: u32,
    outside: [f32; 4],
    unobserved: [f32; 4],
    uncertain: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<Params>() == 64);

fn colour(c: [u8; 3]) -> [f32; 4] {
    [c[0] as f32, c[1] as f32, c[2] as f32, 0.0]
}

/// One byte per texel, four to a word (the shader's `needs`).
pub fn pack_needs(needs: &[TexelNeed]) -> Vec<u32> {
    needs
        .chunks(4)
        .map(|c| {
            c.iter().enumerate().fold(0u32, |w, (k, n)| {
                let code = match n {
                    TexelNeed::Outside => 0u32,
                    TexelNeed::Unobserved => 1,
                    TexelNeed::Uncertain => 2,
                    TexelNeed::Good => 3,
                };
                w | code << (8 * k)
            })
        })
        .collect()
}

/// The fused estimate's layout (`vec4<f32>` per texel) from CPU atlases:
/// the run's final atlases, which come after the backend is gone.
pub fn mean_from_albedo(device: &wgpu::Device, albedo: &RgbaImage) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("view final albedo"),
        contents: bytemuck::cast_slice(&albedo.pixels),
        usage: wgpu::BufferUsages::STORAGE,
    })
}

/// An RGBA8 texture the pass writes and a panel samples.
pub fn panel_texture(device: &wgpu::Device, label: &str, width: u32, height: u32) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba8Unorm,
        usage: wgpu::TextureUsages::TEXTURE_BINDING
            | wgpu::TextureUsages::STORAGE_BINDING
            | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    })
}

#[derive(Debug)]
pub struct AlbedoPass {
    pipeline: wgpu::ComputePipeline,
    uniform: wgpu::Buffer,
    /// The atlas panel's picture, the window's own (registered with egui).
    pub atlas: Option<wgpu::Texture>,
}

impl AlbedoPass {
    pub fn new(device: &wgpu::Device) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("albedo.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("view albedo"),
            layout: None,
            module: &module,
            entry_point: Some("cs_albedo"),
            compilation_options: Default::default(),
            cache: None,
        });
        let uniform = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view albedo params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Self {
            pipeline,
            uniform,
            atlas: None,
        }
    }

    /// Draws the atlas picture (into [`Self::atlas`], made anew when the
    /// size changes: then `true`, and the caller registers it again) and the
    /// object's texture `object` (`width`×`height`, from
    /// [`panel_texture`]) from `mean`. Submitted, never waited for.
    #[allow(clippy::too_many_arguments)]
    pub fn draw(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        mean: &wgpu::Buffer,
        needs: &[TexelNeed],
        (width, height): (u32, u32),
        tint: bool,
        object: &wgpu::Texture,
    ) -> bool {
        let remade = self
            .atlas
            .as_ref()
            .is_none_or(|t| (t.width(), t.height()) != (width, height));
        if remade {
            self.atlas = Some(panel_texture(device, "view atlas", width, height));
        }
        let atlas = self.atlas.as_ref().expect("made above");
        let p = Params {
            width,
            height,
            tint: u32::from(tint),
            pad: 0,
            outside: colour(super::images::OUTSIDE),
            unobserved: colour(super::images::UNOBSERVED),
            uncertain: colour(super::images::UNCERTAIN),
        };
        queue.write_buffer(&self.uniform, 0, bytemuck::bytes_of(&p));
        let needs = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("view needs"),
            contents: bytemuck::cast_slice(&pack_needs(needs)),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let view = |t: &wgpu::Texture| t.create_view(&Default::default());
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view albedo"),
            layout: &self.pipeline.get_bind_group_layout(0),
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: self.uniform.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: mean.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: needs.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: wgpu::BindingResource::TextureView(&view(atlas)),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: wgpu::BindingResource::TextureView(&view(object)),
                },
            ],
        });
        let mut enc = device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(width.div_ceil(8), height.div_ceil(8), 1);
        }
        queue.submit([enc.finish()]);
        remade
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_albedo_shader_validates() {
        crate::view::assert_wgsl_validates("albedo.wgsl", SHADER);
    }

    #[test]
    fn needs_pack_four_to_a_word() {
        use TexelNeed::*;
        let w = pack_needs(&[Outside, Unobserved, Uncertain, Good, Good]);
        assert_eq!(w, vec![0x0302_0100, 3]);
    }
}
