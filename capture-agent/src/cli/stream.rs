//! `rhocap-agent stream`: a camera source (or several, merged) to the host
//! over TCP or serial, optionally tracking the observation camera's markers.

use clap::ValueEnum;
use rhocap_agent::calibrate::file::read_calibration;
use rhocap_agent::linearise::Response;
use rhocap_agent::link::queue::QueueLimits;
use rhocap_agent::link::secure::{SecureTransport, read_key_file};
use rhocap_agent::link::stream::{StreamOptions, stream};
use rhocap_agent::link::transport::{SerialTransport, TcpTransport, Transport};
use rhocap_agent::process::{LightMapOptions, ObjectBounds, RegionOptions, WireFormat};
use rhocap_agent::rig::{LinkTo, Rig};
use rhocap_agent::source::replay::{Pace, ReplaySource};
use rhocap_agent::source::sensor_sim::SimulatedSensor;
use rhocap_agent::source::{CameraInfo, CameraSource, ExposureSetting, GainUnit, SourceSpec};
use rhocap_shared::secure::LinkKey;
use rhocap_shared::wire::{CalibrationV1, CameraRole};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum PaceArg {
    /// At the recorded capture times (times --speed).
    Timestamps,
    /// As fast as the agent can read.
    Max,
}

/// How a device's exposure is known (a rig's `exposure` mode).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ExposureArg {
    /// Read from the camera with every frame (GenICam `ExposureTime` and
    /// `Gain` in dB, V4L2 `exposure_time_absolute` with gain 1) and folded
    /// into the frame's radiance scale.
    PerFrame,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum RoleArg {
    Light,
    Observation,
}

#[derive(Debug, clap::Args)]
pub struct StreamArgs {
    /// replay:RECORDING (from `rhocap record` or --record), v4l2:/dev/videoN,
    /// or aravis:ID (aravis:fake is Aravis's fake GenICam camera). Given
    /// more than once, the sources are merged in capture-time order: each
    /// camera (and the poses) from the first source that has it.
    #[arg(long, required_unless_present = "rig", conflicts_with = "rig")]
    source: Vec<SourceSpec>,
    /// Every camera from a rig file (docs/rig-file.md): each its own source,
    /// role, pixel format, calibration, response and exposure. The flags
    /// the rig also says (--source, --role, --calibration, --response,
    /// --pixel-format; --markers and the link when the rig names them) are
    /// refused beside it, never silently overridden.
    #[arg(long, value_name = "RIG.toml")]
    rig: Option<PathBuf>,
    /// How a replay is paced.
    #[arg(long, value_enum, default_value_t = PaceArg::Timestamps)]
    pace: PaceArg,
    /// Replay this many times faster than recorded (with --pace timestamps).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// The host's `rhocap live` listener.
    #[arg(long, value_name = "HOST:PORT", conflicts_with = "serial")]
    tcp: Option<String>,
    /// A serial device to the host.
    #[arg(long, value_name = "DEV")]
    serial: Option<String>,
    /// The serial link's baud rate [default: 115200].
    #[arg(long)]
    baud: Option<u32>,
    /// Authenticate and encrypt the link with this key file (the host's
    /// `rhocap live --key FILE --pair` makes one; copy it here).
    #[arg(long, value_name = "FILE")]
    key: Option<PathBuf>,
    /// Also record every captured message (before any drop) to this file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Observation frames that may wait for the link; beyond, the oldest is dropped.
    #[arg(long, default_value_t = 4)]
    queue_frames: usize,
    /// Light frames that may wait; beyond, the oldest is dropped (never the newest).
    #[arg(long, default_value_t = 4)]
    queue_light_frames: usize,
    /// Give up when the link stays down this many seconds.
    #[arg(long, default_value_t = 60.0)]
    retry_secs: f64,
    #[arg(long, default_value = "rhocap-agent")]
    name: String,
    /// aravis: the GenICam pixel format to select (Mono8, Mono12, Mono16, …).
    #[arg(long, conflicts_with = "rig")]
    pixel_format: Option<String>,
    /// V4L2, aravis: which camera the device is.
    #[arg(long, value_enum, default_value_t = RoleArg::Observation, conflicts_with = "rig")]
    role: RoleArg,
    /// V4L2, aravis: the camera's calibration (JSON, rhocap_shared::camera::Calibration).
    #[arg(long, conflicts_with = "rig")]
    calibration: Option<PathBuf>,
    /// V4L2, aravis: the sensor response, log:BITS:MIN:MAX, linear:BITS:BLACK:SCALE or
    /// table:FILE (radiance per code, from `calibrate response --model curve`).
    #[arg(long, default_value = "linear:8:0:1", conflicts_with = "rig")]
    response: Response,
    /// V4L2, aravis: the exposure, as a rig's `exposure = { mode =
    /// "per-frame" }` (docs/rig-file.md). Without it, radiance is the
    /// response's alone.
    #[arg(long, value_enum, conflicts_with = "rig")]
    exposure: Option<ExposureArg>,
    /// Width of the light camera's lat-long map (height is half).
    #[arg(long, default_value_t = rhocap_agent::reparam::DEFAULT_WIDTH)]
    lat_long_width: u32,
    /// How observation frames of sensor codes go out: codes (protocol 4:
    /// row-delta u16 codes + zstd, the sensor response sent once) or f16
    /// (RGB half floats, protocol 1's frames). Light frames go out as half
    /// floats either way, and replayed frames as recorded (a recording of
    /// codes with its recorded response, region and compression).
    #[arg(long, value_enum, default_value_t = WireArg::Codes)]
    wire: WireArg,
    /// The object's bounding sphere in the object frame, metres: with a
    /// pose (the frame's from --markers, or the latest), only the pixels
    /// it can project into (plus --roi-margin-px) are sent (--wire codes).
    #[arg(long, value_name = "X,Y,Z,R")]
    object_bounds: Option<ObjectBounds>,
    /// Pixels added on every side of the object's projected bounding box.
    #[arg(long, value_name = "N", default_value_t = rhocap_agent::process::DEFAULT_ROI_MARGIN_PX)]
    roi_margin_px: u32,
    /// The link's rate budget, megabits per second of capture time: an
    /// observation frame that would take the stream over it (beyond a
    /// quarter second's burst) is dropped before it is sent, and counted. Light
    /// frames, poses and calibrations always go. Without it, frames are
    /// dropped only when the link falls behind (--queue-frames).
    #[arg(long, value_name = "MBIT_PER_S")]
    max_mbit: Option<f64>,
    /// replay: film the recording's observation frames with a simulated
    /// 12-bit linear RGB camera, auto-exposed per frame, so that they take
    /// the device path (codes on the wire, --object-bounds regions, the
    /// exposure in the radiance scale) as a GenICam RGB12 camera's would.
    #[arg(long, value_enum, conflicts_with = "rig")]
    simulate_sensor: Option<SensorArg>,
    #[command(flatten)]
    markers: MarkerArgs,
}

/// A simulated camera for `--simulate-sensor`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum SensorArg {
    /// 12-bit linear RGB (GenICam RGB12).
    Rgb12,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum WireArg {
    Codes,
    F16,
}

#[derive(Debug, clap::Args)]
struct MarkerArgs {
    /// Track the observation camera with the AprilTag (tag36h11) markers of
    /// this layout (JSON; see rhocap_agent::pose::layout). A replay's own
    /// poses are then left out.
    #[arg(long, value_name = "LAYOUT.json")]
    markers: Option<PathBuf>,
    /// Quads are searched on the frame decimated by this factor (faster, shorter range).
    #[arg(long, default_value_t = 2.0)]
    marker_decimate: f32,
    /// Detector threads.
    #[arg(long, default_value_t = 1)]
    marker_threads: u8,
    /// Poses with a larger RMS reprojection error (pixels) are not sent.
    #[arg(long, default_value_t = 2.0)]
    max_reprojection_px: f64,
}

impl MarkerArgs {
    /// The tracker's options for the layout at `path` (--markers or the rig's).
    fn options(
        &self,
        path: Option<&Path>,
    ) -> anyhow::Result<Option<rhocap_agent::pose::TrackerOptions>> {
        let Some(path) = path else {
            return Ok(None);
        };
        anyhow::ensure!(
            self.marker_decimate >= 1.0,
            "--marker-decimate must be at least 1"
        );
        let layout = rhocap_agent::pose::layout::MarkerLayout::load(path)?;
        let mut o = rhocap_agent::pose::TrackerOptions::new(layout);
        o.detector.decimate = self.marker_decimate;
        o.detector.threads = self.marker_threads.max(1);
        o.max_rms_px = self.max_reprojection_px;
        Ok(Some(o))
    }
}

/// A device camera's role, calibration and response, from the command line.
fn device_camera(args: &StreamArgs) -> anyhow::Result<CameraInfo> {
    let role = match args.role {
        RoleArg::Light => CameraRole::Light,
        RoleArg::Observation => CameraRole::Observation,
    };
    let calibration = args
        .calibration
        .as_deref()
        .map(|p| -> anyhow::Result<_> {
            Ok(CalibrationV1 {
                camera: role,
                calibration: read_calibration(p)?,
                world_from_camera_rows: None,
            })
        })
        .transpose()?;
    Ok(CameraInfo {
        role,
        calibration,
        response: Some(args.response.clone()),
    })
}

fn pace(args: &StreamArgs) -> anyhow::Result<Pace> {
    Ok(match args.pace {
        PaceArg::Timestamps => {
            anyhow::ensure!(
                args.speed.is_finite() && args.speed > 0.0,
                "--speed must be positive"
            );
            Pace::Timestamps { speed: args.speed }
        }
        PaceArg::Max => Pace::AsFastAsPossible,
    })
}

/// `--max-mbit` in bits per second.
fn max_bits_per_sec(max_mbit: Option<f64>) -> anyhow::Result<Option<f64>> {
    max_mbit
        .map(|m| {
            anyhow::ensure!(
                m.is_finite() && m > 0.0,
                "--max-mbit must be a positive number of megabits per second (got {m})"
            );
            Ok(m * 1e6)
        })
        .transpose()
}

/// `--exposure`, as the rig's defaults for its mode have it (GenICam
/// `Gain` in dB as SFNC says, a V4L2 gain factor of 1).
fn device_exposure(args: &StreamArgs) -> Option<ExposureSetting> {
    args.exposure
        .map(|ExposureArg::PerFrame| ExposureSetting::PerFrame {
            gain_unit: GainUnit::Decibel,
            gain: 1.0,
        })
}

fn open_source(args: &StreamArgs) -> anyhow::Result<Box<dyn CameraSource>> {
    let mut sources = args
        .source
        .iter()
        .map(|spec| open_one_source(args, spec))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(match sources.len() {
        1 => sources.pop().expect("one"),
        _ => Box::new(rhocap_agent::source::merge::MergedSource::new(sources)?),
    })
}

fn open_one_source(args: &StreamArgs, spec: &SourceSpec) -> anyhow::Result<Box<dyn CameraSource>> {
    anyhow::ensure!(
        args.simulate_sensor.is_none() || matches!(spec, SourceSpec::Replay(_)),
        "--simulate-sensor films a recording (replay:FILE); {} is a camera already",
        match spec {
            SourceSpec::V4l2(p) => format!("v4l2:{}", p.display()),
            SourceSpec::Aravis(id) => format!("aravis:{id}"),
            SourceSpec::Replay(p) => format!("replay:{}", p.display()),
        }
    );
    Ok(match spec {
        SourceSpec::Replay(path) => {
            let replay = Box::new(ReplaySource::open(path, pace(args)?)?);
            match args.simulate_sensor {
                Some(SensorArg::Rgb12) => Box::new(SimulatedSensor::new(replay)?),
                None => replay,
            }
        }
        SourceSpec::V4l2(path) => {
            rhocap_agent::source::v4l2::open(path, device_camera(args)?, device_exposure(args))?
        }
        SourceSpec::Aravis(id) => rhocap_agent::source::genicam::open(
            id,
            device_camera(args)?,
            args.pixel_format.as_deref(),
            device_exposure(args),
        )?,
    })
}

/// The transport, encrypted under `key` when there is one.
fn secured<T: Transport + 'static>(inner: T, key: Option<LinkKey>) -> Box<dyn Transport> {
    match key {
        Some(key) => Box::new(SecureTransport { inner, key }),
        None => Box::new(inner),
    }
}

/// The link from the flags, or from the rig's `[link]` (then no link flag
/// may be given: refused, so that no one wonders which one won).
fn transport(args: &StreamArgs, rig: Option<&Rig>) -> anyhow::Result<Box<dyn Transport>> {
    if let Some(rig) = rig
        && let Some(link) = &rig.link
    {
        for (given, flag) in [
            (args.tcp.is_some(), "--tcp"),
            (args.serial.is_some(), "--serial"),
            (args.baud.is_some(), "--baud"),
            (args.key.is_some(), "--key"),
        ] {
            anyhow::ensure!(
                !given,
                "{flag}: the rig file {} names the link ([link]); give it there or here, not both",
                rig.path.display()
            );
        }
        let key = link.key.as_deref().map(read_key_file).transpose()?;
        return Ok(match &link.to {
            LinkTo::Tcp(address) => secured(
                TcpTransport {
                    address: address.clone(),
                },
                key,
            ),
            LinkTo::Serial { path, baud } => secured(
                SerialTransport {
                    path: path.clone(),
                    baud: *baud,
                },
                key,
            ),
        });
    }
    let key = args.key.as_deref().map(read_key_file).transpose()?;
    Ok(match (&args.tcp, &args.serial, key) {
        (Some(address), None, key) => secured(
            TcpTransport {
                address: address.clone(),
            },
            key,
        ),
        (None, Some(path), key) => secured(
            SerialTransport {
                path: path.clone(),
                baud: args.baud.unwrap_or(115_200),
            },
            key,
        ),
        _ => anyhow::bail!(
            "name the link: --tcp HOST:PORT or --serial DEV (or [link] in a rig file)"
        ),
    })
}

pub fn run(args: StreamArgs) -> anyhow::Result<()> {
    // Checked before anything is opened.
    let max_bits_per_sec = max_bits_per_sec(args.max_mbit)?;
    let rig = args.rig.as_deref().map(Rig::load).transpose()?;
    let mut transport = transport(&args, rig.as_ref())?;
    // A bad layout fails before any camera is opened.
    let markers_path = match (&rig, &args.markers.markers) {
        (Some(rig), Some(_)) if rig.markers.is_some() => anyhow::bail!(
            "--markers: the rig file {} names the marker layout (markers); give it there or here, not both",
            rig.path.display()
        ),
        (Some(rig), None) => rig.markers.clone(),
        (_, given) => given.clone(),
    };
    let markers = args.markers.options(markers_path.as_deref())?;
    if args.object_bounds.is_some() && args.wire == WireArg::F16 {
        eprintln!(
            "rhocap-agent: warning: --object-bounds only narrows frames of codes (--wire codes); \
             with --wire f16 whole frames are sent"
        );
    }
    let source = match &rig {
        Some(rig) => rig.open(pace(&args)?)?,
        None => open_source(&args)?,
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // First Ctrl-C: stop capturing, send what is queued and a goodbye.
        let _ = ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("rhocap-agent: stopping; sending what is queued (Ctrl-C again to abort)");
        });
    }
    let options = StreamOptions {
        agent_name: args.name.clone(),
        limits: QueueLimits {
            max_observation_frames: args.queue_frames,
            max_light_frames: args.queue_light_frames,
            ..QueueLimits::default()
        },
        light: match &rig {
            Some(rig) => rig.light_options(args.lat_long_width),
            None => LightMapOptions {
                width: args.lat_long_width,
                ..LightMapOptions::default()
            },
        },
        wire: match args.wire {
            WireArg::Codes => WireFormat::Codes,
            WireArg::F16 => WireFormat::F16,
        },
        region: args.object_bounds.map(|bounds| RegionOptions {
            bounds,
            margin_px: args.roi_margin_px,
        }),
        record: args.record.clone(),
        max_bits_per_sec,
        retry_for: Duration::from_secs_f64(args.retry_secs.max(0.0)),
        markers,
        ..StreamOptions::default()
    };
    eprintln!(
        "rhocap-agent: streaming {} to {}",
        source.name(),
        transport.describe()
    );
    let summary = stream(source, transport.as_mut(), &options, &stop)?;
    eprintln!("rhocap-agent: {}", summary.line());
    if let Some(t) = &summary.tracking {
        eprintln!("rhocap-agent: {}", t.line());
    }
    if let Some(path) = &args.record {
        eprintln!(
            "rhocap-agent: recorded {} messages to {}",
            summary.recorded_messages,
            path.display()
        );
    }
    if let Some(e) = summary.source_error {
        anyhow::bail!("{e}; everything captured before was sent");
    }
    Ok(())
}
