//! Pose matrices. nerfstudio's `transform_matrix` (camera-to-world, OpenGL camera axes) is a
//! row-major 4×4 list of rows; glam stores columns, so every conversion goes through here.

use glam::DMat4;

/// Matrix from a row-major `[[f64; 4]; 4]` (as in nerfstudio's `transform_matrix`).
pub fn mat4_from_rows(rows: [[f64; 4]; 4]) -> DMat4 {
    DMat4::from_cols_array_2d(&rows).transpose()
}

/// Row-major `[[f64; 4]; 4]` of a matrix (as in nerfstudio's `transform_matrix`).
pub fn rows_from_mat4(m: &DMat4) -> [[f64; 4]; 4] {
    m.transpose().to_cols_array_2d()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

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
}
