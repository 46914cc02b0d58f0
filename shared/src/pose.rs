//! Pose matrices. nerfstudio's `transform_matrix` (camera-to-world, OpenGL camera axes) is a
//! row-major 4×4 list of rows; glam stores columns, so every conversion goes through here.

use glam::{DMat4, DVec3};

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
