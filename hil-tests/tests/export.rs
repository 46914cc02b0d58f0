//! The AR asset: `rhocap reconstruct --export` and `rhocap export` write a
//! glTF binary that the Khronos glTF-Validator accepts without errors or
//! warnings, whose texture is the reconstructed albedo.
//!
//! The validator runs under Node from `scripts/gltf-validator` (installed
//! there by scripts/setup.sh, which scripts/test.sh runs first).

use rhocap_hil_tests::{args, run};
use rhocap_host::image::RgbaImage;
use rhocap_host::output::gltf::{glb_from_parts, read_glb, view_bytes};
use rhocap_host::output::texture::srgb_from_linear;
use std::path::{Path, PathBuf};
use std::process::Command;

fn validator_script() -> PathBuf {
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/gltf-validator/validate.mjs");
    let module = script.with_file_name("node_modules/gltf-validator/package.json");
    assert!(
        module.exists(),
        "{} is missing: run `bash scripts/setup.sh` (scripts/test.sh does), which installs the glTF-Validator",
        module.display()
    );
    script
}

/// The validator's report on `glb`.
fn validate(glb: &Path) -> serde_json::Value {
    let out = Command::new("node")
        .arg(validator_script())
        .arg(glb)
        .output()
        .expect("node runs (scripts/setup.sh installs it)");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the validator printed no report ({e}): {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    report
}

/// Decodes a PNG to samples in [0, 1] (8- or 16-bit), with its size and
/// channel count.
fn decode_png(bytes: &[u8]) -> (u32, u32, usize, Vec<f32>) {
    let mut r = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    let samples = match info.bit_depth {
        png::BitDepth::Eight => buf.iter().map(|&b| b as f32 / 255.0).collect(),
        png::BitDepth::Sixteen => buf
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 / 65535.0)
            .collect(),
        d => panic!("unexpected depth {d:?}"),
    };
    (info.width, info.height, info.color_type.samples(), samples)
}

/// Checks the base colour texture of `glb` against `albedo.exr`: inside the
/// estimate, the sRGB encoding of ρ to within half a step of `levels`;
/// everywhere else, filled (no black background for bilinear sampling to
/// pull in). Returns the texture's PNG bytes.
fn check_texture(glb: &Path, albedo: &RgbaImage, levels: f32) -> Vec<u8> {
    let bytes = std::fs::read(glb).unwrap();
    let (doc, bin) = read_glb(&bytes).unwrap();
    let material = &doc["materials"][0]["pbrMetallicRoughness"];
    assert_eq!(material["metallicFactor"].as_f64(), Some(0.0));
    assert_eq!(material["roughnessFactor"].as_f64(), Some(1.0));
    let texture = material["baseColorTexture"]["index"].as_u64().unwrap() as usize;
    let image = doc["textures"][texture]["source"].as_u64().unwrap() as usize;
    let view = doc["images"][image]["bufferView"].as_u64().unwrap() as usize;
    let png_bytes = view_bytes(&doc, &bin, view).unwrap().to_vec();
    let (w, h, channels, samples) = decode_png(&png_bytes);
    assert_eq!((w, h, channels), (albedo.width, albedo.height, 3));
    let (mut inside, mut worst) = (0usize, 0.0f32);
    for (i, p) in albedo.pixels.iter().enumerate() {
        let got = &samples[i * 3..i * 3 + 3];
        if p[3] > 0.0 {
            inside += 1;
            for c in 0..3 {
                worst = worst.max((got[c] - srgb_from_linear(p[c])).abs() * levels);
            }
        }
    }
    assert!(inside > 100, "only {inside} texels estimated");
    assert!(
        worst <= 0.5 + 1e-3,
        "worst texel {worst} steps from sRGB(albedo.exr)"
    );
    // The chart's darkest patch is well above 0 in sRGB: a texel at 0 would
    // be background that the dilation missed.
    let black = samples
        .chunks_exact(3)
        .filter(|s| s.iter().all(|&v| v == 0.0))
        .count();
    assert_eq!(
        black, 0,
        "{black} texels of the texture are black background"
    );
    png_bytes
}

#[test]
fn reconstruct_exports_a_valid_glb_whose_texture_is_the_albedo() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    run(
        "rhocap-tools",
        args![
            "synth",
            "--scene",
            "convex",
            "--out",
            cap,
            "--atlas-size",
            "64",
            "--frames",
            "4"
        ],
        true,
    );
    let glb = out.join("model.glb");
    let o = run(
        "rhocap",
        args![
            "reconstruct",
            cap,
            "--out",
            out,
            "--backend",
            "cpu",
            "--lighting",
            "sh9",
            "--export",
            glb,
            "--colour-space",
            "srgb"
        ],
        true,
    );
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("exported"),
        "{o:?}"
    );

    let report = validate(&glb);
    let issues = &report["issues"];
    assert_eq!(issues["numErrors"], 0, "{report:#}");
    assert_eq!(issues["numWarnings"], 0, "{report:#}");
    let info = &report["info"];
    assert_eq!(info["version"], "2.0");
    assert_eq!(info["materialCount"], 1);
    assert_eq!(info["hasTextures"], true);
    assert!(info["totalTriangleCount"].as_u64().unwrap() > 100, "{info}");

    let albedo = RgbaImage::read_exr(&out.join("albedo.exr")).unwrap();
    let texture = check_texture(&glb, &albedo, 255.0);
    assert_eq!(
        std::fs::read(out.join("albedo.png")).unwrap(),
        texture,
        "albedo.png is the glb's texture"
    );
    let (doc, _) = read_glb(&std::fs::read(&glb).unwrap()).unwrap();
    let extras = &doc["extras"]["rhocap"];
    assert!(
        extras["colour_space"].as_str().unwrap().starts_with("sRGB"),
        "{extras}"
    );
    assert_eq!(
        doc["images"][extras["uncertainty"]["image"].as_u64().unwrap() as usize]["name"],
        "uncertainty"
    );
    assert_eq!(
        doc["images"][extras["coverage"]["image"].as_u64().unwrap() as usize]["name"],
        "coverage"
    );

    // `rhocap export` of the same folder finds the mesh through report.json;
    // 16-bit on request, camera RGB by default.
    let again = dir.path().join("again.glb");
    run(
        "rhocap",
        args!["export", out, "--glb", again, "--texture-bits", "16"],
        true,
    );
    let report = validate(&again);
    assert_eq!(report["issues"]["numErrors"], 0, "{report:#}");
    assert_eq!(report["issues"]["numWarnings"], 0, "{report:#}");
    check_texture(&again, &albedo, 65535.0);
    let (doc, _) = read_glb(&std::fs::read(&again).unwrap()).unwrap();
    assert!(
        doc["extras"]["rhocap"]["colour_space"]
            .as_str()
            .unwrap()
            .starts_with("camera RGB")
    );
}

#[test]
fn export_without_a_mesh_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let o = run("rhocap", args!["export", out], false);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("albedo.exr"), "{stderr}");

    // Atlases present, but report.json names a live run: --mesh is needed.
    let mut a = RgbaImage::new(4, 4);
    a.pixels[0] = [0.5, 0.5, 0.5, 1.0];
    for f in ["albedo.exr", "uncertainty.exr", "confidence.exr"] {
        a.write_exr(&out.join(f)).unwrap();
    }
    std::fs::write(
        out.join("report.json"),
        r#"{"capture": "tcp 127.0.0.1:7077"}"#,
    )
    .unwrap();
    let o = run("rhocap", args!["export", out], false);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("report.json") && stderr.contains("--mesh"),
        "{stderr}"
    );
}

#[test]
fn the_validator_is_not_a_rubber_stamp() {
    // A file the validator must refuse: the glb with its texture's image
    // pointing past the images there are. If this passed, the checks above
    // would prove nothing.
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    run(
        "rhocap-tools",
        args![
            "synth",
            "--scene",
            "checker",
            "--out",
            cap,
            "--atlas-size",
            "32",
            "--frames",
            "2"
        ],
        true,
    );
    run(
        "rhocap",
        args![
            "reconstruct",
            cap,
            "--out",
            out,
            "--backend",
            "cpu",
            "--lighting",
            "sh9"
        ],
        true,
    );
    let glb = out.join("model.glb");
    run("rhocap", args!["export", out], true);
    let bytes = std::fs::read(&glb).unwrap();
    let (mut doc, bin) = read_glb(&bytes).unwrap();
    doc["textures"][0]["source"] = serde_json::json!(7);
    let broken = glb_from_parts(&doc, &bin).unwrap();
    let bad = dir.path().join("broken.glb");
    std::fs::write(&bad, broken).unwrap();
    let report = validate(&bad);
    assert!(
        report["issues"]["numErrors"].as_u64().unwrap() > 0,
        "{report:#}"
    );
}
