//! `rhocap-agent calibrate response`: a sensor's response from an exposure
//! sweep ([`rhocap_agent::calibrate::response`]); this reads the files,
//! prints the result and writes it into the rig, a table or a report.

use anyhow::Context as _;
use clap::ValueEnum;
use rhocap_agent::calibrate::response::curve::{CurveFit, fit_curve};
use rhocap_agent::calibrate::response::input::{exposures_of_folder, read_exposures, read_sweep};
use rhocap_agent::calibrate::response::linear::{LinearFit, fit_linear};
use rhocap_agent::calibrate::response::verify::{CheckReport, check_response};
use rhocap_agent::calibrate::response::{Reference, Region, ResponseError, ResponseOptions, Sweep};
use rhocap_agent::linearise::Response;
use rhocap_agent::linearise::table::write_table;
use rhocap_agent::rig::edit::set_camera_response;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ModelArg {
    /// A linear sensor: black level and scale, refused when the codes are
    /// not linear in the exposure.
    Linear,
    /// Any monotone response (Debevec–Malik), written as a table of
    /// radiance per code (--out).
    Curve,
}

#[derive(Debug, clap::Args)]
pub struct ResponseArgs {
    /// What to fit.
    #[arg(
        long,
        value_enum,
        required_unless_present = "check",
        conflicts_with = "check"
    )]
    model: Option<ModelArg>,
    /// Check a stated response (log:BITS:MIN:MAX, linear:BITS:BLACK:SCALE
    /// or table:FILE) against the sweep instead: exit status 1 when a ratio
    /// between two exposures is off by more than --tolerance-stops.
    #[arg(long, value_name = "RESPONSE")]
    check: Option<String>,
    /// The sweep's folder: its PNGs and exposures.csv (file,exposure_micros[,gain]).
    #[arg(long, value_name = "DIR", required_unless_present = "exposures")]
    images: Option<PathBuf>,
    /// Or the list itself (its files relative to its folder).
    #[arg(long, value_name = "EXPOSURES.csv", conflicts_with = "images")]
    exposures: Option<PathBuf>,
    /// The sensor's code bits (--model; --check takes the response's).
    #[arg(long, required_unless_present = "check")]
    bits: Option<u8>,
    /// Codes at or above this are saturated (default: the top code).
    #[arg(long, value_name = "CODE")]
    saturated_at: Option<u16>,
    /// A region of the scene of known radiance (X,Y,W,H, pixels), e.g. a
    /// grey card measured with a meter: it sets the unit. Without it the
    /// unit is relative (1 reads the middle code after 1 s at gain 1).
    #[arg(long, value_name = "X,Y,W,H", requires = "reference_radiance")]
    reference_region: Option<Region>,
    #[arg(long, value_name = "RADIANCE", requires = "reference_region")]
    reference_radiance: Option<f64>,
    /// --model curve: where the table goes (CSV, one row per code).
    #[arg(long, value_name = "TABLE.csv")]
    out: Option<PathBuf>,
    /// --model linear: the most an exposure's codes may lie from the line.
    #[arg(long, default_value_t = 2.0)]
    max_deviation_percent: f64,
    /// --model curve: the smoothness weight λ.
    #[arg(long, default_value_t = 1e-4)]
    lambda: f64,
    /// --check: the largest error of a ratio between two exposures.
    #[arg(long, default_value_t = 0.05)]
    tolerance_stops: f64,
    /// Write the fitted response into this rig file's camera (--camera).
    #[arg(long, value_name = "RIG.toml", requires = "camera")]
    rig: Option<PathBuf>,
    /// The rig's camera: its role (light, observation) or index.
    #[arg(long, value_name = "ROLE|INDEX", requires = "rig")]
    camera: Option<String>,
    /// Also write the report (JSON): the fit, per-image rows.
    #[arg(long, value_name = "REPORT.json")]
    report: Option<PathBuf>,
}

fn write_report(path: Option<&Path>, report: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(path) = path {
        let text = serde_json::to_string_pretty(report).expect("plain data serialises") + "\n";
        std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn sweep(args: &ResponseArgs) -> anyhow::Result<Sweep> {
    let entries = match (&args.images, &args.exposures) {
        (Some(dir), _) => exposures_of_folder(dir)?,
        (None, Some(list)) => read_exposures(list)?,
        (None, None) => anyhow::bail!("give --images DIR or --exposures EXPOSURES.csv"),
    };
    Ok(read_sweep(&entries, args.reference_region)?)
}

pub fn run(args: ResponseArgs) -> anyhow::Result<()> {
    let sweep = sweep(&args)?;
    let mut options = ResponseOptions::new(args.bits.unwrap_or(16));
    options.saturated_at = args.saturated_at;
    options.max_deviation_percent = args.max_deviation_percent;
    options.lambda = args.lambda;
    options.tolerance_stops = args.tolerance_stops;
    options.reference = args
        .reference_region
        .zip(args.reference_radiance)
        .map(|(region, radiance)| Reference { region, radiance });
    println!(
        "{} images of {}×{} ({} pixels sampled), {} to {} µs",
        sweep.images.len(),
        sweep.width,
        sweep.height,
        sweep.pixels.len(),
        sweep.images.first().map_or(0.0, |i| i.exposure_micros),
        sweep.images.last().map_or(0.0, |i| i.exposure_micros),
    );
    if let Some(text) = &args.check {
        return check(&args, &sweep, text, &options);
    }
    let response = match args.model.expect("clap requires --model or --check") {
        ModelArg::Linear => linear(&args, &sweep, &options)?,
        ModelArg::Curve => curve(&args, &sweep, &options)?,
    };
    match (&args.rig, &args.camera) {
        (Some(rig), Some(camera)) => {
            let (index, _, still) = set_camera_response(rig, camera, &response)?;
            println!(
                "wrote response = \"{response}\" into {} (cameras[{index}])",
                rig.display()
            );
            if let Some(e) = still {
                eprintln!(
                    "rhocap-agent: warning: the rig does not load yet, for a reason other than the response: {e}"
                );
            }
        }
        _ => println!("response = \"{response}\""),
    }
    Ok(())
}

fn linear(args: &ResponseArgs, sweep: &Sweep, options: &ResponseOptions) -> anyhow::Result<String> {
    let fit = match fit_linear(sweep, options) {
        Ok(fit) => fit,
        Err(ResponseError::NotLinear(fit)) => {
            print_linear(&fit);
            write_report(args.report.as_deref(), &fit)?;
            return Err(ResponseError::NotLinear(fit).into());
        }
        Err(e) => return Err(e.into()),
    };
    print_linear(&fit);
    write_report(args.report.as_deref(), &fit)?;
    Ok(fit.response)
}

fn print_linear(fit: &LinearFit) {
    println!(
        "linear, {} bits: black level {:.2}, scale {:.6e} per code ({}); R² {:.6}, RMS residual \
         {:.2} codes, {} pixels",
        fit.bits,
        fit.black,
        fit.scale,
        fit.scale_unit,
        fit.r_squared,
        fit.rms_residual_codes,
        fit.pixels
    );
    for e in &fit.exposures {
        if e.pixels == 0 {
            println!(
                "  {} ({} µs × {}): no pixel 5 % of the range above black",
                e.file, e.exposure_micros, e.gain
            );
            continue;
        }
        println!(
            "  {} ({} µs × {}): {:+.3} % from the line ({} pixels)",
            e.file, e.exposure_micros, e.gain, e.deviation_percent, e.pixels
        );
    }
}

fn curve(args: &ResponseArgs, sweep: &Sweep, options: &ResponseOptions) -> anyhow::Result<String> {
    let out = args
        .out
        .as_deref()
        .context("--model curve writes a table: give --out TABLE.csv")?;
    let fit = fit_curve(sweep, options)?;
    print_curve(&fit);
    let about = format!(
        "rhocap response table: radiance per code of a {}-bit sensor, {}\n\
         measured between codes {} and {} (extrapolated beyond) by rhocap-agent calibrate \
         response --model curve",
        fit.bits, fit.scale_unit, fit.measured_codes[0], fit.measured_codes[1]
    );
    write_table(out, &fit.table, &about)?;
    println!("wrote {} ({} rows)", out.display(), fit.table.len());
    write_report(args.report.as_deref(), &fit)?;
    let path = match &args.rig {
        // Relative to the rig's folder when it is inside it, as the rig reads it.
        Some(rig) => relative_to(out, rig.parent().unwrap_or(Path::new(""))),
        None => out.to_owned(),
    };
    Ok(format!("table:{}", path.display()))
}

/// `path` relative to `folder` when it lies inside it, else absolute.
fn relative_to(path: &Path, folder: &Path) -> PathBuf {
    let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_owned());
    let (path, folder) = (abs(path), abs(folder));
    path.strip_prefix(&folder)
        .map(Path::to_owned)
        .unwrap_or(path)
}

fn print_curve(fit: &CurveFit) {
    println!(
        "curve (Debevec–Malik), {} bits, {} knots, λ {}: measured between codes {} and {}, RMS \
         residual {:.4} stops, {} pixels, {} samples; radiance {}",
        fit.bits,
        fit.knots,
        fit.lambda,
        fit.measured_codes[0],
        fit.measured_codes[1],
        fit.rms_residual_stops,
        fit.pixels,
        fit.samples,
        fit.scale_unit
    );
    for r in &fit.residuals {
        println!(
            "  {} ({} µs × {}): RMS {:.4} stops ({} samples)",
            r.file, r.exposure_micros, r.gain, r.rms_stops, r.samples
        );
    }
    if fit.monotone_fixes > 0 {
        println!(
            "  {} codes raised to their neighbour's radiance so the table never decreases",
            fit.monotone_fixes
        );
    }
}

fn check(
    args: &ResponseArgs,
    sweep: &Sweep,
    text: &str,
    options: &ResponseOptions,
) -> anyhow::Result<()> {
    let response: Response = text.parse()?;
    if let (Some(bits), Some(stated)) = (args.bits, response.bits()) {
        anyhow::ensure!(
            bits == stated,
            "--bits {bits}, but {text} is a response for {stated} bits"
        );
    }
    let (report, failed) = match check_response(sweep, &response, text, options) {
        Ok(report) => (report, false),
        Err(ResponseError::CheckFailed(report)) => (*report, true),
        Err(e) => return Err(e.into()),
    };
    print_check(&report);
    write_report(args.report.as_deref(), &report)?;
    if args.rig.is_some() {
        println!("(a checked response is not written into the rig)");
    }
    if failed {
        anyhow::bail!("{}", report.failure());
    }
    println!(
        "{text} holds: every ratio within {:.3} stops ({:.2} %) of the exposures' (at most {})",
        report.max_error_stops, report.max_error_percent, report.tolerance_stops
    );
    Ok(())
}

fn print_check(report: &CheckReport) {
    for p in &report.pairs {
        match (p.measured_ratio, p.error_stops) {
            (Some(m), Some(e)) => println!(
                "  {} → {}: exposure ×{:.4}, radiance ×{:.4}: {:+.4} stops ({} pixels)",
                p.shorter, p.longer, p.predicted_ratio, m, e, p.pixels
            ),
            _ => println!(
                "  {} → {}: {} pixels well exposed in both, not compared",
                p.shorter, p.longer, p.pixels
            ),
        }
    }
}
