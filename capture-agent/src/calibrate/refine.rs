//! Levenberg–Marquardt over the intrinsics (fx, fy, cx, cy, four
//! distortion coefficients) and every view's pose, on the corners' pixel
//! reprojection error.
//!
//! Each corner's residual depends on the 8 intrinsics and its view's 6
//! pose parameters only, so the normal equations are assembled block by
//! block (a dense (8 + 6·views)² matrix, a few hundred unknowns). The
//! Jacobian is by central differences of the projection: its formulas
//! differ per model and near the optical axis, and 14 derivatives of a
//! closed-form projection per corner cost far less than detection.

use super::model::{INTRINSIC_PARAMETERS, Intrinsics, ViewPose};
use glam::DVec2;
use nalgebra::{DMatrix, DVector};

/// One view's corners: board points (metres, z = 0) and their pixels.
pub type ViewCorners<'a> = (&'a [DVec2], &'a [DVec2]);

const POSE: usize = 6;

/// The fit.
#[derive(Clone, Debug, PartialEq)]
pub struct Refined {
    pub intrinsics: Intrinsics,
    pub poses: Vec<ViewPose>,
    /// Levenberg–Marquardt iterations taken.
    pub iterations: usize,
    /// RMS over all corners of the 2-D reprojection error (pixels).
    pub rms_px: f64,
    /// One standard deviation of each intrinsic parameter (the order of
    /// [`Intrinsics::to_vector`]), from the Gauss–Newton covariance scaled
    /// by the residual variance.
    pub standard_deviation: [f64; INTRINSIC_PARAMETERS],
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RefineError {
    #[error(
        "view {view}: a corner of the initial guess does not project (behind the camera or beyond the lens model)"
    )]
    InitialNotProjecting { view: usize },
    #[error(
        "the normal equations are singular: the views do not determine every parameter \
         (vary the board's tilt and place it across the whole image)"
    )]
    Singular,
}

fn residual(k: &Intrinsics, pose: &ViewPose, board: DVec2, pixel: DVec2) -> Option<DVec2> {
    Some(k.project(pose.camera_point(board))? - pixel)
}

fn sum_squares(k: &Intrinsics, poses: &[ViewPose], views: &[ViewCorners]) -> Option<f64> {
    let mut total = 0.0;
    for (pose, (board, pixels)) in poses.iter().zip(views) {
        for (b, p) in board.iter().zip(pixels.iter()) {
            total += residual(k, pose, *b, *p)?.length_squared();
        }
    }
    Some(total)
}

/// Central-difference steps: relative for focal lengths, absolute for the
/// rest (pixels, dimensionless coefficients, radians, metres relative to
/// the board's distance).
fn intrinsic_step(k: &[f64], i: usize) -> f64 {
    match i {
        0 | 1 => 1e-6 * k[i].abs().max(1.0),
        2 | 3 => 1e-3,
        _ => 1e-7,
    }
}

/// The normal equations JᵀJ, Jᵀr and the cost at the current parameters;
/// `None` where a perturbed corner leaves the model's range.
fn normal_equations(
    k: &Intrinsics,
    poses: &[ViewPose],
    views: &[ViewCorners],
) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let n = INTRINSIC_PARAMETERS + POSE * poses.len();
    let mut jtj = DMatrix::<f64>::zeros(n, n);
    let mut jtr = DVector::<f64>::zeros(n);
    let kv = k.to_vector();
    for (v, (pose, (board, pixels))) in poses.iter().zip(views).enumerate() {
        let offset = INTRINSIC_PARAMETERS + POSE * v;
        let scale = pose.translation.length().max(1e-3);
        for (b, p) in board.iter().zip(pixels.iter()) {
            let r = residual(k, pose, *b, *p)?;
            // Columns: 8 intrinsics, then this view's 6 pose parameters.
            let mut jac = [DVec2::ZERO; INTRINSIC_PARAMETERS + POSE];
            for i in 0..INTRINSIC_PARAMETERS {
                let h = intrinsic_step(&kv, i);
                let mut plus = kv;
                let mut minus = kv;
                plus[i] += h;
                minus[i] -= h;
                let rp = residual(&Intrinsics::from_vector(k.model, &plus), pose, *b, *p)?;
                let rm = residual(&Intrinsics::from_vector(k.model, &minus), pose, *b, *p)?;
                jac[i] = (rp - rm) / (2.0 * h);
            }
            for i in 0..POSE {
                let h = if i < 3 { 1e-7 } else { 1e-7 * scale };
                let mut step = [0.0; POSE];
                step[i] = h;
                let rp = residual(k, &pose.stepped(&step), *b, *p)?;
                step[i] = -h;
                let rm = residual(k, &pose.stepped(&step), *b, *p)?;
                jac[INTRINSIC_PARAMETERS + i] = (rp - rm) / (2.0 * h);
            }
            let column = |i: usize| {
                if i < INTRINSIC_PARAMETERS {
                    i
                } else {
                    offset + i - INTRINSIC_PARAMETERS
                }
            };
            for a in 0..jac.len() {
                let ca = column(a);
                jtr[ca] += jac[a].dot(r);
                for b in 0..=a {
                    let cb = column(b);
                    let value = jac[a].dot(jac[b]);
                    jtj[(ca, cb)] += value;
                    if ca != cb {
                        jtj[(cb, ca)] += value;
                    }
                }
            }
        }
    }
    Some((jtj, jtr))
}

fn apply(k: &Intrinsics, poses: &[ViewPose], step: &DVector<f64>) -> (Intrinsics, Vec<ViewPose>) {
    let mut kv = k.to_vector();
    for (i, v) in kv.iter_mut().enumerate() {
        *v += step[i];
    }
    let poses = poses
        .iter()
        .enumerate()
        .map(|(v, pose)| {
            let o = INTRINSIC_PARAMETERS + POSE * v;
            pose.stepped(&step.as_slice()[o..o + POSE])
        })
        .collect();
    (Intrinsics::from_vector(k.model, &kv), poses)
}

/// Iterations at most; in practice 10–40 from Zhang's start.
const MAX_ITERATIONS: usize = 200;

/// Refines `initial` and `poses` (one per view) on `views`' corners.
pub fn refine(
    initial: Intrinsics,
    poses: Vec<ViewPose>,
    views: &[ViewCorners],
) -> Result<Refined, RefineError> {
    let mut k = initial;
    let mut poses = poses;
    for (v, (pose, (board, pixels))) in poses.iter().zip(views).enumerate() {
        let bad = board
            .iter()
            .zip(pixels.iter())
            .any(|(b, p)| residual(&k, pose, *b, *p).is_none());
        if bad {
            return Err(RefineError::InitialNotProjecting { view: v });
        }
    }
    let mut cost =
        sum_squares(&k, &poses, views).ok_or(RefineError::InitialNotProjecting { view: 0 })?;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        let Some((jtj, jtr)) = normal_equations(&k, &poses, views) else {
            break;
        };
        let mut accepted = false;
        let mut converged = false;
        for _ in 0..30 {
            let mut a = jtj.clone();
            for i in 0..a.nrows() {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&(-&jtr));
            let (k_new, poses_new) = apply(&k, &poses, &step);
            match sum_squares(&k_new, &poses_new, views) {
                Some(c) if c <= cost => {
                    converged = cost - c <= 1e-12 * cost.max(1e-30);
                    (k, poses, cost) = (k_new, poses_new, c);
                    lambda = (lambda / 3.0).max(1e-12);
                    accepted = true;
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted || converged {
            break;
        }
    }
    let corners: usize = views.iter().map(|(b, _)| b.len()).sum();
    let (jtj, _) = normal_equations(&k, &poses, views).ok_or(RefineError::Singular)?;
    let unknowns = jtj.nrows();
    let chol = jtj.cholesky().ok_or(RefineError::Singular)?;
    let residuals = 2 * corners;
    let variance = cost / (residuals.saturating_sub(unknowns)).max(1) as f64;
    let mut standard_deviation = [0.0; INTRINSIC_PARAMETERS];
    for (i, s) in standard_deviation.iter_mut().enumerate() {
        let mut e = DVector::<f64>::zeros(unknowns);
        e[i] = 1.0;
        *s = (chol.solve(&e)[i] * variance).sqrt();
    }
    Ok(Refined {
        intrinsics: k,
        poses,
        iterations,
        rms_px: (cost / corners.max(1) as f64).sqrt(),
        standard_deviation,
    })
}
