//! The operator's window, for real: `rhocap view` under Xvfb on lavapipe,
//! on a synthetic capture, with screenshots after the first and the last
//! frame. The frame loop waits for the window at every frame in this mode,
//! so what the pictures show does not depend on timing.
//!
//! Checked on the pictures themselves: the 3-D panel traced pixel by pixel
//! (from the camera the window reports) against the written albedo.exr and
//! the ground truth; the coverage panel growing; the guidance (unobserved
//! surface, the next-view arrow); the lights on the environment; the plots.
//! On both backends: with the GPU backend the window runs on the
//! reconstruction's device and draws the albedo panels from the estimate
//! there (report.json's `window_device` says which), with the CPU backend
//! on a device of its own from CPU pictures.

mod common;

use rhocap_hil_tests::{Running, binary, run};
use rhocap_host::image::RgbaImage;
use rhocap_host::output::texture::srgb_from_linear;
use rhocap_host::scene::{Mesh, RayCaster};
use rhocap_host::view::images::{
    LIGHT_MARKER, MARK_NEXT, OUTSIDE, PLOT_COVERAGE, PLOT_RECONSTRUCT, PLOT_SIGMA, UNCERTAIN,
    UNOBSERVED,
};
use std::path::Path;
use std::process::Command;

struct Shot {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Shot {
    fn read(path: &Path) -> Self {
        let (width, height, rgb) = rhocap_host::render::read_png(path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Self { width, height, rgb }
    }
    fn at(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
    /// Pixels of `rect` within `tol` of `c` in every channel.
    fn count(&self, rect: Rect, c: [u8; 3], tol: u8) -> usize {
        rect.pixels()
            .filter(|&(x, y)| near(self.at(x, y), c, tol))
            .count()
    }
}

fn near(a: [u8; 3], b: [u8; 3], tol: u8) -> bool {
    (0..3).all(|k| a[k].abs_diff(b[k]) <= tol)
}

fn max_diff(a: [u8; 3], b: [u8; 3]) -> u8 {
    (0..3).map(|k| a[k].abs_diff(b[k])).max().unwrap()
}

#[derive(Clone, Copy, Debug)]
struct Rect {
    x: u32,
    y: u32,
    w: u32,
    h: u32,
    /// The rectangle as drawn (physical pixels, fractional).
    exact: [f64; 4],
}

impl Rect {
    fn from_json(v: &serde_json::Value) -> Self {
        let f = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("layout: no {k}"));
        let exact = [f("x"), f("y"), f("width"), f("height")];
        // Inside by a pixel: the edges blend with the panel around.
        let (x, y) = (exact[0].ceil() as u32 + 1, exact[1].ceil() as u32 + 1);
        let (w, h) = (exact[2] as u32 - 3, exact[3] as u32 - 3);
        Self { x, y, w, h, exact }
    }
    fn pixels(self) -> impl Iterator<Item = (u32, u32)> {
        (self.y..self.y + self.h).flat_map(move |y| (self.x..self.x + self.w).map(move |x| (x, y)))
    }
}

fn xvfb_run() -> &'static str {
    let path = "/usr/bin/xvfb-run";
    assert!(
        Path::new(path).exists(),
        "{path} is missing: run `bash scripts/setup.sh` (scripts/test.sh does), which installs Xvfb"
    );
    path
}

fn encode(rho: f32) -> u8 {
    (srgb_from_linear(rho) * 255.0 + 0.5) as u8
}

#[test]
fn the_window_shows_the_run_converging_and_where_to_film_next() {
    let report = window_over_a_sphere("cpu");
    let device = report["window_device"].as_str().unwrap_or_default();
    assert!(device.starts_with("own ("), "window_device: {device:?}");
}

/// The GPU backend's run with `--view-device shared`: the window on the
/// reconstruction's own device,
/// its albedo panels drawn there from the fused estimate (no readback),
/// and the same pictures as the CPU path's.
#[test]
fn the_window_on_the_gpu_backends_device_shows_the_same() {
    let report = window_over_a_sphere("gpu");
    let device = report["window_device"].as_str().unwrap_or_default();
    assert!(
        device.starts_with("shared with the reconstruction ("),
        "window_device: {device:?}"
    );
    assert_eq!(report["backend"], "gpu");
}

/// The viewer over a sphere filmed from a circling camera on `backend`,
/// its screenshots checked; returns the run's report.json.
fn window_over_a_sphere(backend: &str) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out, shots) = (
        dir.path().join("cap"),
        dir.path().join("out"),
        dir.path().join("shots"),
    );
    // The sphere filmed from a camera that circles it: each frame shows
    // surface the earlier ones did not.
    run(
        "rhocap-tools",
        &[
            "synth".as_ref(),
            "--scene".as_ref(),
            "convex".as_ref(),
            "--atlas-size".as_ref(),
            "64".as_ref(),
            "--frames".as_ref(),
            "8".as_ref(),
            "--env-width".as_ref(),
            "64".as_ref(),
            "--out".as_ref(),
            cap.as_os_str(),
        ],
        true,
    );
    let runtime = tempfile::tempdir().unwrap();
    let result = Command::new(xvfb_run())
        .args(["-a", "-s", "-screen 0 1600x1000x24"])
        .arg(binary("rhocap"))
        .arg("view")
        .arg(&cap)
        .arg("--out")
        .arg(&out)
        .args(["--backend", backend, "--lighting", "sh9"])
        // Shared wherever the backend is the GPU (`auto` would keep a
        // window of its own on lavapipe).
        .args(["--view-device", "shared"])
        .args(["--uncertain-above", "0.05"])
        .arg("--screenshots")
        .arg(&shots)
        .env("WGPU_BACKEND", "vulkan")
        .env("XDG_RUNTIME_DIR", runtime.path())
        .output()
        .expect("xvfb-run starts");
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        result.status.success(),
        "rhocap view failed: {}\n{stderr}",
        result.status
    );
    assert!(out.join("albedo.exr").exists(), "the run wrote its outputs");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();

    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shots.join("layout.json")).unwrap()).unwrap();
    let panel = |name: &str| Rect::from_json(&layout["panels"][name]);
    let (first, last) = (
        Shot::read(&shots.join("first.png")),
        Shot::read(&shots.join("last.png")),
    );
    assert_eq!((first.width, first.height), (last.width, last.height));

    // Coverage grows: texels neither outside the layout nor unobserved.
    let covered = |s: &Shot| {
        let r = panel("coverage");
        r.pixels()
            .filter(|&(x, y)| {
                let c = s.at(x, y);
                !near(c, OUTSIDE, 2) && !near(c, UNOBSERVED, 2)
            })
            .count()
    };
    let (c0, c1) = (covered(&first), covered(&last));
    assert!(
        c0 > 0 && c1 as f64 > 1.3 * c0 as f64,
        "coverage panel: {c0} → {c1} pixels"
    );

    // The guidance: after one frame much of the sphere is unobserved, on the
    // 3-D panel, and the composite carries the next-view arrow.
    let object = panel("object");
    let (u0, u1) = (
        first.count(object, UNOBSERVED, 2),
        last.count(object, UNOBSERVED, 2),
    );
    assert!(
        u0 > 500 && u1 < u0 / 2,
        "unobserved on the object: {u0} → {u1} pixels"
    );
    assert!(
        first.count(panel("composite"), MARK_NEXT, 40) > 30,
        "the composite shows where to film next"
    );
    assert!(
        last.count(panel("environment"), LIGHT_MARKER, 40) > 30,
        "the environment shows its lights"
    );

    // The plots: below every panel, each line drawn.
    let bottom = [
        "composite",
        "object",
        "environment",
        "atlas",
        "uncertainty",
        "coverage",
    ]
    .iter()
    .map(|n| {
        let r = panel(n);
        r.y + r.h
    })
    .max()
    .unwrap()
        + 30;
    let plots = Rect {
        x: 0,
        y: bottom,
        w: last.width,
        h: last.height - bottom,
        exact: [0.0; 4],
    };
    for (name, c) in [
        ("coverage", PLOT_COVERAGE),
        ("mean σ", PLOT_SIGMA),
        ("reconstruct ms", PLOT_RECONSTRUCT),
    ] {
        let n = last.count(plots, c, 30);
        assert!(n > 60, "the {name} plot's line: {n} pixels");
    }

    // The 3-D panel, traced: each pixel's ray through the window's camera
    // finds the texel it must show, in albedo.exr as written at the end.
    let mesh = Mesh::load_obj(&cap.join("mesh.obj")).unwrap();
    let caster = RayCaster::new(&mesh);
    let albedo = RgbaImage::read_exr(&out.join("albedo.exr")).unwrap();
    let sigma = RgbaImage::read_exr(&out.join("uncertainty.exr")).unwrap();
    let truth = RgbaImage::read_exr(&cap.join("truth/albedo.exr")).unwrap();
    let view = &layout["object_view"];
    let cols: Vec<f64> = view["clip_from_local_cols"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let clip = glam::DMat4::from_cols_slice(&cols);
    let local_from_clip = clip.inverse();
    let c = &view["centre"];
    let centre = glam::DVec3::new(
        c[0].as_f64().unwrap(),
        c[1].as_f64().unwrap(),
        c[2].as_f64().unwrap(),
    );
    let (mut shown, mut exact, mut against_truth) = (0usize, 0usize, Vec::new());
    for (x, y) in object.pixels() {
        let [ox, oy, ow, oh] = object.exact;
        let ndc_x = (x as f64 + 0.5 - ox) / ow * 2.0 - 1.0;
        let ndc_y = 1.0 - (y as f64 + 0.5 - oy) / oh * 2.0;
        let near_p = local_from_clip.project_point3(glam::DVec3::new(ndc_x, ndc_y, 0.0));
        let far_p = local_from_clip.project_point3(glam::DVec3::new(ndc_x, ndc_y, 1.0));
        let d = (far_p - near_p).normalize();
        let pixel = last.at(x, y);
        let Some(hit) = caster.closest_hit(near_p + centre, d, 0.0, f64::INFINITY) else {
            continue;
        };
        let uv = mesh.uv(hit.triangle as usize, hit.bary);
        let t = rhocap_shared::atlas::texel_coords_from_uv(uv, albedo.width, albedo.height);
        let i = (t.y.floor().clamp(0.0, albedo.height as f64 - 1.0) as u32 * albedo.width
            + t.x.floor().clamp(0.0, albedo.width as f64 - 1.0) as u32) as usize;
        let a = albedo.pixels[i];
        let s = sigma.pixels[i];
        let srgb = [encode(a[0]), encode(a[1]), encode(a[2])];
        let expected = if a[3] == 0.0 {
            UNOBSERVED
        } else if s[0].max(s[1]).max(s[2]) > 0.05 {
            std::array::from_fn(|k| (srgb[k] as f32 * 0.5 + UNCERTAIN[k] as f32 * 0.5 + 0.5) as u8)
        } else {
            srgb
        };
        shown += 1;
        if max_diff(pixel, expected) <= 6 {
            exact += 1;
        }
        let tr = truth.pixels[i];
        if a[3] > 0.0 && tr[3] > 0.0 {
            against_truth.push(max_diff(
                pixel,
                [encode(tr[0]), encode(tr[1]), encode(tr[2])],
            ));
        }
    }
    assert!(
        shown > 20_000,
        "the sphere fills the 3-D panel: {shown} pixels"
    );
    let share = exact as f64 / shown as f64;
    assert!(
        share > 0.85,
        "3-D panel against albedo.exr: {:.1} % of {shown} pixels within 6/255",
        share * 100.0
    );
    against_truth.sort_unstable();
    let median = against_truth[against_truth.len() / 2];
    assert!(
        median <= 8,
        "3-D panel against the truth: median {median}/255 over {} pixels",
        against_truth.len()
    );
    {
        // The atlas panel: each pixel's texel (nearest sampling) in the
        // colour albedo.exr gives it, untinted.
        let r = panel("atlas");
        let [ax, ay, aw, ah] = r.exact;
        let (mut checked, mut matching) = (0usize, 0usize);
        for (x, y) in r.pixels() {
            let tx = ((x as f64 + 0.5 - ax) / aw * albedo.width as f64).floor() as u32;
            let ty = ((y as f64 + 0.5 - ay) / ah * albedo.height as f64).floor() as u32;
            let a = albedo.pixels
                [(ty.min(albedo.height - 1) * albedo.width + tx.min(albedo.width - 1)) as usize];
            if a[3] == 0.0 {
                continue;
            }
            checked += 1;
            if max_diff(last.at(x, y), [encode(a[0]), encode(a[1]), encode(a[2])]) <= 2 {
                matching += 1;
            }
        }
        let share = matching as f64 / checked.max(1) as f64;
        assert!(
            checked > 20_000 && share > 0.95,
            "atlas panel against albedo.exr: {:.1} % of {checked} pixels within 2/255",
            share * 100.0
        );
    }
    if backend == "cpu" && std::env::var_os("RHOCAP_WRITE_DOCS").is_some() {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/images/viewer.png");
        std::fs::create_dir_all(docs.parent().unwrap()).unwrap();
        std::fs::copy(shots.join("last.png"), &docs).unwrap();
    }
    eprintln!(
        "viewer ({backend}): coverage panel {c0} → {c1} px; unobserved on the object {u0} → {u1} px; \
         3-D panel {:.1} % within 6/255 of albedo.exr, median {median}/255 from the truth",
        share * 100.0
    );
    report
}

/// `rhocap live --view`: the window over the live link shows the link's
/// counters, and the run ends and closes it as the agent says goodbye.
#[test]
fn the_live_window_shows_the_link() {
    let s = common::scene(4);
    let (out, shots) = (s.dir.join("live"), s.dir.join("shots"));
    let runtime = tempfile::tempdir().unwrap();
    let runtime_var = format!("XDG_RUNTIME_DIR={}", runtime.path().display());
    let rhocap = binary("rhocap");
    let mut a: Vec<std::ffi::OsString> = [
        "-a",
        "-s",
        "-screen 0 1600x1000x24",
        "env",
        "WGPU_BACKEND=vulkan",
        &runtime_var,
    ]
    .map(std::ffi::OsString::from)
    .to_vec();
    a.push(rhocap.into());
    a.extend(["live", "--tcp", "127.0.0.1:0"].map(std::ffi::OsString::from));
    a.extend(common::live_args(&s, &out));
    a.extend([
        "--view".into(),
        "--screenshots".into(),
        shots.clone().into(),
    ]);
    let live = Running::start_path(Path::new(xvfb_run()), &common::refs(&a));
    let line = live.wait_for_line("listening on tcp:", common::WAIT);
    let port: u16 = line.rsplit(':').next().unwrap().trim().parse().unwrap();
    let agent = common::agent(
        &s,
        &["--tcp", &format!("127.0.0.1:{port}")],
        &common::LOSSLESS,
    );
    common::finish_ok(agent, "agent");
    let (stdout, _) = common::finish_ok(live, "rhocap live --view");
    assert!(stdout.contains("4 frames read"), "{stdout}");
    let layout = common::json(&shots.join("layout.json"));
    let status: Vec<&str> = layout["status"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let all = status.join("\n");
    assert!(all.contains("frames 4 fused, 0 rejected"), "{all}");
    assert!(all.contains("link: connections 1"), "{all}");
    assert!(all.contains("corrupt 0"), "{all}");
    assert!(all.contains("agent: dropped 0 of 4"), "{all}");
    assert!(all.contains("finished: 4 frames"), "{all}");
    for f in ["first.png", "last.png"] {
        assert!(shots.join(f).exists(), "{f}");
    }
}

/// The process ids whose command line starts with `program` and holds `arg`.
fn pids_of(program: &Path, arg: &str) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.filter_map(|e| {
        let pid: u32 = e.ok()?.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let mut parts = cmd.split(|&b| b == 0).map(String::from_utf8_lossy);
        let first = parts.next()?;
        (Path::new(first.as_ref()) == program && parts.any(|p| p == arg)).then_some(pid)
    })
    .collect()
}

#[test]
fn ctrl_c_once_the_run_is_over_closes_the_window() {
    let s = common::scene(2);
    let out = s.dir.join("out");
    let runtime = tempfile::tempdir().unwrap();
    let runtime_var = format!("XDG_RUNTIME_DIR={}", runtime.path().display());
    let rhocap = binary("rhocap");
    let out_arg = out.to_str().unwrap().to_owned();
    let a: Vec<std::ffi::OsString> = vec![
        "-a".into(),
        "-s".into(),
        "-screen 0 1200x800x24".into(),
        "env".into(),
        "WGPU_BACKEND=vulkan".into(),
        runtime_var.into(),
        rhocap.clone().into(),
        "view".into(),
        s.rec.clone().into(),
        "--mesh".into(),
        s.cap.join("mesh.obj").into(),
        "--out".into(),
        out_arg.clone().into(),
        "--backend".into(),
        "cpu".into(),
        "--atlas-size".into(),
        "64".into(),
    ];
    let view = Running::start_path(Path::new(xvfb_run()), &common::refs(&a));
    // Printed once the outputs are written and Ctrl-C closes the window.
    view.wait_for_line("press Ctrl-C to exit", common::WAIT);
    assert!(out.join("albedo.exr").exists());
    let pids = pids_of(&rhocap, &out_arg);
    assert_eq!(pids.len(), 1, "{pids:?}");
    let sent = Command::new("kill")
        .args(["-INT", &pids[0].to_string()])
        .status()
        .expect("kill runs");
    assert!(sent.success());
    // One Ctrl-C: a clean exit (status 0), not the abort a second gives.
    let (_, stderr) = common::finish_ok(view, "rhocap view after Ctrl-C");
    assert!(!stderr.contains("stopping after this frame"), "{stderr}");
}
