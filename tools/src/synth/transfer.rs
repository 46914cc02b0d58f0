//! The synthesis's use of the exact environment transfer
//! ([`rhocap_host::lighting::transfer`]): border dilation of the irradiance
//! atlas, and tests of the transfer on the synthetic scenes.

pub use rhocap_host::lighting::transfer::{BrightDirection, Interreflection, Transfer};

/// Fills texels outside the layout from their covered neighbours, a few
/// rings deep, so that bilinear lookups at chart borders never mix in zeros.
pub fn dilate(values: &mut [[f64; 3]], covered: &[bool], width: u32, height: u32, rings: u32) {
    let mut known = covered.to_vec();
    for _ in 0..rings {
        let mut next = known.clone();
        let snapshot = values.to_vec();
        for row in 0..height as i64 {
            for col in 0..width as i64 {
                let i = (row * width as i64 + col) as usize;
                if known[i] {
                    continue;
                }
                let mut sum = [0.0; 3];
                let mut n = 0.0;
                for (dr, dc) in [
                    (-1, 0),
                    (1, 0),
                    (0, -1),
                    (0, 1),
                    (-1, -1),
                    (1, 1),
                    (-1, 1),
                    (1, -1),
                ] {
                    let (r, c) = (row + dr, col + dc);
                    if r < 0 || c < 0 || r >= height as i64 || c >= width as i64 {
                        continue;
                    }
                    let j = (r * width as i64 + c) as usize;
                    if known[j] {
                        for k in 0..3 {
                            sum[k] += snapshot[j][k];
                        }
                        n += 1.0;
                    }
                }
                if n > 0.0 {
                    values[i] = sum.map(|s| s / n);
                    next[i] = true;
                }
            }
        }
        known = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scenes;
    use rhocap_host::image::RgbImage;
    use rhocap_host::scene::{GeometryAtlas, RayCaster};

    #[test]
    fn bright_split_adds_up_to_the_full_integral() {
        let obj = scenes::convex_sphere(32);
        let caster = RayCaster::new(&obj.mesh);
        let atlas = GeometryAtlas::build(&obj.mesh, 32, 32);
        let tr = Transfer::trace(&atlas, &caster, 32);
        let env = RgbImage::from_fn(32, 16, |c, r| {
            if (c, r) == (5, 4) {
                [500.0; 3]
            } else {
                [1.0 + c as f32 * 0.1, 1.0, 2.0]
            }
        });
        let full = tr.irradiance(&env, &[], 1024);
        let bright = tr.bright_directions(&env, 0.5, 8);
        assert!(!bright.is_empty());
        let rest = tr.irradiance(&env, &bright, 1024);
        for (i, t) in atlas.texels.iter().enumerate() {
            let Some(t) = t else { continue };
            let mut e = rest[i];
            for b in &bright {
                let cos = t.normal.dot(b.direction);
                if cos > 0.0 && caster.visible_towards(t.position, t.normal, b.direction) {
                    for c in 0..3 {
                        e[c] += b.radiance_solid_angle[c] * cos;
                    }
                }
            }
            for c in 0..3 {
                assert!(
                    (e[c] - full[i][c]).abs() < 1e-9 * full[i][c].max(1.0),
                    "texel {i}: {e:?} vs {:?}",
                    full[i]
                );
            }
        }
    }

    #[test]
    fn the_runs_sum_to_the_direction_by_direction_irradiance() {
        let pillars = scenes::concave_pillars();
        let caster = RayCaster::new(&pillars.mesh);
        let atlas = GeometryAtlas::build(&pillars.mesh, 48, 48);
        let tr = Transfer::trace(&atlas, &caster, 64);
        // A sky with a sun and colour that varies by direction.
        let env = RgbImage::from_fn(64, 32, |c, r| {
            let sun = if (c, r) == (40, 9) { 5e4 } else { 0.0 };
            [
                0.5 + c as f32 * 0.02 + sun,
                1.0 + r as f32 * 0.05,
                2.0 - c as f32 * 0.01,
            ]
        });
        let light = tr.grid_light(&env);
        let mut worst = 0f64;
        for row in 0..tr.texels().len() {
            let (runs, bits) = (
                tr.texel_irradiance(row, &light),
                tr.texel_irradiance_by_bits(row, &light.weights),
            );
            for c in 0..3 {
                worst = worst.max((runs[c] - bits[c]).abs() / bits[c].max(1e-3));
            }
        }
        assert!(worst < 1e-9, "worst relative difference {worst}");
        // The pillars shadow the plate: more than the hemisphere's rows.
        assert!(tr.mean_runs() > 10.0, "{} runs a texel", tr.mean_runs());
    }

    #[test]
    fn a_convex_object_sees_none_of_itself_and_pillars_see_the_plate() {
        let sphere = scenes::convex_sphere(24);
        let caster = RayCaster::new(&sphere.mesh);
        let atlas = GeometryAtlas::build(&sphere.mesh, 32, 32);
        let ir = Interreflection::trace(&atlas, &caster, &sphere.mesh, 16);
        assert!(
            ir.entry_count() == 0,
            "{} self-hits on a sphere",
            ir.entry_count()
        );

        let pillars = scenes::concave_pillars();
        let caster = RayCaster::new(&pillars.mesh);
        let atlas = GeometryAtlas::build(&pillars.mesh, 64, 64);
        let ir = Interreflection::trace(&atlas, &caster, &pillars.mesh, 16);
        assert!(ir.entry_count() > 0);
        // A uniform radiosity of 1 everywhere gives each texel the cosine-
        // weighted solid angle it sees of the object: between 0 and π.
        let e = ir.irradiance(&vec![[1.0; 3]; 64 * 64]);
        let max = e.iter().map(|v| v[0]).fold(0.0, f64::max);
        assert!(max > 0.3 && max < std::f64::consts::PI, "{max}");
    }
}
