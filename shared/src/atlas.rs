//! Texture-atlas texel convention (OBJ/OpenGL): v points up, so image row 0 holds v ≈ 1.
//! Texel (col, row) of a W × H atlas has its centre at u = (col + 0.5)/W, v = 1 − (row + 0.5)/H.

use glam::DVec2;

/// Centre of texel (col, row) in atlas uv.
pub fn texel_center_uv(col: u32, row: u32, width: u32, height: u32) -> DVec2 {
    DVec2::new(
        (col as f64 + 0.5) / width as f64,
        1.0 - (row as f64 + 0.5) / height as f64,
    )
}

/// Continuous texel coordinates (col_f, row_f) = (u·W, (1 − v)·H): texel (col, row) covers
/// [col, col+1) × [row, row+1) and its centre is at integer + 0.5, so `floor` gives the texel.
pub fn texel_coords_from_uv(uv: DVec2, width: u32, height: u32) -> DVec2 {
    DVec2::new(uv.x * width as f64, (1.0 - uv.y) * height as f64)
}

/// Inverse of [`texel_coords_from_uv`].
pub fn uv_from_texel_coords(coords: DVec2, width: u32, height: u32) -> DVec2 {
    DVec2::new(coords.x / width as f64, 1.0 - coords.y / height as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conventions() {
        // Row 0 is the top of the image, i.e. v near 1.
        assert_eq!(texel_center_uv(0, 0, 4, 2), DVec2::new(0.125, 0.75));
        assert_eq!(texel_center_uv(3, 1, 4, 2), DVec2::new(0.875, 0.25));
        for (col, row) in [(0, 0), (3, 1), (2, 0)] {
            let c = texel_coords_from_uv(texel_center_uv(col, row, 4, 2), 4, 2);
            assert_eq!(c, DVec2::new(col as f64 + 0.5, row as f64 + 0.5));
            let uv = uv_from_texel_coords(c, 4, 2);
            assert_eq!(uv, texel_center_uv(col, row, 4, 2));
        }
        assert_eq!(
            texel_coords_from_uv(DVec2::new(0.0, 1.0), 4, 2),
            DVec2::ZERO
        );
        assert_eq!(
            texel_coords_from_uv(DVec2::new(1.0, 0.0), 4, 2),
            DVec2::new(4.0, 2.0)
        );
    }
}
