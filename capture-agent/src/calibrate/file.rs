//! Calibration files: what `rhocap-agent stream --calibration` reads, and
//! what `rhocap-agent calibrate intrinsics` writes.
//!
//! The file is `rhocap_shared::camera::Calibration` as JSON (nerfstudio's
//! field names; `model` is `"Pinhole"`, `{"OpenCv": {k1, k2, p1, p2}}` or
//! `{"OpenCvFisheye": {k1, k2, k3, k4}}`). The reader ignores keys it does
//! not know, so the calibration command adds its report under
//! [`REPORT_KEY`] in the same file and the file can be used as it is.

use super::CalibrationReport;
use rhocap_shared::camera::Calibration;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The key of the calibration command's report in the file.
pub const REPORT_KEY: &str = "calibration_report";

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{path}: cannot read: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: not a calibration: {error}")]
    Parse {
        path: PathBuf,
        error: serde_json::Error,
    },
    #[error("{path}: cannot write: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
}

/// The calibration in a file, as `--calibration` reads it (the fields are
/// not validated here: the host validates every calibration it receives).
pub fn read_calibration(path: &Path) -> Result<Calibration, CalibrationFileError> {
    read_json(path)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CalibrationFileError> {
    let text = std::fs::read_to_string(path).map_err(|error| CalibrationFileError::Read {
        path: path.to_owned(),
        error,
    })?;
    serde_json::from_str(&text).map_err(|error| CalibrationFileError::Parse {
        path: path.to_owned(),
        error,
    })
}

/// A calibration file with the command's report beside the fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    #[serde(flatten)]
    pub calibration: Calibration,
    pub calibration_report: CalibrationReport,
}

/// The report in a file the calibration command wrote.
pub fn read_calibration_file(path: &Path) -> Result<CalibrationFile, CalibrationFileError> {
    read_json(path)
}

pub fn write_calibration_file(
    path: &Path,
    file: &CalibrationFile,
) -> Result<(), CalibrationFileError> {
    let mut text = serde_json::to_string_pretty(file).expect("plain data serialises");
    text.push('\n');
    std::fs::write(path, text).map_err(|error| CalibrationFileError::Write {
        path: path.to_owned(),
        error,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plain_calibration_reads_and_bad_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cam.json");
        let c = Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        std::fs::write(&p, serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(read_calibration(&p).unwrap(), c);
        std::fs::write(&p, "{\"model\": 3}").unwrap();
        let e = read_calibration(&p).unwrap_err().to_string();
        assert!(e.contains("cam.json: not a calibration"), "{e}");
        let e = read_calibration(&dir.path().join("none.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.json: cannot read"), "{e}");
    }
}
