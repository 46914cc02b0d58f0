//! Writing a reconstruction's results: `albedo.exr` (RGBA, the capture
//! spec's output), `uncertainty.exr` (the total σ),
//! `uncertainty_statistical.exr` (its statistical part alone),
//! `confidence.exr` and `report.json` (assembled in [`report`]);
//! and, on request, the AR asset ([`gltf`]: a `.glb` with the mesh and the
//! albedo texture, and the same texture as `albedo.png`).

pub mod gltf;
pub mod report;
pub mod texture;

use crate::image::ImageError;
use crate::recon::Atlases;
use report::Report;
use std::path::{Path, PathBuf};

/// What a run gives: the atlases, its report and the replica.
#[derive(Debug)]
pub struct Outcome {
    pub atlases: Atlases,
    pub report: Report,
    /// The virtual replica of the last frame processed (HDR).
    pub replica: Option<crate::image::RgbImage>,
}

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: cannot create output folder: {source}")]
    CreateDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("{path}: cannot write report: {source}")]
    Report {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Paths of everything written.
#[derive(Clone, Debug)]
pub struct Written {
    pub albedo: PathBuf,
    pub uncertainty: PathBuf,
    pub statistical_uncertainty: PathBuf,
    pub confidence: PathBuf,
    pub report: PathBuf,
    /// `replica.exr` and `replica.png`, when a replica was rendered.
    pub replica: Option<(PathBuf, PathBuf)>,
}

pub fn write_outcome(out: &Path, outcome: &Outcome) -> Result<Written, OutputError> {
    std::fs::create_dir_all(out).map_err(|source| OutputError::CreateDir {
        path: out.to_owned(),
        source,
    })?;
    let w = Written {
        albedo: out.join("albedo.exr"),
        uncertainty: out.join("uncertainty.exr"),
        statistical_uncertainty: out.join("uncertainty_statistical.exr"),
        confidence: out.join("confidence.exr"),
        report: out.join("report.json"),
        replica: outcome
            .replica
            .as_ref()
            .map(|_| (out.join("replica.exr"), out.join("replica.png"))),
    };
    outcome.atlases.albedo.write_exr(&w.albedo)?;
    outcome.atlases.uncertainty.write_exr(&w.uncertainty)?;
    outcome
        .atlases
        .statistical_uncertainty
        .write_exr(&w.statistical_uncertainty)?;
    outcome.atlases.confidence.write_exr(&w.confidence)?;
    if let (Some(img), Some((exr, png))) = (&outcome.replica, &w.replica) {
        img.write_exr(exr)?;
        crate::render::write_png(png, img.width, img.height, &crate::render::tone_map(img))
            .map_err(|source| OutputError::Report {
                path: png.clone(),
                source,
            })?;
    }
    let json = serde_json::to_string_pretty(&outcome.report).expect("reports serialise");
    std::fs::write(&w.report, json + "\n").map_err(|source| OutputError::Report {
        path: w.report.clone(),
        source,
    })?;
    Ok(w)
}
