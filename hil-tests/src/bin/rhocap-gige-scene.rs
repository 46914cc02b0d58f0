//! `rhocap-gige-scene`: a GigE Vision camera on 127.0.0.1 that films a
//! recording's observation frames — the synthetic scene as a 12-bit
//! logarithmic colour sensor would deliver it — for the GenICam HIL test.
//!
//! ```text
//! rhocap-gige-scene RECORDING --response log:12:MIN:MAX [--fps 10] [--serial RHOCAP-SCENE]
//!                   [--lost-packet-ratio R] [--exposures-micros T1,T2,…]
//! ```
//!
//! It hosts Aravis's `ArvGvFakeCamera` (GVCP control, GVSP streaming) with
//! the stock fake XML extended by an `RGB12` pixel format, sets the
//! sensor's Width, Height and PixelFormat registers to the recording's
//! observation camera, and installs a fill-pattern callback that writes
//! frame n of the recording into the n-th buffer the camera sends: each
//! radiance as its code of the logarithmic response, and the frame's
//! capture time as the buffer's timestamp, so the frames pair with the
//! recording's poses and light frames by time (a camera on the scene's
//! clock, as PTP puts a real one on the rig's). After the last frame it
//! goes on filming the last one, stamped at the scene's frame spacing
//! beyond its end, as a camera runs on after a take: a merged agent
//! stream ends with the recording and never pairs these, and a last frame
//! lost on the way does not leave the agent waiting for a camera that
//! fell silent.
//!
//! Why a program of our own rather than `arv-fake-gv-camera-0.8`: the fill
//! pattern can only be set in the process that hosts the fake camera.
//! Why the GigE Vision fake and not Aravis's in-process Fake interface:
//! `arv_fake_camera_fill_buffer` (arvfakecamera.c, 0.8.26) sets the
//! buffer's part size from `buffer->priv->received_size` after the
//! callback, and only the built-in pattern can set that private field;
//! `ArvFakeStream` zeroes it before each fill, so a custom pattern's
//! frames arrive empty. The GigE Vision fake instead sends the whole
//! payload (Width·Height·bits/8) over GVSP whatever the callback set, and
//! the receiving stream counts what arrives.
//!
//! With `--exposures-micros`, the camera runs on auto-exposure: frame n is
//! taken at exposure T(n mod k) (the register behind `ExposureTimeAbs`,
//! which Aravis reads as `ExposureTime`; `GainRaw` stays 0, i.e. 0 dB) and
//! its radiance scaled by T / 1 s before it becomes codes, so a shorter
//! exposure sends darker codes, and an agent that divides the codes'
//! radiance by the exposure it reads (seconds × gain) gets the recording's
//! radiance back. The exposure is written in the fill callback, before the
//! frame's first packet leaves, and stays until the next frame is filled:
//! an agent that reads `ExposureTime` after a frame has arrived and before
//! the next one is filled (within one frame period, 100 ms at 10 fps)
//! reads the exposure that frame was taken with. Without the option the
//! exposure register is left alone and the codes are the radiance's.
//! After the take the last frame is filmed on at its exposure.
//!
//! It prints one line on stderr when it listens (tests wait for
//! `serving`), one when the take is over, and exits when stdin closes.

// The fill pattern has no safe binding in the aravis crate: the callback
// and its registration go through aravis-sys, confined to this file.
#![allow(unsafe_code)]

use aravis_sys as ffi;
use glib::object::ObjectType as _;
use rhocap_shared::radiance::LogResponse;
use rhocap_shared::recording::RecordingDecoder;
use rhocap_shared::wire::Message;
use std::ffi::c_void;
use std::io::Read as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// PFNC RGB12 (RGB12Packed in GigE Vision 1.x): 3 × 12 bits in 16, 48 bits a pixel.
const PFNC_RGB12: u32 = 0x0230_001A;
/// GigE Vision's control port, which the fake binds on 127.0.0.1.
const GVCP_PORT: u16 = 3956;

struct Args {
    recording: PathBuf,
    response: LogResponse,
    fps: f64,
    serial: String,
    /// GVSP packets the fake drops on purpose (its `gvsp-lost-ratio`).
    lost_packet_ratio: f64,
    /// Frame n's exposure, µs: the n mod k-th (auto-exposure).
    exposures_micros: Vec<u32>,
}

/// The exposure at which a frame's codes are the recording's radiance
/// (1 s: the agent's radiance scale 1 / (seconds × gain) is then 1).
const REFERENCE_EXPOSURE_MICROS: f64 = 1e6;

/// `T1,T2,…`: exposures in µs within the fake's `ExposureTimeAbs` range.
fn parse_exposures(v: &str) -> Result<Vec<u32>, String> {
    v.split(',')
        .map(|t| {
            t.trim()
                .parse()
                .ok()
                .filter(|t| (10..=10_000_000).contains(t))
                .ok_or(format!(
                    "--exposures-micros {v}: expected µs from 10 to 10000000, comma-separated"
                ))
        })
        .collect()
}

fn parse_args() -> Result<Args, String> {
    let usage = "usage: rhocap-gige-scene RECORDING --response log:12:MIN:MAX [--fps 10] [--serial RHOCAP-SCENE] [--lost-packet-ratio R] [--exposures-micros T1,T2,…]";
    let mut recording = None;
    let mut response = None;
    let mut fps = 10.0;
    let mut serial = "RHOCAP-SCENE".to_owned();
    let mut lost_packet_ratio = 0.0;
    let mut exposures_micros = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| args.next().ok_or(format!("{name} needs a value; {usage}"));
        match a.as_str() {
            "--response" => {
                let v = value("--response")?;
                let parts: Vec<&str> = v.split(':').collect();
                let parsed = match parts[..] {
                    ["log", "12", lo, hi] => lo.parse().ok().zip(hi.parse().ok()),
                    _ => None,
                };
                let (min_radiance, max_radiance) = parsed.ok_or(format!(
                    "--response {v}: expected log:12:MIN:MAX (the camera is a 12-bit log sensor)"
                ))?;
                let r = LogResponse {
                    min_radiance,
                    max_radiance,
                    bits: 12,
                };
                r.validate().map_err(|e| format!("--response {v}: {e}"))?;
                response = Some(r);
            }
            "--fps" => {
                let v = value("--fps")?;
                fps = v
                    .parse()
                    .ok()
                    .filter(|f: &f64| f.is_finite() && *f > 0.0)
                    .ok_or(format!("--fps {v}: expected frames per second above 0"))?;
            }
            "--serial" => serial = value("--serial")?,
            "--lost-packet-ratio" => {
                let v = value("--lost-packet-ratio")?;
                lost_packet_ratio = v
                    .parse()
                    .ok()
                    .filter(|r| (0.0..=1.0).contains(r))
                    .ok_or(format!("--lost-packet-ratio {v}: expected 0 to 1"))?;
            }
            "--exposures-micros" => {
                exposures_micros = parse_exposures(&value("--exposures-micros")?)?
            }
            _ if !a.starts_with('-') && recording.is_none() => recording = Some(PathBuf::from(a)),
            _ => return Err(format!("unexpected argument {a}; {usage}")),
        }
    }
    Ok(Args {
        recording: recording.ok_or(usage.to_owned())?,
        response: response.ok_or(format!("--response is required; {usage}"))?,
        fps,
        serial,
        lost_packet_ratio,
        exposures_micros,
    })
}

/// One frame as the sensor would read it out.
struct Frame {
    capture_time_micros: u64,
    /// What the exposure register is set to before the frame is sent.
    exposure_micros: Option<u32>,
    /// R, G, B codes a pixel, little-endian u16, row-major.
    bytes: Vec<u8>,
}

/// What the fill callback reads (shared with the fake camera's thread).
struct Scene {
    /// The camera whose exposure register each frame sets.
    camera: *mut ffi::ArvFakeCamera,
    width: u32,
    height: u32,
    frames: Vec<Frame>,
    /// Time between frames after the take (the scene's spacing).
    period_micros: u64,
    next: AtomicUsize,
    warned: AtomicBool,
}

/// The recording's observation frames as 12-bit log codes, frame n taken
/// at `exposures[n mod k]` (at the reference exposure when there are none).
fn load(
    path: &PathBuf,
    response: &LogResponse,
    exposures: &[u32],
) -> Result<(u32, u32, Vec<Frame>), String> {
    let name = path.display();
    let mut file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let mut decoder = RecordingDecoder::new(256 << 20);
    let mut frames = Vec::new();
    let mut size = None;
    let mut problem = None;
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).map_err(|e| format!("{name}: {e}"))?;
        if n == 0 {
            break;
        }
        decoder
            .push(&buf[..n], |m| {
                let Ok(env) = m else { return };
                let Message::ObservationFrameV1(o) = env.message else {
                    return;
                };
                if let Err(e) = o.validate() {
                    problem.get_or_insert(format!("{name}: observation {}: {e}", o.frame_index));
                    return;
                }
                if *size.get_or_insert((o.width, o.height)) != (o.width, o.height) {
                    problem.get_or_insert(format!(
                        "{name}: observation {} is {}×{}, the first was {:?}",
                        o.frame_index, o.width, o.height, size
                    ));
                    return;
                }
                let exposure_micros =
                    (!exposures.is_empty()).then(|| exposures[frames.len() % exposures.len()]);
                let k =
                    exposure_micros.map_or(1.0, |t| (t as f64 / REFERENCE_EXPOSURE_MICROS) as f32);
                let bytes = o
                    .pixels
                    .to_radiance(o.exposure_scale)
                    .into_iter()
                    .flat_map(|v| response.code_from_radiance(v * k).to_le_bytes())
                    .collect();
                frames.push(Frame {
                    capture_time_micros: o.capture_time_micros,
                    exposure_micros,
                    bytes,
                });
            })
            .map_err(|e| format!("{name}: {e}"))?;
    }
    if let Some(p) = problem {
        return Err(p);
    }
    let (width, height) = size.ok_or(format!("{name}: no observation frames"))?;
    Ok((width, height, frames))
}

/// Aravis's fill pattern: frame n of the scene into the n-th buffer.
///
/// # Safety
/// Called by `arv_fake_camera_fill_buffer` with a buffer whose image width,
/// height and pixel format are the camera's registers and whose allocation
/// holds at least the payload (width·height·bits/8; it checks that before
/// calling), and with `data` the `Scene` registered in `main`, which lives
/// as long as the process.
unsafe extern "C" fn fill(
    buffer: *mut ffi::ArvBuffer,
    data: *mut c_void,
    _exposure_time_us: u32,
    _gain: u32,
    pixel_format: ffi::ArvPixelFormat,
) {
    // SAFETY: `data` is the leaked `Scene` (see above).
    let scene = unsafe { &*(data as *const Scene) };
    let n = scene.next.fetch_add(1, Ordering::SeqCst);
    let last = scene.frames.len() - 1;
    let frame = &scene.frames[n.min(last)];
    let capture_time_micros =
        frame.capture_time_micros + n.saturating_sub(last) as u64 * scene.period_micros;
    // SAFETY: a valid buffer, as the caller guarantees.
    let (w, h) = unsafe {
        (
            ffi::arv_buffer_get_image_width(buffer),
            ffi::arv_buffer_get_image_height(buffer),
        )
    };
    if pixel_format != PFNC_RGB12 || (w, h) != (scene.width as i32, scene.height as i32) {
        if !scene.warned.swap(true, Ordering::SeqCst) {
            eprintln!(
                "rhocap-gige-scene: the client set {w}×{h} pixel format {pixel_format:#010x}; the scene is {}×{} RGB12 ({PFNC_RGB12:#010x}): frames not filled",
                scene.width, scene.height
            );
        }
        return;
    }
    // The exposure this frame was taken at, readable from now until the
    // next frame is filled (no packet of this one has left yet).
    if let Some(t) = frame.exposure_micros {
        // SAFETY: the camera outlives the callback (see `Scene`); a register
        // write takes no lock the fill holds.
        unsafe {
            ffi::arv_fake_camera_write_register(
                scene.camera,
                ffi::ARV_FAKE_CAMERA_REGISTER_EXPOSURE_TIME_US as u32,
                t,
            )
        };
    }
    // SAFETY: the allocation holds the payload, w·h·6 bytes for RGB12,
    // and nothing else touches it during the fill.
    let out = unsafe {
        std::slice::from_raw_parts_mut(
            ffi::arv_buffer_get_data(buffer, std::ptr::null_mut()),
            frame.bytes.len(),
        )
    };
    out.copy_from_slice(&frame.bytes);
    // The agent reads device time 0 as "no timestamp" (and takes the host's
    // clock); 1 ns more keeps a scene's first frame at 0 µs.
    // SAFETY: a valid buffer.
    unsafe { ffi::arv_buffer_set_timestamp(buffer, capture_time_micros * 1000 + 1) };
    if n == last {
        eprintln!(
            "rhocap-gige-scene: sent all {} frames; filming the last one on",
            scene.frames.len()
        );
    }
}

/// The stock fake camera's XML with an RGB12 entry in PixelFormat.
fn extended_xml() -> Result<String, String> {
    let (xml, _) = aravis::FakeCamera::new("rhocap-xml").genicam_xml();
    let anchor = "<pValue>PixelFormatRegister</pValue>";
    if !xml.contains(anchor) {
        return Err(format!(
            "Aravis's fake camera XML has no `{anchor}`: this Aravis is not the 0.8 this program knows"
        ));
    }
    let entry = format!(
        "<EnumEntry Name=\"RGB12\" NameSpace=\"Standard\">\n\t\t\t<Value>{PFNC_RGB12}</Value>\n\t\t</EnumEntry>\n\t\t"
    );
    Ok(xml.replacen(anchor, &format!("{entry}{anchor}"), 1))
}

fn run() -> Result<(), String> {
    let args = parse_args()?;
    let (width, height, frames) = load(&args.recording, &args.response, &args.exposures_micros)?;
    // The fake does not report a failed bind: find out first.
    std::net::UdpSocket::bind(("127.0.0.1", GVCP_PORT)).map_err(|e| {
        format!(
            "127.0.0.1:{GVCP_PORT} (GigE Vision control) is taken, another fake camera runs? {e}"
        )
    })?;
    let xml_path =
        std::env::temp_dir().join(format!("rhocap-gige-scene-{}.xml", std::process::id()));
    std::fs::write(&xml_path, extended_xml()?)
        .map_err(|e| format!("{}: {e}", xml_path.display()))?;
    let gv = aravis::GvFakeCamera::new_full(
        Some("127.0.0.1"),
        Some(&args.serial),
        Some(&xml_path.to_string_lossy()),
    );
    // Read at construction: not needed any more.
    let _ = std::fs::remove_file(&xml_path);
    if !gv.is_running() {
        return Err("Aravis's GigE Vision fake camera did not start on 127.0.0.1".into());
    }
    gv.set_gvsp_lost_ratio(args.lost_packet_ratio);
    let fake = gv
        .fake_camera()
        .ok_or("the GigE Vision fake camera has no fake camera")?;
    for (register, value) in [
        (ffi::ARV_FAKE_CAMERA_REGISTER_WIDTH, width),
        (ffi::ARV_FAKE_CAMERA_REGISTER_HEIGHT, height),
        (ffi::ARV_FAKE_CAMERA_REGISTER_PIXEL_FORMAT, PFNC_RGB12),
        (
            ffi::ARV_FAKE_CAMERA_REGISTER_ACQUISITION_FRAME_PERIOD_US,
            (1e6 / args.fps).round() as u32,
        ),
    ]
    .into_iter()
    .chain(
        // Before the first frame: what the agent reads when it opens.
        frames[0].exposure_micros.into_iter().flat_map(|t| {
            [
                (ffi::ARV_FAKE_CAMERA_REGISTER_EXPOSURE_TIME_US, t),
                (ffi::ARV_FAKE_CAMERA_REGISTER_GAIN_RAW, 0),
            ]
        }),
    ) {
        if !fake.write_register(register as u32, value) {
            return Err(format!("fake camera register {register:#x}: not writable"));
        }
    }
    let n = frames.len();
    let spacing = match &frames[..] {
        [first, .., last] => {
            (last
                .capture_time_micros
                .saturating_sub(first.capture_time_micros))
                / (n as u64 - 1)
        }
        _ => 0,
    };
    let period_micros = if spacing > 0 {
        spacing
    } else {
        (1e6 / args.fps) as u64
    };
    let scene: &'static Scene = Box::leak(Box::new(Scene {
        camera: fake.as_ptr(),
        width,
        height,
        frames,
        period_micros,
        next: AtomicUsize::new(0),
        warned: AtomicBool::new(false),
    }));
    // SAFETY: `fill` matches ArvFakeCameraFillPattern; `scene` is leaked
    // (the callback may run until the process exits).
    unsafe {
        ffi::arv_fake_camera_set_fill_pattern(
            fake.as_ptr(),
            Some(fill),
            scene as *const Scene as *mut c_void,
        )
    };
    let exposures = match &args.exposures_micros[..] {
        [] => String::new(),
        t => format!(", exposures {t:?} µs"),
    };
    eprintln!(
        "rhocap-gige-scene: serving {n} frames ({width}×{height} RGB12, log {}..{}) as GigE Vision camera {} on 127.0.0.1 at {} fps{exposures}",
        args.response.min_radiance, args.response.max_radiance, args.serial, args.fps
    );
    // Until the test (or the shell) closes stdin.
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
    drop(gv);
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rhocap-gige-scene: error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
