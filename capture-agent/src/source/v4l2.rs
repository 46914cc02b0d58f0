//! V4L2 cameras. The device part needs the `v4l` feature (its bindings are
//! generated with libclang); without it, or without a device, opening says
//! so plainly. Pixel formats are [`super::pixel`]'s.

use super::{CameraInfo, CameraSource, ExposureSetting, SourceError};
use std::path::Path;

/// Why no device: this machine may have no V4L2 at all.
fn no_device_hint() -> &'static str {
    let any = std::fs::read_dir("/dev").is_ok_and(|d| {
        d.filter_map(Result::ok)
            .any(|e| e.file_name().to_string_lossy().starts_with("video"))
    });
    if any {
        ""
    } else {
        " (this machine has no /dev/video* at all: no V4L2 driver is loaded)"
    }
}

/// The V4L2 control `exposure_time_absolute` (V4L2_CID_EXPOSURE_ABSOLUTE),
/// in units of 100 µs.
pub const EXPOSURE_TIME_ABSOLUTE: u32 = 0x009a_0902;

/// Opens a V4L2 capture device for one camera; with
/// [`ExposureSetting::PerFrame`], every frame carries the device's
/// `exposure_time_absolute` (read after the frame) and the rig's gain.
pub fn open(
    path: &Path,
    camera: CameraInfo,
    exposure: Option<ExposureSetting>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    if !path.exists() {
        return Err(SourceError::NoDevice {
            path: path.to_owned(),
            hint: no_device_hint(),
        });
    }
    open_device(path, camera, exposure)
}

#[cfg(not(feature = "v4l"))]
fn open_device(
    path: &Path,
    _camera: CameraInfo,
    _exposure: Option<ExposureSetting>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    Err(SourceError::NotBuilt {
        what: format!("V4L2 device {}", path.display()),
        feature: "v4l",
    })
}

#[cfg(feature = "v4l")]
fn open_device(
    path: &Path,
    camera: CameraInfo,
    exposure: Option<ExposureSetting>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    let per_frame_gain = match exposure {
        Some(ExposureSetting::PerFrame { gain, .. }) => Some(gain),
        _ => None,
    };
    Ok(Box::new(device::V4l2Source::open(
        path,
        camera,
        per_frame_gain,
    )?))
}

#[cfg(feature = "v4l")]
mod device {
    use super::super::pixel::PixelFormat;
    use super::super::{
        CameraInfo, CameraSource, FrameExposure, FramePixels, RawFrame, SourceError, SourceItem,
    };
    use std::path::Path;
    use v4l::buffer::Type;
    use v4l::io::traits::CaptureStream as _;
    use v4l::video::Capture as _;

    pub struct V4l2Source {
        name: String,
        cameras: Vec<CameraInfo>,
        // The stream borrows the device's buffers; it is dropped first.
        stream: v4l::io::mmap::Stream<'static>,
        _device: v4l::Device,
        format: PixelFormat,
        width: u32,
        height: u32,
        stride_bytes: usize,
        frames: u64,
        /// Per-frame exposure: the gain factor stated beside the device's
        /// exposure time, and the last reading (kept when one fails).
        per_frame_gain: Option<f64>,
        last_exposure: Option<FrameExposure>,
    }

    impl std::fmt::Debug for V4l2Source {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("V4l2Source")
                .field("name", &self.name)
                .finish()
        }
    }

    impl V4l2Source {
        pub fn open(
            path: &Path,
            camera: CameraInfo,
            per_frame_gain: Option<f64>,
        ) -> Result<Self, SourceError> {
            let name = format!("v4l2:{}", path.display());
            let open = |e: std::io::Error| SourceError::Open {
                name: name.clone(),
                reason: e.to_string(),
            };
            let device = v4l::Device::with_path(path).map_err(open)?;
            let fmt = device.format().map_err(open)?;
            let format = PixelFormat::from_fourcc(&fmt.fourcc.repr).ok_or_else(|| {
                SourceError::Format {
                    name: name.clone(),
                    reason: format!(
                        "pixel format {} is not one the agent reads (GREY, Y16, Y12, Y12P, YUYV, RGB3)",
                        String::from_utf8_lossy(&fmt.fourcc.repr)
                    ),
                }
            })?;
            // Refused now, not at the first frame, where it cannot be read.
            let last_exposure = per_frame_gain
                .map(|gain| {
                    read_exposure(&device, gain).map_err(|reason| SourceError::Exposure {
                        name: name.clone(),
                        reason,
                    })
                })
                .transpose()?;
            let stream = v4l::io::mmap::Stream::with_buffers(&device, Type::VideoCapture, 4)
                .map_err(open)?;
            Ok(Self {
                per_frame_gain,
                last_exposure,
                name,
                cameras: vec![camera],
                stream,
                _device: device,
                format,
                width: fmt.width,
                height: fmt.height,
                stride_bytes: fmt.stride as usize,
                frames: 0,
            })
        }
    }

    /// `exposure_time_absolute` (100 µs units) and the stated gain.
    fn read_exposure(device: &v4l::Device, gain: f64) -> Result<FrameExposure, String> {
        let c = device
            .control(super::EXPOSURE_TIME_ABSOLUTE)
            .map_err(|e| format!("exposure_time_absolute: {e}"))?;
        match c.value {
            v4l::control::Value::Integer(v) if v > 0 => Ok(FrameExposure {
                exposure_micros: v as f64 * 100.0,
                gain,
            }),
            v => Err(format!(
                "exposure_time_absolute reads {v:?}, not a positive time"
            )),
        }
    }

    impl CameraSource for V4l2Source {
        fn name(&self) -> &str {
            &self.name
        }

        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }

        fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
            let (buf, meta) = self.stream.next().map_err(|e| SourceError::Lost {
                name: self.name.clone(),
                frames: self.frames,
                reason: e.to_string(),
            })?;
            self.frames += 1;
            let micros = meta.timestamp.sec as u64 * 1_000_000 + meta.timestamp.usec as u64;
            let used = (meta.bytesused as usize).min(buf.len());
            let bytes = buf[..used].to_vec();
            // Read after the frame: an auto-exposure change lands on the
            // frame it was read with, at worst one frame late.
            if let Some(gain) = self.per_frame_gain {
                match read_exposure(&self._device, gain) {
                    Ok(e) => self.last_exposure = Some(e),
                    Err(e) => tracing::warn!(
                        "{}: frame {}: {e}; the last exposure is used",
                        self.name,
                        meta.sequence
                    ),
                }
            }
            Ok(Some(SourceItem::Frame(RawFrame {
                role: self.cameras[0].role,
                frame_index: meta.sequence,
                capture_time_micros: micros,
                exposure: self.last_exposure,
                width: self.width,
                height: self.height,
                pixels: FramePixels::Codes {
                    format: self.format,
                    stride_bytes: self.stride_bytes.max(self.format.row_bytes(self.width)),
                    bytes,
                },
            })))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::wire::CameraRole;

    #[test]
    fn a_missing_device_is_named() {
        let camera = CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: None,
        };
        let Err(e) = open(Path::new("/dev/video97"), camera, None) else {
            panic!("/dev/video97 opened")
        };
        let text = e.to_string();
        assert!(text.starts_with("no V4L2 device /dev/video97"), "{text}");
    }
}
