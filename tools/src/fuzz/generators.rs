//! Structure-aware generators: bytes (from the seeded PRNG, or a mutated
//! corpus entry) read through [`arbitrary::Unstructured`] into wire
//! messages, calibrations, poses and capture.json documents. Mostly
//! well-formed, with hostile values (zero, subnormal, negative, NaN, ∞,
//! huge, wrong sizes, lying lengths) mixed in field by field.
//!
//! Every draw is infallible: an exhausted `Unstructured` yields the
//! benign choice (`ratio` answers true, ranges their start), so generation
//! always ends and short inputs give plain, valid structures.

use arbitrary::Unstructured;
use arbitrary::unstructured::Int;
use glam::{DMat4, DQuat, DVec3};
use half::f16;
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::framing::encode_frame;
use rhocap_shared::pose::{rows_from_mat4, world_from_camera_looking_at};
use rhocap_shared::wire::{
    CalibrationV1, CameraRole, Capabilities, Envelope, EnvironmentFrameV1, ErrorCode, HelloV1,
    HelloV2, LinkStatsV1, Message, ObservationFrameV1, PROTOCOL_VERSION, PixelsV1, PoseV1,
    WireError,
};
use serde_json::{Value, json};
use std::ops::RangeInclusive;

/// Infallible draws over an [`Unstructured`].
pub struct Gen<'a>(Unstructured<'a>);

impl<'a> Gen<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self(Unstructured::new(data))
    }

    pub fn int<T: Int>(&mut self, range: RangeInclusive<T>) -> T {
        let start = *range.start();
        self.0.int_in_range(range).unwrap_or(start)
    }

    /// True with probability `n / d` (and always once the data ran out).
    pub fn ratio(&mut self, n: u32, d: u32) -> bool {
        self.0.ratio(n, d).unwrap_or(true)
    }

    /// Usually true: "keep this field well-formed".
    pub fn sane(&mut self) -> bool {
        self.ratio(7, 8)
    }

    pub fn pick<T: Clone>(&mut self, choices: &[T]) -> T {
        choices[self.int(0..=choices.len() - 1)].clone()
    }

    pub fn u64(&mut self) -> u64 {
        self.0.arbitrary().unwrap_or(0)
    }

    pub fn u32(&mut self) -> u32 {
        self.0.arbitrary().unwrap_or(0)
    }

    pub fn bytes(&mut self, max: usize) -> Vec<u8> {
        let n = self.int(0..=max).min(self.0.len());
        self.0.bytes(n).map(<[u8]>::to_vec).unwrap_or_default()
    }

    /// A hostile f64: the edges of the type, or any bit pattern.
    pub fn extreme_f64(&mut self) -> f64 {
        match self.int(0u8..=17) {
            0 => 0.0,
            1 => -0.0,
            2 => 1e-320,
            3 => f64::MIN_POSITIVE,
            4 => f64::EPSILON,
            5 => -1.0,
            6 => 1e300,
            7 => f64::MAX,
            8 => f64::INFINITY,
            9 => f64::NEG_INFINITY,
            10 => f64::NAN,
            11 => -1e300,
            12 => 1e-12,
            13 => 1e12,
            14 => u32::MAX as f64,
            15 => 0.5,
            16 => -f64::MIN_POSITIVE,
            _ => f64::from_bits(self.u64()),
        }
    }

    /// A plausible value near `typical` (×[1/4, 4]), or a hostile one.
    pub fn f64_near(&mut self, typical: f64) -> f64 {
        if self.sane() {
            typical * (0.25 + self.int(0u32..=1000) as f64 * (3.75 / 1000.0))
        } else {
            self.extreme_f64()
        }
    }

    /// A small coefficient (distortion, noise), or a hostile one.
    pub fn small_f64(&mut self) -> f64 {
        if self.sane() {
            (self.int(0u32..=2000) as f64 - 1000.0) * 1e-4
        } else {
            self.extreme_f64()
        }
    }

    /// A radiance-like f32: mostly in [0, 4], sometimes not a radiance.
    pub fn radiance(&mut self) -> f32 {
        if self.ratio(31, 32) {
            self.int(0u32..=4096) as f32 / 1024.0
        } else {
            let any = f32::from_bits(self.u32());
            self.pick(&[
                f32::NAN,
                f32::INFINITY,
                -1.0,
                -0.0,
                1e-40,
                65504.0,
                1e30,
                f32::MAX,
                any,
            ])
        }
    }

    pub fn exposure_scale(&mut self) -> f32 {
        if self.sane() {
            self.pick(&[1.0, 0.5, 2.0, 1.0 / 1024.0, 4096.0])
        } else {
            let any = f32::from_bits(self.u32());
            self.pick(&[
                0.0,
                -1.0,
                f32::NAN,
                f32::INFINITY,
                1e38,
                1e-45,
                f32::MAX,
                any,
            ])
        }
    }

    /// An image dimension: small, or an edge of u32.
    pub fn dimension(&mut self, typical: u32) -> u32 {
        if self.sane() {
            typical
        } else {
            let any = self.u32();
            self.pick(&[0, 1, 2, typical + 1, 1 << 16, u32::MAX, any])
        }
    }
}

/// The benign, small calibrations the wire and capture generators build
/// streams around (so that frames get assembled).
pub const CAMERA_SIZES: [(u32, u32); 4] = [(4, 3), (8, 6), (1, 1), (16, 12)];

/// A calibration of any model, each field plausible for `w`×`h` or hostile.
pub fn calibration(g: &mut Gen, w: u32, h: u32) -> Calibration {
    let model = match g.int(0u8..=2) {
        0 => CameraModel::Pinhole,
        1 => CameraModel::OpenCv {
            k1: g.small_f64(),
            k2: g.small_f64(),
            p1: g.small_f64(),
            p2: g.small_f64(),
        },
        _ => CameraModel::OpenCvFisheye {
            k1: g.small_f64(),
            k2: g.small_f64(),
            k3: g.small_f64(),
            k4: g.small_f64(),
        },
    };
    let width = g.dimension(w);
    let height = g.dimension(h);
    let f = f64::from(w.max(h));
    Calibration {
        model,
        width,
        height,
        fl_x: g.f64_near(f),
        fl_y: g.f64_near(f),
        cx: g.f64_near(f64::from(w) / 2.0),
        cy: g.f64_near(f64::from(h) / 2.0),
    }
}

/// Camera-to-world: a camera outside the unit sphere looking at it, or a
/// hostile matrix (degenerate, inside the object, not rigid, NaN).
pub fn pose(g: &mut Gen) -> DMat4 {
    let dir = DVec3::new(
        g.int(0u32..=200) as f64 - 100.0,
        g.int(0u32..=200) as f64 - 100.0,
        g.int(0u32..=200) as f64 - 100.0,
    )
    .try_normalize()
    .unwrap_or(DVec3::Z);
    if g.sane() {
        let distance = g.pick(&[3.0, 2.0, 5.0, 1.5, 10.0]);
        return world_from_camera_looking_at(dir * distance, DVec3::ZERO);
    }
    match g.int(0u8..=6) {
        0 => DMat4::ZERO,
        1 => world_from_camera_looking_at(dir * 0.5, DVec3::ZERO),
        2 => world_from_camera_looking_at(dir * 1.000001, DVec3::ZERO),
        3 => world_from_camera_looking_at(dir * 1e9, DVec3::ZERO),
        4 => DMat4::from_scale(DVec3::splat(g.extreme_f64())),
        5 => DMat4::from_rotation_translation(
            DQuat::from_xyzw(g.small_f64(), g.small_f64(), g.small_f64(), g.small_f64()),
            DVec3::splat(g.extreme_f64()),
        ),
        _ => {
            let mut rows = rows_from_mat4(&world_from_camera_looking_at(dir * 3.0, DVec3::ZERO));
            rows[g.int(0..=3)][g.int(0..=3)] = g.extreme_f64();
            rhocap_shared::pose::mat4_from_rows(rows)
        }
    }
}

fn pixels(g: &mut Gen, values: usize) -> PixelsV1 {
    // One value repeated, or each drawn: both cheap for the small frames here.
    let per_value = g.ratio(1, 2);
    let first = g.radiance();
    let draw = |g: &mut Gen| if per_value { g.radiance() } else { first };
    if g.ratio(1, 2) {
        PixelsV1::F16 {
            values: (0..values).map(|_| f16::from_f32(draw(g))).collect(),
        }
    } else {
        PixelsV1::F32 {
            values: (0..values).map(|_| draw(g)).collect(),
        }
    }
}

/// The pixel count a frame claims to carry: right, or off.
fn value_count(g: &mut Gen, width: u32, height: u32) -> usize {
    let right = (width as usize)
        .saturating_mul(height as usize)
        .saturating_mul(3);
    if right <= 4096 && g.sane() {
        right
    } else {
        g.pick(&[
            0,
            1,
            3,
            right.min(4096).saturating_sub(1),
            right.min(4096) + 3,
        ])
    }
}

/// State a stream generator keeps so that its messages fit together.
struct Session {
    width: u32,
    height: u32,
    env_height: u32,
    micros: u64,
    seq: u32,
    frame: u32,
}

/// A frame of sensor codes (protocol 4): a region that fits or not, 1 or 3
/// channels or another count, codes raw or row-delta compressed, or bytes
/// that lie (random, cut, a stream that would expand far beyond its
/// region), codes within the response's table or past it.
fn observation_codes(g: &mut Gen, s: &Session) -> Message {
    use rhocap_shared::codes::{PixelRegion, codes_to_le_bytes, planar_encode, row_delta_encode};
    let width = g.dimension(s.width);
    let height = g.dimension(s.height);
    let region = if g.sane() {
        let x = g.int(0..=width.saturating_sub(1).min(64));
        let y = g.int(0..=height.saturating_sub(1).min(64));
        PixelRegion {
            x,
            y,
            width: g.int(1..=width.saturating_sub(x).clamp(1, 64)),
            height: g.int(1..=height.saturating_sub(y).clamp(1, 64)),
        }
    } else {
        PixelRegion {
            x: g.u32(),
            y: g.pick(&[0, 1, u32::MAX]),
            width: g.pick(&[0, 1, width, u32::MAX]),
            height: g.int(0..=3),
        }
    };
    let channels = if g.sane() {
        g.pick(&[1u8, 3])
    } else {
        g.int(0u8..=255)
    };
    let n = region.pixels().min(4096) * channels as usize;
    let top = if g.sane() {
        4095
    } else {
        g.pick(&[255u16, u16::MAX])
    };
    let mut codes: Vec<u16> = (0..n).map(|_| g.int(0..=top)).collect();
    // Two thirds valid (as before the planar form), a third damaged.
    let codes = match g.int(0u8..=11) {
        0..=2 => rhocap_shared::wire::CodesV1::U16 {
            bytes: codes_to_le_bytes(&codes),
        },
        3..=5 => {
            row_delta_encode(
                &mut codes,
                region.width as usize * channels.max(1) as usize,
                channels as usize,
            );
            rhocap_shared::wire::CodesV1::RowDeltaZstd {
                bytes: zstd::bulk::compress(&codes_to_le_bytes(&codes), 1).unwrap_or_default(),
            }
        }
        8 => rhocap_shared::wire::CodesV1::RowDeltaZstd { bytes: g.bytes(64) },
        9 => rhocap_shared::wire::CodesV1::RowDeltaZstd {
            // Zeros far beyond any region: a few bytes that would expand.
            bytes: zstd::bulk::compress(&vec![0u8; 1 << 16], 3).unwrap_or_default(),
        },
        6 | 7 => {
            let planar = planar_encode(
                &mut codes,
                region.width as usize * channels.max(1) as usize,
                channels as usize,
            );
            rhocap_shared::wire::CodesV1::PlanarZstd {
                bytes: zstd::bulk::compress(&planar, 1).unwrap_or_default(),
            }
        }
        10 => rhocap_shared::wire::CodesV1::PlanarZstd { bytes: g.bytes(64) },
        _ => rhocap_shared::wire::CodesV1::PlanarZstd {
            // Zeros far beyond any region, as above.
            bytes: zstd::bulk::compress(&vec![0u8; 1 << 16], 3).unwrap_or_default(),
        },
    };
    Message::ObservationFrameV2(rhocap_shared::wire::ObservationFrameV2 {
        frame_index: s.frame,
        capture_time_micros: s.micros,
        width,
        height,
        region,
        channels,
        codes,
        radiance_scale: g.exposure_scale(),
    })
}

/// The observation sensor's response: a log table of 4096 entries, or a
/// hostile one (too short, NaN, negative, huge).
fn sensor_response(g: &mut Gen) -> Message {
    let entries = if g.sane() {
        4096
    } else {
        g.pick(&[0usize, 1, 2, 256, 70_000])
    };
    let hostile = !g.sane();
    let radiance_per_code = (0..entries)
        .map(|i| {
            if hostile && i % 97 == 1 {
                g.radiance()
            } else {
                1e-3 * (1e12f32).powf(i as f32 / 4095.0)
            }
        })
        .collect();
    Message::SensorResponseV1(rhocap_shared::wire::SensorResponseV1 {
        camera: if g.sane() {
            CameraRole::Observation
        } else {
            CameraRole::Light
        },
        radiance_per_code,
    })
}

fn observation(g: &mut Gen, s: &Session) -> Message {
    if g.ratio(1, 4) {
        return observation_codes(g, s);
    }
    let width = g.dimension(s.width);
    let height = g.dimension(s.height);
    let n = value_count(g, width, height);
    Message::ObservationFrameV1(ObservationFrameV1 {
        frame_index: s.frame,
        capture_time_micros: s.micros,
        width,
        height,
        pixels: pixels(g, n),
        exposure_scale: g.exposure_scale(),
    })
}

fn environment(g: &mut Gen, s: &Session) -> Message {
    let height = g.dimension(s.env_height);
    let width = if g.sane() {
        2 * height.min(1 << 20)
    } else {
        g.dimension(height)
    };
    let n = value_count(g, width, height);
    let texels = (width as usize).saturating_mul(height as usize);
    let valid_mask = match g.int(0u8..=5) {
        0..=2 => None,
        3 => Some(vec![0xff; texels.div_ceil(8).min(1024)]),
        4 => {
            // Some texels seen, some not (or none: a frame seen nowhere).
            let n = texels.div_ceil(8).min(1024);
            Some((0..n).map(|_| g.int(0u8..=255)).collect())
        }
        _ => Some(g.bytes(64)),
    };
    Message::EnvironmentFrameV1(EnvironmentFrameV1 {
        frame_index: s.frame,
        capture_time_micros: s.micros,
        width,
        height,
        pixels: pixels(g, n),
        exposure_scale: g.exposure_scale(),
        valid_mask,
    })
}

fn other_message(g: &mut Gen, s: &Session) -> Message {
    match g.int(0u8..=6) {
        0 => Message::ByeV1,
        1 => Message::ErrorV1(WireError {
            code: g.pick(&[
                ErrorCode::VersionMismatch,
                ErrorCode::FrameTooLarge,
                ErrorCode::Corrupt,
                ErrorCode::CameraLost,
                ErrorCode::Internal,
            ]),
            detail: String::from_utf8_lossy(&g.bytes(24)).into_owned(),
        }),
        2 => Message::LinkStatsV1(LinkStatsV1 {
            capture_time_micros: s.micros,
            observation_frames_captured: g.u64(),
            observation_frames_dropped: g.u64(),
            light_frames_captured: g.u64(),
            light_frames_superseded: g.u64(),
            other_messages_dropped: g.u64(),
            messages_sent: g.u64(),
            reconnects: g.u32(),
        }),
        3 => Message::CalibrationV1(CalibrationV1 {
            camera: CameraRole::Light,
            calibration: calibration(g, 8, 8),
            world_from_camera_rows: Some(rows_from_mat4(&pose(g))),
        }),
        4 => hello(g),
        5 => Message::CalibrationV1(CalibrationV1 {
            // A second observation calibration: the assembler keeps the first.
            camera: CameraRole::Observation,
            calibration: calibration(g, s.width, s.height),
            world_from_camera_rows: None,
        }),
        _ => Message::PoseV1(PoseV1 {
            capture_time_micros: g.u64(),
            world_from_camera_rows: rows_from_mat4(&pose(g)),
            reprojection_error_px: g.radiance(),
            markers_used: g.int(0u8..=255),
        }),
    }
}

fn hello(g: &mut Gen) -> Message {
    let protocol_version = if g.sane() {
        PROTOCOL_VERSION
    } else {
        g.int(0u16..=u16::MAX)
    };
    let agent_name = String::from_utf8_lossy(&g.bytes(16)).into_owned();
    let capabilities = Capabilities {
        light_camera: g.ratio(1, 2),
        observation_camera: g.ratio(1, 2),
        pose: g.ratio(1, 2),
        f16_frames: g.ratio(1, 2),
        recording: g.ratio(1, 2),
    };
    let max_frame_bytes = g.u32();
    if g.ratio(1, 2) {
        Message::HelloV1(HelloV1 {
            protocol_version,
            agent_name,
            capabilities,
            max_frame_bytes,
        })
    } else {
        Message::HelloV2(HelloV2 {
            protocol_version,
            agent_name,
            capabilities,
            max_frame_bytes,
            session_id: g.ratio(3, 4).then(|| g.u64()),
        })
    }
}

/// The envelope's postcard bytes, sometimes damaged before framing so the
/// damage passes the CRC and reaches the message decoder: a flipped,
/// inserted or removed byte, a lying varint (a length or count near
/// u32::MAX), trailing bytes, a cut.
fn payload(g: &mut Gen, env: &Envelope) -> Vec<u8> {
    let mut p = postcard::to_allocvec(env).expect("wire types always serialise");
    if g.ratio(3, 4) || p.is_empty() {
        return p;
    }
    let at = g.int(0..=p.len() - 1);
    match g.int(0u8..=6) {
        0 => p[at] ^= 1u8 << g.int(0u32..=7),
        1 => p[at] = g.pick(&[0x00, 0x01, 0x7f, 0x80, 0xff]),
        2 => {
            let lie: &[u8] = g.pick(&[
                &[0xff, 0xff, 0xff, 0xff, 0x0f][..],
                &[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01][..],
                &[0x80, 0x80, 0x80, 0x80, 0x80, 0x80][..],
                &[0xff, 0xff, 0x03][..],
            ]);
            p.splice(at..(at + 1).min(p.len()), lie.iter().copied());
        }
        3 => p.extend(g.bytes(8).into_iter().chain([0])),
        4 => p.truncate(at),
        5 => {
            p.remove(at);
        }
        _ => p.insert(at, g.int(0u8..=255)),
    }
    p
}

fn push(g: &mut Gen, out: &mut Vec<u8>, s: &mut Session, message: Message) {
    let version = if g.ratio(15, 16) {
        PROTOCOL_VERSION
    } else {
        g.pick(&[0, 1, PROTOCOL_VERSION + 1, u16::MAX])
    };
    let env = Envelope {
        protocol_version: version,
        seq: s.seq,
        message,
    };
    s.seq = if g.sane() {
        s.seq.wrapping_add(1)
    } else {
        g.u32()
    };
    out.extend(encode_frame(&payload(g, &env)));
}

/// A framed message stream as the agent sends it: hello, the observation
/// camera's calibration, then per frame a pose, an environment frame and an
/// observation in varying order and timing, with other messages between.
pub fn stream(g: &mut Gen) -> Vec<u8> {
    let (width, height) = g.pick(&CAMERA_SIZES);
    let mut s = Session {
        width,
        height,
        env_height: g.pick(&[4, 2, 1, 8]),
        micros: g.int(0u64..=1_000_000),
        seq: g.u32(),
        frame: 0,
    };
    let mut out = Vec::new();
    if g.sane() {
        let m = hello(g);
        push(g, &mut out, &mut s, m);
    }
    if g.sane() {
        let m = Message::CalibrationV1(CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: if g.sane() {
                Calibration::pinhole(
                    width,
                    height,
                    8.0,
                    8.0,
                    width as f64 / 2.0,
                    height as f64 / 2.0,
                )
            } else {
                calibration(g, width, height)
            },
            world_from_camera_rows: None,
        });
        push(g, &mut out, &mut s, m);
    }
    if g.sane() {
        let m = sensor_response(g);
        push(g, &mut out, &mut s, m);
    }
    let frames = g.int(0u32..=6);
    for _ in 0..frames {
        let mut messages = Vec::with_capacity(4);
        if g.sane() {
            messages.push(Message::PoseV1(PoseV1 {
                capture_time_micros: s.micros,
                world_from_camera_rows: rows_from_mat4(&pose(g)),
                reprojection_error_px: 0.0,
                markers_used: 4,
            }));
        }
        if g.sane() {
            messages.push(environment(g, &s));
        }
        if g.sane() {
            messages.push(observation(g, &s));
        }
        if g.ratio(1, 4) {
            messages.push(other_message(g, &s));
        }
        // Tracking and frames do not come in lockstep: sometimes the pose
        // comes last, or the environment after the observation.
        if messages.len() > 1 && g.ratio(1, 4) {
            let i = g.int(0..=messages.len() - 1);
            let m = messages.remove(i);
            messages.push(m);
        }
        for m in messages {
            push(g, &mut out, &mut s, m);
        }
        s.frame = if g.sane() { s.frame + 1 } else { g.u32() };
        s.micros = if g.sane() {
            s.micros.saturating_add(g.int(1u64..=100_000))
        } else {
            let any = g.u64();
            g.pick(&[0, s.micros, s.micros.saturating_sub(1), u64::MAX, any])
        };
    }
    if g.sane() {
        push(g, &mut out, &mut s, Message::ByeV1);
    }
    out
}

// ---------------------------------------------------------------------------
// capture.json

/// Files the capture target's fixture folder holds, by role, paths
/// relative to the folder.
#[derive(Debug)]
pub struct CaptureFiles {
    /// Observation EXRs, one per [`CAMERA_SIZES`] entry.
    pub observations: Vec<String>,
    /// Equirectangular environment EXRs.
    pub environments: Vec<String>,
    /// Damaged or unsuitable images (NaN, negative, cut, not an EXR, wrong shape).
    pub bad_images: Vec<String>,
    /// OBJ files, good and bad.
    pub meshes: Vec<String>,
}

fn number(g: &mut Gen, typical: f64) -> Value {
    if g.sane() {
        json!(typical)
    } else {
        hostile_json(g, typical)
    }
}

/// A value of the wrong type or an out-of-range number.
fn hostile_json(g: &mut Gen, typical: f64) -> Value {
    match g.int(0u8..=11) {
        0 => Value::Null,
        1 => json!(typical.to_string()),
        2 => json!([typical]),
        3 => json!({ "value": typical }),
        4 => json!(true),
        5 => json!(0),
        6 => json!(-1),
        7 => json!(u64::MAX),
        8 => json!(i64::MIN),
        9 => json!(1e308),
        10 => json!(5e-324),
        // NaN and ∞ serialise as null; the text mutator writes them as tokens.
        _ => serde_json::Number::from_f64(g.extreme_f64()).map_or(Value::Null, Value::Number),
    }
}

fn path(g: &mut Gen, good: &[String], files: &CaptureFiles) -> Value {
    if g.sane() && !good.is_empty() {
        return json!(g.pick(good));
    }
    match g.int(0u8..=9) {
        0 => json!(""),
        1 => json!("missing.exr"),
        2 => json!("/nonexistent/x.exr"),
        3 => json!("../outside.exr"),
        4 => json!("obs"),
        5 => json!("capture.json"),
        6 => json!("a\u{0}b.exr"),
        7 => json!("x".repeat(300)),
        8 if !files.bad_images.is_empty() => json!(g.pick(&files.bad_images)),
        _ => hostile_json(g, 1.0),
    }
}

fn matrix(g: &mut Gen, m: DMat4) -> Value {
    let mut rows = rows_from_mat4(&m);
    if !g.sane() {
        match g.int(0u8..=3) {
            0 => return json!(&rows[..3]),
            1 => return json!([[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
            2 => rows[g.int(0..=3)][g.int(0..=3)] += g.small_f64(),
            _ => {
                let mut v = json!(rows);
                v[g.int(0..=3)][g.int(0..=3)] = hostile_json(g, 1.0);
                return v;
            }
        }
    }
    json!(rows)
}

/// A capture.json document: the format's skeleton, each field plausible
/// for the fixture's files or hostile (missing, wrong type, extreme).
pub fn capture_json(g: &mut Gen, files: &CaptureFiles) -> Value {
    let size = g.int(0..=CAMERA_SIZES.len() - 1);
    let (w, h) = CAMERA_SIZES[size];
    let cal = if g.ratio(3, 4) {
        let f = f64::from(w.max(h));
        Calibration::pinhole(w, h, f, f, f64::from(w) / 2.0, f64::from(h) / 2.0)
    } else {
        calibration(g, w, h)
    };
    let model = match cal.model {
        CameraModel::Pinhole => "PINHOLE",
        CameraModel::OpenCv { .. } => "OPENCV",
        CameraModel::OpenCvFisheye { .. } => "OPENCV_FISHEYE",
    };
    let mut camera = json!({
        "camera_model": if g.sane() { json!(model) } else {
            json!(g.pick(&["pinhole", "SIMPLE_RADIAL", "", "OPENCV", "OPENCV_FISHEYE"]))
        },
        "w": if g.sane() { json!(w) } else { number(g, cal.width as f64) },
        "h": if g.sane() { json!(h) } else { number(g, cal.height as f64) },
        "fl_x": number(g, cal.fl_x),
        "fl_y": number(g, cal.fl_y),
        "cx": number(g, cal.cx),
        "cy": number(g, cal.cy),
    });
    let coefficients = match cal.model {
        CameraModel::Pinhole => vec![],
        CameraModel::OpenCv { k1, k2, p1, p2 } => {
            vec![("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2)]
        }
        CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
            vec![("k1", k1), ("k2", k2), ("k3", k3), ("k4", k4)]
        }
    };
    for (key, v) in coefficients {
        if g.sane() {
            camera[key] = number(g, v);
        }
    }
    if !g.sane() {
        camera["k3"] = number(g, 0.01);
    }
    let observation_of_size = vec![files.observations[size].clone()];
    let frames_n = g.int(0u32..=5);
    let mut time = 0.0;
    let frames: Vec<Value> = (0..frames_n)
        .map(|_| {
            time += if g.sane() { 0.04 } else { -0.04 };
            let time_secs = number(g, time);
            let observation = path(g, &observation_of_size, files);
            let m = pose(g);
            let transform_matrix = matrix(g, m);
            let mut f = json!({
                "time_secs": time_secs,
                "observation": observation,
                "transform_matrix": transform_matrix,
            });
            if g.ratio(1, 2) {
                f["environment"] = path(g, &files.environments, files);
            }
            if !g.sane() {
                f.as_object_mut().expect("an object").remove(g.pick(&[
                    "time_secs",
                    "observation",
                    "transform_matrix",
                ]));
            }
            if !g.sane() {
                f["file_path"] = json!("images/0.png");
            }
            f
        })
        .collect();
    let mut root = json!({
        "format": if g.sane() { json!("rhocap-capture") } else { hostile_json(g, 0.0) },
        "version": if g.sane() { json!(1) } else { number(g, 2.0) },
        "mesh": path(g, &files.meshes, files),
        "observation_camera": camera,
        "frames": if g.sane() { json!(frames) } else { hostile_json(g, 0.0) },
    });
    if g.sane() {
        let mut env = json!({ "image": path(g, &files.environments, files) });
        if g.ratio(1, 4) {
            env["world_from_environment"] =
                matrix(g, DMat4::from_quat(DQuat::from_rotation_y(1.0)));
        }
        root["environment"] = env;
    }
    if g.ratio(1, 4) {
        root["ground_truth"] = json!({ "albedo": path(g, &files.environments, files) });
    }
    if !g.sane() {
        let key = g.pick(&[
            "format",
            "version",
            "mesh",
            "observation_camera",
            "environment",
        ]);
        root.as_object_mut().expect("an object").remove(key);
    }
    if !g.sane() {
        root["rhocap_synth"] = hostile_json(g, 0.0);
    }
    root
}
