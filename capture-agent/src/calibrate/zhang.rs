//! Closed-form starting points for the refinement.
//!
//! Pinhole-type lenses (`OPENCV`): Zhang (2000). A homography per view
//! maps the board plane to the image (normalised DLT, Hartley 1997); each
//! gives two linear constraints on the image of the absolute conic
//! B = K⁻ᵀK⁻¹, from which K follows in closed form (zero skew assumed, as
//! the shared camera model has none); each view's pose follows from its
//! homography and K. Distortion starts at zero.
//!
//! Fisheye lenses (`OPENCV_FISHEYE`): a homography of pixels assumes a
//! pinhole, so the fisheye starts from the equidistant model (r = f·θ,
//! k1..k4 = 0) with the principal point at the image centre. Pixels are
//! turned into rays through that model, and for the right f the rays of a
//! planar board are, up to scale, a homography of the board points
//! (d ∝ H·(X, Y, 1), solved linearly from d × H·X = 0, which holds at any
//! angle, beyond 90° too). f is the value that makes the views' rays fit
//! their homographies best (a 1-D search over the range where every corner
//! lies within the model's θ < π); the poses come from those homographies.
//!
//! Both report how well the views constrain the focal length: Zhang's
//! linear system on the (normalised) homographies, σ₄/σ₁ of its five
//! singular values. Boards that are all nearly parallel to the image plane
//! (or parallel to each other) leave B's null space more than
//! one-dimensional, and σ₄ falls towards σ₅ ≈ 0.

use super::model::{Intrinsics, LensModel, ViewPose};
use glam::{DMat3, DVec2, DVec3};
use nalgebra::{DMatrix, SMatrix, SymmetricEigen};

/// A homography and how well its corners determine it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography {
    /// Maps (X, Y, 1) on the board to a direction (pixels: (u, v, 1) up to
    /// scale; rays: the ray up to scale).
    pub h: DMat3,
    /// σ₈/σ₁ of the normalised DLT system: near zero when the corners leave
    /// the homography undetermined (nearly collinear, or too few).
    pub conditioning: f64,
}

/// Similarity that moves points to their centroid and scales their mean
/// distance from it to √2 (Hartley's normalisation).
fn normaliser(points: impl Iterator<Item = DVec2> + Clone) -> Option<DMat3> {
    let n = points.clone().count() as f64;
    let centroid = points.clone().sum::<DVec2>() / n;
    let mean = points.map(|p| (p - centroid).length()).sum::<f64>() / n;
    if !(mean > 0.0) || !mean.is_finite() {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean;
    Some(DMat3::from_cols(
        DVec3::new(s, 0.0, 0.0),
        DVec3::new(0.0, s, 0.0),
        DVec3::new(-s * centroid.x, -s * centroid.y, 1.0),
    ))
}

/// The homography taking board points to directions, from d × H·X = 0
/// (three rows per point, rank two). Directions must be well scaled
/// (unit rays, or normalised pixels with z = 1).
fn dlt(board: &[DVec2], dirs: &[DVec3]) -> Option<Homography> {
    if board.len() < 4 || board.len() != dirs.len() {
        return None;
    }
    let t = normaliser(board.iter().copied())?;
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (b, d) in board.iter().zip(dirs) {
        let x = t * b.extend(1.0);
        let x = [x.x, x.y, x.z];
        let mut rows = [[0.0; 9]; 3];
        for k in 0..3 {
            // c1 = d2 q3 − d3 q2, c2 = d3 q1 − d1 q3, c3 = d1 q2 − d2 q1,
            // with q_i = (row i of H)·x.
            rows[0][3 + k] = -d.z * x[k];
            rows[0][6 + k] = d.y * x[k];
            rows[1][k] = d.z * x[k];
            rows[1][6 + k] = -d.x * x[k];
            rows[2][k] = -d.y * x[k];
            rows[2][3 + k] = d.x * x[k];
        }
        for r in &rows {
            let v = SMatrix::<f64, 9, 1>::from_row_slice(r);
            ata += v * v.transpose();
        }
    }
    let eigen = SymmetricEigen::new(ata);
    let mut order: Vec<usize> = (0..9).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[a].total_cmp(&eigen.eigenvalues[b]));
    let largest = eigen.eigenvalues[order[8]].max(0.0);
    let second = eigen.eigenvalues[order[1]].max(0.0);
    if !(largest > 0.0) {
        return None;
    }
    let v = eigen.eigenvectors.column(order[0]);
    // Row-major H' (rows q1, q2, q3) → glam's columns.
    let hn = DMat3::from_cols(
        DVec3::new(v[0], v[3], v[6]),
        DVec3::new(v[1], v[4], v[7]),
        DVec3::new(v[2], v[5], v[8]),
    );
    let h = hn * t;
    h.is_finite().then_some(Homography {
        h,
        conditioning: (second / largest).sqrt(),
    })
}

/// Board → pixels, for pinhole-type lenses (pixels normalised first).
pub fn pixel_homography(board: &[DVec2], pixels: &[DVec2]) -> Option<Homography> {
    let t = normaliser(pixels.iter().copied())?;
    let dirs: Vec<DVec3> = pixels.iter().map(|p| t * p.extend(1.0)).collect();
    let mut hom = dlt(board, &dirs)?;
    hom.h = t.inverse() * hom.h;
    Some(hom)
}

/// Board → rays (any angle).
pub fn ray_homography(board: &[DVec2], rays: &[DVec3]) -> Option<Homography> {
    dlt(board, rays)
}

/// Zhang's system on homographies already in roughly normalised camera
/// coordinates: the zero-skew image of the absolute conic
/// b = (B11, B22, B13, B23, B33), and σ₄/σ₁.
fn absolute_conic(homographies: &[DMat3]) -> Option<([f64; 5], f64)> {
    let mut rows = Vec::with_capacity(2 * homographies.len());
    for h in homographies {
        let h = *h / h.to_cols_array().iter().map(|v| v * v).sum::<f64>().sqrt();
        // v_ij with the skew term (B12) left out.
        let v = |i: usize, j: usize| -> [f64; 5] {
            let (a, b) = (h.col(i), h.col(j));
            [
                a.x * b.x,
                a.y * b.y,
                a.z * b.x + a.x * b.z,
                a.z * b.y + a.y * b.z,
                a.z * b.z,
            ]
        };
        let (v12, v11, v22) = (v(0, 1), v(0, 0), v(1, 1));
        rows.push(v12);
        rows.push(std::array::from_fn(|k| v11[k] - v22[k]));
    }
    let m = DMatrix::from_fn(rows.len(), 5, |r, c| rows[r][c]);
    let svd = m.svd(false, true);
    let vt = svd.v_t?;
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    if order.len() < 5 {
        return None;
    }
    let s = &svd.singular_values;
    let conditioning = s[order[3]] / s[order[0]];
    let b = vt.row(order[4]);
    Some(([b[0], b[1], b[2], b[3], b[4]], conditioning))
}

/// The camera matrix that normalises pixel coordinates roughly (focal
/// from the image size, centre): Zhang's system is solved after it so
/// that its conditioning is that of the geometry, not of pixel units.
pub fn preconditioner(width: u32, height: u32) -> DMat3 {
    let s = 0.5 * f64::from(width + height);
    DMat3::from_cols(
        DVec3::new(s, 0.0, 0.0),
        DVec3::new(0.0, s, 0.0),
        DVec3::new(0.5 * f64::from(width), 0.5 * f64::from(height), 1.0),
    )
}

/// σ₄/σ₁ of Zhang's system for the views' homographies (pixel
/// homographies, or ray homographies with `k` the identity).
pub fn conditioning(homographies: &[DMat3], k_inv: &DMat3) -> Option<f64> {
    let hs: Vec<DMat3> = homographies.iter().map(|h| *k_inv * *h).collect();
    absolute_conic(&hs).map(|(_, c)| c)
}

/// Why no closed form came out.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ZhangError {
    #[error(
        "Zhang's closed form gives no real camera matrix (B11 = {b11:.3e}, B22 = {b22:.3e}, \
         λ = {lambda:.3e} must share a sign)"
    )]
    NotPositive { b11: f64, b22: f64, lambda: f64 },
    #[error("Zhang's linear system could not be solved")]
    Singular,
}

/// What an initialisation gives: the camera, each view's pose, and σ₄/σ₁.
#[derive(Clone, Debug, PartialEq)]
pub struct Initial {
    pub intrinsics: Intrinsics,
    pub poses: Vec<ViewPose>,
    pub conditioning: f64,
}

/// Zhang's closed-form camera matrix (zero skew) from pixel homographies.
pub fn pinhole_intrinsics(
    homographies: &[DMat3],
    width: u32,
    height: u32,
) -> Result<(DMat3, f64), ZhangError> {
    let k0 = preconditioner(width, height);
    let k0_inv = k0.inverse();
    let hs: Vec<DMat3> = homographies.iter().map(|h| k0_inv * *h).collect();
    let ([b11, b22, b13, b23, b33], cond) = absolute_conic(&hs).ok_or(ZhangError::Singular)?;
    let cx = -b13 / b11;
    let cy = -b23 / b22;
    let lambda = b33 - b13 * b13 / b11 - b23 * b23 / b22;
    let (fx2, fy2) = (lambda / b11, lambda / b22);
    if !(fx2 > 0.0 && fy2 > 0.0) {
        return Err(ZhangError::NotPositive { b11, b22, lambda });
    }
    let k = DMat3::from_cols(
        DVec3::new(fx2.sqrt(), 0.0, 0.0),
        DVec3::new(0.0, fy2.sqrt(), 0.0),
        DVec3::new(cx, cy, 1.0),
    );
    Ok((k0 * k, cond))
}

/// `camera_from_board` from a board → direction homography with the
/// camera matrix taken out (`k_inv`·H ∝ [r1 r2 t]); the sign is the one
/// that puts the corners along their rays, not opposite.
pub fn pose_from_homography(h: &DMat3, k_inv: &DMat3, board: &[DVec2], dirs: &[DVec3]) -> ViewPose {
    let mut a = *k_inv * *h;
    let along: f64 = board
        .iter()
        .zip(dirs)
        .map(|(b, d)| (*k_inv * *d).dot(a * b.extend(1.0)))
        .sum();
    if along < 0.0 {
        a = -a;
    }
    let scale = 2.0 / (a.x_axis.length() + a.y_axis.length());
    let r1 = a.x_axis * scale;
    let r2 = a.y_axis * scale;
    let t = a.z_axis * scale;
    ViewPose::from_matrix(nearest_rotation(DMat3::from_cols(r1, r2, r1.cross(r2))), t)
}

/// The rotation nearest a matrix (Frobenius norm), through its SVD.
fn nearest_rotation(m: DMat3) -> DMat3 {
    let a = nalgebra::Matrix3::from_column_slice(&m.to_cols_array());
    let svd = a.svd(true, true);
    let (u, vt) = (svd.u.expect("asked for"), svd.v_t.expect("asked for"));
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u = u;
        u.column_mut(2).neg_mut();
        r = u * vt;
    }
    DMat3::from_cols_slice(r.as_slice())
}

/// Zhang's initialisation for `OPENCV`: intrinsics, poses, conditioning.
/// `views` are each view's board points and pixels.
pub fn initialise_pinhole(
    views: &[(Vec<DVec2>, Vec<DVec2>)],
    homographies: &[DMat3],
    width: u32,
    height: u32,
) -> Result<Initial, ZhangError> {
    let (k, conditioning) = pinhole_intrinsics(homographies, width, height)?;
    let k_inv = k.inverse();
    let poses = views
        .iter()
        .zip(homographies)
        .map(|((board, pixels), h)| {
            let dirs: Vec<DVec3> = pixels.iter().map(|p| p.extend(1.0)).collect();
            pose_from_homography(h, &k_inv, board, &dirs)
        })
        .collect();
    Ok(Initial {
        intrinsics: Intrinsics {
            model: LensModel::OpenCv,
            fx: k.x_axis.x,
            fy: k.y_axis.y,
            cx: k.z_axis.x,
            cy: k.z_axis.y,
            distortion: [0.0; 4],
        },
        poses,
        conditioning,
    })
}

/// Rays (OpenCV axes) of pixels through an equidistant lens of focal `f`
/// centred at `c`.
fn equidistant_rays(pixels: &[DVec2], f: f64, c: DVec2) -> Vec<DVec3> {
    pixels
        .iter()
        .map(|p| {
            let m = (*p - c) / f;
            let theta = m.length();
            if theta == 0.0 {
                return DVec3::Z;
            }
            let s = theta.sin() / theta;
            DVec3::new(s * m.x, s * m.y, theta.cos())
        })
        .collect()
}

/// How far (pixels, summed squares) the views' equidistant rays at focal
/// `f` are from the best homography of their board points, and those
/// homographies.
fn equidistant_misfit(
    views: &[(Vec<DVec2>, Vec<DVec2>)],
    f: f64,
    c: DVec2,
) -> Option<(f64, Vec<DMat3>)> {
    let mut total = 0.0;
    let mut hs = Vec::with_capacity(views.len());
    for (board, pixels) in views {
        let rays = equidistant_rays(pixels, f, c);
        let h = ray_homography(board, &rays)?.h;
        let along: f64 = board
            .iter()
            .zip(&rays)
            .map(|(b, d)| d.dot(h * b.extend(1.0)))
            .sum();
        let h = if along < 0.0 { -h } else { h };
        for (b, d) in board.iter().zip(&rays) {
            let q = h * b.extend(1.0);
            // Angle between ray and model, in pixels of an equidistant lens.
            let angle = d.cross(q).length().atan2(d.dot(q));
            total += (f * angle).powi(2);
        }
        hs.push(h);
    }
    Some((total, hs))
}

/// The equidistant initialisation for `OPENCV_FISHEYE` (see the module
/// comment): focal from a 1-D search, principal point at the image centre,
/// poses from the ray homographies.
pub fn initialise_fisheye(
    views: &[(Vec<DVec2>, Vec<DVec2>)],
    width: u32,
    height: u32,
) -> Result<Initial, ZhangError> {
    let c = DVec2::new(0.5 * f64::from(width), 0.5 * f64::from(height));
    let max_r = views
        .iter()
        .flat_map(|(_, px)| px.iter().map(|p| (*p - c).length()))
        .fold(0.0, f64::max);
    let diagonal = f64::from(width).hypot(f64::from(height));
    // Every corner within θ < 3 rad at the smallest focal; the largest is
    // a narrow lens, where the misfit no longer changes with f.
    let (lo, hi) = ((max_r / 3.0).max(1e-3 * diagonal), 4.0 * diagonal);
    const STEPS: usize = 96;
    let at = |i: usize| lo * (hi / lo).powf(i as f64 / (STEPS - 1) as f64);
    let cost = |f: f64| equidistant_misfit(views, f, c).map_or(f64::INFINITY, |(m, _)| m);
    let costs: Vec<f64> = (0..STEPS).map(|i| cost(at(i))).collect();
    let best = (0..STEPS)
        .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
        .ok_or(ZhangError::Singular)?;
    if !costs[best].is_finite() {
        return Err(ZhangError::Singular);
    }
    // Golden-section search on log f between the grid neighbours.
    let (mut a, mut b) = (
        at(best.saturating_sub(1)).ln(),
        at((best + 1).min(STEPS - 1)).ln(),
    );
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut c1, mut c2) = (cost(x1.exp()), cost(x2.exp()));
    for _ in 0..60 {
        if c1 < c2 {
            b = x2;
            (x2, c2) = (x1, c1);
            x1 = b - g * (b - a);
            c1 = cost(x1.exp());
        } else {
            a = x1;
            (x1, c1) = (x2, c2);
            x2 = a + g * (b - a);
            c2 = cost(x2.exp());
        }
    }
    let f = (0.5 * (a + b)).exp();
    let (_, hs) = equidistant_misfit(views, f, c).ok_or(ZhangError::Singular)?;
    let identity = DMat3::IDENTITY;
    let conditioning = conditioning(&hs, &identity).ok_or(ZhangError::Singular)?;
    let poses = views
        .iter()
        .zip(&hs)
        .map(|((board, pixels), h)| {
            pose_from_homography(h, &identity, board, &equidistant_rays(pixels, f, c))
        })
        .collect();
    Ok(Initial {
        intrinsics: Intrinsics {
            model: LensModel::OpenCvFisheye,
            fx: f,
            fy: f,
            cx: c.x,
            cy: c.y,
            distortion: [0.0; 4],
        },
        poses,
        conditioning,
    })
}
