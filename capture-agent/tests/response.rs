//! `calibrate response` on synthetic exposure sweeps of known truth: the
//! library's fits against the true response, then the binary on PNG files
//! and a rig file that `stream --rig` reads.

use rhocap_agent::calibrate::image::write_gray_png;
use rhocap_agent::calibrate::response::curve::fit_curve;
use rhocap_agent::calibrate::response::linear::fit_linear;
use rhocap_agent::calibrate::response::synthetic::{
    Noise, TrueResponse, render_sweep, scene, stops, sweep_of,
};
use rhocap_agent::calibrate::response::verify::check_response;
use rhocap_agent::calibrate::response::{Reference, ResponseError, ResponseOptions, Sweep};
use rhocap_agent::linearise::Response;
use rhocap_agent::rig::Rig;
use rhocap_shared::radiance::LogResponse;
use rhocap_shared::wire::CameraRole;
use std::path::Path;

const WIDTH: u32 = 120;
const HEIGHT: u32 = 72;

/// 2 electrons per code, 4 electrons of read noise: a small-pixel sensor.
const NOISE: Noise = Noise {
    electrons_per_unit: 2000.0,
    read_electrons: 4.0,
};

/// Ten times the light: the curve tests' sensor. Debevec–Malik regresses
/// g on noisy codes, which biases the toe: under [`NOISE`] the S-curve's
/// code at 5 % of the range holds 25 electrons (20 % noise) and comes out
/// 6 % off; here 250 (6 %), and within 1 %.
const BRIGHT: Noise = Noise {
    electrons_per_unit: 20000.0,
    read_electrons: 4.0,
};

/// A 12-bit linear sensor, black level 64, 1000 codes per unit of
/// radiance × seconds.
const LINEAR: TrueResponse = TrueResponse::Linear {
    black: 64.0,
    codes_per_unit: 1000.0,
};

fn log12() -> LogResponse {
    LogResponse {
        min_radiance: 1e-3,
        max_radiance: 1e9,
        bits: 12,
    }
}

/// The scene (radiance 2 to 500 over 8 stops), 8 exposures a stop apart
/// from 0.25 ms, through `response`.
fn linear_scene_sweep(
    response: &TrueResponse,
    bits: u8,
    seed: u64,
) -> (Sweep, Vec<(rhocap_agent::calibrate::response::Region, f64)>) {
    let (radiance, patches) = scene(WIDTH, HEIGHT, 2.0, 500.0);
    let exposures = stops(0.25e-3, 8);
    let codes = render_sweep(&radiance, &exposures, response, bits, Some(NOISE), seed);
    (sweep_of(WIDTH, HEIGHT, &exposures, codes), patches)
}

#[test]
fn a_linear_sensor_s_black_level_and_scale_are_recovered() {
    let (sweep, patches) = linear_scene_sweep(&LINEAR, 12, 1);
    let options = ResponseOptions::new(12);
    let fit = fit_linear(&sweep, &options).unwrap();
    // Relative unit: 1 reads the middle code after 1 s.
    let relative = 1.0 / (2048.0 - 64.0);
    eprintln!(
        "linear: black {:.3} (truth 64), relative scale {:.6e} ({:+.4} %), max deviation {:.4} %, R² {:.7}",
        fit.black,
        fit.scale,
        100.0 * (fit.scale / relative - 1.0),
        fit.max_deviation_percent,
        fit.r_squared
    );
    assert!((fit.black - 64.0).abs() < 0.5, "{fit:?}");
    assert!((fit.scale / relative - 1.0).abs() < 0.005, "{fit:?}");
    assert!(
        fit.max_deviation_percent < 0.5 && fit.r_squared > 0.999,
        "{fit:?}"
    );
    assert_eq!(
        fit.response.split(':').take(3).collect::<Vec<_>>(),
        ["linear", "12", "64"]
    );
    let parsed: Response = fit.response.parse().unwrap();
    assert!(matches!(
        parsed,
        Response::Linear {
            bits: 12,
            black: 64,
            ..
        }
    ));
    // With a patch of known radiance, the absolute scale: 1/k.
    let (region, radiance) = patches[2];
    let with_reference = ResponseOptions {
        reference: Some(Reference { region, radiance }),
        ..options
    };
    let fit = fit_linear(&sweep, &with_reference).unwrap();
    eprintln!(
        "linear, referenced: scale {:.6e} against 1e-3 ({:+.4} %)",
        fit.scale,
        100.0 * (fit.scale / 1e-3 - 1.0)
    );
    assert!((fit.scale / 1e-3 - 1.0).abs() < 0.005, "{fit:?}");
    assert!(fit.scale_unit.contains("reference"), "{}", fit.scale_unit);
}

#[test]
fn log_and_gamma_sensors_are_refused_as_linear() {
    let log = TrueResponse::Log(log12());
    let (radiance, _) = scene(WIDTH, HEIGHT, 1.0, 1e6);
    let exposures = stops(1e-3, 6);
    let codes = render_sweep(&radiance, &exposures, &log, 12, Some(NOISE), 2);
    let sweep = sweep_of(WIDTH, HEIGHT, &exposures, codes);
    let e = fit_linear(&sweep, &ResponseOptions::new(12)).unwrap_err();
    eprintln!("log as linear: {e}");
    assert!(matches!(e, ResponseError::NotLinear(_)), "{e}");
    assert!(
        e.to_string()
            .starts_with("the codes are not linear in the exposure"),
        "{e}"
    );
    assert!(e.to_string().contains("--model curve"), "{e}");
    let gamma = TrueResponse::Gamma {
        x_max: 8.0,
        gamma: 2.2,
    };
    let (sweep, _) = linear_scene_sweep(&gamma, 12, 3);
    let e = fit_linear(&sweep, &ResponseOptions::new(12)).unwrap_err();
    eprintln!("gamma as linear: {e}");
    assert!(matches!(e, ResponseError::NotLinear(_)), "{e}");
}

/// The largest relative error of the fitted table against the truth over
/// codes `lo..=hi`, both normalised at the middle code.
fn curve_error(table: &[f32], truth: &TrueResponse, bits: u8, lo: u16, hi: u16) -> f64 {
    let top = f64::from((1u32 << bits) - 1);
    let middle = 1usize << (bits - 1);
    let t_mid = truth.exposure_of(middle as f64, top);
    let r_mid = f64::from(table[middle]);
    (lo..=hi)
        .map(|z| {
            let want = truth.exposure_of(f64::from(z), top) / t_mid;
            let got = f64::from(table[usize::from(z)]) / r_mid;
            (got / want - 1.0).abs()
        })
        .fold(0.0, f64::max)
}

#[test]
fn debevec_malik_recovers_an_s_curve_and_a_gamma_curve() {
    let (radiance, _) = scene(WIDTH, HEIGHT, 1.0, 1e4);
    let exposures = stops(1e-4, 10);
    for (name, truth, bits) in [
        (
            "S-curve, 12 bits",
            TrueResponse::SCurve {
                x_half: 0.5,
                power: 0.8,
            },
            12u8,
        ),
        (
            "gamma 2.2, 10 bits",
            TrueResponse::Gamma {
                x_max: 40.0,
                gamma: 2.2,
            },
            10,
        ),
        (
            "gamma 2.2, 8 bits",
            TrueResponse::Gamma {
                x_max: 40.0,
                gamma: 2.2,
            },
            8,
        ),
    ] {
        let codes = render_sweep(&radiance, &exposures, &truth, bits, Some(BRIGHT), 4);
        let sweep = sweep_of(WIDTH, HEIGHT, &exposures, codes);
        let fit = fit_curve(&sweep, &ResponseOptions::new(bits)).unwrap();
        let top = (1u32 << bits) - 1;
        let middle = 1usize << (bits - 1);
        assert_eq!(fit.table.len(), top as usize + 1);
        assert!((fit.table[middle] - 1.0).abs() < 1e-6, "g(middle) = 0");
        assert!(
            fit.table.windows(2).all(|w| w[0] <= w[1]),
            "{name}: monotone"
        );
        let at = |share: f64| (share * f64::from(top)).round() as u16;
        let well = curve_error(&fit.table, &truth, bits, at(0.05), at(0.95));
        let inner = curve_error(&fit.table, &truth, bits, at(0.1), at(0.9));
        eprintln!(
            "{name}: RMS residual {:.4} stops; max error over codes 5–95 % {:.3} %, 10–90 % {:.3} % (measured {:?}, {} fixes)",
            fit.rms_residual_stops,
            100.0 * well,
            100.0 * inner,
            fit.measured_codes,
            fit.monotone_fixes
        );
        // Measured: S-curve 0.95 % (5–95 %) and 0.95 % (10–90 %), gamma
        // 10 bits 0.28 % and 0.05 %, gamma 8 bits 0.82 % and 0.33 %.
        assert!(well < 0.02 && inner < 0.015, "{name}: {well} {inner}");
    }
}

#[test]
fn a_stated_log_model_passes_when_right_and_fails_when_wrong() {
    let log = TrueResponse::Log(log12());
    let (radiance, _) = scene(WIDTH, HEIGHT, 1.0, 1e6);
    let exposures = stops(1e-3, 6);
    let codes = render_sweep(&radiance, &exposures, &log, 12, Some(NOISE), 5);
    let sweep = sweep_of(WIDTH, HEIGHT, &exposures, codes);
    let options = ResponseOptions::new(12);
    let right = "log:12:0.001:1e9";
    let report = check_response(&sweep, &right.parse().unwrap(), right, &options).unwrap();
    eprintln!(
        "{right}: max error {:.5} stops ({:.3} %)",
        report.max_error_stops, report.max_error_percent
    );
    assert!(report.passed && report.max_error_stops < 0.01, "{report:?}");
    assert_eq!(report.pairs.len(), 5);
    // A range a decade short: every doubling reads 8 % short.
    for wrong in ["log:12:0.001:1e8", "log:12:0.0001:1e9", "linear:12:0:1"] {
        let e = check_response(&sweep, &wrong.parse().unwrap(), wrong, &options).unwrap_err();
        let ResponseError::CheckFailed(report) = &e else {
            panic!("{wrong}: {e}");
        };
        eprintln!("{wrong}: {e}");
        assert!(
            !report.passed && report.max_error_stops > 0.05,
            "{report:?}"
        );
        assert!(
            e.to_string()
                .starts_with(&format!("the sweep is not {wrong}: from sweep-0")),
            "{e}"
        );
    }
    // The fitted linear response checks out against its own sweep.
    let (sweep, _) = linear_scene_sweep(&LINEAR, 12, 6);
    let fitted = fit_linear(&sweep, &options).unwrap().response;
    let report = check_response(&sweep, &fitted.parse().unwrap(), &fitted, &options).unwrap();
    eprintln!("{fitted}: max error {:.5} stops", report.max_error_stops);
    // Measured 0.016 stops: the noise of codes a little above black.
    assert!(report.passed && report.max_error_stops < 0.03, "{report:?}");
}

#[test]
fn too_few_exposures_saturated_images_and_falling_codes_are_refused_by_name() {
    let (radiance, _) = scene(WIDTH, HEIGHT, 2.0, 500.0);
    let render = |exposures: &[f64]| {
        let codes = render_sweep(&radiance, exposures, &LINEAR, 12, Some(NOISE), 7);
        sweep_of(WIDTH, HEIGHT, exposures, codes)
    };
    let options = ResponseOptions::new(12);
    // Two exposures (three images): a line cannot show it is one.
    let e = fit_linear(&render(&[1e-3, 2e-3, 2e-3]), &options).unwrap_err();
    assert_eq!(
        e.to_string(),
        "2 different exposures (3 images); a response needs at least 3: take the sweep at more \
         exposures, a stop or two apart"
    );
    // The longest exposure saturates almost everything.
    let e = fit_curve(&render(&[1e-3, 2e-3, 4e-3, 5.0]), &options).unwrap_err();
    assert_eq!(
        e.to_string(),
        "sweep-03.png: 100.0 % of its codes are saturated (≥ 4095), more than 90 %: shorten its \
         exposure or leave it out"
    );
    // An exposure listed wrong: sweep-02 was taken at 2 ms, not 8 ms.
    let mut sweep = render(&[1e-3, 4e-3, 2e-3, 16e-3]);
    sweep.images.sort_by(|a, b| a.name.cmp(&b.name));
    sweep.images[2].exposure_micros = 8000.0;
    let sweep = Sweep::new(WIDTH, HEIGHT, sweep.images);
    let e = fit_linear(&sweep, &options).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("sweep-02.png (8000 µs) reads lower codes than sweep-01.png (4000 µs) at"),
        "{e}"
    );
    // Codes above the sensor's top: wrong bits.
    let e = fit_linear(&render(&[1e-3, 2e-3, 4e-3]), &ResponseOptions::new(10)).unwrap_err();
    assert!(
        e.to_string()
            .contains("is above the top code 1023 of a 10-bit sensor"),
        "{e}"
    );
}

// The binary, on files.

fn agent(args: &[&dyn AsRef<std::ffi::OsStr>]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rhocap-agent"))
        .args(args)
        .output()
        .expect("the agent runs")
}

/// The sweep's PNGs (16-bit) and exposures.csv in `dir`.
fn write_sweep(dir: &Path, sweep: &Sweep) {
    std::fs::create_dir_all(dir).unwrap();
    let mut list = String::from("# a synthetic sweep\nfile,exposure_micros,gain\n");
    for image in &sweep.images {
        write_gray_png(
            &dir.join(&image.name),
            sweep.width,
            sweep.height,
            &image.codes,
            true,
        )
        .unwrap();
        list += &format!("{},{},{}\n", image.name, image.exposure_micros, image.gain);
    }
    std::fs::write(dir.join("exposures.csv"), list).unwrap();
}

fn rig_text(response: &str) -> String {
    format!(
        r#"format = "rhocap-rig/1"

# The observation camera, a linear machine-vision sensor.
[[cameras]]
source = "v4l2:/dev/video2"
role = "observation"
pixel_format = "Y12"
calibration = "obs.json"
response = "{response}"   # from the sweep
"#
    )
}

fn rig_dir(d: &Path) -> std::path::PathBuf {
    let cal = rhocap_shared::camera::Calibration::pinhole(WIDTH, HEIGHT, 100.0, 100.0, 60.0, 36.0);
    std::fs::write(d.join("obs.json"), serde_json::to_string(&cal).unwrap()).unwrap();
    let rig = d.join("rig.toml");
    std::fs::write(&rig, rig_text("linear:12:0:1")).unwrap();
    rig
}

fn output(o: &std::process::Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn the_linear_fit_goes_into_the_rig_s_camera() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (sweep, _) = linear_scene_sweep(&LINEAR, 12, 8);
    write_sweep(&d.join("sweep"), &sweep);
    let rig = rig_dir(d);
    let report = d.join("response.json");
    let o = agent(&[
        &"calibrate",
        &"response",
        &"--model",
        &"linear",
        &"--bits",
        &"12",
        &"--images",
        &d.join("sweep"),
        &"--rig",
        &rig,
        &"--camera",
        &"observation",
        &"--report",
        &report,
    ]);
    let (stdout, stderr) = output(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    eprintln!("{stdout}");
    assert!(
        stdout.contains("linear, 12 bits: black level 6"),
        "{stdout}"
    );
    assert!(
        stdout.contains("wrote response = \"linear:12:64:"),
        "{stdout}"
    );
    let loaded = Rig::load(&rig).unwrap();
    let camera = loaded.camera(CameraRole::Observation).unwrap();
    assert!(
        matches!(
            camera.response,
            Some(Response::Linear {
                bits: 12,
                black: 64,
                ..
            })
        ),
        "{:?}",
        camera.response
    );
    let text = std::fs::read_to_string(&rig).unwrap();
    assert!(
        text.contains("# The observation camera, a linear machine-vision sensor."),
        "{text}"
    );
    assert!(text.contains("   # from the sweep"), "{text}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["exposures"].as_array().unwrap().len(), 8);
    assert!(
        (json["black"].as_f64().unwrap() - 64.0).abs() < 0.5,
        "{json}"
    );
    // Without a rig it prints the line; a missing exposure is named.
    std::fs::remove_file(d.join("sweep/exposures.csv")).unwrap();
    let o = agent(&[
        &"calibrate",
        &"response",
        &"--model",
        &"linear",
        &"--bits",
        &"12",
        &"--images",
        &d.join("sweep"),
    ]);
    let (_, stderr) = output(&o);
    assert!(
        !o.status.success() && stderr.contains("exposures.csv: cannot read"),
        "{stderr}"
    );
}

#[test]
fn the_curve_goes_into_a_table_the_rig_reads_and_a_stated_model_is_checked() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let truth = TrueResponse::SCurve {
        x_half: 0.5,
        power: 0.8,
    };
    let (radiance, _) = scene(WIDTH, HEIGHT, 1.0, 1e4);
    let exposures = stops(1e-4, 10);
    let codes = render_sweep(&radiance, &exposures, &truth, 12, Some(BRIGHT), 9);
    write_sweep(
        &d.join("sweep"),
        &sweep_of(WIDTH, HEIGHT, &exposures, codes),
    );
    let rig = rig_dir(d);
    let table = d.join("obs-response.csv");
    let o = agent(&[
        &"calibrate",
        &"response",
        &"--model",
        &"curve",
        &"--bits",
        &"12",
        &"--exposures",
        &d.join("sweep/exposures.csv"),
        &"--out",
        &table,
        &"--rig",
        &rig,
        &"--camera",
        &"0",
    ]);
    let (stdout, stderr) = output(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    eprintln!("{stdout}");
    assert!(
        stdout.contains("wrote response = \"table:obs-response.csv\""),
        "{stdout}"
    );
    let loaded = Rig::load(&rig).unwrap();
    let Some(Response::Table {
        radiance_per_code, ..
    }) = &loaded.cameras[0].response
    else {
        panic!("{:?}", loaded.cameras[0].response);
    };
    assert_eq!(radiance_per_code.len(), 4096);
    // The table checks out against the sweep it came from.
    let o = agent(&[
        &"calibrate",
        &"response",
        &"--check",
        &format!("table:{}", table.display()),
        &"--images",
        &d.join("sweep"),
    ]);
    let (stdout, stderr) = output(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("holds: every ratio within"), "{stdout}");
    // A stated linear model does not: exit status 1, with the reason.
    let report = d.join("check.json");
    let o = agent(&[
        &"calibrate",
        &"response",
        &"--check",
        &"linear:12:0:1",
        &"--images",
        &d.join("sweep"),
        &"--report",
        &report,
    ]);
    let (_, stderr) = output(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("the sweep is not linear:12:0:1: from "),
        "{stderr}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["passed"], false);
    // A broken table: the rig names the file and the line.
    let text = std::fs::read_to_string(&table).unwrap();
    let broken = text.replacen("\n100,", "\n100,-", 1);
    std::fs::write(&table, broken).unwrap();
    let e = Rig::load(&rig).unwrap_err().to_string();
    assert!(
        e.contains("cameras[0].response: sensor response: ")
            && e.contains("obs-response.csv: line ")
            && e.contains("radiance of code 100 is negative"),
        "{e}"
    );
}
