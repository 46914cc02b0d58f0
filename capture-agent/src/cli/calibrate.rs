//! `rhocap-agent calibrate …`: calibrations from recorded images, so they
//! run on the board or on the host. The work is in
//! [`rhocap_agent::calibrate`]; this reads the files and prints the result.

use anyhow::Context as _;
use clap::{Subcommand, ValueEnum};
use rhocap_agent::calibrate::board::{Board, BoardDetector};
use rhocap_agent::calibrate::file::read_calibration;
use rhocap_agent::calibrate::file::{CalibrationFile, write_calibration_file};
use rhocap_agent::calibrate::image::{pngs_in, read_gray_png};
use rhocap_agent::calibrate::placement::place;
use rhocap_agent::calibrate::rectified::calibrate_rectified;
use rhocap_agent::calibrate::{CalibrateOptions, LensModel, RECOMMENDED_VIEWS, calibrate};
use rhocap_agent::pose::layout::MarkerLayout;
use rhocap_agent::rig::edit::{light_entry, set_light_placement};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum CalibrateCommand {
    /// Fit a camera's intrinsics (focal lengths, principal point,
    /// distortion) to 15–40 images of a printed AprilTag board, and write
    /// the calibration JSON that `stream --calibration` reads.
    Intrinsics(IntrinsicsArgs),
    /// Find the light camera's rotation in the world (marker) frame from
    /// images in which it sees the world's markers, and write it into the
    /// rig file (`world_from_camera`) or print it.
    Placement(PlacementArgs),
    /// Measure a sensor's response from an exposure sweep of a static
    /// scene (PNGs of its codes and their exposures): a linear sensor's
    /// black level and linearity, any sensor's curve as a table, or a
    /// check of a stated response; written into the rig's camera or printed.
    Response(super::calibrate_response::ResponseArgs),
}

#[derive(Debug, clap::Args)]
pub struct PlacementArgs {
    /// The rig file: its light camera's calibration and its `markers` are
    /// used (unless given below), and the placement is written into it,
    /// the rest of the file kept as it is.
    #[arg(long, value_name = "RIG.toml")]
    rig: Option<PathBuf>,
    /// The light camera's calibration (from `calibrate intrinsics`).
    #[arg(long, value_name = "CALIBRATION.json")]
    calibration: Option<PathBuf>,
    /// The world's marker layout (the `stream --markers` file).
    #[arg(long, value_name = "MARKERS.json")]
    layout: Option<PathBuf>,
    /// Also write the report (JSON): the placement, per-image errors.
    #[arg(long, value_name = "REPORT.json")]
    report: Option<PathBuf>,
    /// Every PNG in this folder (by name), after the images named one by one.
    #[arg(long, value_name = "DIR")]
    images: Option<PathBuf>,
    /// The light camera's images: 8- or 16-bit grayscale PNG of its
    /// calibration's size.
    #[arg(value_name = "IMAGE")]
    files: Vec<PathBuf>,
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
        CalibrateCommand::Placement(args) => placement(args),
        CalibrateCommand::Response(args) => super::calibrate_response::run(args),
    }
}

/// The images named one by one, then every PNG in `folder` (by name).
fn image_files(
    named: &[PathBuf],
    folder: Option<&std::path::Path>,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = named.to_vec();
    if let Some(dir) = folder {
        files.extend(pngs_in(dir)?);
    }
    anyhow::ensure!(
        !files.is_empty(),
        "no images: name them (IMAGE...) or a folder of them (--images DIR)"
    );
    Ok(files)
}

fn placement(args: PlacementArgs) -> anyhow::Result<()> {
    let entry = args.rig.as_deref().map(light_entry).transpose()?;
    let rig_says = |what: &str| match &args.rig {
        Some(r) => format!("{}'s light camera has no {what}", r.display()),
        None => "no --rig".into(),
    };
    let calibration = args
        .calibration
        .clone()
        .or_else(|| entry.as_ref().and_then(|e| e.calibration.clone()))
        .with_context(|| format!("give --calibration ({})", rig_says("calibration")))?;
    let layout = args
        .layout
        .clone()
        .or_else(|| entry.as_ref().and_then(|e| e.markers.clone()))
        .with_context(|| {
            format!(
                "give --layout ({})",
                rig_says("markers").replace("light camera has no", "file has no")
            )
        })?;
    let camera = read_calibration(&calibration)?;
    camera
        .validate()
        .with_context(|| format!("{}: not a valid calibration", calibration.display()))?;
    let layout_file = layout;
    let layout = MarkerLayout::load(&layout_file)?;
    let files = image_files(&args.files, args.images.as_deref())?;
    let images = files
        .iter()
        .map(|p| Ok((p.display().to_string(), read_gray_png(p)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let p = place(&camera, &layout, &images)?;
    println!(
        "light camera placed by {} markers of {} in {} images: RMS {:.3} px, max {:.3} px",
        p.markers_used.len(),
        layout_file.display(),
        p.views.len(),
        p.rms_px,
        p.max_px
    );
    for v in &p.views {
        let angle = v
            .angle_from_joint_deg
            .map_or("no pose of its own".into(), |a| {
                format!("{a:.3}° from the joint rotation")
            });
        println!(
            "  {}: {} markers, RMS {:.3} px, {angle}",
            v.name, v.markers, v.rms_px
        );
    }
    if !p.markers_dropped.is_empty() {
        println!("  markers left out as outliers: {:?}", p.markers_dropped);
    }
    let [x, y, z] = p.position_m;
    println!(
        "  position in the world: ({x:.4}, {y:.4}, {z:.4}) m (not used: the light is at infinity)"
    );
    for w in &p.warnings {
        eprintln!("rhocap-agent: warning: {w}");
    }
    if let Some(path) = &args.report {
        let text = serde_json::to_string_pretty(&p).expect("plain data serialises") + "\n";
        std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))?;
        println!("wrote {}", path.display());
    }
    match &args.rig {
        Some(rig) => {
            set_light_placement(rig, p.world_from_camera())?;
            println!(
                "wrote world_from_camera into {} (cameras[{}])",
                rig.display(),
                entry.map_or(0, |e| e.index)
            );
        }
        None => {
            let rows: Vec<String> = p
                .world_from_camera_rows
                .iter()
                .map(|r| format!("[{:.9}, {:.9}, {:.9}]", r[0], r[1], r[2]))
                .collect();
            println!(
                "world_from_camera = [{}]",
                rows.join(",\n                     ")
            );
        }
    }
    Ok(())
}

fn intrinsics(args: IntrinsicsArgs) -> anyhow::Result<()> {
    let layout = MarkerLayout::load(&args.layout)?;
    let board = Board::from_layout(&layout)
        .with_context(|| format!("{}: not a calibration board", args.layout.display()))?;
    let files = image_files(&args.files, args.images.as_deref())?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(8) as u8);
    let mut detector = BoardDetector::new(board, threads)?;
    let mut views = Vec::with_capacity(files.len());
    let mut images = Vec::with_capacity(files.len());
    for path in &files {
        let gray = read_gray_png(path)?;
        let view = detector.detect(&path.display().to_string(), &gray)?;
        views.push(view);
        images.push(gray);
    }
    let model = match args.model {
        ModelArg::Opencv => LensModel::OpenCv,
        ModelArg::OpencvFisheye => LensModel::OpenCvFisheye,
    };
    let options = CalibrateOptions {
        skip_bad_views: args.skip_bad_views,
        ..CalibrateOptions::new(model)
    };
    let first = calibrate(&views, &options)?;
    let first_rms = first.report.rms_reprojection_px;
    let result = calibrate_rectified(&mut detector, &images, &views, first, &options)?;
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
    if !report.rectified_rounds_rms_px.is_empty() {
        let rounds: Vec<String> = report
            .rectified_rounds_rms_px
            .iter()
            .map(|r| format!("{r:.3}"))
            .collect();
        println!(
            "corners found again in rectified images: RMS {first_rms:.3} → {} px",
            rounds.join(" → ")
        );
    }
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
