//! A rig of two GigE Vision devices on loopback (`rhocap-gige-scene`
//! fakes filming a recording), streamed by `rhocap-agent stream --rig` into
//! the real `rhocap live`. Needs the binaries built with Aravis in
//! target/devices (see `device_binary`; scripts/test.sh builds them).

use super::{LOSSLESS, WAIT, finish_ok, refs};
use rhocap_hil_tests::{Running, device_binary, start_live_tcp};
use std::ffi::{OsStr, OsString};
use std::path::Path;
use std::time::{Duration, Instant, SystemTime};

/// The sensor of both cameras (as the GenICam tests').
pub const RESPONSE: &str = "log:12:1e-3:1e9";

/// The rig file of the two fakes: the light camera (127.0.0.2) first, so
/// that it is grabbing before the observation camera's first frame (an
/// observation before any light frame has nothing to pair with), RGB12
/// and [`RESPONSE`] on both, calibrations `light-camera.json` and
/// `observation-camera.json` beside it. `light_axis_angle`: the light
/// camera's placement (None: not yet measured); `observation_exposure`:
/// the observation camera's `exposure` value, if any.
pub fn rig_text(
    markers: &Path,
    light_axis_angle: Option<[f64; 4]>,
    light_fov_deg: f64,
    observation_exposure: Option<&str>,
) -> String {
    let placement = light_axis_angle.map_or(String::new(), |[x, y, z, degrees]| {
        format!("world_from_camera_axis_angle = [{x}, {y}, {z}, {degrees}]\n")
    });
    let exposure = observation_exposure.map_or(String::new(), |e| format!("exposure = {e}\n"));
    format!(
        r#"format = "rhocap-rig/1"
markers = "{markers}"

[[cameras]]
source = "aravis:127.0.0.2"
role = "light"
pixel_format = "RGB12"
calibration = "light-camera.json"
response = "{RESPONSE}"
{placement}fov_deg = {light_fov_deg}

[[cameras]]
source = "aravis:127.0.0.1"
role = "observation"
pixel_format = "RGB12"
calibration = "observation-camera.json"
response = "{RESPONSE}"
{exposure}"#,
        markers = markers.display()
    )
}

/// `rhocap-gige-scene` serving the `frames` frames of recording `rec` at
/// `fps` with the machine's clock on its timestamps (`extra`: address,
/// role, exposures), once it says it is serving.
pub fn serve(rec: &Path, frames: usize, fps: &str, extra: &[&OsStr]) -> Running {
    let args: Vec<&OsStr> = [rec.as_os_str()]
        .into_iter()
        .chain(
            [
                "--response",
                RESPONSE,
                "--fps",
                fps,
                "--timestamps",
                "camera",
            ]
            .map(OsStr::new),
        )
        .chain(extra.iter().copied())
        .collect();
    let camera = Running::start_path(&device_binary("rhocap-gige-scene"), &args);
    camera.wait_for_line(&format!("rhocap-gige-scene: serving {frames} frames"), WAIT);
    camera
}

/// The frames `rhocap live` has fused so far, from its progress lines.
pub fn fused(host_stderr: &str) -> usize {
    host_stderr
        .lines()
        .filter(|l| l.starts_with("frame ") && !l.contains(" skipped: "))
        .count()
}

fn now_micros() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

/// What a run of the rig left.
#[derive(Debug)]
pub struct RigRun {
    pub host_stdout: String,
    pub host_err: String,
    pub agent_err: String,
    /// The machine's clock when the host listened and when both had ended.
    pub started_micros: u64,
    pub stopped_micros: u64,
}

/// `rhocap-agent stream --rig RIG`, only the region of `mesh`'s bounding
/// sphere on the wire, into `rhocap live HOST_ARGS`, until the host has
/// fused `frames` frames; then Ctrl-C to the agent, and both finish.
/// Two devices never end: they film on after their take, and every frame
/// of the take went before those, so once `frames` are fused each has been
/// fused, rejected or lost.
pub fn stream_rig(rig: &Path, mesh: &Path, host_args: &[OsString], frames: usize) -> RigRun {
    let (live, port) = start_live_tcp(&refs(host_args));
    let started_micros = now_micros();
    let mesh = rhocap_host::scene::Mesh::load_obj(mesh).unwrap();
    let (centre, radius) = mesh.bounding_sphere();
    let bounds = format!("{},{},{},{}", centre.x, centre.y, centre.z, radius);
    let tcp = format!("127.0.0.1:{port}");
    let agent_args: Vec<&OsStr> = [
        "stream",
        "--rig",
        rig.to_str().unwrap(),
        "--tcp",
        &tcp,
        "--marker-decimate",
        "1",
        "--object-bounds",
        &bounds,
    ]
    .into_iter()
    .chain(LOSSLESS)
    .map(OsStr::new)
    .collect();
    let agent = Running::start_path(&device_binary("rhocap-agent"), &agent_args);
    let deadline = Instant::now() + WAIT;
    while fused(&live.stderr()) < frames {
        assert!(
            Instant::now() < deadline,
            "the host fused {} frames within {WAIT:?}\nhost:\n{}\nagent:\n{}",
            fused(&live.stderr()),
            live.stderr(),
            agent.stderr()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let interrupted = std::process::Command::new("kill")
        .args(["-INT", &agent.child.id().to_string()])
        .status()
        .unwrap();
    assert!(interrupted.success());
    let (_, agent_err) = finish_ok(agent, "agent");
    let (host_stdout, host_err) = finish_ok(live, "rhocap live");
    RigRun {
        host_stdout,
        host_err,
        agent_err,
        started_micros,
        stopped_micros: now_micros(),
    }
}
