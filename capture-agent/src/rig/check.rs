//! `rhocap-agent check`: every camera of a rig opened on its own, one
//! frame grabbed, and per camera what is right and what is wrong, each
//! problem naming the rig file and the field to change.

use super::{Rig, RigCamera, role_name};
use crate::linearise::{Lineariser, Response};
use crate::reparam::LatLongTable;
use crate::source::replay::Pace;
use crate::source::{ExposureSetting, FramePixels, RawFrame, SourceItem};
use glam::DVec3;
use rhocap_shared::wire::CameraRole;
use std::fmt;
use std::path::PathBuf;

/// More than this share of saturated pixels is a problem: whatever is
/// saturated has no radiance, only a lower bound.
pub const MAX_SATURATED_SHARE: f64 = 0.02;

/// One finding about one camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Finding {
    pub ok: bool,
    /// What was looked at: `opened`, `frame size`, `pixel format`, …
    pub what: &'static str,
    /// The field to change, for a problem (`cameras[1].calibration`).
    pub field: Option<String>,
    pub text: String,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CameraReport {
    pub index: usize,
    pub role: CameraRole,
    pub source: String,
    pub findings: Vec<Finding>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CheckReport {
    pub file: PathBuf,
    pub cameras: Vec<CameraReport>,
}

impl CheckReport {
    /// The findings that are problems.
    pub fn problems(&self) -> impl Iterator<Item = &Finding> {
        self.cameras
            .iter()
            .flat_map(|c| &c.findings)
            .filter(|f| !f.ok)
    }
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for c in &self.cameras {
            writeln!(
                f,
                "cameras[{}]: {} camera, {}",
                c.index,
                role_name(c.role),
                c.source
            )?;
            for x in &c.findings {
                match (&x.field, x.ok) {
                    (Some(field), false) => writeln!(
                        f,
                        "  WRONG {:<13} {}: {field}: {}",
                        x.what,
                        self.file.display(),
                        x.text
                    )?,
                    (_, ok) => writeln!(
                        f,
                        "  {} {:<13} {}",
                        if ok { "ok   " } else { "WRONG" },
                        x.what,
                        x.text
                    )?,
                }
            }
        }
        let n = self.problems().count();
        if n == 0 {
            writeln!(f, "{}: every camera is ready", self.file.display())
        } else {
            writeln!(
                f,
                "{}: {n} problem{}",
                self.file.display(),
                if n == 1 { "" } else { "s" }
            )
        }
    }
}

/// Checks every camera of `rig` (each opened alone, one frame grabbed).
pub fn check(rig: &Rig) -> CheckReport {
    CheckReport {
        file: rig.path.clone(),
        cameras: rig.cameras.iter().map(|c| check_camera(rig, c)).collect(),
    }
}

struct Findings<'a> {
    camera: &'a RigCamera,
    list: Vec<Finding>,
}

impl Findings<'_> {
    fn ok(&mut self, what: &'static str, text: impl Into<String>) {
        self.list.push(Finding {
            ok: true,
            what,
            field: None,
            text: text.into(),
        });
    }

    fn wrong(&mut self, what: &'static str, field: &str, text: impl Into<String>) {
        self.list.push(Finding {
            ok: false,
            what,
            field: Some(self.camera.field(field)),
            text: text.into(),
        });
    }
}

fn check_camera(rig: &Rig, camera: &RigCamera) -> CameraReport {
    let mut f = Findings {
        camera,
        list: Vec::new(),
    };
    let source = match &camera.source {
        crate::source::SourceSpec::Replay(p) => format!("replay:{}", p.display()),
        crate::source::SourceSpec::V4l2(p) => format!("v4l2:{}", p.display()),
        crate::source::SourceSpec::Aravis(id) => format!("aravis:{id}"),
    };
    grab_and_check(rig, camera, &mut f);
    CameraReport {
        index: camera.index,
        role: camera.role,
        source,
        findings: f.list,
    }
}

fn grab_and_check(rig: &Rig, camera: &RigCamera, f: &mut Findings<'_>) {
    let mut source = match camera.open(&rig.path, Pace::AsFastAsPossible) {
        Ok(s) => s,
        Err(e) => {
            // The field the open named (source, exposure, pixel_format).
            let field = e
                .field
                .rsplit_once('.')
                .map_or("source", |(_, k)| k)
                .to_owned();
            f.wrong("opened", &field, e.reason);
            return;
        }
    };
    f.ok("opened", source.name().to_owned());
    let frame = loop {
        match source.next_item() {
            Ok(Some(SourceItem::Frame(frame))) => break frame,
            Ok(Some(SourceItem::Pose(_))) => continue,
            Ok(None) => {
                f.wrong("frame", "source", "the source ended before its first frame");
                return;
            }
            Err(e) => {
                f.wrong("frame", "source", format!("no frame: {e}"));
                return;
            }
        }
    };
    if camera.is_replay() {
        check_replayed(camera, &frame, f);
    } else {
        check_device(rig, camera, &frame, f);
    }
}

fn check_replayed(camera: &RigCamera, frame: &RawFrame, f: &mut Findings<'_>) {
    let size = format!("{}×{}", frame.width, frame.height);
    match (camera.role, &camera.calibration) {
        (CameraRole::Light, _) => f.ok(
            "frame size",
            format!("{size} lat-long map (replayed; no lens to calibrate)"),
        ),
        (CameraRole::Observation, Some((path, c))) => {
            if (c.width, c.height) == (frame.width, frame.height) {
                f.ok("frame size", format!("{size}, as the calibration"));
            } else {
                f.wrong(
                    "frame size",
                    "calibration",
                    format!(
                        "{}: {}×{}, but the frames are {size}",
                        path.display(),
                        c.width,
                        c.height
                    ),
                );
            }
        }
        (CameraRole::Observation, None) => f.ok(
            "frame size",
            format!("{size} (the recording's own calibration is sent)"),
        ),
    }
    if let FramePixels::Recorded(o) = &frame.pixels {
        f.ok(
            "pixel format",
            format!(
                "sensor codes, {} channel(s) (replayed as recorded, with the recorded sensor response)",
                o.channels
            ),
        );
        f.ok("exposure", "recorded in the frame's radiance scale");
        return;
    }
    f.ok("pixel format", "radiance (replayed)");
    f.ok("exposure", "replayed radiance: nothing to fold in");
    if let FramePixels::Radiance {
        pixels,
        exposure_scale,
        ..
    } = &frame.pixels
    {
        let r = pixels.to_radiance(*exposure_scale);
        let top = r.iter().fold(0f32, |a, v| a.max(*v));
        if top > 0.0 {
            f.ok("levels", format!("largest radiance {top:.3e}"));
        } else {
            f.wrong("levels", "source", "the frame is all black");
        }
    }
}

fn check_device(rig: &Rig, camera: &RigCamera, frame: &RawFrame, f: &mut Findings<'_>) {
    let size = format!("{}×{}", frame.width, frame.height);
    if let Some((path, c)) = &camera.calibration {
        if (c.width, c.height) == (frame.width, frame.height) {
            f.ok("frame size", format!("{size}, as the calibration"));
        } else {
            f.wrong(
                "frame size",
                "calibration",
                format!(
                    "{}: {}×{}, but the camera delivers {size}",
                    path.display(),
                    c.width,
                    c.height
                ),
            );
        }
    }
    let FramePixels::Codes {
        format,
        stride_bytes,
        bytes,
    } = &frame.pixels
    else {
        f.ok("pixel format", "radiance");
        return;
    };
    // A recording's table (a replay) has no bits: checked in check_replayed.
    let response_bits = camera.response.as_ref().and_then(Response::bits);
    match (&camera.pixel_format, response_bits) {
        (_, Some(bits)) if bits != format.code_bits() => f.wrong(
            "pixel format",
            "response",
            format!(
                "{} delivers {}-bit codes, the response is for {bits} bits",
                format.name(),
                format.code_bits()
            ),
        ),
        (Some(want), _)
            if matches!(camera.source, crate::source::SourceSpec::V4l2(_))
                && super::fourcc_format(want) != Some(*format) =>
        {
            f.wrong(
                "pixel format",
                "pixel_format",
                format!(
                    "the device delivers {}, not {want} (set it with v4l2-ctl --set-fmt-video)",
                    format.name()
                ),
            )
        }
        _ => f.ok(
            "pixel format",
            format!("{} ({}-bit codes)", format.name(), format.code_bits()),
        ),
    }
    match (camera.exposure, frame.exposure) {
        (None, _) => f.ok(
            "exposure",
            "not given: radiance is the response's, not divided by exposure × gain",
        ),
        (Some(ExposureSetting::Fixed(e)), _) => f.ok(
            "exposure",
            format!(
                "fixed {} µs × gain {} (stated, not read from the camera)",
                e.exposure_micros, e.gain
            ),
        ),
        (Some(ExposureSetting::PerFrame { .. }), Some(e)) => f.ok(
            "exposure",
            format!(
                "read {} µs × gain {:.4}: radiance × {:.4e}",
                e.exposure_micros,
                e.gain,
                e.radiance_scale().unwrap_or(f32::NAN)
            ),
        ),
        (Some(ExposureSetting::PerFrame { .. }), None) => f.wrong(
            "exposure",
            "exposure",
            "per-frame, but the frame came without a reading",
        ),
    }
    levels(camera, *format, frame, *stride_bytes, bytes, f);
    if camera.role == CameraRole::Light {
        placement(rig, camera, f);
    }
}

fn levels(
    camera: &RigCamera,
    format: crate::source::pixel::PixelFormat,
    frame: &RawFrame,
    stride_bytes: usize,
    bytes: &[u8],
    f: &mut Findings<'_>,
) {
    let codes = match format.unpack(bytes, frame.width, frame.height, stride_bytes) {
        Ok(c) => c,
        Err(e) => {
            f.wrong(
                "levels",
                "pixel_format",
                format!("cannot unpack the frame: {e}"),
            );
            return;
        }
    };
    let Some(lineariser) = camera
        .response
        .as_ref()
        .and_then(|r| Lineariser::new(r).ok())
    else {
        return;
    };
    let top = lineariser.max_code();
    let black = match camera.response {
        Some(Response::Linear { black, .. }) => black,
        _ => 0,
    };
    let n = codes.len().max(1) as f64;
    let saturated = codes.iter().filter(|&&c| c >= top).count() as f64 / n;
    if codes.iter().all(|&c| c <= black) {
        f.wrong(
            "levels",
            "exposure",
            format!("the frame is all black (every code ≤ {black}): lens cap, or far too short an exposure"),
        );
    } else if saturated > MAX_SATURATED_SHARE {
        f.wrong(
            "levels",
            "exposure",
            format!(
                "{:.1} % of the codes are saturated (at most {:.0} %): shorten the exposure",
                saturated * 100.0,
                MAX_SATURATED_SHARE * 100.0
            ),
        );
    } else {
        f.ok(
            "levels",
            format!(
                "{:.2} % saturated, codes {}..{}",
                saturated * 100.0,
                codes.iter().min().copied().unwrap_or(0),
                codes.iter().max().copied().unwrap_or(0)
            ),
        );
    }
}

fn placement(rig: &Rig, camera: &RigCamera, f: &mut Findings<'_>) {
    let (Some(r), Some(fov), Some((_, cal))) = (
        camera.world_from_camera,
        camera.fov_deg,
        &camera.calibration,
    ) else {
        return;
    };
    // The camera looks along its −z (OpenGL axes).
    let axis = r * DVec3::NEG_Z;
    f.ok(
        "placement",
        format!(
            "looks along world ({:.3}, {:.3}, {:.3})",
            axis.x, axis.y, axis.z
        ),
    );
    let o = rig.light_options(crate::reparam::DEFAULT_WIDTH);
    let coverage = LatLongTable::new(cal, r, o.half_fov_radians, o.width).coverage();
    if coverage > 0.0 {
        f.ok(
            "field of view",
            format!(
                "{fov}°: the lat-long map sees {:.1} % of the sphere",
                coverage * 100.0
            ),
        );
    } else {
        f.wrong(
            "field of view",
            "fov_deg",
            format!("{fov}°: through this calibration the lens sees nothing of the sphere"),
        );
    }
}
