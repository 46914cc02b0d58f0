//! `rhocap-agent bench`: what a frame costs on the board, and what the link
//! carries. A measurement to print, never a timed test.

use crate::linearise::{Lineariser, Response, encode_f16_scaled_fast};
use crate::link::transport::{SerialTransport, TcpTransport, Transport};
use crate::process::{FrameProcessor, LightMapOptions, ProcessOptions, RegionOptions, WireFormat};
use crate::reparam::LatLongTable;
use crate::source::pixel::PixelFormat;
use crate::source::{CameraInfo, RawFrame};
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::framing::{FrameDecoder, encode_envelope};
use rhocap_shared::radiance::LogResponse;
use rhocap_shared::wire::{CalibrationV1, CameraRole, Envelope, Message, pack_mask};
use std::fmt::Write as _;
use std::io::Read;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    pub lat_long_width: u32,
    /// How long each link is driven.
    pub link_secs: f64,
    pub tcp: bool,
    pub pty: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            width: 1280,
            height: 1024,
            frames: 20,
            lat_long_width: crate::reparam::DEFAULT_WIDTH,
            link_secs: 2.0,
            tcp: true,
            pty: true,
        }
    }
}

fn ms(d: Duration, n: usize) -> f64 {
    d.as_secs_f64() * 1e3 / n.max(1) as f64
}

/// A 12-bit frame with every code in use (a ramp with some texture).
fn y12_frame(w: u32, h: u32) -> Vec<u8> {
    (0..w * h)
        .flat_map(|i| (((i * 2654435761u32) >> 7) as u16 & 0x0fff).to_le_bytes())
        .collect()
}

/// The response of the bench's frames: 12-bit log, 10⁻³ to 10⁹.
fn log12() -> Response {
    Response::Log(LogResponse {
        min_radiance: 1e-3,
        max_radiance: 1e9,
        bits: 12,
    })
}

/// A Y12 frame of what the log sensor reads for each luminance value.
fn y12_of_luminance(luminance: &[f32]) -> Vec<u8> {
    let Response::Log(r) = log12() else {
        unreachable!("log12 is logarithmic")
    };
    luminance
        .iter()
        .flat_map(|&v| r.code_from_radiance(v).to_le_bytes())
        .collect()
}

fn raw_frame(role: CameraRole, w: u32, h: u32, bytes: Vec<u8>) -> RawFrame {
    RawFrame::packed(role, PixelFormat::Y12, w, h, bytes)
}

struct MarkerRows {
    rows: Vec<(String, f64)>,
    /// Map + detection at the default decimation + PnP.
    default_ms: f64,
    note: String,
}

/// Marker tracking on a rendered frame: eight tags of 12 cm in a ring on a
/// table, seen from 1.8 m, read by the log sensor, at both decimations. The
/// map is made as the agent makes it, from the frame's codes.
fn marker_rows(w: u32, h: u32, n: usize) -> MarkerRows {
    use crate::pose::detect::{DetectorOptions, Gray8, MarkerDetector};
    use crate::pose::layout::{MarkerLayout, MarkerPlacement, PrintedMarkers};
    use crate::pose::pnp::{correspondences, solve};
    use glam::{DMat4, DVec3};
    let markers = (0..8)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / 8.0;
            let m = DMat4::from_translation(DVec3::new(0.6 * a.cos(), 0.0, 0.6 * a.sin()))
                * DMat4::from_rotation_y(-a)
                * DMat4::from_rotation_x(-std::f64::consts::FRAC_PI_2);
            MarkerPlacement {
                id: i,
                size_m: 0.12,
                world_from_marker_rows: rhocap_shared::pose::rows_from_mat4(&m),
            }
        })
        .collect();
    let layout = MarkerLayout {
        family: "tag36h11".into(),
        markers,
    };
    let f = w as f64 * 0.8;
    let camera = Calibration::pinhole(w, h, f, f, w as f64 / 2.0, h as f64 / 2.0);
    let truth =
        rhocap_shared::pose::world_from_camera_looking_at(DVec3::new(0.3, 1.5, 0.8), DVec3::ZERO);
    let lum = crate::pose::render::render_luminance(
        &PrintedMarkers::new(&layout),
        &camera,
        &truth,
        3.0,
        0.3,
    );
    // The stages of FrameProcessor::process_frame's marker map.
    let raw = y12_of_luminance(&lum);
    let lin = Lineariser::new(&log12()).expect("valid response");
    let codes = PixelFormat::Y12
        .unpack(&raw, w, h, w as usize * 2)
        .expect("sized");
    let decoded = lin.f16_table(&codes).decoded();
    let t = Instant::now();
    let mut gray = None;
    for _ in 0..n {
        gray = Some(Gray8::from_codes(&codes, 1, &decoded, w, h));
    }
    let map_ms = ms(t.elapsed(), n);
    let gray = gray.expect("n ≥ 1");
    let mut rows = vec![(
        "markers: codes → 8-bit log map (4096-entry table)".to_string(),
        map_ms,
    )];
    let mut default_ms = map_ms;
    let mut found = Vec::new();
    for decimate in [2.0f32, 1.0] {
        let mut detector = MarkerDetector::new(DetectorOptions {
            decimate,
            ..DetectorOptions::default()
        })
        .expect("detector");
        let t = Instant::now();
        let mut detections = Vec::new();
        for _ in 0..n {
            detections = detector.detect(&gray).expect("sized");
        }
        let detect_ms = ms(t.elapsed(), n);
        rows.push((
            format!("markers: AprilTag detection, decimation {decimate}"),
            detect_ms,
        ));
        if decimate == 2.0 {
            default_ms += detect_ms;
        }
        found.push((decimate, detections));
    }
    let points = correspondences(&found[0].1, &layout);
    let t = Instant::now();
    let mut fit = None;
    for _ in 0..n {
        fit = solve(&camera, &points);
    }
    let pnp_ms = ms(t.elapsed(), n);
    rows.push((
        "markers: SQPnP + reprojection refinement".to_string(),
        pnp_ms,
    ));
    default_ms += pnp_ms;
    let note = match fit {
        Some(fit) => {
            let got = fit.world_from_camera;
            let deg = glam::DQuat::from_mat4(&got)
                .angle_between(glam::DQuat::from_mat4(&truth))
                .to_degrees();
            let mm = (got.w_axis - truth.w_axis).truncate().length() * 1e3;
            format!(
                "(markers found: {} at decimation 2, {} at 1, of 8; pose {deg:.3}° and {mm:.1} mm off, {:.2} px RMS)",
                found[0].1.len(),
                found[1].1.len(),
                fit.rms_reprojection_px
            )
        }
        None => format!(
            "(markers found: {} at decimation 2: no pose)",
            found[0].1.len()
        ),
    };
    MarkerRows {
        rows,
        default_ms,
        note,
    }
}

struct CodesRows {
    /// (name, ms per frame): whole frame first.
    rows: Vec<(String, f64)>,
    note: String,
    /// The whole frame's message and its framed bytes.
    whole: Message,
    whole_wire: usize,
    region_wire: usize,
    /// postcard + COBS + CRC of the whole frame's message.
    encode_ms: f64,
}

/// Observation frames as they go out by default (protocol 4: codes,
/// row-delta, zstd), through the real [`FrameProcessor`], on the wire
/// budget's noisy scene (a clean frame would flatter the compression):
/// the whole frame, and the region of a bounding sphere centred in the
/// view whose box (with the default margin) covers about 30 % of it.
fn codes_rows(w: u32, h: u32, n: usize, light: LightMapOptions) -> CodesRows {
    use crate::wire_budget::{ROI_FRACTION, SEED, noisy_scene_codes};
    let Response::Log(response) = log12() else {
        unreachable!("log12 is logarithmic")
    };
    let raw: Vec<u8> = noisy_scene_codes(w, h, &response, SEED)
        .iter()
        .flat_map(|c| c.to_le_bytes())
        .collect();
    let f = w as f64 * 0.8;
    let camera = Calibration::pinhole(w, h, f, f, w as f64 / 2.0, h as f64 / 2.0);
    let margin_px = crate::process::DEFAULT_ROI_MARGIN_PX;
    // A sphere at the origin seen from 2 m along +z (OpenGL axes: the
    // camera looks along −z): its outline's radius in pixels is f·tan α,
    // sin α = R/D; the box is that radius and the margin on each side.
    let side = (ROI_FRACTION * w as f64 * h as f64).sqrt();
    let t = (side / 2.0 - margin_px as f64) / f;
    let distance = 2.0;
    let radius = distance * t / (1.0 + t * t).sqrt();
    let pose = glam::DMat4::from_translation(glam::DVec3::new(0.0, 0.0, distance));
    let cameras = [CameraInfo {
        role: CameraRole::Observation,
        calibration: Some(CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: camera,
            world_from_camera_rows: None,
        }),
        response: Some(log12()),
    }];
    let processor = FrameProcessor::new(
        &cameras,
        &ProcessOptions {
            light,
            wire: WireFormat::Codes,
            region: Some(RegionOptions {
                bounds: crate::process::ObjectBounds {
                    centre: glam::DVec3::ZERO,
                    radius,
                },
                margin_px,
            }),
        },
    )
    .expect("valid cameras");
    let run = |pose: Option<&glam::DMat4>| {
        let mut total = Duration::ZERO;
        let mut message = None;
        for _ in 0..n {
            let frame = raw_frame(CameraRole::Observation, w, h, raw.clone());
            let t = Instant::now();
            let p = processor
                .process_frame(frame, false)
                .expect("a valid frame");
            message = Some(p.into_message(pose).expect("compresses"));
            total += t.elapsed();
        }
        (ms(total, n), message.expect("frames ≥ 1"))
    };
    let (whole_ms, whole) = run(None);
    let (region_ms, in_region) = run(Some(&pose));
    let t = Instant::now();
    let mut framed = Vec::new();
    for seq in 0..5 {
        framed = encode_envelope(&Envelope::new(seq, whole.clone()));
    }
    let encode_ms = ms(t.elapsed(), 5);
    let whole_wire = framed.len();
    let region_wire = encode_envelope(&Envelope::new(0, in_region.clone())).len();
    let note = match &in_region {
        Message::ObservationFrameV2(f) => format!(
            "(codes: noisy scene of the wire budget; region {}×{} at ({}, {}), {:.1} % of the frame: \
             a {radius:.3} m sphere at {distance} m plus {margin_px} px; whole frame {:.3} of 16-bit codes, \
             region {:.3})",
            f.region.width,
            f.region.height,
            f.region.x,
            f.region.y,
            100.0 * f.region.pixels() as f64 / (w as f64 * h as f64),
            whole_wire as f64 / (2.0 * w as f64 * h as f64),
            region_wire as f64 / (2.0 * f.region.pixels() as f64)
        ),
        m => format!("(codes: not a frame of codes: {m:?})"),
    };
    CodesRows {
        rows: vec![
            (
                "FrameProcessor, observation as codes (whole frame)".into(),
                whole_ms,
            ),
            (
                format!(
                    "FrameProcessor, observation as codes ({:.0} % region)",
                    ROI_FRACTION * 100.0
                ),
                region_ms,
            ),
        ],
        note,
        whole,
        whole_wire,
        region_wire,
        encode_ms,
    }
}

/// The bench's cameras and what is built from them once.
struct Setup {
    /// The frame every stage reads (Y12).
    raw: Vec<u8>,
    lin: Lineariser,
    table: LatLongTable,
    /// What building `table` took.
    table_ms: f64,
    light: LightMapOptions,
    /// The V1 path (half floats): the stage rows and the wire budget's "today".
    processor: FrameProcessor,
}

fn setup(o: &BenchOptions) -> Setup {
    let (w, h) = (o.width, o.height);
    let raw = y12_frame(w, h);
    let lin = Lineariser::new(&log12()).expect("valid response");
    // An equidistant fisheye filling the short side, looking up.
    let f = (h as f64 / 2.0) / (95f64.to_radians());
    let cam = Calibration {
        model: CameraModel::OpenCvFisheye {
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        },
        ..Calibration::pinhole(w, h, f, f, w as f64 / 2.0, h as f64 / 2.0)
    };
    let up = glam::DMat3::from_cols(glam::DVec3::X, glam::DVec3::Z, -glam::DVec3::Y);
    let t = Instant::now();
    let table = LatLongTable::new(&cam, up, 95f64.to_radians(), o.lat_long_width);
    let table_ms = ms(t.elapsed(), 1);
    let light = LightMapOptions {
        width: o.lat_long_width,
        half_fov_radians: 95f64.to_radians(),
    };
    let cameras = [
        CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: Some(log12()),
        },
        CameraInfo {
            role: CameraRole::Light,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Light,
                calibration: cam,
                world_from_camera_rows: Some(rhocap_shared::pose::rows_from_mat4(
                    &glam::DMat4::from_mat3(up),
                )),
            }),
            response: Some(log12()),
        },
    ];
    let processor =
        FrameProcessor::new(&cameras, &ProcessOptions::f16(light)).expect("valid cameras");
    Setup {
        raw,
        lin,
        table,
        table_ms,
        light,
        processor,
    }
}

/// Each stage as FrameProcessor::process_frame runs it, one after another:
/// the time each took over all `frames`.
fn stage_times(s: &Setup, w: u32, h: u32, frames: usize) -> [Duration; 6] {
    let mut stage = [Duration::ZERO; 6];
    for _ in 0..frames {
        let t0 = Instant::now();
        let codes = PixelFormat::Y12
            .unpack(&s.raw, w, h, w as usize * 2)
            .expect("sized");
        let t1 = Instant::now();
        let f16 = s.lin.f16_table(&codes);
        let t2 = Instant::now();
        let obs = f16.rgb(&codes, 1);
        std::hint::black_box(&obs);
        let t3 = Instant::now();
        let light_codes = PixelFormat::Y12
            .unpack(&s.raw, w, h, w as usize * 2)
            .expect("sized");
        let t4 = Instant::now();
        let (map, valid) = s.table.apply_codes(&light_codes, 1, s.lin.table());
        let mask = pack_mask(&valid);
        std::hint::black_box(&mask);
        let t5 = Instant::now();
        let (env, _) = encode_f16_scaled_fast(&map);
        std::hint::black_box(&env);
        let t6 = Instant::now();
        for (s, d) in stage
            .iter_mut()
            .zip([t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5])
        {
            *s += d;
        }
    }
    stage
}

/// Whole frames through FrameProcessor::process (the bytes are copied
/// outside the clock: a camera hands them over). Returns (ms per frame, the
/// last message).
fn end_to_end(s: &Setup, role: CameraRole, w: u32, h: u32, frames: usize) -> (f64, Message) {
    let mut total = Duration::ZERO;
    let mut message = None;
    for _ in 0..frames {
        let frame = raw_frame(role, w, h, s.raw.clone());
        let t = Instant::now();
        message = Some(s.processor.process(frame).expect("a valid frame"));
        total += t.elapsed();
    }
    (ms(total, frames), message.expect("frames ≥ 1"))
}

fn write_stage_rows(
    out: &mut String,
    o: &BenchOptions,
    table: &LatLongTable,
    stage: &[Duration; 6],
) {
    let (w, h, n) = (o.width, o.height, o.frames);
    let _ = writeln!(
        out,
        "rhocap-agent bench: {w}×{h} 12-bit log frames (Y12), {n} frames, lat-long {}×{}",
        table.width, table.height
    );
    let _ = writeln!(out, "{:<52} {:>9}", "stage", "ms/frame");
    let rows = [
        ("unpack Y12 → codes (observation)", ms(stage[0], n)),
        (
            "max code → exposure scale, 4096-entry f16 table",
            ms(stage[1], n),
        ),
        (
            "codes → RGB half floats (one lookup a value)",
            ms(stage[2], n),
        ),
        ("unpack Y12 → codes (light camera)", ms(stage[3], n)),
        (
            "lat-long reparametrisation from codes + mask",
            ms(stage[4], n),
        ),
        ("half floats + exposure scale (lat-long)", ms(stage[5], n)),
    ];
    for (name, v) in rows {
        let _ = writeln!(out, "{name:<52} {v:>9.2}");
    }
}

/// End-to-end times of the half-float path, with marker tracking.
struct FrameTimes {
    obs_ms: f64,
    light_ms: f64,
    table_ms: f64,
}

fn write_marker_and_total_rows(out: &mut String, markers: &MarkerRows, t: &FrameTimes) {
    for (name, v) in &markers.rows {
        let _ = writeln!(out, "{name:<52} {v:>9.2}");
    }
    let _ = writeln!(
        out,
        "{:<52} {:>9.2}",
        "FrameProcessor::process, observation (end to end)", t.obs_ms
    );
    let _ = writeln!(
        out,
        "{:<52} {:>9.2}",
        "FrameProcessor::process, light camera (end to end)", t.light_ms
    );
    let total = t.obs_ms + t.light_ms + markers.default_ms;
    let _ = writeln!(
        out,
        "{:<52} {total:>9.2}",
        "total per frame pair (markers at decimation 2)"
    );
    let _ = writeln!(
        out,
        "{:<52} {:>9.2}",
        "(lat-long table, built once)", t.table_ms
    );
    let _ = writeln!(out, "{}", markers.note);
}

fn write_codes_rows(out: &mut String, codes: &CodesRows, megapixels: f64) {
    for (name, v) in &codes.rows {
        let _ = writeln!(out, "{name:<52} {v:>9.2}");
    }
    let _ = writeln!(
        out,
        "agent ms per megapixel (unpack + codes + zstd, whole frame): {:.2}",
        codes.rows[0].1 / megapixels
    );
    let _ = writeln!(out, "{}", codes.note);
    let _ = writeln!(
        out,
        "wire bytes per observation frame (codes, whole frame): {}",
        codes.whole_wire
    );
    let _ = writeln!(
        out,
        "wire bytes per observation frame (codes, 30 % region): {}",
        codes.region_wire
    );
}

/// One link's measured (MB/s, frames/s), or why it failed; MB/s with
/// `decimals` places and frames/s with one more.
fn write_throughput_row(
    out: &mut String,
    name: &str,
    bytes: usize,
    measured: std::io::Result<(f64, f64)>,
    decimals: usize,
) {
    let row = match measured {
        Ok((mbs, fps)) => {
            let fps_decimals = decimals + 1;
            format!("{mbs:>9.decimals$} {fps:>9.fps_decimals$}")
        }
        Err(e) => format!("failed: {e}"),
    };
    let _ = writeln!(out, "{name:<38} {bytes:>10} {row}");
}

/// The link: observation frames as they go out, framed, end to end.
fn write_link_rows(out: &mut String, o: &BenchOptions, obs: &Message, codes: &CodesRows) {
    let t = Instant::now();
    let mut framed = Vec::new();
    for seq in 0..5 {
        framed = encode_envelope(&Envelope::new(seq, obs.clone()));
    }
    let encode_ms = ms(t.elapsed(), 5);
    let _ = writeln!(
        out,
        "\n{:<38} {:>10} {:>9} {:>9}",
        "link (observation frames)", "bytes", "MB/s", "frames/s"
    );
    let _ = writeln!(
        out,
        "{:<38} {:>10} {:>9} {:>9}   ({encode_ms:.2} ms per frame)",
        "postcard + COBS + CRC encode",
        framed.len(),
        format!("{:.0}", framed.len() as f64 / 1e6 / (encode_ms / 1e3)),
        format!("{:.1}", 1e3 / encode_ms)
    );
    let _ = writeln!(
        out,
        "{:<38} {:>10} {:>9} {:>9}   ({:.2} ms per frame)",
        "codes: postcard + COBS + CRC encode",
        codes.whole_wire,
        format!(
            "{:.0}",
            codes.whole_wire as f64 / 1e6 / (codes.encode_ms / 1e3)
        ),
        format!("{:.1}", 1e3 / codes.encode_ms),
        codes.encode_ms
    );
    // TCP rows with whole MB/s, the slower pty with a decimal more.
    if o.tcp {
        let measured = tcp_throughput(&codes.whole, o.link_secs);
        write_throughput_row(out, "codes: tcp loopback", codes.whole_wire, measured, 0);
    }
    if o.pty {
        let measured = pty_throughput(&codes.whole, o.link_secs);
        write_throughput_row(out, "codes: pty serial line", codes.whole_wire, measured, 1);
    }
    if o.tcp {
        let measured = tcp_throughput(obs, o.link_secs);
        let name = "tcp loopback (encode+send+decode)";
        write_throughput_row(out, name, framed.len(), measured, 0);
    }
    if o.pty {
        let measured = pty_throughput(obs, o.link_secs);
        let name = "pty serial line (encode+send+decode)";
        write_throughput_row(out, name, framed.len(), measured, 1);
    }
}

/// Runs the benchmark and returns the table.
pub fn run(o: &BenchOptions) -> String {
    let (w, h) = (o.width, o.height);
    let s = setup(o);
    let stage = stage_times(&s, w, h, o.frames);
    let (obs_ms, obs) = end_to_end(&s, CameraRole::Observation, w, h, o.frames);
    let (light_ms, _) = end_to_end(&s, CameraRole::Light, w, h, o.frames);

    let mut out = String::new();
    write_stage_rows(&mut out, o, &s.table, &stage);
    let markers = marker_rows(w, h, o.frames);
    let times = FrameTimes {
        obs_ms,
        light_ms,
        table_ms: s.table_ms,
    };
    write_marker_and_total_rows(&mut out, &markers, &times);
    let megapixels = (w as f64 * h as f64) / 1e6;
    let _ = writeln!(
        out,
        "agent ms per megapixel (unpack + linearise + output): {:.2}",
        obs_ms / megapixels
    );
    let codes = codes_rows(w, h, o.frames, s.light);
    write_codes_rows(&mut out, &codes, megapixels);
    write_link_rows(&mut out, o, &obs, &codes);
    // What each compaction would put on the wire instead (a measurement:
    // the link above still carries today's messages).
    let Response::Log(response) = log12() else {
        unreachable!("log12 is logarithmic")
    };
    match crate::wire_budget::table(w, h, o.frames.min(5), &response, &s.processor) {
        Ok(t) => out.push_str(&t),
        Err(e) => {
            // A representation that does not round-trip is a bug.
            print!("{out}");
            tracing::warn!("wire budget: {e}");
            std::process::exit(1);
        }
    }
    out
}

/// Sends frames until `secs` have passed; a reader thread decodes them.
/// Returns (MB/s, frames/s) as the receiver saw them.
fn drive(
    writer: &mut dyn std::io::Write,
    mut reader: Box<dyn Read + Send>,
    message: &Message,
    secs: f64,
) -> std::io::Result<(f64, f64)> {
    let receiver = std::thread::spawn(move || {
        let mut dec = FrameDecoder::new(64 << 20);
        let mut buf = vec![0u8; 1 << 16];
        let (mut frames, mut bytes) = (0u64, 0u64);
        let t0 = Instant::now();
        loop {
            match reader.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    bytes += n as u64;
                    let mut bye = false;
                    dec.push(&buf[..n], |f| {
                        if let Ok(p) = f {
                            match rhocap_shared::framing::decode_envelope(p) {
                                Ok(e) if e.message == Message::ByeV1 => bye = true,
                                Ok(_) => frames += 1,
                                Err(_) => {}
                            }
                        }
                    });
                    if bye {
                        break;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => break,
            }
        }
        (frames, bytes, t0.elapsed().as_secs_f64())
    });
    let t0 = Instant::now();
    let mut seq = 0;
    while t0.elapsed().as_secs_f64() < secs {
        writer.write_all(&encode_envelope(&Envelope::new(seq, message.clone())))?;
        seq += 1;
    }
    writer.write_all(&encode_envelope(&Envelope::new(seq, Message::ByeV1)))?;
    writer.flush()?;
    let (frames, bytes, elapsed) = receiver.join().expect("reader does not panic");
    Ok((bytes as f64 / 1e6 / elapsed, frames as f64 / elapsed))
}

fn tcp_throughput(message: &Message, secs: f64) -> std::io::Result<(f64, f64)> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    let mut t = TcpTransport {
        address: listener.local_addr()?.to_string(),
    };
    let mut w = t.open()?;
    let (r, _) = listener.accept()?;
    drive(&mut w, Box::new(r), message, secs)
}

fn pty_throughput(message: &Message, secs: f64) -> std::io::Result<(f64, f64)> {
    let (mut master, slave) = serialport::TTYPort::pair().map_err(std::io::Error::from)?;
    use serialport::SerialPort as _;
    master
        .set_timeout(Duration::from_millis(200))
        .map_err(std::io::Error::from)?;
    let path = slave.name().unwrap_or_default();
    let mut t = SerialTransport {
        path,
        baud: 4_000_000,
    };
    let mut w = t.open()?;
    let r = drive(&mut w, Box::new(master), message, secs);
    drop(slave);
    r
}
