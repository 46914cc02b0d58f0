//! The four targets. Each turns PRNG bytes into a concrete input (a byte
//! stream, a recording file, a capture.json text, a calibration's bytes),
//! mutates inputs, and runs one input through the real decoders and
//! loaders, counting how deep it got and checking what came out.
//!
//! An input is always a plain byte string, so a crash is reproduced by
//! running the same bytes again (`--replay`); whatever else an iteration
//! needs (chunk sizes, frame limits) is derived from the bytes.

use super::FuzzError;
use super::generators::{self, CAMERA_SIZES, CaptureFiles, Gen};
use super::mutate;
use glam::{DMat3, DVec2, DVec3};
use rand::rngs::SmallRng;
use rand::{Rng, RngCore};
use rhocap_host::image::RgbImage;
use rhocap_host::ingest::assembler::{AssembledFrame, Assembler};
use rhocap_host::ingest::capture::{EnvCache, LoadedFrame, read_capture};
use rhocap_host::ingest::recording::{MAX_FRAME_BYTES, recording_source};
use rhocap_host::pipeline::{Backend, FrameSource, Quiet, RunOptions, read_truth, reconstruct};
use rhocap_host::recon::Settings;
use rhocap_host::scene::Mesh;
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::framing::{FrameDecoder, decode_envelope};
use rhocap_shared::recording::{RECORDING_HEADER_LEN, RecordingDecoder, recording_header};
use rhocap_shared::wire::Message;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// What one execution found: how far the input got, named counts, and
/// the outcomes it reached (hashes), which decide whether it joins the corpus.
#[derive(Debug)]
pub struct Exec {
    names: &'static [&'static str],
    pub counts: Vec<u64>,
    pub accepted: bool,
    pub features: Vec<u64>,
}

impl Exec {
    pub fn new(names: &'static [&'static str]) -> Self {
        Self {
            names,
            counts: vec![0; names.len()],
            accepted: false,
            features: Vec::new(),
        }
    }

    fn index(&self, name: &str) -> usize {
        self.names
            .iter()
            .position(|k| *k == name)
            .unwrap_or_else(|| panic!("fuzz driver: unknown counter {name:?}"))
    }

    fn add(&mut self, name: &str, n: u64) {
        let i = self.index(name);
        self.counts[i] += n;
    }

    fn get(&self, name: &str) -> u64 {
        self.counts[self.index(name)]
    }

    /// An outcome, by a text naming it (digits dropped, so "frame 3" and
    /// "frame 7" are one outcome).
    fn feature(&mut self, tag: &str, what: &str) {
        let mut h = std::hash::DefaultHasher::new();
        tag.hash(&mut h);
        for c in what.chars().filter(|c| !c.is_ascii_digit()).take(96) {
            c.hash(&mut h);
        }
        self.features.push(h.finish());
    }

    fn feature_count(&mut self, tag: &str, n: u64) {
        // Counts by order of magnitude.
        self.feature(tag, &"x".repeat((64 - n.leading_zeros()) as usize));
    }
}

/// One fuzz target.
pub trait Target {
    /// Counter names.
    fn counters(&self) -> &'static [&'static str];
    /// A fresh input from PRNG bytes.
    fn generate(&mut self, rng: &mut SmallRng) -> Vec<u8>;
    /// Damages `input`; `other` is another corpus entry to splice from.
    fn mutate(&mut self, rng: &mut SmallRng, input: &mut Vec<u8>, other: &[u8]);
    /// Runs one input. Panics (the decoders' or a failed check here) are
    /// the findings.
    fn execute(&mut self, input: &[u8], x: &mut Exec);
    /// A one-line note on what the target does (printed in the summary).
    fn note(&self) -> String {
        String::new()
    }
    /// The input as a reader should see it in a crash report, where the
    /// bytes alone do not show it (empty: the bytes are the input).
    fn describe(&self, _input: &[u8]) -> String {
        String::new()
    }
}

fn random_bytes(rng: &mut SmallRng, max: usize) -> Vec<u8> {
    let mut buf = vec![0u8; rng.random_range(0..=max)];
    rng.fill_bytes(&mut buf);
    buf
}

/// A small hash of the input: picks the per-input knobs (limits, chunks).
fn knob(input: &[u8]) -> u64 {
    input
        .iter()
        .take(64)
        .fold(input.len() as u64 ^ 0x9e37_79b9_7f4a_7c15, |h, b| {
            (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3)
        })
}

/// Splits `data` into chunks whose sizes come from `k` (1 byte up to all).
fn chunks(data: &[u8], mut k: u64) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut rest = data;
    while !rest.is_empty() {
        let n = match k % 4 {
            0 => rest.len(),
            1 => 1 + (k >> 2) as usize % 7,
            2 => 1 + (k >> 2) as usize % 300,
            _ => 1 + (k >> 2) as usize % 5000,
        }
        .min(rest.len());
        out.push(&rest[..n]);
        rest = &rest[n..];
        k = k
            .rotate_left(7)
            .wrapping_mul(0x5851_f42d_4c95_7f2d)
            .wrapping_add(1);
    }
    out
}

fn variant(m: &Message) -> &'static str {
    match m {
        Message::HelloV1(_) => "hello",
        Message::HelloV2(_) => "hello v2",
        Message::CalibrationV1(_) => "calibration",
        Message::EnvironmentFrameV1(_) => "environment",
        Message::ObservationFrameV1(_) => "observation",
        Message::PoseV1(_) => "pose",
        Message::ErrorV1(_) => "error",
        Message::ByeV1 => "bye",
        Message::LinkStatsV1(_) => "link stats",
        Message::SensorResponseV1(_) => "sensor response",
        Message::ObservationFrameV2(_) => "observation codes",
    }
}

fn pixels_ok(img: &RgbImage) -> bool {
    img.pixels.len() == img.width as usize * img.height as usize
        && img
            .pixels
            .iter()
            .all(|p| p.iter().all(|v| v.is_finite() && *v >= 0.0))
}

/// The checks on every frame a source yields: the observation is the
/// camera's size, the environment 2:1, every pixel a finite non-negative
/// radiance.
fn check_frame(f: &LoadedFrame, camera: Option<&Calibration>, what: &str) {
    if let Some(c) = camera {
        assert_eq!(
            (f.observation.width, f.observation.height),
            (c.width, c.height),
            "{what}: frame {}: observation size differs from its camera",
            f.index
        );
    }
    assert!(
        pixels_ok(&f.observation),
        "{what}: frame {}: observation has a pixel that is not a finite non-negative radiance",
        f.index
    );
    let e = &f.environment;
    assert_eq!(
        e.width,
        2 * e.height,
        "{what}: frame {}: environment not 2:1",
        f.index
    );
    assert!(
        pixels_ok(e),
        "{what}: frame {}: environment has a pixel that is not a finite non-negative radiance",
        f.index
    );
    assert!(
        (0.0..=1.0).contains(&f.environment_masked_fraction),
        "{what}: frame {}: masked fraction {}",
        f.index,
        f.environment_masked_fraction
    );
}

/// Counts and checks assembled frames.
fn assembled(frames: &[AssembledFrame], camera: Option<Calibration>, x: &mut Exec) {
    for (_, f) in frames {
        match f {
            Ok(f) => {
                check_frame(f, camera.as_ref(), "assembler");
                x.add("frames ok", 1);
                if !f.world_from_camera.is_finite() {
                    x.add("frames ok with a non-finite pose", 1);
                }
                x.feature("frame", "ok");
            }
            Err(reason) => {
                x.add("frames rejected", 1);
                x.feature("frame", &reason.to_string());
            }
        }
    }
}

// ---------------------------------------------------------------------------
// wire

/// Bytes → `FrameDecoder` → `decode_envelope` → the live assembler.
#[derive(Debug, Default)]
pub struct Wire;

const WIRE_COUNTERS: &[&str] = &[
    "frames intact",
    "frames damaged",
    "messages decoded",
    "messages undecodable",
    "frames ok",
    "frames rejected",
    "frames ok with a non-finite pose",
    "warnings",
];

fn decode_stream(input: &[u8], x: &mut Exec) {
    let k = knob(input);
    let limit = [1 << 20, 64, 4096, 300][(k >> 8) as usize % 4];
    let max_pending = 1 + (k >> 12) as usize % 8;
    let mut decoder = FrameDecoder::new(limit);
    let mut assembler = Assembler::new("fuzz", max_pending);
    let mut frames = Vec::new();
    let mut intact = 0u64;
    for chunk in chunks(input, k) {
        decoder.push(chunk, |frame| match frame {
            Ok(payload) => {
                intact += 1;
                assert!(payload.len() <= limit, "payload over the decoder's limit");
                match decode_envelope(payload) {
                    Ok(env) => {
                        x.add("messages decoded", 1);
                        x.feature("message", variant(&env.message));
                        assembler.push(env.message, &mut frames);
                    }
                    Err(e) => {
                        x.add("messages undecodable", 1);
                        x.feature("undecodable", &e.to_string());
                    }
                }
            }
            Err(e) => {
                x.add("frames damaged", 1);
                x.feature("damaged", &format!("{e:?}"));
            }
        });
    }
    assembler.finish(&mut frames);
    let stats = decoder.stats();
    assert_eq!(
        stats.frames_ok, intact,
        "frame counter differs from frames delivered"
    );
    x.add("frames intact", intact);
    let warnings = assembler.take_warnings();
    x.add("warnings", warnings.len() as u64);
    for w in &warnings {
        x.feature("warning", w);
    }
    x.feature_count("frames", frames.len() as u64);
    assembled(&frames, assembler.camera(), x);
    x.accepted = x.get("messages decoded") > 0;
}

impl Target for Wire {
    fn counters(&self) -> &'static [&'static str] {
        WIRE_COUNTERS
    }

    fn generate(&mut self, rng: &mut SmallRng) -> Vec<u8> {
        let bytes = random_bytes(rng, 4096);
        generators::stream(&mut Gen::new(&bytes))
    }

    fn mutate(&mut self, rng: &mut SmallRng, input: &mut Vec<u8>, other: &[u8]) {
        if rng.random_ratio(1, 3) && mutate::frame_payload(rng, input, 0) {
            return;
        }
        mutate::bytes(rng, input, other);
    }

    fn execute(&mut self, input: &[u8], x: &mut Exec) {
        decode_stream(input, x);
    }
}

// ---------------------------------------------------------------------------
// recording

/// File bytes → `RecordingDecoder` in any chunking and in one piece (the
/// same messages either way); and the same bytes as a file → the host's
/// `recording_source` (decoder and whole-file assembler) → frames, checked.
#[derive(Debug)]
pub struct Recording {
    _dir: tempfile::TempDir,
    file: PathBuf,
}

impl Recording {
    pub fn new() -> Result<Self, FuzzError> {
        let dir = tempdir()?;
        let file = dir.path().join("fuzz.rhocap");
        Ok(Self { _dir: dir, file })
    }
}

const RECORDING_COUNTERS: &[&str] = &[
    "headers refused",
    "messages decoded",
    "messages undecodable",
    "sources read",
    "sources refused",
    "frames ok",
    "frames rejected",
    "frames ok with a non-finite pose",
    "warnings",
];

impl Target for Recording {
    fn counters(&self) -> &'static [&'static str] {
        RECORDING_COUNTERS
    }

    fn generate(&mut self, rng: &mut SmallRng) -> Vec<u8> {
        let bytes = random_bytes(rng, 4096);
        let mut g = Gen::new(&bytes);
        let mut out = recording_header().to_vec();
        if !g.ratio(15, 16) {
            match g.int(0u8..=4) {
                0 => out[g.int(0..=7)] ^= 0x20,
                1 => out[8..10].copy_from_slice(&0u16.to_le_bytes()),
                2 => out[8..10].copy_from_slice(&2u16.to_le_bytes()),
                3 => out[8..12].copy_from_slice(&[0xff; 4]),
                _ => out.truncate(g.int(0..=RECORDING_HEADER_LEN)),
            }
        }
        out.extend(generators::stream(&mut g));
        out
    }

    fn mutate(&mut self, rng: &mut SmallRng, input: &mut Vec<u8>, other: &[u8]) {
        if rng.random_ratio(1, 3) && mutate::frame_payload(rng, input, RECORDING_HEADER_LEN) {
            return;
        }
        mutate::bytes(rng, input, other);
    }

    fn execute(&mut self, input: &[u8], x: &mut Exec) {
        // The shared decoder, in chunks the input picks, and in one piece:
        // what it delivers must not depend on the chunking.
        let k = knob(input);
        let limit = [MAX_FRAME_BYTES, 64, 4096][(k >> 8) as usize % 3];
        let mut chunked = RecordingDecoder::new(limit);
        let mut refused = None;
        let mut delivered = Vec::new();
        for chunk in chunks(input, k) {
            let pushed = chunked.push(chunk, |m| {
                match &m {
                    Ok(env) => {
                        x.add("messages decoded", 1);
                        x.feature("message", variant(&env.message));
                    }
                    Err(e) => {
                        x.add("messages undecodable", 1);
                        x.feature("undecodable", &e.to_string());
                    }
                }
                delivered.push(m.map(|env| env.seq).map_err(|e| e.to_string()));
            });
            if let Err(e) = pushed {
                refused = Some(e);
                break;
            }
        }
        let chunked = chunked.finish();
        let mut whole = RecordingDecoder::new(limit);
        let mut whole_delivered = Vec::new();
        let whole_push = whole.push(input, |m| {
            whole_delivered.push(m.map(|env| env.seq).map_err(|e| e.to_string()));
        });
        let whole = whole.finish();
        match (&chunked, &whole) {
            (Ok(a), Ok(b)) => assert_eq!(a, b, "recording summary depends on chunking"),
            (Err(a), Err(b)) => assert_eq!(a, b, "recording error depends on chunking"),
            _ => panic!(
                "recording decoder: chunked {chunked:?} (push {refused:?}) but whole {whole:?} (push {whole_push:?})"
            ),
        }
        assert!(
            delivered == whole_delivered,
            "recording decoder: the messages delivered depend on chunking"
        );
        match &chunked {
            Ok(summary) => x.feature_count("truncated", summary.truncated_bytes as u64),
            Err(e) => {
                x.add("headers refused", 1);
                x.feature("header", &format!("{e:?}"));
            }
        }
        // The host's reader, from a file: decoder, whole-file assembler.
        if std::fs::write(&self.file, input).is_ok() {
            let file = self.file.to_string_lossy().into_owned();
            match recording_source(&self.file, None) {
                Ok(source) => {
                    x.add("sources read", 1);
                    x.add("warnings", source.warnings.len() as u64);
                    for w in &source.warnings {
                        x.feature("warning", &w.replace(&file, ""));
                    }
                    let camera = source.camera;
                    let mut n = 0;
                    for (_, f) in source.frames {
                        n += 1;
                        match f {
                            Ok(f) => {
                                check_frame(&f, Some(&camera), "recording_source");
                                x.add("frames ok", 1);
                                if !f.world_from_camera.is_finite() {
                                    x.add("frames ok with a non-finite pose", 1);
                                }
                                x.feature("frame", "ok");
                            }
                            Err(reason) => {
                                x.add("frames rejected", 1);
                                x.feature("frame", &reason.to_string().replace(&file, ""));
                            }
                        }
                    }
                    x.feature_count("frames", n);
                }
                Err(e) => {
                    x.add("sources refused", 1);
                    x.feature("source", &e.to_string().replace(&file, ""));
                }
            }
        }
        x.accepted = x.get("messages decoded") > 0;
    }
}

/// A scratch folder, in memory where Linux offers one (/dev/shm): the
/// recording and capture targets write a file every iteration.
fn tempdir() -> Result<tempfile::TempDir, FuzzError> {
    let shm = Path::new("/dev/shm");
    let parent = if shm.is_dir() {
        shm.to_owned()
    } else {
        std::env::temp_dir()
    };
    tempfile::Builder::new()
        .prefix("rhocap-fuzz-")
        .tempdir_in(&parent)
        .or_else(|_| tempfile::Builder::new().prefix("rhocap-fuzz-").tempdir())
        .map_err(|e| FuzzError::Io {
            path: parent,
            source: e,
        })
}

// ---------------------------------------------------------------------------
// capture

/// capture.json text (generated structure-aware, mutated as text) in a
/// fixture folder of tiny EXR and OBJ files → `read_capture`, every frame's
/// `load_frame`, the mesh and the ground truth.
#[derive(Debug)]
pub struct Capture {
    dir: tempfile::TempDir,
    files: CaptureFiles,
}

const CAPTURE_COUNTERS: &[&str] = &[
    "captures refused",
    "captures loaded",
    "frame entries",
    "frame entries rejected",
    "frames loaded",
    "frames refused",
    "meshes loaded",
    "meshes refused",
    "truths read",
    "truths refused",
];

const GOOD_OBJ: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n\
f 1/1 3/3 2/2\nf 1/1 2/2 4/4\nf 1/1 4/4 3/3\nf 2/2 3/3 4/4\n";

impl Capture {
    pub fn new() -> Result<Self, FuzzError> {
        let dir = tempdir()?;
        let root = dir.path();
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| FuzzError::Io { path, source }
        };
        for sub in ["obs", "env", "bad", "mesh"] {
            std::fs::create_dir_all(root.join(sub)).map_err(io(&root.join(sub)))?;
        }
        let exr = |rel: &str, img: &RgbImage| -> Result<String, FuzzError> {
            img.write_exr(&root.join(rel))
                .map_err(|e| FuzzError::Fixture(e.to_string()))?;
            Ok(rel.to_owned())
        };
        let gradient =
            |w: u32, h: u32| RgbImage::from_fn(w, h, |c, r| [c as f32 * 0.1, r as f32 * 0.1, 0.5]);
        let mut observations = Vec::new();
        for (w, h) in CAMERA_SIZES {
            observations.push(exr(&format!("obs/{w}x{h}.exr"), &gradient(w, h))?);
        }
        let mut environments = Vec::new();
        for (w, h) in [(8, 4), (2, 1), (16, 8)] {
            environments.push(exr(&format!("env/{w}x{h}.exr"), &gradient(w, h))?);
        }
        let mut bad_images = Vec::new();
        let mut nan = gradient(8, 4);
        nan.pixels[5][1] = f32::NAN;
        bad_images.push(exr("bad/nan.exr", &nan)?);
        let mut negative = gradient(4, 3);
        negative.pixels[0][0] = -1.0;
        bad_images.push(exr("bad/negative.exr", &negative)?);
        let mut inf = gradient(8, 4);
        inf.pixels[31][2] = f32::INFINITY;
        bad_images.push(exr("bad/inf.exr", &inf)?);
        bad_images.push(exr("bad/square.exr", &gradient(4, 4))?);
        // Cut and damaged files: the EXR header itself is left intact (a
        // lying data window is the image reader's own hardening).
        let whole = std::fs::read(root.join("env/8x4.exr")).map_err(io(root))?;
        for (name, bytes) in [
            ("bad/cut.exr", whole[..whole.len() / 2].to_vec()),
            ("bad/empty.exr", Vec::new()),
            ("bad/text.exr", b"not an exr".to_vec()),
            ("bad/tail.exr", {
                let mut b = whole.clone();
                let n = b.len();
                b[n - 16..].fill(0xff);
                b
            }),
        ] {
            std::fs::write(root.join(name), bytes).map_err(io(&root.join(name)))?;
            bad_images.push(name.to_owned());
        }
        let mut meshes = Vec::new();
        for (name, text) in [
            ("mesh/good.obj", GOOD_OBJ.to_owned()),
            (
                "mesh/nouv.obj",
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_owned(),
            ),
            (
                "mesh/index.obj",
                "v 0 0 0\nvt 0 0\nf 1/1 2/1 9/1\n".to_owned(),
            ),
            ("mesh/empty.obj", String::new()),
            (
                "mesh/garbage.obj",
                "v nan inf -inf\nvt 1e999 0\nf 1/1 1/1 1/1\n".to_owned(),
            ),
            (
                "mesh/degenerate.obj",
                "v 0 0 0\nv 0 0 0\nv 0 0 0\nvt 0 0\nvt 0 0\nvt 0 0\nf 1/1 2/2 3/3\n".to_owned(),
            ),
        ] {
            std::fs::write(root.join(name), text).map_err(io(&root.join(name)))?;
            meshes.push(name.to_owned());
        }
        Ok(Self {
            dir,
            files: CaptureFiles {
                observations,
                environments,
                bad_images,
                meshes,
            },
        })
    }
}

impl Target for Capture {
    fn counters(&self) -> &'static [&'static str] {
        CAPTURE_COUNTERS
    }

    fn generate(&mut self, rng: &mut SmallRng) -> Vec<u8> {
        let bytes = random_bytes(rng, 1024);
        let doc = generators::capture_json(&mut Gen::new(&bytes), &self.files);
        let text = if rng.random_ratio(1, 2) {
            serde_json::to_vec(&doc)
        } else {
            serde_json::to_vec_pretty(&doc)
        };
        text.expect("a JSON value serialises")
    }

    fn mutate(&mut self, rng: &mut SmallRng, input: &mut Vec<u8>, other: &[u8]) {
        mutate::json_text(rng, input, other);
    }

    fn execute(&mut self, input: &[u8], x: &mut Exec) {
        let dir = self.dir.path();
        if std::fs::write(dir.join("capture.json"), input).is_err() {
            return;
        }
        let capture = match read_capture(dir) {
            Ok(c) => c,
            Err(e) => {
                x.add("captures refused", 1);
                x.feature(
                    "refused",
                    &e.to_string().replace(&*dir.to_string_lossy(), ""),
                );
                return;
            }
        };
        x.accepted = true;
        x.add("captures loaded", 1);
        x.add("frame entries", capture.frames.len() as u64);
        x.add("frame entries rejected", capture.rejected.len() as u64);
        for r in &capture.rejected {
            x.feature("entry", &r.reason);
        }
        let camera = capture.observation_camera;
        assert!(
            camera.validate().is_ok(),
            "read_capture returned an invalid camera"
        );
        let mut cache = EnvCache::default();
        for entry in capture.frames.iter().take(6) {
            match capture.load_frame(entry, &mut cache) {
                Ok(f) => {
                    check_frame(&f, Some(&camera), "load_frame");
                    x.add("frames loaded", 1);
                    x.feature("frame", "ok");
                }
                Err(e) => {
                    x.add("frames refused", 1);
                    x.feature("frame", &e.reason);
                }
            }
        }
        match Mesh::load_obj(&capture.mesh_path) {
            Ok(_) => x.add("meshes loaded", 1),
            Err(e) => {
                x.add("meshes refused", 1);
                x.feature("mesh", &e.to_string().replace(&*dir.to_string_lossy(), ""));
            }
        }
        if capture.ground_truth_albedo.is_some() {
            match read_truth(&capture) {
                Ok(_) => x.add("truths read", 1),
                Err(_) => x.add("truths refused", 1),
            }
        }
    }
}

// ---------------------------------------------------------------------------
// calibration

/// A calibration from bytes (every model, extreme values) → `validate`;
/// when valid, `project`/`unproject` round trips and, on a share of them,
/// one frame through the CPU reconstruction (16² atlas, 8-segment sphere).
#[derive(Debug)]
pub struct CalibrationTarget {
    mesh: Mesh,
    environment: Arc<RgbImage>,
    recon_every: u64,
    valid: u64,
    /// Replaying one input: reconstruct it whatever its place in the run.
    pub always_reconstruct: bool,
}

impl CalibrationTarget {
    pub fn new(recon_every: u64) -> Self {
        Self {
            mesh: rhocap_host::scene::shapes::uv_sphere(8),
            environment: Arc::new(RgbImage::from_fn(8, 4, |c, r| {
                [1.0 + c as f32 * 0.1, 0.5 + r as f32 * 0.2, 0.8]
            })),
            recon_every: recon_every.max(1),
            valid: 0,
            always_reconstruct: false,
        }
    }
}

const CALIBRATION_COUNTERS: &[&str] = &[
    "refused",
    "validated",
    "round trips",
    "round trips off",
    "not projected",
    "not unprojected",
    "reconstructions",
    "reconstructions refused",
    "frames refused by the pipeline",
    "texels observed",
    "texels fused",
];

/// Largest observation side the reconstruction is given.
const RECON_MAX_SIDE: u32 = 48;

/// The calibration an input's bytes describe, with the camera pose and
/// pixel value the reconstruction is given.
pub fn calibration_input(input: &[u8]) -> (Calibration, glam::DMat4, f32) {
    let mut g = Gen::new(input);
    let (w, h) = if g.sane() {
        (g.int(16u32..=RECON_MAX_SIDE), g.int(12u32..=RECON_MAX_SIDE))
    } else {
        (
            g.pick(&[1, 2, 640, 4000, 1 << 20]),
            g.pick(&[1, 3, 480, 3000, 1 << 20]),
        )
    };
    let cal = generators::calibration(&mut g, w, h);
    let pose = generators::pose(&mut g);
    let value = g.radiance();
    (cal, pose, value)
}

impl Target for CalibrationTarget {
    fn counters(&self) -> &'static [&'static str] {
        CALIBRATION_COUNTERS
    }

    fn generate(&mut self, rng: &mut SmallRng) -> Vec<u8> {
        random_bytes(rng, 96)
    }

    fn mutate(&mut self, rng: &mut SmallRng, input: &mut Vec<u8>, other: &[u8]) {
        mutate::bytes(rng, input, other);
        input.truncate(256);
    }

    fn describe(&self, input: &[u8]) -> String {
        let (cal, pose, value) = calibration_input(input);
        format!("{cal:?}, world_from_camera {pose:?}, pixel value {value}")
    }

    fn note(&self) -> String {
        format!(
            "the CPU reconstruction runs on every {}th calibration that validates",
            self.recon_every
        )
    }

    fn execute(&mut self, input: &[u8], x: &mut Exec) {
        let (cal, pose, value) = calibration_input(input);
        if let Err(e) = cal.validate() {
            x.add("refused", 1);
            x.feature("refused", &format!("{e:?}"));
            return;
        }
        x.accepted = true;
        x.add("validated", 1);
        x.feature(
            "model",
            match cal.model {
                CameraModel::Pinhole => "pinhole",
                CameraModel::OpenCv { .. } => "opencv",
                CameraModel::OpenCvFisheye { .. } => "fisheye",
            },
        );
        round_trips(&cal, x);
        self.valid += 1;
        if self.always_reconstruct || self.valid.is_multiple_of(self.recon_every) {
            self.reconstruct(&cal, pose, value, x);
        }
    }
}

/// Round trips at a few angles inside the model's field of view and at a
/// few pixels: no answer and a loose answer are counted, not failures
/// (extreme calibrations lose precision legitimately).
fn round_trips(cal: &Calibration, x: &mut Exec) {
    let max = cal.max_view_angle_radians();
    assert!(!max.is_nan(), "max_view_angle_radians is NaN");
    for (k, frac) in [0.0, 0.3, 0.7, 0.95].into_iter().enumerate() {
        let theta = max.min(std::f64::consts::PI) * frac;
        let phi = k as f64 * 1.9;
        let dir = DVec3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            -theta.cos(),
        );
        for depth in [1.0, 1e-3, 1e3] {
            let Some(px) = cal.project(dir * depth) else {
                x.add("not projected", 1);
                continue;
            };
            match cal.unproject(px) {
                Some(back) => {
                    let err = back.normalize_or_zero().angle_between(dir);
                    if err.is_finite() && err < 1e-6 {
                        x.add("round trips", 1);
                    } else {
                        x.add("round trips off", 1);
                    }
                }
                None => x.add("not unprojected", 1),
            }
        }
    }
    let (w, h) = (cal.width as f64, cal.height as f64);
    for px in [
        DVec2::new(cal.cx, cal.cy),
        DVec2::new(0.0, 0.0),
        DVec2::new(w, h),
        DVec2::new(w * 0.25, h * 0.75),
    ] {
        if let Some(d) = cal.unproject(px) {
            let _ = cal.project(d);
        }
    }
}

impl CalibrationTarget {
    fn reconstruct(&self, cal: &Calibration, pose: glam::DMat4, value: f32, x: &mut Exec) {
        let camera = Calibration {
            width: cal.width.min(RECON_MAX_SIDE),
            height: cal.height.min(RECON_MAX_SIDE),
            ..*cal
        };
        let value = if value.is_finite() && value >= 0.0 {
            value
        } else {
            0.5
        };
        let observation = RgbImage::from_fn(camera.width, camera.height, |c, r| {
            [
                value,
                value * (1.0 + (c % 3) as f32 * 0.1),
                value * (1.0 + (r % 2) as f32 * 0.2),
            ]
        });
        let frame = LoadedFrame {
            index: 0,
            time_secs: 0.0,
            observation,
            environment: self.environment.clone(),
            environment_masked_fraction: 0.0,
            environment_extrapolated_fraction: 0.0,
            world_from_camera: pose,
            observed_region: None,
        };
        let source = FrameSource {
            name: "fuzz".into(),
            camera,
            world_from_environment: DMat3::IDENTITY,
            frames: Box::new(std::iter::once((0, Ok(frame)))),
            expected: 1,
            rejected: Vec::new(),
            warnings: Vec::new(),
            truth: None,
            patches: None,
        };
        let options = RunOptions {
            backend: Some(Backend::Cpu),
            atlas_size: Some(16),
            settings: Settings {
                lights: 4,
                ..Settings::default()
            },
            max_frames: None,
            replica: false,
            setup: Default::default(),
        };
        match reconstruct(
            &self.mesh,
            source,
            &options,
            &mut Quiet,
            &AtomicBool::new(false),
        ) {
            Ok(outcome) => {
                x.add("reconstructions", 1);
                let r = &outcome.report;
                x.add(
                    "frames refused by the pipeline",
                    r.frames_rejected.len() as u64,
                );
                x.add("texels observed", r.texel_totals.observed as u64);
                x.add("texels fused", r.texel_totals.fused as u64);
                x.feature_count("observed", r.texel_totals.observed as u64);
                x.feature_count("fused", r.texel_totals.fused as u64);
                let albedo = &outcome.atlases.albedo;
                assert!(
                    albedo
                        .pixels
                        .iter()
                        .all(|p| p.iter().all(|v| v.is_finite() && *v >= 0.0)),
                    "the reconstructed albedo has a value that is not finite and non-negative"
                );
            }
            Err(e) => {
                x.add("reconstructions refused", 1);
                x.feature("reconstruction", &e.to_string());
            }
        }
    }
}
