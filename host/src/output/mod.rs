//! Writing a reconstruction's results: `albedo.exr` (RGBA, the capture
//! spec's output), `uncertainty.exr`, `confidence.exr` and `report.json`.

use crate::image::ImageError;
use crate::pipeline::Outcome;
use std::path::{Path, PathBuf};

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
    pub confidence: PathBuf,
    pub report: PathBuf,
}

pub fn write_outcome(out: &Path, outcome: &Outcome) -> Result<Written, OutputError> {
    std::fs::create_dir_all(out).map_err(|source| OutputError::CreateDir {
        path: out.to_owned(),
        source,
    })?;
    let w = Written {
        albedo: out.join("albedo.exr"),
        uncertainty: out.join("uncertainty.exr"),
        confidence: out.join("confidence.exr"),
        report: out.join("report.json"),
    };
    outcome.atlases.albedo.write_exr(&w.albedo)?;
    outcome.atlases.uncertainty.write_exr(&w.uncertainty)?;
    outcome.atlases.confidence.write_exr(&w.confidence)?;
    let json = serde_json::to_string_pretty(&outcome.report).expect("reports serialise");
    std::fs::write(&w.report, json + "\n").map_err(|source| OutputError::Report {
        path: w.report.clone(),
        source,
    })?;
    Ok(w)
}
