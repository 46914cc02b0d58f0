//! The paper's confidence oracle: a weighted sum of four terms, each in
//! [0, 1], normalised by the sum of the weights.

use glam::{DMat4, DVec2, DVec3};
use serde::{Deserialize, Serialize};

/// The paper's weights: λd = 0.3, λa = 0.7, λp = 0.2, λv = 0.2.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceWeights {
    pub distance: f64,
    pub angle: f64,
    pub centre: f64,
    pub speed: f64,
    /// Views closer than this to the tangent plane (cosine) fade linearly to
    /// zero confidence: at grazing angles a texel's footprint smears over
    /// many pixels and the silhouette, whatever the other terms say.
    pub grazing_cosine: f64,
}

impl Default for ConfidenceWeights {
    fn default() -> Self {
        Self {
            distance: 0.3,
            angle: 0.7,
            centre: 0.2,
            speed: 0.2,
            grazing_cosine: 0.26, // cos 75°
        }
    }
}

/// Per-frame values the oracle needs once, not per texel.
#[derive(Clone, Copy, Debug)]
pub struct FrameContext {
    pub camera_position: DVec3,
    /// Depth range of the object's bounding sphere from this camera: the
    /// "normalised depth" is taken within it.
    pub near: f64,
    pub far: f64,
    pub image_centre: DVec2,
    pub half_diagonal: f64,
    /// The speed term for the whole frame.
    pub speed_term: f64,
}

impl FrameContext {
    pub fn new(
        world_from_camera: &DMat4,
        previous: Option<(f64, DMat4)>,
        time_secs: f64,
        object_centre: DVec3,
        object_radius: f64,
        width: u32,
        height: u32,
    ) -> Self {
        let camera_position = world_from_camera.w_axis.truncate();
        let dist = camera_position.distance(object_centre);
        let near = (dist - object_radius).max(dist * 1e-6);
        let far = dist + object_radius;
        Self {
            camera_position,
            near,
            far,
            image_centre: DVec2::new(width as f64, height as f64) * 0.5,
            half_diagonal: DVec2::new(width as f64, height as f64).length() * 0.5,
            speed_term: speed_term(previous, time_secs, world_from_camera, object_radius),
        }
    }
}

/// 1 for a still camera, falling as translation (in object radii per second)
/// and rotation (radians per second) speed up: both scale motion blur.
pub fn speed_term(
    previous: Option<(f64, DMat4)>,
    time_secs: f64,
    current: &DMat4,
    object_radius: f64,
) -> f64 {
    let Some((t0, prev)) = previous else {
        return 1.0;
    };
    let dt = time_secs - t0;
    if !(dt > 0.0) {
        return 1.0;
    }
    let translation = current.w_axis.truncate().distance(prev.w_axis.truncate());
    let r0 = glam::DMat3::from_mat4(prev);
    let r1 = glam::DMat3::from_mat4(*current);
    let rel = r0.transpose() * r1;
    let cos_angle = ((rel.x_axis.x + rel.y_axis.y + rel.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0);
    let angle = cos_angle.acos();
    let v = translation / dt / object_radius.max(f64::MIN_POSITIVE);
    let w = angle / dt;
    1.0 / (1.0 + v + w)
}

impl ConfidenceWeights {
    /// Confidence of one observation: texel at `position` with unit normal
    /// `normal`, seen at pixel `pixel`. 0 for back-facing views.
    pub fn evaluate(
        &self,
        ctx: &FrameContext,
        position: DVec3,
        normal: DVec3,
        pixel: DVec2,
    ) -> f64 {
        let to_camera = ctx.camera_position - position;
        let dist = to_camera.length();
        if !(dist > 0.0) {
            return 0.0;
        }
        let cos_view = normal.dot(to_camera / dist);
        if !(cos_view > 0.0) {
            return 0.0;
        }
        let depth = 1.0 - ((dist - ctx.near) / (ctx.far - ctx.near)).clamp(0.0, 1.0);
        let centre =
            1.0 - ((pixel - ctx.image_centre).length() / ctx.half_diagonal).clamp(0.0, 1.0);
        let total = self.distance + self.angle + self.centre + self.speed;
        if !(total > 0.0) {
            return 0.0;
        }
        let sum = self.distance * depth
            + self.angle * cos_view
            + self.centre * centre
            + self.speed * ctx.speed_term;
        let gate = if self.grazing_cosine > 0.0 {
            (cos_view / self.grazing_cosine).min(1.0)
        } else {
            1.0
        };
        (sum / total * gate).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx(speed_term: f64) -> FrameContext {
        FrameContext {
            camera_position: DVec3::new(0.0, 0.0, 3.0),
            near: 2.0,
            far: 4.0,
            image_centre: DVec2::new(160.0, 120.0),
            half_diagonal: 200.0,
            speed_term,
        }
    }

    #[test]
    fn head_on_centred_close_still_view_has_full_confidence() {
        let w = ConfidenceWeights::default();
        let c = w.evaluate(
            &ctx(1.0),
            DVec3::new(0.0, 0.0, 1.0 - 1e-12),
            DVec3::Z,
            DVec2::new(160.0, 120.0),
        );
        assert!((c - 1.0).abs() < 1e-9, "{c}");
    }

    #[test]
    fn each_term_lowers_confidence_by_its_weight() {
        let w = ConfidenceWeights::default();
        let full = w.evaluate(
            &ctx(1.0),
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::Z,
            DVec2::new(160.0, 120.0),
        );
        // At the far end of the depth range the distance term (0.3 of 1.4) is lost.
        let far = w.evaluate(
            &ctx(1.0),
            DVec3::new(0.0, 0.0, -1.0),
            DVec3::Z,
            DVec2::new(160.0, 120.0),
        );
        assert!((full - far - 0.3 / 1.4).abs() < 1e-9, "{full} {far}");
        // A moving camera with speed term 0 loses 0.2 of 1.4.
        let moving = w.evaluate(
            &ctx(0.0),
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::Z,
            DVec2::new(160.0, 120.0),
        );
        assert!((full - moving - 0.2 / 1.4).abs() < 1e-9);
        // The image corner loses the centre term.
        let corner = w.evaluate(
            &ctx(1.0),
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::Z,
            DVec2::new(0.0, 0.0),
        );
        assert!((full - corner - 0.2 / 1.4).abs() < 1e-9);
    }

    #[test]
    fn grazing_and_back_facing_views_go_to_zero() {
        let w = ConfidenceWeights::default();
        let p = DVec3::ZERO;
        let n = DVec3::X; // camera on +z: n·v = 0
        assert_eq!(w.evaluate(&ctx(1.0), p, n, DVec2::new(160.0, 120.0)), 0.0);
        assert_eq!(
            w.evaluate(&ctx(1.0), p, -DVec3::Z, DVec2::new(160.0, 120.0)),
            0.0
        );
        let nearly = DVec3::new(1.0, 0.0, 1e-3).normalize();
        assert!(w.evaluate(&ctx(1.0), p, nearly, DVec2::new(160.0, 120.0)) < 0.01);
    }

    #[test]
    fn speed_term_falls_with_motion() {
        let a = DMat4::IDENTITY;
        let b = DMat4::from_translation(DVec3::new(1.0, 0.0, 0.0));
        assert_eq!(speed_term(None, 0.0, &a, 1.0), 1.0);
        assert_eq!(speed_term(Some((0.0, a)), 1.0, &a, 1.0), 1.0);
        assert!((speed_term(Some((0.0, a)), 1.0, &b, 1.0) - 0.5).abs() < 1e-12);
        let r = DMat4::from_rotation_y(1.0);
        assert!((speed_term(Some((0.0, a)), 1.0, &r, 1.0) - 0.5).abs() < 1e-9);
    }
}
