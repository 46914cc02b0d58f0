//! `rhocap-gige-scene`: a GigE Vision camera on loopback that films a
//! recording — the synthetic scene as a 12-bit logarithmic colour sensor
//! would deliver it — for the GenICam HIL tests: the observation camera
//! (the recording's observation frames), or with `--light` the light
//! camera (its environment frames, as a fisheye sees them).
//!
//! ```text
//! rhocap-gige-scene RECORDING --response log:12:MIN:MAX [--fps 10] [--serial S]
//!                   [--address 127.0.0.1] [--timestamps scene|camera]
//!                   [--light CALIBRATION.json --world-from-camera-axis-angle X,Y,Z,DEG --fov-deg F]
//!                   [--lost-packet-ratio R] [--exposures-micros T1,T2,…] [--gains-db G1,G2,…]
//!                   [--hold-until-read]
//! ```
//!
//! It hosts Aravis's `ArvGvFakeCamera` (GVCP control, GVSP streaming) with
//! the stock fake XML extended by an `RGB12` pixel format, sets the
//! sensor's Width, Height and PixelFormat registers to the camera's frames,
//! and installs a fill-pattern callback that writes frame n of the take
//! into the n-th buffer the camera sends: each radiance as its code of the
//! logarithmic response, and (`--timestamps scene`, the default) the
//! frame's capture time as the buffer's timestamp, so the frames pair with
//! the recording's poses and light frames by time (a camera on the scene's
//! clock, as PTP puts a real one on the rig's). After the last frame it
//! goes on filming the last one, stamped at the scene's frame spacing
//! beyond its end, as a camera runs on after a take: a merged agent
//! stream ends with the recording and never pairs these, and a last frame
//! lost on the way does not leave the agent waiting for a camera that
//! fell silent. `--timestamps camera` leaves the fake's own stamp, the
//! machine's real time when the frame is filled: two instances then share
//! a clock as two PTP-synchronised cameras of one rig do, whatever the
//! recording's times.
//!
//! With `--light`, the take is the recording's environment frames
//! (lat-long maps in the world frame) as a light camera films them: one of
//! that calibration (the JSON `rhocap-agent stream --calibration` reads),
//! turned by `world_from_camera` (the rig file's axis and angle), its lens
//! seeing `fov_deg` (`rhocap_hil_tests::fisheye`, the inverse of the
//! agent's lat-long reparam; pixels beyond the lens's field are black).
//!
//! `--address` is the IPv4 address it serves on. Aravis's fake binds only
//! to an address one of the machine's interfaces has (it looks the
//! address up with getifaddrs), and loopback has 127.0.0.1 alone although
//! Linux answers every 127/8 address on it; so for another loopback
//! address this program answers the fake's getifaddrs with loopback's
//! entries and that address added (`getifaddrs` below), and two instances
//! (127.0.0.1 and 127.0.0.2) serve two cameras at once without root.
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
//! `--gains-db` does the same for the gain (with `--exposures-micros`):
//! frame n at gain G(n mod k) dB, a whole number from 0 to 10 (the fake's
//! `GainRaw` register, which Aravis reads as `Gain` when the camera has no
//! float `Gain`), its radiance scaled by 10^(G/20) as well.
//!
//! `--hold-until-read` (with `--exposures-micros`) takes the race out of
//! that window: frame n+1 is filled only once the client has read frame
//! n's exposure (and, with `--gains-db`, its gain) registers, as a camera
//! whose auto-exposure steps no faster than its host reads it. Without
//! it, a host descheduled for a frame period reads the next frame's
//! exposure, which on a loaded 2-core machine happened at 2 fps. The hold
//! puts the fake in software-trigger mode after each fill and fires the
//! trigger from the register read (`arv_fake_camera_read_memory` below,
//! interposed as `getifaddrs` is; checked at start); a frame the client
//! never got (lost packets) is followed anyway after
//! [`HOLD_LIMIT_MICROS`], well within the agent's 3 s frame timeout at
//! the tests' 5 fps. A client's reads before the first frame (the agent
//! reads the exposure once before it starts acquisition) hold nothing.
//! After the take it films on freely.
//!
//! It prints one line on stderr when it listens (tests wait for
//! `serving`), one when the take is over, and exits when stdin closes.

// The fill pattern has no safe binding in the aravis crate: the callback
// and its registration go through aravis-sys, confined to this file; so
// does the getifaddrs that shows the fake a loopback alias.
#![allow(unsafe_code)]

use aravis_sys as ffi;
use glam::{DMat3, DVec3};
use glib::object::ObjectType as _;
use rhocap_hil_tests::fisheye::FisheyeView;
use rhocap_shared::camera::Calibration;
use rhocap_shared::radiance::LogResponse;
use rhocap_shared::recording::RecordingDecoder;
use rhocap_shared::wire::Message;
use std::ffi::{c_char, c_int, c_uint, c_void};
use std::io::Read as _;
use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// PFNC RGB12 (RGB12Packed in GigE Vision 1.x): 3 × 12 bits in 16, 48 bits a pixel.
const PFNC_RGB12: u32 = 0x0230_001A;
/// GigE Vision's control port, which the fake binds on its address.
const GVCP_PORT: u16 = 3956;

/// Whose clock stamps the frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Timestamps {
    /// The recording's capture times (frames pair with a replay's).
    Scene,
    /// The fake's own: the machine's real time at each fill.
    Camera,
}

/// `--light`: the light camera, its lens and where it points.
struct LightCamera {
    calibration: Calibration,
    world_from_camera: DMat3,
    fov_deg: f64,
}

struct Args {
    recording: PathBuf,
    response: LogResponse,
    fps: f64,
    serial: Option<String>,
    address: Ipv4Addr,
    timestamps: Timestamps,
    light: Option<LightCamera>,
    /// GVSP packets the fake drops on purpose (its `gvsp-lost-ratio`).
    lost_packet_ratio: f64,
    /// Frame n's exposure, µs: the n mod k-th (auto-exposure).
    exposures_micros: Vec<u32>,
    /// Frame n's gain, dB: the n mod k-th.
    gains_db: Vec<u32>,
    /// The next frame waits for the client's read of this one's exposure.
    hold_until_read: bool,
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

/// `G1,G2,…`: gains in dB, whole numbers within the fake's `GainRaw` range.
fn parse_gains(v: &str) -> Result<Vec<u32>, String> {
    v.split(',')
        .map(|g| {
            g.trim()
                .parse()
                .ok()
                .filter(|g| *g <= 10)
                .ok_or(format!(
                    "--gains-db {v}: expected whole dB from 0 to 10 (the fake's GainRaw), comma-separated"
                ))
        })
        .collect()
}

/// `X,Y,Z,DEG` as the rig file's `world_from_camera_axis_angle`: a
/// rotation about an axis of any length but zero.
fn parse_axis_angle(v: &str) -> Result<DMat3, String> {
    let bad = || {
        format!("--world-from-camera-axis-angle {v}: expected X,Y,Z,DEGREES with a nonzero axis")
    };
    let n: Vec<f64> = v
        .split(',')
        .map(|x| x.trim().parse().ok().filter(|x: &f64| x.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(bad)?;
    let [x, y, z, degrees] = n[..] else {
        return Err(bad());
    };
    let axis = DVec3::new(x, y, z);
    if axis.length() == 0.0 {
        return Err(bad());
    }
    Ok(DMat3::from_axis_angle(
        axis.normalize(),
        degrees.to_radians(),
    ))
}

/// The calibration JSON, as the agent's `read_calibration` reads it.
fn read_calibration(path: &Path) -> Result<Calibration, String> {
    let name = path.display();
    let text = std::fs::read_to_string(path).map_err(|e| format!("--light {name}: {e}"))?;
    let c: Calibration = serde_json::from_str(&text)
        .map_err(|e| format!("--light {name}: not a calibration: {e}"))?;
    c.validate().map_err(|e| format!("--light {name}: {e}"))?;
    Ok(c)
}

fn parse_args() -> Result<Args, String> {
    let usage = "usage: rhocap-gige-scene RECORDING --response log:12:MIN:MAX [--fps 10] [--serial S] [--address 127.0.0.1] [--timestamps scene|camera] [--light CALIBRATION.json --world-from-camera-axis-angle X,Y,Z,DEG --fov-deg F] [--lost-packet-ratio R] [--exposures-micros T1,T2,… [--gains-db G1,G2,…] [--hold-until-read]]";
    let mut recording = None;
    let mut response = None;
    let mut fps = 10.0;
    let mut serial = None;
    let mut address = Ipv4Addr::LOCALHOST;
    let mut timestamps = Timestamps::Scene;
    let mut light_calibration = None;
    let mut world_from_camera = None;
    let mut fov_deg = None;
    let mut lost_packet_ratio = 0.0;
    let mut exposures_micros = Vec::new();
    let mut gains_db = Vec::new();
    let mut hold_until_read = false;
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
            "--serial" => serial = Some(value("--serial")?),
            "--address" => {
                let v = value("--address")?;
                address = v
                    .parse()
                    .map_err(|_| format!("--address {v}: expected an IPv4 address"))?;
            }
            "--timestamps" => {
                timestamps = match value("--timestamps")?.as_str() {
                    "scene" => Timestamps::Scene,
                    "camera" => Timestamps::Camera,
                    v => return Err(format!("--timestamps {v}: expected scene or camera")),
                }
            }
            "--light" => light_calibration = Some(PathBuf::from(value("--light")?)),
            "--world-from-camera-axis-angle" => {
                world_from_camera =
                    Some(parse_axis_angle(&value("--world-from-camera-axis-angle")?)?)
            }
            "--fov-deg" => {
                let v = value("--fov-deg")?;
                fov_deg = Some(
                    v.parse()
                        .ok()
                        .filter(|f: &f64| *f > 0.0 && *f <= 360.0)
                        .ok_or(format!(
                            "--fov-deg {v}: the lens's whole field of view, above 0 and at most 360"
                        ))?,
                );
            }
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
            "--gains-db" => gains_db = parse_gains(&value("--gains-db")?)?,
            "--hold-until-read" => hold_until_read = true,
            _ if !a.starts_with('-') && recording.is_none() => recording = Some(PathBuf::from(a)),
            _ => return Err(format!("unexpected argument {a}; {usage}")),
        }
    }
    let light = match (light_calibration, world_from_camera, fov_deg) {
        (Some(path), Some(world_from_camera), Some(fov_deg)) => Some(LightCamera {
            calibration: read_calibration(&path)?,
            world_from_camera,
            fov_deg,
        }),
        (Some(_), _, _) => {
            return Err(format!(
                "--light needs --world-from-camera-axis-angle and --fov-deg (where the light camera points, and its lens); {usage}"
            ));
        }
        (None, None, None) => None,
        (None, _, _) => {
            return Err(format!(
                "--world-from-camera-axis-angle and --fov-deg are the light camera's: give --light too; {usage}"
            ));
        }
    };
    if !gains_db.is_empty() && exposures_micros.is_empty() {
        return Err(format!(
            "--gains-db goes with --exposures-micros (an auto-exposure camera sets both); {usage}"
        ));
    }
    if hold_until_read && exposures_micros.is_empty() {
        return Err(format!(
            "--hold-until-read waits for reads of the exposure: give --exposures-micros too; {usage}"
        ));
    }
    Ok(Args {
        recording: recording.ok_or(usage.to_owned())?,
        response: response.ok_or(format!("--response is required; {usage}"))?,
        fps,
        serial,
        address,
        timestamps,
        light,
        lost_packet_ratio,
        exposures_micros,
        gains_db,
        hold_until_read,
    })
}

/// One frame as the sensor would read it out.
struct Frame {
    capture_time_micros: u64,
    /// What the exposure register is set to before the frame is sent.
    exposure_micros: Option<u32>,
    /// And the gain register (`GainRaw`, dB).
    gain_db: Option<u32>,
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
    timestamps: Timestamps,
    /// Time between frames after the take (the scene's spacing).
    period_micros: u64,
    next: AtomicUsize,
    warned: AtomicBool,
    /// `--hold-until-read`: each fill arms [`HOLD`].
    hold_until_read: bool,
}

/// One recorded image the camera films: an observation, or with `--light`
/// an environment map.
struct Recorded {
    frame_index: u32,
    capture_time_micros: u64,
    width: u32,
    height: u32,
    /// Interleaved RGB radiance.
    radiance: Vec<f32>,
}

/// The recorded image in `message` that this camera films, if any.
fn recorded(message: Message, light: bool) -> Option<Result<Recorded, String>> {
    let (r, pixels, exposure_scale, mask) = match message {
        Message::ObservationFrameV1(o) if !light => {
            if let Err(e) = o.validate() {
                return Some(Err(format!("frame {}: {e}", o.frame_index)));
            }
            let r = (o.frame_index, o.capture_time_micros, o.width, o.height);
            (r, o.pixels, o.exposure_scale, None)
        }
        Message::EnvironmentFrameV1(e) if light => {
            if let Err(err) = e.validate() {
                return Some(Err(format!("frame {}: {err}", e.frame_index)));
            }
            let r = (e.frame_index, e.capture_time_micros, e.width, e.height);
            (r, e.pixels, e.exposure_scale, e.valid_mask)
        }
        _ => return None,
    };
    let (frame_index, capture_time_micros, width, height) = r;
    let mut radiance = pixels.to_radiance(exposure_scale);
    // What the recording's light camera did not see films as black.
    if let Some(mask) = mask {
        for (i, texel) in radiance.chunks_exact_mut(3).enumerate() {
            if !rhocap_shared::wire::mask_bit(&mask, i) {
                texel.fill(0.0);
            }
        }
    }
    Some(Ok(Recorded {
        frame_index,
        capture_time_micros,
        width,
        height,
        radiance,
    }))
}

/// The take: the recording's observation frames (or, with `light`, its
/// environment frames through the lens) as 12-bit log codes, frame n taken
/// at `exposures[n mod k]` (at the reference exposure when there are
/// none); and the frames' size.
fn load(
    path: &PathBuf,
    response: &LogResponse,
    exposures: &[u32],
    gains_db: &[u32],
    light: Option<&LightCamera>,
) -> Result<(u32, u32, Vec<Frame>), String> {
    let name = path.display();
    let what = if light.is_some() {
        "environment"
    } else {
        "observation"
    };
    let mut file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let mut decoder = RecordingDecoder::new(256 << 20);
    let mut frames = Vec::new();
    let mut size = None;
    let mut view: Option<FisheyeView> = None;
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
                let r = match recorded(env.message, light.is_some()) {
                    None => return,
                    Some(Err(e)) => {
                        problem.get_or_insert(format!("{name}: {what} {e}"));
                        return;
                    }
                    Some(Ok(r)) => r,
                };
                if *size.get_or_insert((r.width, r.height)) != (r.width, r.height) {
                    problem.get_or_insert(format!(
                        "{name}: {what} frame {} is {}×{}, the first was {:?}",
                        r.frame_index, r.width, r.height, size
                    ));
                    return;
                }
                let radiance = match light {
                    None => r.radiance,
                    Some(l) => view
                        .get_or_insert_with(|| {
                            FisheyeView::new(
                                &l.calibration,
                                l.world_from_camera,
                                (l.fov_deg / 2.0).to_radians(),
                                r.width,
                                r.height,
                            )
                        })
                        .render(&r.radiance),
                };
                let exposure_micros =
                    (!exposures.is_empty()).then(|| exposures[frames.len() % exposures.len()]);
                let gain_db =
                    (!gains_db.is_empty()).then(|| gains_db[frames.len() % gains_db.len()]);
                let k = (exposure_micros.map_or(1.0, |t| t as f64 / REFERENCE_EXPOSURE_MICROS)
                    * gain_db.map_or(1.0, |g| 10f64.powf(g as f64 / 20.0)))
                    as f32;
                let bytes = radiance
                    .into_iter()
                    .flat_map(|v| response.code_from_radiance(v * k).to_le_bytes())
                    .collect();
                frames.push(Frame {
                    capture_time_micros: r.capture_time_micros,
                    exposure_micros,
                    gain_db,
                    bytes,
                });
            })
            .map_err(|e| format!("{name}: {e}"))?;
    }
    if let Some(p) = problem {
        return Err(p);
    }
    let (width, height) = match (light, size) {
        (_, None) => return Err(format!("{name}: no {what} frames")),
        (Some(l), Some(_)) => (l.calibration.width, l.calibration.height),
        (None, Some(s)) => s,
    };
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
    if let Some(g) = frame.gain_db {
        // SAFETY: as for the exposure.
        unsafe {
            ffi::arv_fake_camera_write_register(
                scene.camera,
                ffi::ARV_FAKE_CAMERA_REGISTER_GAIN_RAW as u32,
                g,
            )
        };
    }
    if scene.hold_until_read {
        // SAFETY: as for the exposure.
        unsafe { hold_after_fill(scene.camera, n, n < last) };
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
    if scene.timestamps == Timestamps::Scene {
        // The agent reads device time 0 as "no timestamp" (and takes the
        // host's clock); 1 ns more keeps a scene's first frame at 0 µs.
        // SAFETY: a valid buffer.
        unsafe { ffi::arv_buffer_set_timestamp(buffer, capture_time_micros * 1000 + 1) };
    }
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

/// glibc's `struct ifaddrs`.
#[repr(C)]
struct IfAddrs {
    next: *mut IfAddrs,
    name: *const c_char,
    flags: c_uint,
    addr: *const SockAddrIn,
    netmask: *const SockAddrIn,
    /// `ifa_broadaddr` (a union with `ifa_dstaddr`).
    broadaddr: *const SockAddrIn,
    data: *mut c_void,
}
const _: () = assert!(std::mem::size_of::<IfAddrs>() == 7 * std::mem::size_of::<usize>());

/// `struct sockaddr_in`, as large as a `struct sockaddr`.
#[repr(C)]
struct SockAddrIn {
    family: u16,
    port_be: u16,
    addr: [u8; 4],
    zero: [u8; 8],
}
const _: () = assert!(std::mem::size_of::<SockAddrIn>() == 16);

const AF_INET: u16 = 2;
/// IFF_UP | IFF_LOOPBACK | IFF_RUNNING.
const LOOPBACK_FLAGS: c_uint = 0x1 | 0x8 | 0x40;

unsafe extern "C" {
    fn dlsym(handle: *mut c_void, symbol: *const c_char) -> *mut c_void;
}

/// The loopback alias the fake is to find among the interfaces: a leaked
/// `IfAddrs` node (0 while there is none).
static LOOPBACK_ALIAS: AtomicUsize = AtomicUsize::new(0);

/// Makes getifaddrs list `address` on loopback (unless an interface has it).
fn add_loopback_alias(address: Ipv4Addr) {
    let sockaddr = |a: [u8; 4]| -> *const SockAddrIn {
        Box::leak(Box::new(SockAddrIn {
            family: AF_INET,
            port_be: 0,
            addr: a,
            zero: [0; 8],
        }))
    };
    let addr = sockaddr(address.octets());
    let node = Box::leak(Box::new(IfAddrs {
        next: std::ptr::null_mut(),
        name: c"lo".as_ptr(),
        flags: LOOPBACK_FLAGS,
        addr,
        netmask: sockaddr([255, 0, 0, 0]),
        // Its own address: the fake then binds no subnet-discovery
        // socket, which loopback has no broadcast address for.
        broadaddr: addr,
        data: std::ptr::null_mut(),
    }));
    LOOPBACK_ALIAS.store(node as *mut IfAddrs as usize, Ordering::SeqCst);
}

/// glibc's getifaddrs, with the loopback alias appended. It interposes on
/// libc's for Aravis (an executable's symbols come first in the dynamic
/// lookup); the alias node is static, so glibc's freeifaddrs, which frees
/// the one block its getifaddrs allocated, never frees it.
///
/// # Safety
/// As getifaddrs(3): `list` points to writable storage for a pointer.
#[unsafe(no_mangle)]
unsafe extern "C" fn getifaddrs(list: *mut *mut IfAddrs) -> c_int {
    type GetIfAddrs = unsafe extern "C" fn(*mut *mut IfAddrs) -> c_int;
    // glibc's RTLD_NEXT: the next object after this one in the lookup order.
    let rtld_next = -1isize as *mut c_void;
    // SAFETY: dlsym with a NUL-terminated name.
    let real = unsafe { dlsym(rtld_next, c"getifaddrs".as_ptr()) };
    if real.is_null() {
        return -1;
    }
    // SAFETY: libc's getifaddrs has this signature.
    let real: GetIfAddrs = unsafe { std::mem::transmute::<*mut c_void, GetIfAddrs>(real) };
    // SAFETY: the caller's `list`, as getifaddrs(3) takes it.
    let status = unsafe { real(list) };
    let alias = LOOPBACK_ALIAS.load(Ordering::SeqCst) as *mut IfAddrs;
    // SAFETY: on success `*list` is glibc's list, each node valid and
    // ours to link on from until freeifaddrs; `alias` is leaked.
    unsafe {
        if status != 0 || alias.is_null() || (*list).is_null() {
            return status;
        }
        let wanted = (*(*alias).addr).addr;
        let mut node = *list;
        loop {
            let a = (*node).addr;
            if !a.is_null() && (*a).family == AF_INET && (*a).addr == wanted {
                return status;
            }
            if (*node).next.is_null() {
                (*node).next = alias;
                return status;
            }
            node = (*node).next;
        }
    }
}

/// How long a held frame waits for the client's read before the next
/// one goes anyway: a frame whose packets were lost is never read. Under
/// the agent's 3 s frame timeout with a frame period to spare.
const HOLD_LIMIT_MICROS: u64 = 2_000_000;
/// [`Hold::seen`] bits: the exposure register was read, the gain's was.
const READ_EXPOSURE: u32 = 1;
const READ_GAIN: u32 = 2;

/// `--hold-until-read`'s state. The fill callback and the interposed
/// register read both run on the fake's one thread (it polls GVCP between
/// frames); atomics only make the static shareable.
struct Hold {
    /// The held camera; null without the hold.
    camera: AtomicPtr<ffi::ArvFakeCamera>,
    /// Which reads release the next frame.
    wanted: AtomicU32,
    /// Which of them came since the held frame was filled.
    seen: AtomicU32,
    /// The held frame's index.
    frame: AtomicUsize,
    /// When it was filled, µs after [`hold_clock`]'s start + 1; 0 while
    /// nothing is held.
    filled_at: AtomicU64,
}

static HOLD: Hold = Hold {
    camera: AtomicPtr::new(std::ptr::null_mut()),
    wanted: AtomicU32::new(0),
    seen: AtomicU32::new(0),
    frame: AtomicUsize::new(0),
    filled_at: AtomicU64::new(0),
};

/// µs since the first call, + 1 (0 is "not held").
fn hold_clock() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_micros() as u64 + 1
}

/// After frame `n` is filled: with `more` to come, the fake waits in
/// software-trigger mode until the client reads this frame's registers
/// ([`held_read`] fires the trigger); after the last, it runs free.
///
/// # Safety
/// `camera` is the live fake camera, on its own thread.
unsafe fn hold_after_fill(camera: *mut ffi::ArvFakeCamera, n: usize, more: bool) {
    let write = |register: i32, value: u32| {
        // SAFETY: the caller's camera.
        unsafe { ffi::arv_fake_camera_write_register(camera, register as u32, value) };
    };
    if more {
        HOLD.seen.store(0, Ordering::SeqCst);
        HOLD.frame.store(n, Ordering::SeqCst);
        HOLD.filled_at.store(hold_clock(), Ordering::SeqCst);
        // TriggerSource 1 is Software (arv_fake_camera_is_in_software_trigger_mode).
        write(ffi::ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOURCE, 1);
        write(ffi::ARV_FAKE_CAMERA_REGISTER_TRIGGER_MODE, 1);
    } else {
        HOLD.filled_at.store(0, Ordering::SeqCst);
        write(ffi::ARV_FAKE_CAMERA_REGISTER_TRIGGER_MODE, 0);
    }
}

/// A read of `size` bytes at `address` of `camera`'s memory: notes the
/// held frame's exposure and gain reads, and fires the software trigger
/// once all wanted came, or once the hold is over its limit. The fake's
/// thread reads the control-privilege register at every frame tick, so
/// the limit is looked at then too.
fn held_read(camera: *mut ffi::ArvFakeCamera, address: u32, size: u32) {
    if camera.is_null() || HOLD.camera.load(Ordering::SeqCst) != camera {
        return;
    }
    let filled_at = HOLD.filled_at.load(Ordering::SeqCst);
    if filled_at == 0 {
        return;
    }
    let end = address as u64 + size as u64;
    let covers = |register: i32| {
        let r = register as u64;
        (address as u64) < r + 4 && r < end
    };
    let mut bits = 0;
    if covers(ffi::ARV_FAKE_CAMERA_REGISTER_EXPOSURE_TIME_US) {
        bits |= READ_EXPOSURE;
    }
    if covers(ffi::ARV_FAKE_CAMERA_REGISTER_GAIN_RAW) {
        bits |= READ_GAIN;
    }
    let wanted = HOLD.wanted.load(Ordering::SeqCst);
    let seen = HOLD.seen.fetch_or(bits, Ordering::SeqCst) | bits;
    let waited = hold_clock().saturating_sub(filled_at);
    let read = seen & wanted == wanted;
    if !read && waited < HOLD_LIMIT_MICROS {
        return;
    }
    HOLD.filled_at.store(0, Ordering::SeqCst);
    if !read {
        eprintln!(
            "rhocap-gige-scene: frame {}: not read within {} s (lost on the way?); the next one goes",
            HOLD.frame.load(Ordering::SeqCst),
            HOLD_LIMIT_MICROS / 1_000_000
        );
    }
    // SAFETY: the held camera, which lives as long as the process; on
    // the fake's thread, which takes the trigger at its next tick.
    unsafe {
        ffi::arv_fake_camera_write_register(
            camera,
            ffi::ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOFTWARE as u32,
            1,
        )
    };
}

/// Calls into [`arv_fake_camera_read_memory`]: the hold checks at start
/// that libaravis's own calls come here.
static INTERPOSED_READS: AtomicUsize = AtomicUsize::new(0);

/// Aravis's register read, with [`held_read`] after it. It interposes on
/// libaravis's own (the fake's GVCP handler and `read_register` call it
/// through the PLT), found with `RTLD_NEXT` as `getifaddrs` finds glibc's.
///
/// # Safety
/// As `arv_fake_camera_read_memory`: `buffer` holds `size` bytes.
#[unsafe(no_mangle)]
unsafe extern "C" fn arv_fake_camera_read_memory(
    camera: *mut ffi::ArvFakeCamera,
    address: u32,
    size: u32,
    buffer: *mut c_void,
) -> glib::ffi::gboolean {
    type ReadMemory =
        unsafe extern "C" fn(*mut ffi::ArvFakeCamera, u32, u32, *mut c_void) -> glib::ffi::gboolean;
    static REAL: AtomicUsize = AtomicUsize::new(0);
    INTERPOSED_READS.fetch_add(1, Ordering::SeqCst);
    let mut real = REAL.load(Ordering::SeqCst);
    if real == 0 {
        // SAFETY: dlsym with RTLD_NEXT and a NUL-terminated name.
        real = unsafe {
            dlsym(
                -1isize as *mut c_void,
                c"arv_fake_camera_read_memory".as_ptr(),
            )
        } as usize;
        if real == 0 {
            return glib::ffi::GFALSE;
        }
        REAL.store(real, Ordering::SeqCst);
    }
    // SAFETY: libaravis's function has this signature.
    let real: ReadMemory = unsafe { std::mem::transmute::<usize, ReadMemory>(real) };
    // SAFETY: the caller's arguments, as the function takes them.
    let ok = unsafe { real(camera, address, size, buffer) };
    held_read(camera, address, size);
    ok
}

fn run() -> Result<(), String> {
    let args = parse_args()?;
    let light = args.light.as_ref();
    let (width, height, frames) = load(
        &args.recording,
        &args.response,
        &args.exposures_micros,
        &args.gains_db,
        light,
    )?;
    let address = args.address;
    // The fake does not report a failed bind: find out first.
    std::net::UdpSocket::bind((address, GVCP_PORT)).map_err(|e| {
        format!("{address}:{GVCP_PORT} (GigE Vision control): cannot bind, another fake camera runs there? {e}")
    })?;
    if address.is_loopback() {
        add_loopback_alias(address);
    }
    let xml_path =
        std::env::temp_dir().join(format!("rhocap-gige-scene-{}.xml", std::process::id()));
    std::fs::write(&xml_path, extended_xml()?)
        .map_err(|e| format!("{}: {e}", xml_path.display()))?;
    let serial = args.serial.clone().unwrap_or_else(|| {
        match light {
            Some(_) => "RHOCAP-LIGHT",
            None => "RHOCAP-SCENE",
        }
        .to_owned()
    });
    let gv = aravis::GvFakeCamera::new_full(
        Some(&address.to_string()),
        Some(&serial),
        Some(&xml_path.to_string_lossy()),
    );
    // Read at construction: not needed any more.
    let _ = std::fs::remove_file(&xml_path);
    if !gv.is_running() {
        return Err(format!(
            "Aravis's GigE Vision fake camera did not start on {address}"
        ));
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
                (
                    ffi::ARV_FAKE_CAMERA_REGISTER_GAIN_RAW,
                    frames[0].gain_db.unwrap_or(0),
                ),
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
        timestamps: args.timestamps,
        period_micros,
        next: AtomicUsize::new(0),
        warned: AtomicBool::new(false),
        hold_until_read: args.hold_until_read,
    }));
    if args.hold_until_read {
        // libaravis's read_register calls read_memory through its PLT
        // (the stock build): else the hold would never see a read.
        let before = INTERPOSED_READS.load(Ordering::SeqCst);
        let mut width_back = 0;
        // SAFETY: the live fake camera and a valid out pointer.
        unsafe {
            ffi::arv_fake_camera_read_register(
                fake.as_ptr(),
                ffi::ARV_FAKE_CAMERA_REGISTER_WIDTH as u32,
                &mut width_back,
            )
        };
        if INTERPOSED_READS.load(Ordering::SeqCst) == before || width_back != width {
            return Err(
                "--hold-until-read: this libaravis reads its registers without arv_fake_camera_read_memory's symbol (built with -Bsymbolic?), so the client's reads cannot be seen".into(),
            );
        }
        let gain = if args.gains_db.is_empty() {
            0
        } else {
            READ_GAIN
        };
        HOLD.wanted.store(READ_EXPOSURE | gain, Ordering::SeqCst);
        HOLD.camera.store(fake.as_ptr(), Ordering::SeqCst);
        // A held camera's frames come at the trigger ticks.
        // SAFETY: the live fake camera.
        unsafe { ffi::arv_fake_camera_set_trigger_frequency(fake.as_ptr(), args.fps) };
    }
    // SAFETY: `fill` matches ArvFakeCameraFillPattern; `scene` is leaked
    // (the callback may run until the process exits).
    unsafe {
        ffi::arv_fake_camera_set_fill_pattern(
            fake.as_ptr(),
            Some(fill),
            scene as *const Scene as *mut c_void,
        )
    };
    let exposures = match (&args.exposures_micros[..], &args.gains_db[..]) {
        ([], _) => String::new(),
        (t, []) => format!(", exposures {t:?} µs"),
        (t, g) => format!(", exposures {t:?} µs, gains {g:?} dB"),
    } + if args.hold_until_read {
        ", each frame held until its exposure is read"
    } else {
        ""
    };
    let what = match light {
        Some(l) => format!(
            "the environment through a {}° lens, light camera",
            l.fov_deg
        ),
        None => "observation camera".to_owned(),
    };
    let clock = match args.timestamps {
        Timestamps::Scene => "the scene's times",
        Timestamps::Camera => "the machine's clock",
    };
    eprintln!(
        "rhocap-gige-scene: serving {n} frames ({width}×{height} RGB12, log {}..{}; {what}) as GigE Vision camera {serial} on {address} at {} fps, stamped with {clock}{exposures}",
        args.response.min_radiance, args.response.max_radiance, args.fps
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
