//! V4L2 cameras. The device part needs the `v4l` feature (its bindings are
//! generated with libclang); without it, or without a device, opening says
//! so plainly. Pixel formats are [`super::pixel`]'s.

use super::{CameraInfo, CameraSource, SourceError};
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

/// Opens a V4L2 capture device for one camera.
pub fn open(path: &Path, camera: CameraInfo) -> Result<Box<dyn CameraSource>, SourceError> {
    if !path.exists() {
        return Err(SourceError::NoDevice {
            path: path.to_owned(),
            hint: no_device_hint(),
        });
    }
    open_device(path, camera)
}

#[cfg(not(feature = "v4l"))]
fn open_device(path: &Path, _camera: CameraInfo) -> Result<Box<dyn CameraSource>, SourceError> {
    Err(SourceError::NotBuilt {
        what: format!("V4L2 device {}", path.display()),
        feature: "v4l",
    })
}

#[cfg(feature = "v4l")]
fn open_device(path: &Path, camera: CameraInfo) -> Result<Box<dyn CameraSource>, SourceError> {
    Ok(Box::new(device::V4l2Source::open(path, camera)?))
}

#[cfg(feature = "v4l")]
mod device {
    use super::super::pixel::PixelFormat;
    use super::super::{CameraInfo, CameraSource, FramePixels, RawFrame, SourceError, SourceItem};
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
    }

    impl std::fmt::Debug for V4l2Source {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("V4l2Source")
                .field("name", &self.name)
                .finish()
        }
    }

    impl V4l2Source {
        pub fn open(path: &Path, camera: CameraInfo) -> Result<Self, SourceError> {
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
            let stream = v4l::io::mmap::Stream::with_buffers(&device, Type::VideoCapture, 4)
                .map_err(open)?;
            Ok(Self {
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
            Ok(Some(SourceItem::Frame(RawFrame {
                role: self.cameras[0].role,
                frame_index: meta.sequence,
                capture_time_micros: micros,
                width: self.width,
                height: self.height,
                pixels: FramePixels::Codes {
                    format: self.format,
                    stride_bytes: self.stride_bytes.max(self.format.row_bytes(self.width)),
                    bytes: buf[..used].to_vec(),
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
        let Err(e) = open(Path::new("/dev/video97"), camera) else {
            panic!("/dev/video97 opened")
        };
        let text = e.to_string();
        assert!(text.starts_with("no V4L2 device /dev/video97"), "{text}");
    }
}
