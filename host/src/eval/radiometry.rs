//! The radiometric match between the two cameras: ρ = πL/E divides the
//! observation camera's radiance by an irradiance from the light camera's,
//! so a gain g between them makes every estimate g·ρ. Filming a target of
//! known reflectance (the ColorChecker of `data/colorchecker.csv`, or a
//! grey card) and comparing its estimated patches with the known values
//! measures g per channel; dividing the observations by it makes ρ
//! absolute.
//!
//! The fit, per channel: the **median** of ρ_est/ρ_known over the usable
//! patches (a few bad patches — a highlight, a mis-placed rectangle — move
//! a median by at most a neighbour's ratio), its spread the ratios' robust
//! σ (1.4826 × their median absolute deviation). A patch's channel is left
//! out where the known reflectance is below [`MIN_KNOWN`] or the estimate
//! below [`MIN_ESTIMATE`] (too dark: noise and the lighting model's
//! absolute error make the ratio unreliable), or where the estimate is
//! above [`MAX_ESTIMATE`] (near 1, where the reconstruction clamps and
//! withholds ρ, so the ratio is biased low).

use super::PatchRow;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The format tag of a gain file.
pub const FORMAT: &str = "rhocap-gain/1";
/// Known reflectances below this are too dark to take a ratio of.
pub const MIN_KNOWN: f64 = 0.03;
/// Estimates below this are too dark to take a ratio of.
pub const MIN_ESTIMATE: f64 = 0.02;
/// Estimates above this are near the clamp at 1.
pub const MAX_ESTIMATE: f64 = 0.95;
/// Usable patches a channel needs, where the target has this many.
pub const MIN_PATCHES: usize = 3;

/// What was filmed: a target whose reflectance is known.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Target {
    /// The 24-patch ColorChecker (linear sRGB reflectances of
    /// `data/colorchecker.csv`, built in), its patches named as there
    /// (optionally numbered: `01 dark skin`).
    Colorchecker,
    /// A grey card of one reflectance in every channel.
    Grey { reflectance: f64 },
}

impl std::str::FromStr for Target {
    type Err = RadiometryError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "colorchecker" {
            return Ok(Self::Colorchecker);
        }
        let Some(value) = s.strip_prefix("grey:") else {
            return Err(RadiometryError::Target(s.to_owned()));
        };
        match value.parse::<f64>() {
            Ok(r) if r > 0.0 && r <= 1.0 => Ok(Self::Grey { reflectance: r }),
            _ => Err(RadiometryError::GreyReflectance(value.to_owned())),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RadiometryError {
    #[error(
        "--target `{0}`: expected `colorchecker` or `grey:RHO` (RHO the card's reflectance, in (0, 1])"
    )]
    Target(String),
    #[error("--target grey:{0}: the grey card's reflectance must be a number in (0, 1]")]
    GreyReflectance(String),
    #[error(
        "patch `{0}` is not one of the ColorChecker's 24 (named as in data/colorchecker.csv, optionally numbered: `01 dark skin`)"
    )]
    UnknownChartPatch(String),
    #[error("channel {channel}: {usable} usable patches, {needed} needed: {why}")]
    TooFewPatches {
        channel: &'static str,
        usable: usize,
        needed: usize,
        why: String,
    },
    #[error("{path}: cannot read the gain file: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a {FORMAT} gain file: {source}")]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: format: `{found}`, expected `{FORMAT}`")]
    Format { path: PathBuf, found: String },
    #[error("{path}: gain[{channel}] = {value}: a gain must be a positive number")]
    Gain {
        path: PathBuf,
        channel: usize,
        value: f64,
    },
    #[error("{path}: cannot write the gain file: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

const CHANNELS: [&str; 3] = ["R", "G", "B"];

/// The ColorChecker's reflectances (name, linear sRGB), from the copy of
/// `data/colorchecker.csv` built into the program. Cyan's slightly
/// negative red is clamped to 0.005, as the synthesizer does.
pub fn colorchecker() -> Vec<(String, [f64; 3])> {
    let csv = include_str!("../../../data/colorchecker.csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect("a column");
    let (n, r, g, b) = (col("name"), col("R_lin"), col("G_lin"), col("B_lin"));
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let num = |i: usize| f[i].trim().parse::<f64>().expect("a number").max(0.005);
            (f[n].to_owned(), [num(r), num(g), num(b)])
        })
        .collect()
}

/// The ColorChecker's reflectance of the patch named `name` (`dark skin`,
/// `01 dark skin` or `1`).
pub fn chart_reflectance(name: &str) -> Result<[f64; 3], RadiometryError> {
    let wanted = name.trim().to_lowercase();
    let (number, rest) = match wanted.split_once(' ') {
        Some((n, rest)) if n.parse::<usize>().is_ok() => (n.parse::<usize>().ok(), rest),
        _ => (wanted.parse::<usize>().ok(), wanted.as_str()),
    };
    colorchecker()
        .into_iter()
        .enumerate()
        .find(|(i, (n, _))| {
            let name_ok = n.to_lowercase() == rest || wanted.parse::<usize>().is_ok();
            let number_ok = number.is_none_or(|k| k == i + 1);
            name_ok && number_ok
        })
        .map(|(_, (_, rgb))| rgb)
        .ok_or_else(|| RadiometryError::UnknownChartPatch(name.to_owned()))
}

/// One patch in the fit: its rows and what became of each channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PatchResidual {
    pub name: String,
    pub known: [f64; 3],
    /// Mean estimated ρ over the patch (None: no texel estimated).
    pub estimate: Option<[f64; 3]>,
    pub texels: usize,
    /// ρ_est/ρ_known per channel, where the channel was usable.
    pub ratio: [Option<f64>; 3],
    /// estimate/gain − known per channel used (what is left after the
    /// match).
    pub residual: [Option<f64>; 3],
    /// Why a channel was left out (empty: every channel used).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub left_out: Vec<String>,
}

/// A `rhocap-gain/1` file: the gain between the cameras and how it was
/// measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainFile {
    pub format: String,
    /// The capture of the target it was measured from.
    pub capture: String,
    pub target: Target,
    /// How the gain was fitted.
    pub method: String,
    /// ρ estimated = gain × ρ known, per channel (R, G, B).
    pub gain: [f64; 3],
    /// The ratios' robust σ per channel (0 with one patch).
    pub spread: [f64; 3],
    /// Patches used per channel.
    pub patches_used: [usize; 3],
    pub patches: Vec<PatchResidual>,
}

/// Why a channel of a patch row is not used (None: it is).
fn left_out(known: f64, estimate: Option<f64>) -> Option<&'static str> {
    match estimate {
        None => Some("not estimated"),
        Some(_) if known < MIN_KNOWN => Some("known reflectance too dark"),
        Some(e) if e < MIN_ESTIMATE => Some("estimate too dark"),
        Some(e) if e > MAX_ESTIMATE => Some("estimate near the clamp at 1"),
        Some(_) => None,
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The gain per channel from patch rows whose `truth` is the known
/// reflectance (the median of the usable ratios; see the module's text).
pub fn fit(
    rows: &[PatchRow],
    capture: String,
    target: Target,
) -> Result<GainFile, RadiometryError> {
    let mut patches: Vec<PatchResidual> = rows
        .iter()
        .map(|r| {
            let mut left = Vec::new();
            let ratio = [0, 1, 2].map(|c| {
                let e = r.estimate.map(|e| e[c]);
                match left_out(r.truth[c], e) {
                    Some(why) => {
                        left.push(format!("{}: {why}", CHANNELS[c]));
                        None
                    }
                    None => e.map(|e| e / r.truth[c]),
                }
            });
            PatchResidual {
                name: r.name.clone(),
                known: r.truth,
                estimate: r.estimate,
                texels: r.texels,
                ratio,
                residual: [None; 3],
                left_out: left,
            }
        })
        .collect();
    let needed = MIN_PATCHES.min(rows.len()).max(1);
    let (mut gain, mut spread, mut used) = ([0.0; 3], [0.0; 3], [0usize; 3]);
    for c in 0..3 {
        let mut ratios: Vec<f64> = patches.iter().filter_map(|p| p.ratio[c]).collect();
        if ratios.len() < needed {
            let why = patches
                .iter()
                .flat_map(|p| p.left_out.iter().map(move |w| (p, w)))
                .filter(|(_, w)| w.starts_with(CHANNELS[c]))
                .map(|(p, w)| format!("{} ({})", p.name, &w[3..]))
                .collect::<Vec<_>>()
                .join(", ");
            return Err(RadiometryError::TooFewPatches {
                channel: CHANNELS[c],
                usable: ratios.len(),
                needed,
                why: if why.is_empty() {
                    "no patches".into()
                } else {
                    why
                },
            });
        }
        used[c] = ratios.len();
        gain[c] = median(&mut ratios);
        let mut deviations: Vec<f64> = ratios.iter().map(|r| (r - gain[c]).abs()).collect();
        spread[c] = 1.4826 * median(&mut deviations);
    }
    for p in &mut patches {
        let (estimate, ratio, known) = (p.estimate, p.ratio, p.known);
        p.residual = [0, 1, 2].map(|c| ratio[c].and(estimate).map(|e| e[c] / gain[c] - known[c]));
    }
    Ok(GainFile {
        format: FORMAT.to_owned(),
        capture,
        target,
        method: "per channel, the median of estimated/known ρ over the usable patches; spread: 1.4826 × the median absolute deviation".to_owned(),
        gain,
        spread,
        patches_used: used,
        patches,
    })
}

impl GainFile {
    /// Reads and checks a gain file; every error names it.
    pub fn read(path: &Path) -> Result<Self, RadiometryError> {
        let text = std::fs::read_to_string(path).map_err(|source| RadiometryError::Read {
            path: path.to_owned(),
            source,
        })?;
        let file: Self = serde_json::from_str(&text).map_err(|source| RadiometryError::Parse {
            path: path.to_owned(),
            source,
        })?;
        if file.format != FORMAT {
            return Err(RadiometryError::Format {
                path: path.to_owned(),
                found: file.format,
            });
        }
        for (channel, &value) in file.gain.iter().enumerate() {
            if !(value > 0.0 && value.is_finite()) {
                return Err(RadiometryError::Gain {
                    path: path.to_owned(),
                    channel,
                    value,
                });
            }
        }
        Ok(file)
    }

    pub fn write(&self, path: &Path) -> Result<(), RadiometryError> {
        let json = serde_json::to_string_pretty(self).expect("a gain file serialises");
        std::fs::write(path, json + "\n").map_err(|source| RadiometryError::Write {
            path: path.to_owned(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, truth: [f64; 3], estimate: Option<[f64; 3]>) -> PatchRow {
        PatchRow {
            name: name.into(),
            truth,
            estimate,
            texels: 10,
            max_abs_error: None,
        }
    }

    #[test]
    fn the_median_ignores_a_bad_patch_and_the_dark_and_clamped_ones() {
        let g = [1.3, 1.2, 0.9];
        let mut rows: Vec<PatchRow> = [0.2, 0.3, 0.4, 0.5, 0.6]
            .iter()
            .map(|&k| {
                row(
                    &format!("p{k}"),
                    [k; 3],
                    Some([k * g[0], k * g[1], k * g[2]]),
                )
            })
            .collect();
        // A highlight on one patch; a black one; one clamped at 1.
        rows.push(row("shiny", [0.3; 3], Some([0.9; 3])));
        rows.push(row("black", [0.01; 3], Some([0.05; 3])));
        rows.push(row("white", [0.9; 3], Some([1.0, 1.0, 0.81])));
        rows.push(row("unseen", [0.5; 3], None));
        let f = fit(&rows, "c".into(), Target::Colorchecker).unwrap();
        for c in 0..3 {
            assert!((f.gain[c] - g[c]).abs() < 1e-9, "{c}: {:?}", f.gain);
        }
        assert_eq!(f.patches_used, [6, 6, 7]);
        let black = &f.patches[6];
        assert_eq!(black.ratio, [None; 3]);
        assert!(
            black.left_out[0].contains("too dark"),
            "{:?}",
            black.left_out
        );
        assert!(f.patches[7].left_out[0].contains("clamp"));
        assert!(f.patches[0].residual[0].unwrap().abs() < 1e-9);
        assert_eq!(f.patches[7].residual[0], None);
    }

    #[test]
    fn too_few_usable_patches_say_which_and_why() {
        let rows = vec![
            row("a", [0.5; 3], Some([0.6; 3])),
            row("b", [0.01; 3], Some([0.01; 3])),
            row("c", [0.5; 3], None),
        ];
        let e = fit(&rows, "c".into(), Target::Colorchecker)
            .unwrap_err()
            .to_string();
        assert!(e.contains("channel R: 1 usable patches, 3 needed"), "{e}");
        assert!(e.contains("b (known reflectance too dark)") && e.contains("c (not estimated)"));
    }

    #[test]
    fn targets_and_chart_names_parse() {
        assert_eq!(
            "colorchecker".parse::<Target>().unwrap(),
            Target::Colorchecker
        );
        assert_eq!(
            "grey:0.18".parse::<Target>().unwrap(),
            Target::Grey { reflectance: 0.18 }
        );
        for bad in ["grey:0", "grey:1.5", "grey:x", "grey:-0.2"] {
            let e = bad.parse::<Target>().unwrap_err().to_string();
            assert!(e.contains("(0, 1]") && e.contains(&bad[5..]), "{bad}: {e}");
        }
        assert!(
            "gray"
                .parse::<Target>()
                .unwrap_err()
                .to_string()
                .contains("`gray`")
        );
        assert_eq!(colorchecker().len(), 24);
        let skin = chart_reflectance("dark skin").unwrap();
        assert_eq!(chart_reflectance("01 dark skin").unwrap(), skin);
        assert_eq!(chart_reflectance("1").unwrap(), skin);
        assert!((skin[0] - 0.172484).abs() < 1e-9);
        assert!(chart_reflectance("02 dark skin").is_err());
        assert!(
            chart_reflectance("mauve")
                .unwrap_err()
                .to_string()
                .contains("`mauve`")
        );
    }
}
