//! `rhocap-agent calibrate …`: calibrations from recorded images, so they
//! run on the board or on the host. The work is in
//! [`rhocap_agent::calibrate`]; this reads the files and prints the result.

use anyhow::Context as _;
use clap::{Subcommand, ValueEnum};
use rhocap_agent::calibrate::board::{Board, BoardDetector};
use rhocap_agent::calibrate::file::{CalibrationFile, write_calibration_file};
use rhocap_agent::calibrate::image::{pngs_in, read_gray_png};
use rhocap_agent::calibrate::{CalibrateOptions, LensModel, RECOMMENDED_VIEWS, calibrate};
use rhocap_agent::pose::layout::MarkerLayout;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum CalibrateCommand {
    /// Fit a camera's intrinsics (focal lengths, principal point,
    /// distortion) to 15–40 images of a printed AprilTag board, and write
    /// the calibration JSON that `stream --calibration` reads.
    Intrinsics(IntrinsicsArgs),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ModelArg {
    /// OPENCV: k1, k2 radial and p1, p2 tangential distortion.
    Opencv,
    /// OPENCV_FISHEYE: equidistant with k1..k4, beyond 90° off axis.
    OpencvFisheye,
}

#[derive(Debug, clap::Args)]
pub struct IntrinsicsArgs {
    /// The board's marker layout (JSON, the format of `stream --markers`),
    /// every marker in the plane z = 0.
    #[arg(long, value_name = "BOARD.json")]
    layout: PathBuf,
    #[arg(long, value_enum)]
    model: ModelArg,
    /// Where the calibration goes (with its report under `calibration_report`).
    #[arg(long, value_name = "CALIBRATION.json")]
    out: PathBuf,
    /// Every PNG in this folder (by name), after the images named one by one.
    #[arg(long, value_name = "DIR")]
    images: Option<PathBuf>,
    /// Leave out images with too few corners or degenerate corners (listed
    /// in the report) instead of refusing the calibration.
    #[arg(long)]
    skip_bad_views: bool,
    /// Calibration images: 8- or 16-bit grayscale PNG, all of one size.
    #[arg(value_name = "IMAGE")]
    files: Vec<PathBuf>,
}

pub fn run(command: CalibrateCommand) -> anyhow::Result<()> {
    match command {
        CalibrateCommand::Intrinsics(args) => intrinsics(args),
    }
}

fn intrinsics(args: IntrinsicsArgs) -> anyhow::Result<()> {
    let layout = MarkerLayout::load(&args.layout)?;
    let board = Board::from_layout(&layout)
        .with_context(|| format!("{}: not a calibration board", args.layout.display()))?;
    let mut files = args.files.clone();
    if let Some(dir) = &args.images {
        files.extend(pngs_in(dir)?);
    }
    anyhow::ensure!(
        !files.is_empty(),
        "no images: name them (IMAGE...) or a folder of them (--images DIR)"
    );
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(8) as u8);
    let mut detector = BoardDetector::new(board, threads)?;
    let mut views = Vec::with_capacity(files.len());
    for path in &files {
        let gray = read_gray_png(path)?;
        let view = detector.detect(&path.display().to_string(), &gray)?;
        views.push(view);
    }
    let model = match args.model {
        ModelArg::Opencv => LensModel::OpenCv,
        ModelArg::OpencvFisheye => LensModel::OpenCvFisheye,
    };
    let options = CalibrateOptions {
        skip_bad_views: args.skip_bad_views,
        ..CalibrateOptions::new(model)
    };
    let result = calibrate(&views, &options)?;
    let report = &result.report;
    let c = &result.calibration;
    let s = &report.standard_deviation;
    println!(
        "{} {}×{}: fl_x {:.2} ± {:.2}, fl_y {:.2} ± {:.2}, cx {:.2} ± {:.2}, cy {:.2} ± {:.2} px",
        report.model, c.width, c.height, c.fl_x, s.fl_x, c.fl_y, s.fl_y, c.cx, s.cx, c.cy, s.cy
    );
    println!("distortion {:?}", c.model);
    println!(
        "RMS reprojection {:.3} px over {} corners of {} views ({} iterations)",
        report.rms_reprojection_px, report.corners, report.views, report.iterations
    );
    for image in &report.images {
        println!(
            "  {}: {} markers, RMS {:.3} px, max {:.3} px",
            image.file, image.markers, image.rms_px, image.max_px
        );
    }
    for skipped in &report.skipped {
        println!("  {}: left out: {}", skipped.file, skipped.reason);
    }
    if report.views < RECOMMENDED_VIEWS {
        eprintln!(
            "rhocap-agent: warning: {} views; {RECOMMENDED_VIEWS}–40, tilted in different \
             directions and covering the whole image, make a calibration that holds everywhere",
            report.views
        );
    }
    let file = CalibrationFile {
        calibration: result.calibration,
        calibration_report: result.report,
    };
    write_calibration_file(&args.out, &file)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
