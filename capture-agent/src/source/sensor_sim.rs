//! A simulated 12-bit linear RGB camera filming a recording's observation
//! frames: the device path (codes on the wire, regions, per-frame
//! exposure) driven by a recorded stream, for tests and link budgets
//! without a device.
//!
//! Each recorded frame of radiance is auto-exposed so that its brightest
//! value lands on [`AUTO_EXPOSURE_TARGET_CODE`], quantised to 12-bit
//! codes (GenICam RGB12), and stamped with the exposure that took it. The
//! agent then treats it as it treats a GenICam RGB12 camera's frame: the
//! response `linear:12:0:1` with the exposure folded into the radiance
//! scale, so radiance = code × 10⁶ / exposure_micros. Light frames and
//! poses pass through as the recording has them; frames that are already
//! codes are refused by name (they were filmed once).

use super::pixel::PixelFormat;
use super::{
    CameraInfo, CameraSource, FrameExposure, FramePixels, RawFrame, SourceError, SourceItem,
};
use crate::linearise::Response;
use rhocap_shared::wire::CameraRole;

/// The code the frame's brightest value is exposed to: headroom under
/// 4095 so no value clips.
pub const AUTO_EXPOSURE_TARGET_CODE: f64 = 3800.0;

const MAX_CODE: f64 = 4095.0;

/// The response every simulated frame is read back with.
pub fn simulated_response() -> Response {
    Response::Linear {
        bits: 12,
        black: 0,
        scale: 1.0,
    }
}

pub struct SimulatedSensor {
    inner: Box<dyn CameraSource>,
    name: String,
    cameras: Vec<CameraInfo>,
}

impl std::fmt::Debug for SimulatedSensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimulatedSensor")
            .field("name", &self.name)
            .finish()
    }
}

impl SimulatedSensor {
    /// Films `inner`'s observation frames; its observation camera gets the
    /// simulated response, the rest is `inner`'s.
    pub fn new(inner: Box<dyn CameraSource>) -> Result<Self, SourceError> {
        let name = format!("{} (simulated RGB12 camera)", inner.name());
        let mut cameras = inner.cameras().to_vec();
        let observation = cameras
            .iter_mut()
            .find(|c| c.role == CameraRole::Observation)
            .ok_or_else(|| SourceError::Format {
                name: name.clone(),
                reason: "it has no observation camera to simulate".into(),
            })?;
        if matches!(observation.response, Some(Response::Recorded { .. })) {
            return Err(SourceError::Format {
                name,
                reason: "its observation frames are sensor codes already; replay it without --simulate-sensor".into(),
            });
        }
        observation.response = Some(simulated_response());
        Ok(Self {
            inner,
            name,
            cameras,
        })
    }
}

impl CameraSource for SimulatedSensor {
    fn name(&self) -> &str {
        &self.name
    }

    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn yields_poses(&self) -> bool {
        self.inner.yields_poses()
    }

    fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
        match self.inner.next_item()? {
            Some(SourceItem::Frame(f)) if f.role == CameraRole::Observation => {
                film(f, &self.name).map(|f| Some(SourceItem::Frame(f)))
            }
            other => Ok(other),
        }
    }
}

/// One recorded frame of radiance as the simulated camera codes it.
fn film(frame: RawFrame, name: &str) -> Result<RawFrame, SourceError> {
    let FramePixels::Radiance {
        pixels,
        exposure_scale,
        ..
    } = &frame.pixels
    else {
        return Err(SourceError::Format {
            name: name.to_owned(),
            reason: format!(
                "observation frame {} is not radiance, so there is nothing to film",
                frame.frame_index
            ),
        });
    };
    let radiance = pixels.to_radiance(*exposure_scale);
    let brightest = radiance
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0f32, f32::max) as f64;
    // A black frame is filmed at the longest exposure that keeps the
    // scale finite: all codes 0, as a camera would give.
    let exposure_seconds = if brightest > 0.0 {
        AUTO_EXPOSURE_TARGET_CODE / brightest
    } else {
        1.0
    };
    let mut bytes = Vec::with_capacity(radiance.len() * 2);
    for v in &radiance {
        // NaN and negatives read as 0, like a sensor's dark pixel.
        let code = (*v as f64 * exposure_seconds).round().clamp(0.0, MAX_CODE) as u16;
        bytes.extend_from_slice(&code.to_le_bytes());
    }
    Ok(RawFrame {
        pixels: FramePixels::Codes {
            format: PixelFormat::Rgb12,
            stride_bytes: PixelFormat::Rgb12.row_bytes(frame.width),
            bytes,
        },
        exposure: Some(FrameExposure {
            exposure_micros: exposure_seconds * 1e6,
            gain: 1.0,
        }),
        ..frame
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::process::{FrameProcessor, ProcessOptions};
    use crate::source::replay::{Pace, ReplaySource};
    use rhocap_shared::wire::Message;

    fn filmed(frames: u32) -> (SimulatedSensor, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.rhorec");
        std::fs::write(&path, crate::source::replay::tests::recording(frames, 1000)).unwrap();
        let replay = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        (SimulatedSensor::new(Box::new(replay)).unwrap(), dir)
    }

    #[test]
    fn observation_frames_become_auto_exposed_rgb12_codes_and_decode_back() {
        let (mut s, _dir) = filmed(2);
        let observation = s
            .cameras()
            .iter()
            .find(|c| c.role == CameraRole::Observation)
            .unwrap();
        assert_eq!(observation.response, Some(simulated_response()));
        let processor = FrameProcessor::new(s.cameras(), &ProcessOptions::default()).unwrap();
        let (mut observations, mut lights, mut poses) = (0, 0, 0);
        while let Some(item) = s.next_item().unwrap() {
            let SourceItem::Frame(f) = item else {
                poses += 1;
                continue;
            };
            if f.role == CameraRole::Light {
                assert!(matches!(f.pixels, FramePixels::Radiance { .. }));
                lights += 1;
                continue;
            }
            observations += 1;
            let FramePixels::Codes { format, bytes, .. } = &f.pixels else {
                panic!("not codes: {:?}", f.pixels);
            };
            assert_eq!(*format, PixelFormat::Rgb12);
            // Every recorded value is the same: all at the target code.
            assert!(
                bytes
                    .chunks(2)
                    .all(|c| u16::from_le_bytes([c[0], c[1]]) == 3800),
                "{bytes:?}"
            );
            let Message::ObservationFrameV2(m) = processor.process(f).unwrap() else {
                panic!("not a frame of codes");
            };
            // The host's decode: the sent table's entry × scale gives the radiance back.
            let table = processor
                .sensor_response(CameraRole::Observation)
                .unwrap()
                .radiance_per_code;
            let radiance = table[3800] * m.radiance_scale;
            // The recording's 0.5 at exposure scale 2.
            assert!((radiance - 1.0).abs() < 1e-6, "{radiance}");
        }
        assert_eq!((observations, lights, poses), (2, 2, 2));
    }

    #[test]
    fn a_black_frame_and_bad_values_film_as_code_zero_with_a_finite_exposure() {
        let frame = RawFrame {
            role: CameraRole::Observation,
            frame_index: 7,
            capture_time_micros: 0,
            width: 2,
            height: 1,
            pixels: FramePixels::Radiance {
                pixels: rhocap_shared::wire::PixelsV1::F32 {
                    values: vec![0.0, f32::NAN, -1.0, 0.0, 0.0, 0.0],
                },
                exposure_scale: 1.0,
                valid_mask: None,
            },
            exposure: None,
        };
        let f = film(frame, "t").unwrap();
        let FramePixels::Codes { bytes, .. } = &f.pixels else {
            panic!()
        };
        assert!(bytes.iter().all(|b| *b == 0));
        assert!(f.exposure.unwrap().radiance_scale().is_some());
    }

    #[test]
    fn a_frame_of_codes_is_refused_by_name() {
        let (s, _dir) = filmed(1);
        let mut frame = RawFrame::packed(CameraRole::Observation, PixelFormat::Grey, 1, 1, vec![1]);
        frame.frame_index = 3;
        let e = film(frame, s.name()).unwrap_err().to_string();
        assert!(
            e.contains("simulated RGB12") && e.contains("frame 3"),
            "{e}"
        );
    }
}
