//! A source's frame → the message that goes on the link: sensor codes are
//! unpacked and linearised, the light camera's fisheye becomes a masked
//! lat-long map in the object frame; frames that are radiance already (a
//! replay) pass through. Tables are built once, per camera, here; the
//! per-frame half-float table and the marker map come from the same
//! unpacked codes.

use crate::linearise::{LineariseError, Lineariser, encode_f16_scaled_fast};
use crate::pose::detect::Gray8;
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
        self.process_frame(frame, false).map(|p| p.message)
    }

    /// The frame as a wire message and, for an observation frame when
    /// `marker_map` is set, the 8-bit map marker detection reads: the same
    /// as [`Gray8::from_rgb`] of the message's decoded radiance, made from
    /// the codes through tables where the frame has them.
    pub fn process_frame(
        &self,
        frame: RawFrame,
        marker_map: bool,
    ) -> Result<Processed, ProcessError> {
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
        let marker_map = marker_map && role == CameraRole::Observation;
        let (width, height, pixels, exposure_scale, valid_mask, gray) = match pixels {
            FramePixels::Radiance {
                pixels,
                exposure_scale,
                valid_mask,
            } => {
                let gray = marker_map
                    .then(|| Gray8::from_rgb(&pixels.to_radiance(exposure_scale), width, height));
                (width, height, pixels, exposure_scale, valid_mask, gray)
            }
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
                let channels = format.channels();
                match &tables.lat_long {
                    // The map reads four pixels a texel: only those are linearised.
                    Some(table) => {
                        let (map, valid) = table.apply_codes(&codes, channels, lineariser.table());
                        let (values, scale) = encode_f16_scaled_fast(&map);
                        (
                            table.width,
                            table.height,
                            PixelsV1::F16 { values },
                            scale,
                            Some(pack_mask(&valid)),
                            None,
                        )
                    }
                    // Codes → half floats in one lookup per value.
                    None => {
                        let f16 = lineariser.f16_table(&codes);
                        let values = f16.rgb(&codes, channels);
                        let gray = marker_map.then(|| {
                            Gray8::from_codes(&codes, channels, &f16.decoded(), width, height)
                        });
                        (
                            width,
                            height,
                            PixelsV1::F16 { values },
                            f16.exposure_scale,
                            None,
                            gray,
                        )
                    }
                }
            }
        };
        let message = match role {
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
        };
        Ok(Processed {
            message,
            marker_map: gray,
        })
    }
}

/// A processed frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Processed {
    pub message: Message,
    /// The observation frame's 8-bit map for marker detection, when asked.
    pub marker_map: Option<Gray8>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linearise::Response;
    use crate::reparam::LatLongTable;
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

    /// What the agent sent before the per-frame tables: unpack, linearise,
    /// repeat mono into RGB, resample (light) and encode the floats.
    fn reference_message(
        cams: &[CameraInfo],
        light: LightMapOptions,
        frame: &RawFrame,
    ) -> (u32, u32, Vec<half::f16>, f32, Option<Vec<u8>>) {
        let FramePixels::Codes {
            format,
            stride_bytes,
            bytes,
        } = &frame.pixels
        else {
            panic!("codes only")
        };
        let c = cams.iter().find(|c| c.role == frame.role).unwrap();
        let lin = Lineariser::new(c.response.as_ref().unwrap()).unwrap();
        let codes = format
            .unpack(bytes, frame.width, frame.height, *stride_bytes)
            .unwrap();
        let linear = lin.apply(&codes, frame.width, frame.height, format.channels());
        let rgb: Vec<f32> = if linear.channels == 3 {
            linear.values
        } else {
            linear.values.iter().flat_map(|v| [*v, *v, *v]).collect()
        };
        match &c.calibration {
            Some(cal) if frame.role == CameraRole::Light => {
                let table = LatLongTable::new(
                    &cal.calibration,
                    glam::DMat3::from_mat4(cal.world_from_camera().unwrap()),
                    light.half_fov_radians,
                    light.width,
                );
                let (map, valid) = table.apply(&rgb);
                let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&map);
                (
                    table.width,
                    table.height,
                    values,
                    scale,
                    Some(pack_mask(&valid)),
                )
            }
            _ => {
                let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&rgb);
                (frame.width, frame.height, values, scale, None)
            }
        }
    }

    fn bits(v: &[half::f16]) -> Vec<u16> {
        v.iter().map(|h| h.to_bits()).collect()
    }

    #[test]
    fn frames_go_out_bit_for_bit_as_before_with_the_stream_s_marker_map() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
        let size = 48u32;
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let fisheye = CalibrationV1 {
            camera: CameraRole::Light,
            calibration: Calibration {
                model: CameraModel::OpenCvFisheye {
                    k1: 0.0,
                    k2: 0.0,
                    k3: 0.0,
                    k4: 0.0,
                },
                ..Calibration::pinhole(size, size, f, f, size as f64 / 2.0, size as f64 / 2.0)
            },
            world_from_camera_rows: Some([
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, -1.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ]),
        };
        let light = LightMapOptions {
            width: 32,
            half_fov_radians: 1.6,
        };
        let linear12 = Response::Linear {
            bits: 12,
            black: 32,
            scale: 0.125,
        };
        for response in [log12(), linear12] {
            let cams = [
                CameraInfo {
                    role: CameraRole::Observation,
                    calibration: None,
                    response: Some(response.clone()),
                },
                CameraInfo {
                    role: CameraRole::Light,
                    calibration: Some(fisheye),
                    response: Some(response.clone()),
                },
            ];
            let p = FrameProcessor::new(&cams, light).unwrap();
            for format in [PixelFormat::Y12, PixelFormat::Rgb12, PixelFormat::Y12Mipi] {
                for role in [CameraRole::Observation, CameraRole::Light] {
                    // Padded rows; codes 0 and 4095 always present, stray high bits.
                    let stride = format.row_bytes(size) + 4;
                    let mut bytes: Vec<u8> =
                        (0..stride * size as usize).map(|_| rng.random()).collect();
                    bytes[..3].fill(0);
                    bytes[stride..stride + 3].fill(0xff);
                    let frame = RawFrame {
                        role,
                        frame_index: 3,
                        capture_time_micros: 7,
                        width: size,
                        height: size,
                        pixels: FramePixels::Codes {
                            format,
                            stride_bytes: stride,
                            bytes,
                        },
                    };
                    let (w, h, values, scale, mask) = reference_message(&cams, light, &frame);
                    let what = format!("{response:?} {format:?} {role:?}");
                    let got = p.process_frame(frame, true).unwrap();
                    let (gw, gh, pixels, gscale, gmask) = match &got.message {
                        Message::ObservationFrameV1(o) => {
                            (o.width, o.height, &o.pixels, o.exposure_scale, None)
                        }
                        Message::EnvironmentFrameV1(e) => (
                            e.width,
                            e.height,
                            &e.pixels,
                            e.exposure_scale,
                            e.valid_mask.clone(),
                        ),
                        m => panic!("{m:?}"),
                    };
                    let PixelsV1::F16 { values: got_values } = pixels else {
                        panic!("{what}: not f16")
                    };
                    assert_eq!((gw, gh), (w, h), "{what}");
                    assert_eq!(gscale.to_bits(), scale.to_bits(), "{what}");
                    assert_eq!(bits(got_values), bits(&values), "{what}");
                    assert_eq!(gmask, mask, "{what}");
                    // The marker map the stream made from the frame on the wire.
                    match role {
                        CameraRole::Observation => {
                            let rgb = pixels.to_radiance(gscale);
                            assert_eq!(
                                got.marker_map,
                                Some(Gray8::from_luminance(
                                    &crate::pose::detect::luminance_of_rgb(&rgb),
                                    w,
                                    h
                                )),
                                "{what}"
                            );
                        }
                        CameraRole::Light => assert_eq!(got.marker_map, None, "{what}"),
                    }
                }
            }
        }
    }

    #[test]
    fn a_replayed_frame_passes_through_with_its_marker_map() {
        let cams = [CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: None,
        }];
        let p = FrameProcessor::new(&cams, LightMapOptions::default()).unwrap();
        let (values, scale) =
            rhocap_shared::radiance::encode_f16_scaled(&[1.0, 2.0, 3.0, 1e6, 1e6, 1e6]);
        let pixels = PixelsV1::F16 { values };
        let got = p
            .process_frame(
                RawFrame {
                    role: CameraRole::Observation,
                    frame_index: 1,
                    capture_time_micros: 2,
                    width: 2,
                    height: 1,
                    pixels: FramePixels::Radiance {
                        pixels: pixels.clone(),
                        exposure_scale: scale,
                        valid_mask: None,
                    },
                },
                true,
            )
            .unwrap();
        let Message::ObservationFrameV1(o) = &got.message else {
            panic!("{:?}", got.message)
        };
        assert_eq!((&o.pixels, o.exposure_scale), (&pixels, scale));
        let gray = got.marker_map.unwrap();
        assert_eq!(gray, Gray8::from_rgb(&pixels.to_radiance(scale), 2, 1));
        assert!(gray.pixels[0] < gray.pixels[1], "{gray:?}");
    }
}
