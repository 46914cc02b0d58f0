//! The reconstruction as an AR-ready asset: a glTF 2.0 binary (`.glb`) with
//! the mesh and the albedo as its `baseColorTexture`.
//!
//! The material is metallic-roughness with metallic 0 and roughness 1 (no
//! `KHR_materials_unlit`), so a PBR viewer shows a diffuse object lit by
//! its own lights. The texture is the dilated atlas ([`super::texture`]),
//! sRGB-encoded as glTF requires of base colours. The uncertainty and the
//! coverage travel as two more images, named in the root's `extras`
//! (`rhocap.uncertainty`, `rhocap.coverage`), with their encodings.
//!
//! Frames: the capture's world is metres, right-handed, +y up, which is
//! glTF's own, so positions go in unchanged. glTF's texture coordinates
//! have v downwards from the image's top row; the mesh's have v upwards
//! (the capture spec), so TEXCOORD_0 = (u, 1 − v).

use super::texture::{self, Depth};
use crate::recon::Atlases;
use crate::scene::Mesh;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// σ in the uncertainty image: 16-bit grey, value / 65535 = σ (reflectance
/// units, mean over R, G, B), clamped at 1.
pub const UNCERTAINTY_ENCODING: &str = "16-bit grey PNG: sample / 65535 = standard error of rho (mean of R, G, B), clamped at 1; 0 where not estimated";
/// Observations in the coverage image.
pub const COVERAGE_ENCODING: &str =
    "8-bit grey PNG: number of fused observations, capped at 255; 0 = never observed";

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the atlas is {atlas_width}x{atlas_height} but the {which} atlas is {width}x{height}")]
    AtlasSizes {
        which: &'static str,
        atlas_width: u32,
        atlas_height: u32,
        width: u32,
        height: u32,
    },
    #[error("the mesh cannot be exported: {0}")]
    Mesh(String),
}

/// What the file says about the atlas's colours.
#[derive(Clone, Debug, PartialEq)]
pub enum ColourSpace {
    /// The observation camera's own channels: no colour calibration maps
    /// them to a standard space. The file says so in its extras.
    CameraRgb,
    /// Linear sRGB / Rec. 709 primaries (synthetic captures).
    LinearSrgb,
}

impl ColourSpace {
    fn describe(&self) -> &'static str {
        match self {
            ColourSpace::CameraRgb => {
                "camera RGB: the observation camera's linear channels, not colour-calibrated, encoded with the sRGB transfer function"
            }
            ColourSpace::LinearSrgb => {
                "sRGB: linear Rec. 709 reflectance encoded with the sRGB transfer function"
            }
        }
    }
}

#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// Sample depth of the base colour texture.
    pub depth: Depth,
    /// Rings of texels the estimate is grown across seams.
    pub dilation_texels: u32,
    pub colour_space: ColourSpace,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            depth: Depth::Eight,
            dilation_texels: texture::DEFAULT_DILATION_TEXELS,
            colour_space: ColourSpace::CameraRgb,
        }
    }
}

/// Paths written by [`write_export`].
#[derive(Clone, Debug)]
pub struct Exported {
    pub glb: PathBuf,
    pub albedo_png: PathBuf,
    pub glb_bytes: usize,
}

/// Writes `glb` and, beside the atlases, the same base colour texture as a
/// plain `albedo_png`.
pub fn write_export(
    glb: &Path,
    albedo_png: &Path,
    mesh: &Mesh,
    atlases: &Atlases,
    options: &ExportOptions,
) -> Result<Exported, ExportError> {
    let base_colour = base_colour_png(atlases, options);
    let bytes = glb_bytes(mesh, atlases, &base_colour, options)?;
    let write = |path: &Path, data: &[u8]| {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| ExportError::Write {
                path: dir.to_owned(),
                source,
            })?;
        }
        std::fs::write(path, data).map_err(|source| ExportError::Write {
            path: path.to_owned(),
            source,
        })
    };
    write(glb, &bytes)?;
    write(albedo_png, &base_colour)?;
    Ok(Exported {
        glb: glb.to_owned(),
        albedo_png: albedo_png.to_owned(),
        glb_bytes: bytes.len(),
    })
}

/// The dilated, sRGB-encoded albedo as PNG bytes.
pub fn base_colour_png(atlases: &Atlases, options: &ExportOptions) -> Vec<u8> {
    texture::albedo_png(
        &texture::dilate(&atlases.albedo, options.dilation_texels),
        options.depth,
    )
}

/// Accumulates the binary chunk: each view 4-byte aligned, as accessors of
/// 4-byte components require.
struct Bin {
    bytes: Vec<u8>,
    views: Vec<Value>,
}

impl Bin {
    fn push(&mut self, data: &[u8], target: Option<u32>) -> usize {
        self.align();
        let mut view = json!({
            "buffer": 0,
            "byteOffset": self.bytes.len(),
            "byteLength": data.len(),
        });
        if let Some(t) = target {
            view["target"] = json!(t);
        }
        self.bytes.extend_from_slice(data);
        self.views.push(view);
        self.views.len() - 1
    }

    /// Zero bytes up to the next multiple of 4.
    fn align(&mut self) {
        while !self.bytes.len().is_multiple_of(4) {
            self.bytes.push(0);
        }
    }
}

const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;

fn check_sizes(atlases: &Atlases) -> Result<(), ExportError> {
    let a = &atlases.albedo;
    for (which, img) in [
        ("uncertainty", &atlases.uncertainty),
        ("confidence", &atlases.confidence),
    ] {
        if (img.width, img.height) != (a.width, a.height) {
            return Err(ExportError::AtlasSizes {
                which,
                atlas_width: a.width,
                atlas_height: a.height,
                width: img.width,
                height: img.height,
            });
        }
    }
    Ok(())
}

/// The `.glb` file's bytes, with `base_colour` (PNG bytes) as the texture.
pub fn glb_bytes(
    mesh: &Mesh,
    atlases: &Atlases,
    base_colour: &[u8],
    options: &ExportOptions,
) -> Result<Vec<u8>, ExportError> {
    check_sizes(atlases)?;
    mesh.validate().map_err(ExportError::Mesh)?;
    if mesh.triangles.is_empty() {
        return Err(ExportError::Mesh("no triangles".into()));
    }
    let mut bin = Bin {
        bytes: Vec::new(),
        views: Vec::new(),
    };
    let mesh_views = push_mesh(&mut bin, mesh);
    let image_views = push_images(&mut bin, atlases, base_colour);
    bin.align();
    let doc = document(&mesh_views, &image_views, atlases, options, &bin);
    glb_from_parts(&doc, &bin.bytes)
}

/// Where the mesh's arrays lie in the binary chunk, with what their
/// accessors state: counts, and the positions' bounds glTF requires.
struct MeshViews {
    positions: usize,
    normals: usize,
    uvs: usize,
    indices: usize,
    vertices: usize,
    triangles: usize,
    min: [f32; 3],
    max: [f32; 3],
}

/// The buffer views of the three images.
struct ImageViews {
    albedo: usize,
    uncertainty: usize,
    coverage: usize,
}

/// Writes the vertex attributes and the indices, in accessor order.
fn push_mesh(bin: &mut Bin, mesh: &Mesh) -> MeshViews {
    let (positions, min, max) = position_bytes(mesh);
    // glTF asks for unit normals within 5e-4; f64 → f32 may drift, and a
    // zero normal (an isolated vertex) gets +y so the file stays valid.
    let normals: Vec<u8> = mesh
        .normals
        .iter()
        .flat_map(|n| {
            let n = n.as_vec3().try_normalize().unwrap_or(glam::Vec3::Y);
            n.to_array().into_iter().flat_map(f32::to_le_bytes)
        })
        .collect();
    let uvs: Vec<u8> = mesh
        .uvs
        .iter()
        .flat_map(|uv| {
            [uv.x as f32, (1.0 - uv.y) as f32]
                .into_iter()
                .flat_map(f32::to_le_bytes)
        })
        .collect();
    let indices: Vec<u8> = mesh
        .triangles
        .iter()
        .flatten()
        .flat_map(|i| i.to_le_bytes())
        .collect();
    MeshViews {
        positions: bin.push(&positions, Some(ARRAY_BUFFER)),
        normals: bin.push(&normals, Some(ARRAY_BUFFER)),
        uvs: bin.push(&uvs, Some(ARRAY_BUFFER)),
        indices: bin.push(&indices, Some(ELEMENT_ARRAY_BUFFER)),
        vertices: mesh.positions.len(),
        triangles: mesh.triangles.len(),
        min,
        max,
    }
}

/// The positions as little-endian f32, and their per-axis bounds.
fn position_bytes(mesh: &Mesh) -> (Vec<u8>, [f32; 3], [f32; 3]) {
    let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
    let mut positions = Vec::with_capacity(mesh.positions.len() * 12);
    for p in &mesh.positions {
        let p = p.as_vec3().to_array();
        for c in 0..3 {
            lo[c] = lo[c].min(p[c]);
            hi[c] = hi[c].max(p[c]);
        }
        positions.extend(p.iter().flat_map(|v| v.to_le_bytes()));
    }
    (positions, lo, hi)
}

/// Writes the base colour and the uncertainty and coverage images, encoded
/// as [`UNCERTAINTY_ENCODING`] and [`COVERAGE_ENCODING`] say.
fn push_images(bin: &mut Bin, atlases: &Atlases, base_colour: &[u8]) -> ImageViews {
    let (w, h) = (atlases.albedo.width, atlases.albedo.height);
    let sigma: Vec<f32> = atlases
        .uncertainty
        .pixels
        .iter()
        .zip(&atlases.albedo.pixels)
        .map(|(u, a)| {
            if a[3] > 0.0 && u[..3].iter().all(|v| v.is_finite()) {
                (u[0] + u[1] + u[2]) / 3.0
            } else {
                0.0
            }
        })
        .collect();
    let observations: Vec<f32> = atlases
        .confidence
        .pixels
        .iter()
        .map(|c| {
            let n = if c[1].is_finite() { c[1].round() } else { 0.0 };
            n.clamp(0.0, 255.0) / 255.0
        })
        .collect();
    ImageViews {
        albedo: bin.push(base_colour, None),
        uncertainty: bin.push(&texture::grey_png(w, h, &sigma, Depth::Sixteen), None),
        coverage: bin.push(&texture::grey_png(w, h, &observations, Depth::Eight), None),
    }
}

/// The glTF JSON chunk: one node, mesh and material, the images, and the
/// accessors over `bin`'s views.
fn document(
    mesh: &MeshViews,
    images: &ImageViews,
    atlases: &Atlases,
    options: &ExportOptions,
    bin: &Bin,
) -> Value {
    let (w, h) = (atlases.albedo.width, atlases.albedo.height);
    let estimated = atlases.albedo.pixels.iter().filter(|p| p[3] > 0.0).count();
    json!({
        "asset": {
            "version": "2.0",
            "generator": concat!("rhocap ", env!("CARGO_PKG_VERSION")),
        },
        "extras": {
            "rhocap": {
                "colour_space": options.colour_space.describe(),
                "albedo": "diffuse reflectance rho per channel, 0..1",
                "atlas_size": [w, h],
                "estimated_texels": estimated,
                "dilation_texels": options.dilation_texels,
                "uncertainty": { "image": 1, "encoding": UNCERTAINTY_ENCODING },
                "coverage": { "image": 2, "encoding": COVERAGE_ENCODING },
            }
        },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": "object" }],
        "meshes": [{
            "name": "object",
            "primitives": [{
                "attributes": { "POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2 },
                "indices": 3,
                "material": 0,
                "mode": 4,
            }],
        }],
        "materials": [{
            "name": "measured albedo",
            "pbrMetallicRoughness": {
                "baseColorTexture": { "index": 0 },
                "metallicFactor": 0.0,
                "roughnessFactor": 1.0,
            },
        }],
        "textures": [{ "sampler": 0, "source": 0 }],
        "samplers": [{
            "magFilter": 9729,      // LINEAR
            "minFilter": 9987,      // LINEAR_MIPMAP_LINEAR
            "wrapS": 33071,         // CLAMP_TO_EDGE
            "wrapT": 33071,
        }],
        "images": [
            { "name": "albedo", "bufferView": images.albedo, "mimeType": "image/png" },
            { "name": "uncertainty", "bufferView": images.uncertainty, "mimeType": "image/png" },
            { "name": "coverage", "bufferView": images.coverage, "mimeType": "image/png" },
        ],
        "accessors": [
            { "bufferView": mesh.positions, "componentType": FLOAT, "count": mesh.vertices,
              "type": "VEC3", "min": mesh.min, "max": mesh.max },
            { "bufferView": mesh.normals, "componentType": FLOAT, "count": mesh.vertices,
              "type": "VEC3" },
            { "bufferView": mesh.uvs, "componentType": FLOAT, "count": mesh.vertices,
              "type": "VEC2" },
            { "bufferView": mesh.indices, "componentType": UNSIGNED_INT,
              "count": mesh.triangles * 3, "type": "SCALAR" },
        ],
        "bufferViews": bin.views,
        "buffers": [{ "byteLength": bin.bytes.len() }],
    })
}

/// A `.glb` of a JSON document and a binary chunk (4-byte aligned, as
/// [`glb_bytes`] builds it): the inverse of [`read_glb`].
pub fn glb_from_parts(doc: &Value, bin: &[u8]) -> Result<Vec<u8>, ExportError> {
    let mut json_bytes = serde_json::to_vec(doc).expect("a JSON value serialises");
    while !json_bytes.len().is_multiple_of(4) {
        json_bytes.push(b' ');
    }
    let total = 12 + 8 + json_bytes.len() + 8 + bin.len();
    let total = u32::try_from(total)
        .map_err(|_| ExportError::Mesh(format!("{total} bytes: over glTF's 4 GiB binary limit")))?;
    let mut out = Vec::with_capacity(total as usize);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&total.to_le_bytes());
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json_bytes);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(bin);
    Ok(out)
}

/// The parts of a `.glb` file: its JSON document and its binary chunk.
/// For reading an export back (tests, `rhocap` tools); refuses anything but
/// a version-2 file with a JSON chunk first.
pub fn read_glb(bytes: &[u8]) -> Result<(Value, Vec<u8>), String> {
    let u32_at = |at: usize| -> Result<u32, String> {
        bytes
            .get(at..at + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| format!("truncated at byte {at}"))
    };
    if bytes.get(..4) != Some(b"glTF") || u32_at(4)? != 2 {
        return Err("not a glTF 2.0 binary".into());
    }
    let json_len = u32_at(12)? as usize;
    if bytes.get(16..20) != Some(b"JSON") {
        return Err("the first chunk is not JSON".into());
    }
    let json = bytes
        .get(20..20 + json_len)
        .ok_or("the JSON chunk is truncated")?;
    let doc: Value = serde_json::from_slice(json).map_err(|e| format!("JSON chunk: {e}"))?;
    let at = 20 + json_len;
    let bin = if at < bytes.len() {
        let len = u32_at(at)? as usize;
        if bytes.get(at + 4..at + 8) != Some(b"BIN\0") {
            return Err("the second chunk is not BIN".into());
        }
        bytes
            .get(at + 8..at + 8 + len)
            .ok_or("the BIN chunk is truncated")?
            .to_vec()
    } else {
        Vec::new()
    };
    Ok((doc, bin))
}

/// The bytes of buffer view `view` of a file read by [`read_glb`].
pub fn view_bytes<'a>(doc: &Value, bin: &'a [u8], view: usize) -> Result<&'a [u8], String> {
    let v = &doc["bufferViews"][view];
    let offset = v["byteOffset"].as_u64().unwrap_or(0) as usize;
    let len = v["byteLength"]
        .as_u64()
        .ok_or_else(|| format!("buffer view {view} has no byteLength"))? as usize;
    bin.get(offset..offset + len)
        .ok_or_else(|| format!("buffer view {view} runs past the binary chunk"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbaImage;
    use glam::{DVec2, DVec3};

    fn quad() -> Mesh {
        let mut m = Mesh {
            positions: vec![
                DVec3::new(0.0, 0.0, 0.0),
                DVec3::new(1.0, 0.0, 0.0),
                DVec3::new(1.0, 1.0, 0.0),
                DVec3::new(0.0, 1.0, 0.0),
            ],
            normals: Vec::new(),
            uvs: vec![
                DVec2::new(0.0, 0.0),
                DVec2::new(1.0, 0.0),
                DVec2::new(1.0, 1.0),
                DVec2::new(0.0, 1.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        m.compute_normals();
        m
    }

    fn atlases(w: u32, h: u32) -> Atlases {
        let mut albedo = RgbaImage::new(w, h);
        albedo.pixels[0] = [0.5, 0.25, 0.125, 1.0];
        Atlases {
            uncertainty: RgbaImage::new(w, h),
            statistical_uncertainty: RgbaImage::new(w, h),
            confidence: RgbaImage::new(w, h),
            albedo,
        }
    }

    #[test]
    fn a_glb_reads_back_with_its_mesh_material_and_images() {
        let (mesh, a) = (quad(), atlases(4, 4));
        let o = ExportOptions::default();
        let png = base_colour_png(&a, &o);
        let bytes = glb_bytes(&mesh, &a, &png, &o).unwrap();
        assert_eq!(bytes.len() % 4, 0);
        assert_eq!(
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
            bytes.len()
        );
        let (doc, bin) = read_glb(&bytes).unwrap();
        assert_eq!(doc["accessors"][0]["count"], 4);
        assert_eq!(doc["accessors"][3]["count"], 6);
        assert_eq!(doc["accessors"][0]["max"], json!([1.0, 1.0, 0.0]));
        let m = &doc["materials"][0]["pbrMetallicRoughness"];
        assert_eq!(
            (m["metallicFactor"].as_f64(), m["roughnessFactor"].as_f64()),
            (Some(0.0), Some(1.0))
        );
        assert!(doc["extensionsUsed"].is_null(), "no KHR_materials_unlit");
        let image = view_bytes(
            &doc,
            &bin,
            doc["images"][0]["bufferView"].as_u64().unwrap() as usize,
        )
        .unwrap();
        assert_eq!(image, &png[..]);
        // v flipped: the mesh's v = 1 is the image's top row, v = 0 in glTF.
        let uv = view_bytes(&doc, &bin, 2).unwrap();
        let v3 = f32::from_le_bytes(uv[3 * 8 + 4..3 * 8 + 8].try_into().unwrap());
        assert_eq!(v3, 0.0);
        assert!(
            doc["extras"]["rhocap"]["colour_space"]
                .as_str()
                .unwrap()
                .starts_with("camera RGB")
        );
    }

    #[test]
    fn mismatched_atlases_and_empty_meshes_are_refused() {
        let mut a = atlases(4, 4);
        a.confidence = RgbaImage::new(2, 2);
        let o = ExportOptions::default();
        let e = glb_bytes(&quad(), &a, &[], &o).unwrap_err();
        assert!(e.to_string().contains("confidence atlas is 2x2"), "{e}");
        let e = glb_bytes(&Mesh::default(), &atlases(4, 4), &[], &o).unwrap_err();
        assert!(matches!(e, ExportError::Mesh(_)), "{e}");
    }

    #[test]
    fn truncated_files_are_refused_by_the_reader() {
        let (mesh, a) = (quad(), atlases(4, 4));
        let o = ExportOptions::default();
        let bytes = glb_bytes(&mesh, &a, &base_colour_png(&a, &o), &o).unwrap();
        for cut in [0, 3, 11, 19, 40, bytes.len() - 1] {
            assert!(read_glb(&bytes[..cut]).is_err(), "cut at {cut}");
        }
    }
}
