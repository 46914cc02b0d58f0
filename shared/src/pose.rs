//! Pose matrices. nerfstudio's `transform_matrix` (camera-to-world, OpenGL camera axes) is a
//! row-major 4×4 list of rows; glam stores columns, so every conversion goes through here.
//!
//! [`check_world_from_camera_rows`] is the one rule for a camera pose, applied wherever one
//! enters the host (a capture folder's `transform_matrix`, a recording's or the live link's
//! `PoseV1`).

use core::fmt;

use glam::{DMat3, DMat4, DVec3};

/// How far the rotation part of a pose may be from a rotation: the largest entry of `RᵀR − I`
/// and `|det R − 1|`. 1e-4, not tighter, because poses from other tools are often printed
/// with 6–7 digits (capture folders have always accepted that), and a capture folder exported
/// as a recording must be accepted by the recording reader too.
pub const ROTATION_TOLERANCE: f64 = 1e-4;
/// How far the last row of a pose may be from `[0, 0, 0, 1]`.
pub const LAST_ROW_TOLERANCE: f64 = 1e-6;

/// Why a camera-to-world matrix is not a pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PoseError {
    /// Entry (row, col) of the row-major matrix is NaN or infinite.
    NonFinite { row: usize, col: usize, value: f64 },
    /// The last row is not `[0, 0, 0, 1]` (within [`LAST_ROW_TOLERANCE`]).
    LastRow { found: [f64; 4] },
    /// The upper-left 3×3 is not a rotation (orthonormal, det +1) within
    /// [`ROTATION_TOLERANCE`].
    NotRotation { deviation: f64 },
}

impl fmt::Display for PoseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { row, col, value } => write!(
                f,
                "entry (row {row}, column {col}) is {value}, not a finite number"
            ),
            Self::LastRow { found } => {
                write!(f, "last row must be [0, 0, 0, 1], found {found:?}")
            }
            Self::NotRotation { deviation } => write!(
                f,
                "upper-left 3x3 is not a rotation (orthonormal, det +1; deviation \
                 {deviation:.2e} > {ROTATION_TOLERANCE:e})"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for PoseError {}

/// Largest deviation of `m` from a rotation: entries of `mᵀm − I` and `det − 1` (NaN when `m`
/// is not finite).
pub fn rotation_deviation(m: &DMat3) -> f64 {
    let e = m.transpose() * *m - DMat3::IDENTITY;
    e.to_cols_array()
        .iter()
        .fold(libm::fabs(m.determinant() - 1.0), |worst, x| {
            if x.is_nan() || worst.is_nan() {
                f64::NAN
            } else {
                worst.max(libm::fabs(*x))
            }
        })
}

/// Checks a row-major camera-to-world matrix (nerfstudio's `transform_matrix`, `PoseV1`'s
/// `world_from_camera_rows`): every entry finite, last row `[0, 0, 0, 1]`, rotation part a
/// rotation within [`ROTATION_TOLERANCE`].
pub fn check_world_from_camera_rows(rows: &[[f64; 4]; 4]) -> Result<(), PoseError> {
    for (row, r) in rows.iter().enumerate() {
        for (col, &value) in r.iter().enumerate() {
            if !value.is_finite() {
                return Err(PoseError::NonFinite { row, col, value });
            }
        }
    }
    let expected = [0.0, 0.0, 0.0, 1.0];
    if rows[3]
        .iter()
        .zip(expected)
        .any(|(x, e)| !(libm::fabs(x - e) <= LAST_ROW_TOLERANCE))
    {
        return Err(PoseError::LastRow { found: rows[3] });
    }
    let deviation = rotation_deviation(&DMat3::from_mat4(mat4_from_rows(*rows)));
    if !(deviation <= ROTATION_TOLERANCE) {
        return Err(PoseError::NotRotation { deviation });
    }
    Ok(())
}

/// Matrix from a row-major `[[f64; 4]; 4]` (as in nerfstudio's `transform_matrix`).
pub fn mat4_from_rows(rows: [[f64; 4]; 4]) -> DMat4 {
    DMat4::from_cols_array_2d(&rows).transpose()
}

/// Row-major `[[f64; 4]; 4]` of a matrix (as in nerfstudio's `transform_matrix`).
pub fn rows_from_mat4(m: &DMat4) -> [[f64; 4]; 4] {
    m.transpose().to_cols_array_2d()
}

/// Camera-to-world for a camera at `eye` looking at `target` with +y up,
/// OpenGL camera axes (the camera looks along its −z).
pub fn world_from_camera_looking_at(eye: DVec3, target: DVec3) -> DMat4 {
    let z = (eye - target).normalize();
    let x = DVec3::Y.cross(z).try_normalize().unwrap_or(DVec3::X);
    let y = z.cross(x);
    DMat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), eye.extend(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nerfstudio_transform_matrix() {
        // A camera at (0, 0, 2) looking at the origin: looking along −z is the OpenGL camera's
        // own view direction, so the rotation is the identity.
        let rows = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let world_from_camera = mat4_from_rows(rows);
        assert_eq!(
            world_from_camera.w_axis.truncate(),
            DVec3::new(0.0, 0.0, 2.0)
        );
        assert_eq!(
            world_from_camera.transform_point3(DVec3::ZERO),
            DVec3::new(0.0, 0.0, 2.0)
        );
        let camera_from_world = world_from_camera.inverse();
        let origin_in_camera = camera_from_world.transform_point3(DVec3::ZERO);
        assert_eq!(origin_in_camera, DVec3::new(0.0, 0.0, -2.0)); // in front
        assert_eq!(rows_from_mat4(&world_from_camera), rows);

        // A general matrix: element (r, c) lands in row r, column c.
        let mut rows = [[0.0; 4]; 4];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = (10 * r + c) as f64;
            }
        }
        let m = mat4_from_rows(rows);
        assert_eq!(m.row(1).z, 12.0);
        assert_eq!(m.col(3).x, 3.0);
        assert_eq!(rows_from_mat4(&m), rows);
    }

    /// The pose rule, one case per line: the rows and the outcome (`ok` or the message).
    #[test]
    fn pose_rules() {
        fn check(rows: [[f64; 4]; 4], expect: &str) {
            let got = match check_world_from_camera_rows(&rows) {
                Ok(()) => "ok".into(),
                Err(e) => alloc::string::ToString::to_string(&e),
            };
            assert_eq!(got, expect, "{rows:?}");
        }
        let rot = |m: DMat4| rows_from_mat4(&m);
        let r = DMat4::from_rotation_translation(
            glam::DQuat::from_euler(glam::EulerRot::YXZ, 0.3, -1.2, 2.0),
            DVec3::new(1.0, -2.0, 3.0),
        );
        check(rot(DMat4::IDENTITY), "ok");
        check(rot(r), "ok");
        // Printed with 6 digits: still a pose.
        check(rot(r).map(|row| row.map(|x| (x * 1e6).round() / 1e6)), "ok");
        let mut m = rot(r);
        m[1][2] = f64::NAN;
        check(m, "entry (row 1, column 2) is NaN, not a finite number");
        m = rot(r);
        m[0][3] = f64::INFINITY;
        check(m, "entry (row 0, column 3) is inf, not a finite number");
        m = rot(r);
        m[3] = [0.0, 0.0, 1.0, 1.0];
        check(
            m,
            "last row must be [0, 0, 0, 1], found [0.0, 0.0, 1.0, 1.0]",
        );
        // A scale, a mirror (det −1), a shear.
        check(
            rot(DMat4::from_scale(DVec3::splat(2.0))),
            "upper-left 3x3 is not a rotation (orthonormal, det +1; deviation 7.00e0 > 1e-4)",
        );
        check(
            rot(DMat4::from_scale(DVec3::new(-1.0, 1.0, 1.0))),
            "upper-left 3x3 is not a rotation (orthonormal, det +1; deviation 2.00e0 > 1e-4)",
        );
        m = rot(DMat4::IDENTITY);
        m[0][1] = 1e-3;
        check(
            m,
            "upper-left 3x3 is not a rotation (orthonormal, det +1; deviation 1.00e-3 > 1e-4)",
        );
    }

    #[test]
    fn looking_at_puts_the_target_on_the_view_axis() {
        let m = world_from_camera_looking_at(DVec3::new(3.0, 1.0, -2.0), DVec3::new(0.5, 0.0, 0.0));
        let target_in_camera = m.inverse().transform_point3(DVec3::new(0.5, 0.0, 0.0));
        assert!(
            target_in_camera.x.abs() < 1e-12
                && target_in_camera.y.abs() < 1e-12
                && target_in_camera.z < 0.0
        );
        // +y stays up: the camera's y axis has a positive world y.
        assert!(m.y_axis.y > 0.0);
    }
}
