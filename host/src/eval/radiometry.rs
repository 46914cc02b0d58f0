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
//!
//! **The colour matrix** (`--colour-matrix`, a ColorChecker only): where
//! both cameras see colours through the same mixing M of linear sRGB
//! (camera RGB = M · sRGB, rows of M summing to 1 so a white-balanced
//! camera reads grey as grey), a per-channel gain cannot undo the mixing.
//! Lit by irradiance of sRGB colour e, the chart's estimates are
//! ρ_est = diag(v) · M · diag(e) · ρ, v the gain's remaining error per
//! channel over the light camera's colour of e. A least-squares fit of B
//! in ρ_est ≈ B · ρ_known over the patches whose every channel is usable,
//! and the light's colour as the light camera saw it (e_cam = M · e, the
//! irradiance on the target's mean normal from its environment maps),
//! give M by a fixed point: e = M⁻¹ · e_cam, M = B · diag(1/e) with its
//! rows scaled to sum to 1. The file then holds the gain corrected by
//! v ⊙ e_cam and C = M⁻¹, which the frame loop applies to both cameras'
//! radiance at ingest (after the gain, for the observation camera): both
//! are then linear sRGB, and ρ is exact for light of any colour. The fit
//! takes one colour for the light over the whole target; what that leaves
//! is the residual in the file.

use super::PatchRow;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The format tag of a gain file.
pub const FORMAT: &str = "rhocap-gain/1";
/// The format tag of a gain file with a colour matrix (a reader of
/// `rhocap-gain/1` files would ignore the matrix, so it refuses these).
pub const FORMAT_WITH_MATRIX: &str = "rhocap-gain/2";
/// Patches (every channel usable) a colour matrix needs.
pub const MIN_MATRIX_PATCHES: usize = 6;
/// The chart's reflectances' normal matrix must be at least this well
/// conditioned (smallest over largest eigenvalue) for a colour fit.
pub const MIN_MATRIX_CONDITION: f64 = 1e-4;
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
    #[error("{path}: format: `{found}`, expected `{FORMAT}` or `{FORMAT_WITH_MATRIX}`")]
    Format { path: PathBuf, found: String },
    #[error("{path}: `{format}` {says}")]
    MatrixFormat {
        path: PathBuf,
        format: String,
        says: &'static str,
    },
    #[error("{path}: colour_matrix.camera_to_srgb: {why}")]
    Matrix { path: PathBuf, why: String },
    #[error("the colour matrix: {0}")]
    MatrixFit(String),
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
    #[error("{path}: cannot read the patch layout: {source}")]
    ReadLayout {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a {PATCH_LAYOUT_FORMAT} patch layout: {source}")]
    ParseLayout {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {field}: {why}")]
    BadLayout {
        path: PathBuf,
        field: String,
        why: String,
    },
}

/// The format tag of a patch layout file.
pub const PATCH_LAYOUT_FORMAT: &str = "rhocap-patches/1";

/// Where a target's patches lie in its mesh's UV layout: what a capture
/// folder's `capture.json` lists, as a file of its own for a target filmed
/// through the rig (a recording has no capture.json). `rhocap-tools synth`
/// writes one for its chart; for a printed chart, the rectangles of its
/// patches in the UV layout its mesh was made with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchLayout {
    pub format: String,
    pub patches: Vec<PatchRect>,
}

/// One patch: its name (for the ColorChecker, as in data/colorchecker.csv,
/// optionally numbered: `01 dark skin`) and the rectangle averaged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchRect {
    pub name: String,
    /// [u0, v0, u1, v1], 0 ≤ u0 < u1 ≤ 1 and 0 ≤ v0 < v1 ≤ 1.
    pub uv_rect: [f64; 4],
}

impl PatchLayout {
    pub fn new(patches: &[super::Patch]) -> Self {
        Self {
            format: PATCH_LAYOUT_FORMAT.to_owned(),
            patches: patches
                .iter()
                .map(|p| PatchRect {
                    name: p.name.clone(),
                    uv_rect: p.uv_rect,
                })
                .collect(),
        }
    }

    /// Reads and checks a layout; every error names the file and field.
    pub fn read(path: &Path) -> Result<Self, RadiometryError> {
        let text = std::fs::read_to_string(path).map_err(|source| RadiometryError::ReadLayout {
            path: path.to_owned(),
            source,
        })?;
        let layout: Self =
            serde_json::from_str(&text).map_err(|source| RadiometryError::ParseLayout {
                path: path.to_owned(),
                source,
            })?;
        layout
            .validate()
            .map_err(|(field, why)| RadiometryError::BadLayout {
                path: path.to_owned(),
                field,
                why,
            })?;
        Ok(layout)
    }

    fn validate(&self) -> Result<(), (String, String)> {
        if self.format != PATCH_LAYOUT_FORMAT {
            return Err((
                "format".into(),
                format!("`{}`, expected `{PATCH_LAYOUT_FORMAT}`", self.format),
            ));
        }
        if self.patches.is_empty() {
            return Err(("patches".into(), "empty: a target has patches".into()));
        }
        for (i, p) in self.patches.iter().enumerate() {
            let [u0, v0, u1, v1] = p.uv_rect;
            let inside = |a: f64, b: f64| (0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b);
            if !(inside(u0, u1) && inside(v0, v1) && u0 < u1 && v0 < v1) {
                return Err((
                    format!("patches[{i}].uv_rect"),
                    format!(
                        "{:?}: expected [u0, v0, u1, v1] with 0 ≤ u0 < u1 ≤ 1 and 0 ≤ v0 < v1 ≤ 1",
                        p.uv_rect
                    ),
                ));
            }
            if p.name.trim().is_empty() {
                return Err((format!("patches[{i}].name"), "empty".into()));
            }
            if let Some(j) = self.patches[..i].iter().position(|q| q.name == p.name) {
                return Err((
                    format!("patches[{i}].name"),
                    format!("`{}` is also patches[{j}]'s", p.name),
                ));
            }
        }
        Ok(())
    }

    /// The patches, their known reflectance still to be filled in.
    pub fn patches(&self) -> Vec<super::Patch> {
        self.patches
            .iter()
            .map(|p| super::Patch {
                name: p.name.clone(),
                uv_rect: p.uv_rect,
                albedo: [0.0; 3],
            })
            .collect()
    }

    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(
            path,
            serde_json::to_string_pretty(self).expect("a patch layout serialises") + "\n",
        )
    }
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
    /// The colour matrix shared by both cameras (`--colour-matrix`; then
    /// the format is [`FORMAT_WITH_MATRIX`] and `gain` is the one to use
    /// with it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour_matrix: Option<ColourMatrix>,
}

/// The colour matrix fitted beside the gain (see the module's text).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ColourMatrix {
    /// C = M⁻¹, rows R, G, B: linear sRGB = C · camera RGB, applied to
    /// both cameras' radiance.
    pub camera_to_srgb: [[f64; 3]; 3],
    /// The per-channel gain alone, before the matrix's correction of it.
    pub gain_alone: [f64; 3],
    /// Patches in the fit (every channel usable).
    pub patches_used: usize,
    /// RMS of C-corrected estimates against the known reflectances over
    /// those patches, before and after the matrix, reflectance units.
    pub rms_before: f64,
    pub rms_after: f64,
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
        colour_matrix: None,
    })
}

/// `fit` and then the colour matrix over the patches whose every channel
/// was usable; `gain` becomes the one to use with the matrix.
pub fn fit_with_colour_matrix(
    rows: &[PatchRow],
    capture: String,
    target: Target,
    light_colour_camera: [f64; 3],
) -> Result<GainFile, RadiometryError> {
    use glam::{DMat3, DVec3};
    if !matches!(target, Target::Colorchecker) {
        return Err(RadiometryError::MatrixFit(
            "needs the ColorChecker: a grey card has one colour, and a matrix needs several".into(),
        ));
    }
    let mut file = fit(rows, capture, target)?;
    // (known, estimate with the gain divided out) of every usable patch.
    let pairs: Vec<([f64; 3], [f64; 3])> = file
        .patches
        .iter()
        .filter(|p| p.ratio.iter().all(Option::is_some))
        .filter_map(|p| Some((p.known, p.estimate?)))
        .map(|(k, e)| (k, [0, 1, 2].map(|c| e[c] / file.gain[c])))
        .collect();
    if pairs.len() < MIN_MATRIX_PATCHES {
        return Err(RadiometryError::MatrixFit(format!(
            "{} patches have every channel usable, {MIN_MATRIX_PATCHES} needed",
            pairs.len()
        )));
    }
    let b = least_squares_matrix(&pairs)?;
    let e_cam = DVec3::from(light_colour_camera);
    if !(e_cam.min_element() > 0.0 && e_cam.is_finite()) {
        return Err(RadiometryError::MatrixFit(format!(
            "the light on the target has no colour to fit under: irradiance {e_cam}"
        )));
    }
    let e_cam = e_cam / e_cam.element_sum() * 3.0;
    // The fixed point: start from grey light.
    let mut m = row_normalised(b)?;
    for _ in 0..50 {
        let e = m.inverse() * e_cam;
        if e.min_element() <= 0.0 {
            return Err(RadiometryError::MatrixFit(format!(
                "the light's colour {e_cam} comes out as {e} in sRGB: not a light"
            )));
        }
        let next = row_normalised(b * DMat3::from_diagonal(e.recip()))?;
        let moved = (next - m)
            .abs()
            .to_cols_array()
            .iter()
            .fold(0f64, |a, v| a.max(*v));
        m = next;
        if moved < 1e-12 {
            break;
        }
    }
    if m.determinant().abs() < 1e-6 {
        return Err(RadiometryError::MatrixFit(
            "the fitted mixing is singular".into(),
        ));
    }
    let c = m.inverse();
    let e = c * e_cam;
    let v = b * DMat3::from_diagonal(e.recip()) * DVec3::ONE;
    let u = v * e_cam;
    // What the frame loop makes of a patch: the observation divided by the
    // corrected gain and both cameras mixed by C, then divided.
    let corrected = |est: [f64; 3]| {
        let observed = DVec3::from(est) * e_cam / u;
        ((c * observed) / (c * e_cam)).to_array()
    };
    let rms = |f: &dyn Fn([f64; 3]) -> [f64; 3]| {
        let sum: f64 = pairs
            .iter()
            .map(|(k, e)| {
                let g = f(*e);
                (0..3).map(|i| (g[i] - k[i]).powi(2)).sum::<f64>()
            })
            .sum();
        (sum / (3 * pairs.len()) as f64).sqrt()
    };
    let gain_alone = file.gain;
    file.gain = [0, 1, 2].map(|i| gain_alone[i] * u[i]);
    file.format = FORMAT_WITH_MATRIX.to_owned();
    file.method.push_str("; then a 3×3 colour matrix shared by both cameras, least squares over the patches with every channel usable (docs in eval::radiometry)");
    let rows = c.transpose().to_cols_array_2d();
    file.colour_matrix = Some(ColourMatrix {
        camera_to_srgb: rows,
        gain_alone,
        patches_used: pairs.len(),
        rms_before: rms(&|e| e),
        rms_after: rms(&corrected),
    });
    Ok(file)
}

/// `a` with its rows scaled to sum to 1 (a white-balanced camera).
fn row_normalised(a: glam::DMat3) -> Result<glam::DMat3, RadiometryError> {
    let sums = a * glam::DVec3::ONE;
    if sums.min_element() <= 0.0 {
        return Err(RadiometryError::MatrixFit(format!(
            "the fit maps grey to {sums}: not a camera's colour response"
        )));
    }
    Ok(glam::DMat3::from_diagonal(sums.recip()) * a)
}

/// B minimising Σ ‖estimate − B · known‖² (each row its own 3×3 normal
/// equations), refused where the known colours do not span RGB.
fn least_squares_matrix(pairs: &[([f64; 3], [f64; 3])]) -> Result<glam::DMat3, RadiometryError> {
    use glam::{DMat3, DVec3};
    let mut ktk = DMat3::ZERO;
    let mut kty = DMat3::ZERO; // column r: Σ k · estimate_r
    for (k, e) in pairs {
        let k = DVec3::from(*k);
        ktk += DMat3::from_cols(k * k.x, k * k.y, k * k.z);
        kty += DMat3::from_cols(k * e[0], k * e[1], k * e[2]);
    }
    let (lo, hi) = symmetric_eigen_bounds(&ktk);
    if !(lo > MIN_MATRIX_CONDITION * hi) {
        return Err(RadiometryError::MatrixFit(format!(
            "the patches' colours do not span RGB (condition {:.1e}, {MIN_MATRIX_CONDITION:.0e} needed)",
            lo / hi
        )));
    }
    // Rows of B are the solutions; B's rows = (ktk⁻¹ · kty)ᵀ's rows.
    Ok((ktk.inverse() * kty).transpose())
}

/// The smallest and largest eigenvalue of a symmetric positive
/// semi-definite 3×3 matrix (its characteristic cubic, in closed form).
fn symmetric_eigen_bounds(a: &glam::DMat3) -> (f64, f64) {
    let m = a.to_cols_array_2d();
    let p1 = m[0][1].powi(2) + m[0][2].powi(2) + m[1][2].powi(2);
    let q = (m[0][0] + m[1][1] + m[2][2]) / 3.0;
    if p1 == 0.0 {
        let d = [m[0][0], m[1][1], m[2][2]];
        return (
            d.iter().copied().fold(f64::INFINITY, f64::min),
            d.iter().copied().fold(0.0, f64::max),
        );
    }
    let p2 = (m[0][0] - q).powi(2) + (m[1][1] - q).powi(2) + (m[2][2] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let b = (*a - glam::DMat3::from_diagonal(glam::DVec3::splat(q))) * (1.0 / p);
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    (smallest, largest)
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
        match (file.format.as_str(), &file.colour_matrix) {
            (FORMAT, None) | (FORMAT_WITH_MATRIX, Some(_)) => {}
            (FORMAT, Some(_)) => {
                return Err(RadiometryError::MatrixFormat {
                    path: path.to_owned(),
                    format: file.format,
                    says: "has no colour matrix, but the file has one (a colour matrix is `rhocap-gain/2`)",
                });
            }
            (FORMAT_WITH_MATRIX, None) => {
                return Err(RadiometryError::MatrixFormat {
                    path: path.to_owned(),
                    format: file.format,
                    says: "needs a colour_matrix, and the file has none",
                });
            }
            _ => {
                return Err(RadiometryError::Format {
                    path: path.to_owned(),
                    found: file.format,
                });
            }
        }
        if let Some(m) = &file.colour_matrix {
            let c = glam::DMat3::from_cols_array_2d(&m.camera_to_srgb).transpose();
            let why = if !m.camera_to_srgb.iter().flatten().all(|v| v.is_finite()) {
                Some("every entry must be a finite number".to_owned())
            } else if c.determinant().abs() < 1e-6 {
                Some(format!("singular (determinant {:.2e})", c.determinant()))
            } else {
                None
            };
            if let Some(why) = why {
                return Err(RadiometryError::Matrix {
                    path: path.to_owned(),
                    why,
                });
            }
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

    /// The chart as a rig of two cameras whose colours are `m` · sRGB
    /// (rows summing to 1) and whose observation gain is `g` estimates it
    /// under light of sRGB colour `e`: π·observation / irradiance, both as
    /// the cameras see them.
    fn lit_chart(m: glam::DMat3, g: [f64; 3], e: glam::DVec3) -> Vec<PatchRow> {
        colorchecker()
            .into_iter()
            .map(|(name, known)| {
                let observed = m * (e * glam::DVec3::from(known)) * glam::DVec3::from(g);
                let rho = observed / (m * e);
                row(&name, known, Some(rho.to_array()))
            })
            .collect()
    }

    fn mixed_chart(m: glam::DMat3, g: [f64; 3]) -> Vec<PatchRow> {
        lit_chart(m, g, glam::DVec3::ONE)
    }

    const MIXING: [[f64; 3]; 3] = [[0.80, 0.15, 0.05], [0.10, 0.80, 0.10], [0.05, 0.15, 0.80]];

    #[test]
    fn the_colour_matrix_undoes_a_mixing_both_cameras_share() {
        let m = glam::DMat3::from_cols_array_2d(&MIXING).transpose();
        let g = [1.3, 1.25, 1.1];
        let f = fit_with_colour_matrix(
            &mixed_chart(m, g),
            "c".into(),
            Target::Colorchecker,
            [1.0; 3],
        )
        .unwrap();
        assert_eq!(f.format, FORMAT_WITH_MATRIX);
        let cm = f.colour_matrix.as_ref().unwrap();
        let c = glam::DMat3::from_cols_array_2d(&cm.camera_to_srgb).transpose();
        // C is M⁻¹, the gain the rig's, whatever the median made of them.
        assert!((c * m).abs_diff_eq(glam::DMat3::IDENTITY, 1e-9), "{c}");
        for ch in 0..3 {
            assert!((f.gain[ch] - g[ch]).abs() < 1e-9, "{:?}", f.gain);
        }
        assert!(cm.rms_after < 1e-9 && cm.rms_before > 0.01, "{cm:?}");
        // The chart's black, white (clamped at 1.3) and cyan's dark red are out.
        assert!((MIN_MATRIX_PATCHES..24).contains(&cm.patches_used));
        // And the file reads back as it was written (to the last digit
        // or so: serde_json's parse is not exact).
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.json");
        f.write(&path).unwrap();
        let back = GainFile::read(&path).unwrap();
        let back_c = back.colour_matrix.unwrap().camera_to_srgb;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * a.abs().max(1.0);
        assert!(
            back_c
                .iter()
                .flatten()
                .zip(cm.camera_to_srgb.iter().flatten())
                .all(|(a, b)| close(*a, *b))
        );
        assert!(back.gain.iter().zip(&f.gain).all(|(a, b)| close(*a, *b)));
        // Under warm light (as the light camera sees it) the same rig gives
        // the same matrix and gain: the light's colour is not the camera's.
        let warm = glam::DVec3::new(1.4, 1.0, 0.6);
        let f = fit_with_colour_matrix(
            &lit_chart(m, g, warm),
            "c".into(),
            Target::Colorchecker,
            (m * warm * 7.0).to_array(),
        )
        .unwrap();
        let cm = f.colour_matrix.unwrap();
        let c = glam::DMat3::from_cols_array_2d(&cm.camera_to_srgb).transpose();
        assert!((c * m).abs_diff_eq(glam::DMat3::IDENTITY, 1e-6), "{c}");
        assert!(
            (0..3).all(|ch| (f.gain[ch] - g[ch]).abs() < 1e-6),
            "{:?}",
            f.gain
        );
        assert!(cm.rms_after < 1e-6, "{cm:?}");
    }

    #[test]
    fn a_colour_matrix_is_refused_where_the_patches_cannot_give_one() {
        let grey = fit_with_colour_matrix(
            &[row("n", [0.2; 3], Some([0.26; 3]))],
            "c".into(),
            Target::Grey { reflectance: 0.2 },
            [1.0; 3],
        )
        .unwrap_err()
        .to_string();
        assert!(grey.contains("needs the ColorChecker"), "{grey}");
        // Only the neutrals: their colours do not span RGB.
        let neutrals: Vec<PatchRow> = mixed_chart(glam::DMat3::IDENTITY, [1.0; 3])
            .into_iter()
            .filter(|r| r.name.contains("neutral") || r.name.contains("white"))
            .chain((0..3).map(|i| row(&format!("grey{i}"), [0.3; 3], Some([0.3; 3]))))
            .collect();
        let e = fit_with_colour_matrix(&neutrals, "c".into(), Target::Colorchecker, [1.0; 3])
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not span RGB"), "{e}");
        let few = fit_with_colour_matrix(
            &mixed_chart(glam::DMat3::IDENTITY, [1.0; 3])[..5],
            "c".into(),
            Target::Colorchecker,
            [1.0; 3],
        )
        .unwrap_err()
        .to_string();
        assert!(few.contains("6 needed"), "{few}");
    }

    #[test]
    fn a_gain_file_s_format_and_its_matrix_must_agree() {
        let m = glam::DMat3::from_cols_array_2d(&MIXING).transpose();
        let f = fit_with_colour_matrix(
            &mixed_chart(m, [1.0; 3]),
            "c".into(),
            Target::Colorchecker,
            [1.0; 3],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let check = |edit: &dyn Fn(&mut GainFile), says: &str| {
            let mut g = f.clone();
            edit(&mut g);
            let path = dir.path().join("g.json");
            g.write(&path).unwrap();
            let e = GainFile::read(&path).unwrap_err().to_string();
            assert!(e.contains("g.json") && e.contains(says), "{e}");
        };
        check(&|g| g.format = FORMAT.into(), "has no colour matrix");
        check(&|g| g.colour_matrix = None, "needs a colour_matrix");
        check(
            &|g| g.colour_matrix.as_mut().unwrap().camera_to_srgb = [[1.0; 3]; 3],
            "singular",
        );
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
