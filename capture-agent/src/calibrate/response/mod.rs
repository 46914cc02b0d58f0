//! The sensor response from an exposure sweep (`rhocap-agent calibrate
//! response`): images of a static scene under a static light, each with
//! its exposure time (and gain), in the sensor's raw codes.
//!
//! - [`linear`]: a linear sensor's black level and how linear it is
//!   (codes = black + k·L·t at every pixel, one black level for all);
//!   refused when the codes are not on a line.
//! - [`curve`]: any monotone response, Debevec and Malik's g(Z) = ln E +
//!   ln Δt solved by least squares with a smoothness term and the hat
//!   weighting, written as a table of radiance per code (`table:FILE`).
//! - [`verify`]: a stated response (`log:…`, `linear:…`, `table:…`)
//!   against the sweep: the ratio of its radiances between two exposures
//!   must be the ratio of the exposures.
//! - [`input`]: the images and their exposures (`exposures.csv`).
//! - [`synthetic`]: sweeps of a known scene through a known response, for
//!   the tests.
//!
//! Radiance without an absolute reference is relative. Both fits use one
//! unit: **1 is the radiance that reads the middle code (2ⁿ⁻¹) after one
//! second of exposure at gain 1** (Debevec–Malik's g(middle) = 0; for a
//! linear sensor, scale = 1 / (2ⁿ⁻¹ − black)). With [`Reference`] (a
//! region of the scene whose radiance is known, a grey card measured with
//! a meter) the unit is the reference's. The rig's `exposure` divides by
//! the exposure time in seconds × gain, so a frame's radiance is in this
//! unit whatever exposure it was taken at.
//!
//! Every sweep is checked before any fit: at least [`MIN_EXPOSURES`]
//! different exposures, no code above the sensor's top, no image almost
//! all saturated, and codes that rise with the exposure from one image to
//! the next (a refusal names the images).

pub mod curve;
pub mod input;
pub mod linear;
pub mod synthetic;
pub mod verify;

use serde::Serialize;

/// Fewest different exposures a sweep needs: two fix a line, the third
/// shows whether it is one.
pub const MIN_EXPOSURES: usize = 3;

/// One image of the sweep, its codes at the sweep's sample pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepImage {
    pub name: String,
    pub exposure_micros: f64,
    /// A factor (1 = no amplification).
    pub gain: f64,
    pub codes: Vec<u16>,
}

impl SweepImage {
    /// Exposure time in seconds × gain: what the rig's `exposure` divides by.
    pub fn exposure(&self) -> f64 {
        self.exposure_micros * 1e-6 * self.gain
    }
}

/// The images of a sweep, shortest exposure first, each at the same
/// sample pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Sweep {
    pub width: u32,
    pub height: u32,
    /// Each sample's pixel, row-major index into the image.
    pub pixels: Vec<u32>,
    pub images: Vec<SweepImage>,
}

impl Sweep {
    /// A sweep of whole images (every pixel a sample), sorted by exposure.
    pub fn new(width: u32, height: u32, mut images: Vec<SweepImage>) -> Self {
        images.sort_by(|a, b| a.exposure().total_cmp(&b.exposure()));
        Self {
            width,
            height,
            pixels: (0..width * height).collect(),
            images,
        }
    }

    /// The samples (indices into `pixels`) inside `region`.
    pub fn samples_in(&self, region: &Region) -> Vec<usize> {
        self.pixels
            .iter()
            .enumerate()
            .filter(|(_, p)| region.contains(**p % self.width, **p / self.width))
            .map(|(i, _)| i)
            .collect()
    }
}

/// A rectangle of the image, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Region {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Region {
    pub fn contains(&self, x: u32, y: u32) -> bool {
        x >= self.x && y >= self.y && x - self.x < self.width && y - self.y < self.height
    }
}

impl std::fmt::Display for Region {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{},{},{},{}", self.x, self.y, self.width, self.height)
    }
}

impl std::str::FromStr for Region {
    type Err = String;

    /// `X,Y,W,H`.
    fn from_str(s: &str) -> Result<Self, String> {
        let v: Vec<u32> = s
            .split(',')
            .map(|p| p.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("`{s}`: expected X,Y,W,H (whole pixels)"))?;
        match v[..] {
            [x, y, width, height] if width > 0 && height > 0 => Ok(Region {
                x,
                y,
                width,
                height,
            }),
            _ => Err(format!("`{s}`: expected X,Y,W,H with W and H above 0")),
        }
    }
}

/// A region of the scene whose radiance is known: it sets the unit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Reference {
    pub region: Region,
    pub radiance: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ResponseOptions {
    /// The sensor's code bits (codes 0 to 2ⁿ − 1).
    pub bits: u8,
    /// Codes at or above this are saturated (default: the top code).
    pub saturated_at: Option<u16>,
    pub min_exposures: usize,
    /// An image with more than this share of its codes saturated is
    /// refused: it carries almost nothing.
    pub max_saturated_share: f64,
    pub reference: Option<Reference>,
    /// `linear`: the codes of an exposure may lie at most this far from
    /// the line (mean over the pixels, relative to the signal above black).
    pub max_deviation_percent: f64,
    /// `curve`: the smoothness weight λ, and the knots g is solved at
    /// (codes between them interpolated; at most one per code).
    pub lambda: f64,
    pub knots: usize,
    /// `verify`: the largest error of a ratio between two exposures.
    pub tolerance_stops: f64,
}

impl ResponseOptions {
    pub fn new(bits: u8) -> Self {
        Self {
            bits,
            saturated_at: None,
            min_exposures: MIN_EXPOSURES,
            max_saturated_share: 0.9,
            reference: None,
            max_deviation_percent: 2.0,
            lambda: 1e-4,
            knots: 256,
            tolerance_stops: 0.05,
        }
    }

    pub fn top(&self) -> u16 {
        ((1u32 << self.bits.clamp(1, 16)) - 1) as u16
    }

    pub fn saturated(&self) -> u16 {
        self.saturated_at.unwrap_or(self.top()).min(self.top())
    }

    /// The middle code, 2ⁿ⁻¹: the relative unit's.
    pub fn middle(&self) -> u16 {
        (1u32 << (self.bits.clamp(1, 16) - 1)) as u16
    }
}

/// One image as the report lists it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageRow {
    pub file: String,
    pub exposure_micros: f64,
    pub gain: f64,
    pub saturated_percent: f64,
    pub median_code: u16,
}

#[derive(Debug, thiserror::Error)]
pub enum ResponseError {
    #[error("no images")]
    NoImages,
    #[error("{bits} bits: a sensor's codes have 1 to 16")]
    Bits { bits: u8 },
    #[error(
        "{image}: code {code} is above the top code {top} of a {bits}-bit sensor (wrong --bits, or \
         codes shifted into the high bits of 16)"
    )]
    CodeAboveTop {
        image: String,
        code: u16,
        top: u16,
        bits: u8,
    },
    #[error(
        "{distinct} different exposures ({images} images); a response needs at least {min}: \
         take the sweep at more exposures, a stop or two apart"
    )]
    TooFewExposures {
        distinct: usize,
        images: usize,
        min: usize,
    },
    #[error(
        "{image}: {percent:.1} % of its codes are saturated (≥ {at}), more than {max:.0} %: \
         shorten its exposure or leave it out"
    )]
    Saturated {
        image: String,
        percent: f64,
        at: u16,
        max: f64,
    },
    #[error(
        "{longer} ({longer_micros} µs) reads lower codes than {shorter} ({shorter_micros} µs) at \
         {percent:.0} % of the pixels well exposed in both: the codes must rise with the exposure \
         (is an exposure wrong in the list, or did the scene or the light change?)"
    )]
    NotMonotonic {
        shorter: String,
        shorter_micros: f64,
        longer: String,
        longer_micros: f64,
        percent: f64,
    },
    #[error("{0}")]
    TooFewUsable(String),
    #[error(
        "the reference region {region} has no pixel well exposed in any image (or lies outside \
         the {width}×{height} image)"
    )]
    ReferenceUnusable {
        region: Region,
        width: u32,
        height: u32,
    },
    #[error("{}", .0.refusal.clone().unwrap_or_default())]
    NotLinear(Box<linear::LinearFit>),
    #[error("the sweep does not determine the curve: {0}")]
    NoCurve(String),
    #[error("{}", .0.failure())]
    CheckFailed(Box<verify::CheckReport>),
    #[error("the stated response: {0}")]
    Response(String),
}

/// The sweep's images as the report lists them, after the checks every
/// fit shares.
pub fn check_sweep(
    sweep: &Sweep,
    options: &ResponseOptions,
) -> Result<Vec<ImageRow>, ResponseError> {
    if !(1..=16).contains(&options.bits) {
        return Err(ResponseError::Bits { bits: options.bits });
    }
    if sweep.images.is_empty() {
        return Err(ResponseError::NoImages);
    }
    let mut rows = Vec::with_capacity(sweep.images.len());
    for image in &sweep.images {
        rows.push(image_row(image, options)?);
    }
    let mut distinct = 1;
    for w in sweep.images.windows(2) {
        if w[1].exposure() > w[0].exposure() * (1.0 + 1e-9) {
            distinct += 1;
        }
    }
    if distinct < options.min_exposures {
        return Err(ResponseError::TooFewExposures {
            distinct,
            images: sweep.images.len(),
            min: options.min_exposures,
        });
    }
    check_rising(sweep, options)?;
    Ok(rows)
}

fn image_row(image: &SweepImage, options: &ResponseOptions) -> Result<ImageRow, ResponseError> {
    let top = options.top();
    if let Some(&code) = image.codes.iter().find(|&&c| c > top) {
        return Err(ResponseError::CodeAboveTop {
            image: image.name.clone(),
            code,
            top,
            bits: options.bits,
        });
    }
    let at = options.saturated();
    let n = image.codes.len().max(1) as f64;
    let share = image.codes.iter().filter(|&&c| c >= at).count() as f64 / n;
    if share > options.max_saturated_share {
        return Err(ResponseError::Saturated {
            image: image.name.clone(),
            percent: 100.0 * share,
            at,
            max: 100.0 * options.max_saturated_share,
        });
    }
    let mut sorted = image.codes.clone();
    sorted.sort_unstable();
    Ok(ImageRow {
        file: image.name.clone(),
        exposure_micros: image.exposure_micros,
        gain: image.gain,
        saturated_percent: 100.0 * share,
        median_code: sorted.get(sorted.len() / 2).copied().unwrap_or(0),
    })
}

/// Each image against the next longer one: at the pixels well exposed in
/// the shorter (5 % of the range up to saturation), most codes must not
/// fall. Noise makes some fall between close exposures, never most.
fn check_rising(sweep: &Sweep, options: &ResponseOptions) -> Result<(), ResponseError> {
    let at = options.saturated();
    let low = (f64::from(options.top()) * 0.05).ceil() as u16;
    for w in sweep.images.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        if b.exposure() <= a.exposure() * (1.0 + 1e-9) {
            continue;
        }
        let (mut seen, mut fell) = (0usize, 0usize);
        for (&za, &zb) in a.codes.iter().zip(&b.codes) {
            if za >= low && za < at {
                seen += 1;
                fell += usize::from(zb < za);
            }
        }
        if seen >= 10 && fell * 2 > seen {
            return Err(ResponseError::NotMonotonic {
                shorter: a.name.clone(),
                shorter_micros: a.exposure_micros,
                longer: b.name.clone(),
                longer_micros: b.exposure_micros,
                percent: 100.0 * fell as f64 / seen as f64,
            });
        }
    }
    Ok(())
}

/// Samples that tell something: above code 0 and below saturation.
pub(crate) fn usable(code: u16, saturated: u16) -> bool {
    code > 0 && code < saturated
}
