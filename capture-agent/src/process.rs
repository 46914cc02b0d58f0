//! A source's frame → the message that goes on the link: sensor codes are
//! unpacked and linearised, the light camera's fisheye becomes a masked
//! lat-long map in the object frame; frames that are radiance already (a
//! replay) pass through. Tables are built once, per camera, here.

use crate::linearise::{LineariseError, Lineariser};
use crate::reparam::LatLongTable;
use crate::source::{CameraInfo, FramePixels, RawFrame};
use rhocap_shared::wire::{
    CameraRole, EnvironmentFrameV1, Message, ObservationFrameV1, PixelsV1, pack_mask,
};

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("{role:?} camera: {reason}")]
    Setup { role: CameraRole, reason: String },
    #[error("{role:?} frame {frame_index}: {source}")]
    Frame {
        role: CameraRole,
        frame_index: u32,
        #[source]
        source: LineariseError,
    },
    #[error("{role:?} frame {frame_index}: {reason}")]
    Mismatch {
        role: CameraRole,
        frame_index: u32,
        reason: String,
    },
}

/// The light camera's lat-long map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LightMapOptions {
    /// Map width (height is half); the wire default is 256×128.
    pub width: u32,
    /// The lens's field of view from its axis.
    pub half_fov_radians: f64,
}

impl Default for LightMapOptions {
    fn default() -> Self {
        Self {
            width: crate::reparam::DEFAULT_WIDTH,
            half_fov_radians: 95f64.to_radians(),
        }
    }
}

#[derive(Debug)]
struct CameraTables {
    role: CameraRole,
    lineariser: Option<Lineariser>,
    lat_long: Option<LatLongTable>,
}

#[derive(Debug)]
pub struct FrameProcessor {
    cameras: Vec<CameraTables>,
}

impl FrameProcessor {
    pub fn new(cameras: &[CameraInfo], light: LightMapOptions) -> Result<Self, ProcessError> {
        let mut tables = Vec::new();
        for c in cameras {
            let setup = |reason: String| ProcessError::Setup {
                role: c.role,
                reason,
            };
            let lineariser = c
                .response
                .as_ref()
                .map(Lineariser::new)
                .transpose()
                .map_err(|e| setup(e.to_string()))?;
            // A light camera that delivers codes delivers a fisheye image.
            let lat_long = match (c.role, &lineariser) {
                (CameraRole::Light, Some(_)) => {
                    let cal = c.calibration.as_ref().ok_or_else(|| {
                        setup("a light camera needs a calibration for its lat-long table".into())
                    })?;
                    let world_from_camera = cal.world_from_camera().ok_or_else(|| {
                        setup("a light camera needs its world_from_camera placement".into())
                    })?;
                    Some(LatLongTable::new(
                        &cal.calibration,
                        glam::DMat3::from_mat4(world_from_camera),
                        light.half_fov_radians,
                        light.width,
                    ))
                }
                _ => None,
            };
            tables.push(CameraTables {
                role: c.role,
                lineariser,
                lat_long,
            });
        }
        Ok(Self { cameras: tables })
    }

    /// The frame as a wire message.
    pub fn process(&self, frame: RawFrame) -> Result<Message, ProcessError> {
        let RawFrame {
            role,
            frame_index,
            capture_time_micros,
            width,
            height,
            pixels,
        } = frame;
        let mismatch = |reason: String| ProcessError::Mismatch {
            role,
            frame_index,
            reason,
        };
        let (width, height, pixels, exposure_scale, valid_mask) = match pixels {
            FramePixels::Radiance {
                pixels,
                exposure_scale,
                valid_mask,
            } => (width, height, pixels, exposure_scale, valid_mask),
            FramePixels::Codes {
                format,
                stride_bytes,
                bytes,
            } => {
                let tables = self
                    .cameras
                    .iter()
                    .find(|c| c.role == role)
                    .ok_or_else(|| mismatch("no such camera in this source".into()))?;
                let lineariser = tables
                    .lineariser
                    .as_ref()
                    .ok_or_else(|| mismatch("the camera has no response model".into()))?;
                let codes =
                    format
                        .unpack(&bytes, width, height, stride_bytes)
                        .map_err(|source| ProcessError::Frame {
                            role,
                            frame_index,
                            source,
                        })?;
                let linear = lineariser.apply(&codes, width, height, format.channels());
                let rgb = to_rgb(linear.values, linear.channels);
                match &tables.lat_long {
                    Some(table) => {
                        let (map, valid) = table.apply(&rgb);
                        let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&map);
                        (
                            table.width,
                            table.height,
                            PixelsV1::F16 { values },
                            scale,
                            Some(pack_mask(&valid)),
                        )
                    }
                    None => {
                        let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&rgb);
                        (width, height, PixelsV1::F16 { values }, scale, None)
                    }
                }
            }
        };
        Ok(match role {
            CameraRole::Light => Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index,
                capture_time_micros,
                width,
                height,
                pixels,
                exposure_scale,
                valid_mask,
            }),
            CameraRole::Observation => Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index,
                capture_time_micros,
                width,
                height,
                pixels,
                exposure_scale,
            }),
        })
    }
}

/// Mono values repeated into R, G, B (the wire carries RGB).
fn to_rgb(values: Vec<f32>, channels: u32) -> Vec<f32> {
    if channels == 3 {
        values
    } else {
        values.iter().flat_map(|v| [*v, *v, *v]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linearise::Response;
    use crate::source::pixel::PixelFormat;
    use rhocap_shared::camera::{Calibration, CameraModel};
    use rhocap_shared::radiance::LogResponse;
    use rhocap_shared::wire::CalibrationV1;

    fn log12() -> Response {
        Response::Log(LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        })
    }

    #[test]
    fn observation_codes_become_scaled_half_floats() {
        let cams = [CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: Some(log12()),
        }];
        let p = FrameProcessor::new(&cams, LightMapOptions::default()).unwrap();
        // Y12 codes 0, 2048, 4095: 1e-3, ~1e3, 1e9 (the sun) in one frame.
        let bytes = [0x00, 0x00, 0x00, 0x08, 0xff, 0x0f];
        let m = p
            .process(RawFrame {
                role: CameraRole::Observation,
                frame_index: 5,
                capture_time_micros: 99,
                width: 3,
                height: 1,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Y12,
                    stride_bytes: 6,
                    bytes: bytes.to_vec(),
                },
            })
            .unwrap();
        let Message::ObservationFrameV1(o) = m else {
            panic!("{m:?}")
        };
        o.validate().unwrap();
        let r = o.pixels.to_radiance(o.exposure_scale);
        assert_eq!(r.len(), 9);
        assert!((r[8] / 1e9 - 1.0).abs() < 2e-3, "{}", r[8]);
        assert!((r[3] / 1e3 - 1.0).abs() < 0.01, "{}", r[3]);
        assert_eq!((o.frame_index, o.capture_time_micros), (5, 99));
        // A short buffer names the camera and the frame.
        let e = p
            .process(RawFrame {
                role: CameraRole::Observation,
                frame_index: 6,
                capture_time_micros: 0,
                width: 3,
                height: 1,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Y12,
                    stride_bytes: 6,
                    bytes: vec![0; 4],
                },
            })
            .unwrap_err();
        assert!(e.to_string().starts_with("Observation frame 6"), "{e}");
    }

    #[test]
    fn a_fisheye_light_frame_becomes_a_masked_lat_long_map() {
        let size = 64;
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let cal = Calibration {
            model: CameraModel::OpenCvFisheye {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0,
            },
            ..Calibration::pinhole(size, size, f, f, size as f64 / 2.0, size as f64 / 2.0)
        };
        // Looking straight up: camera −z → world +y.
        let rows = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let cams = [CameraInfo {
            role: CameraRole::Light,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Light,
                calibration: cal,
                world_from_camera_rows: Some(rows),
            }),
            response: Some(Response::Linear {
                bits: 8,
                black: 0,
                scale: 2.0,
            }),
        }];
        let p = FrameProcessor::new(
            &cams,
            LightMapOptions {
                width: 32,
                half_fov_radians: std::f64::consts::FRAC_PI_2,
            },
        )
        .unwrap();
        let m = p
            .process(RawFrame {
                role: CameraRole::Light,
                frame_index: 0,
                capture_time_micros: 0,
                width: size,
                height: size,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Grey,
                    stride_bytes: size as usize,
                    bytes: vec![100; (size * size) as usize],
                },
            })
            .unwrap();
        let Message::EnvironmentFrameV1(e) = m else {
            panic!("{m:?}")
        };
        e.validate().unwrap();
        assert_eq!((e.width, e.height), (32, 16));
        // The top row is seen (radiance 200), the bottom row masked.
        assert!(e.is_texel_valid(0, 0) && !e.is_texel_valid(0, 15));
        let r = e.pixels.to_radiance(e.exposure_scale);
        assert!((r[0] - 200.0).abs() < 0.5, "{}", r[0]);
        // Without a placement the table cannot be built.
        let mut no_pose = cams.clone();
        no_pose[0]
            .calibration
            .as_mut()
            .unwrap()
            .world_from_camera_rows = None;
        let e = FrameProcessor::new(&no_pose, LightMapOptions::default()).unwrap_err();
        assert!(e.to_string().contains("world_from_camera"), "{e}");
    }
}
