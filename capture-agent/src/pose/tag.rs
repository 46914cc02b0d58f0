//! The tag36h11 family's bitmaps, read from the AprilTag library's own
//! code tables (`apriltag_to_image`), so a rendered tag and the detector
//! can never disagree about a bit.

// The safe `apriltag` crate does not expose a family's code table; this
// module reads it through the C API and nothing else here uses `unsafe`.
#![allow(unsafe_code)]

use apriltag_sys as sys;

/// One tag as printed: `total_width`² cells, row 0 at the top, `true` =
/// white. The outer ring is the white quiet zone, the next ring black; the
/// black square is `width_at_border` cells wide, and its edge is what a
/// layout's `size_m` measures (AprilTag's convention).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TagBitmap {
    pub total_width: u32,
    pub width_at_border: u32,
    pub white: Vec<bool>,
}

impl TagBitmap {
    /// Whether the point (x right, y up, in units of the black square's
    /// edge, origin at the tag's centre) is white; `None` off the paper.
    pub fn white_at(&self, x: f64, y: f64) -> Option<bool> {
        let cell = 1.0 / self.width_at_border as f64;
        let half = self.total_width as f64 / 2.0;
        let col = (x / cell + half).floor();
        let row = (half - y / cell).floor();
        let n = self.total_width as f64;
        if !(0.0..n).contains(&col) || !(0.0..n).contains(&row) {
            return None;
        }
        Some(self.white[row as usize * self.total_width as usize + col as usize])
    }
}

/// The family, created once; dropped with the library's destructor.
#[derive(Debug)]
pub struct Tag36h11 {
    family: *mut sys::apriltag_family_t,
}

impl Default for Tag36h11 {
    fn default() -> Self {
        // SAFETY: the constructor returns a fully initialised family (static tables).
        Self {
            family: unsafe { sys::tag36h11_create() },
        }
    }
}

impl Drop for Tag36h11 {
    fn drop(&mut self) {
        // SAFETY: created by tag36h11_create and destroyed once.
        unsafe { sys::tag36h11_destroy(self.family) }
    }
}

impl Tag36h11 {
    pub const NAME: &'static str = "tag36h11";

    /// How many ids the family has (587).
    pub fn count(&self) -> u32 {
        // SAFETY: `family` is valid for our lifetime.
        unsafe { (*self.family).ncodes }
    }

    pub fn bitmap(&self, id: u32) -> Option<TagBitmap> {
        if id >= self.count() {
            return None;
        }
        // SAFETY: id is in range (the C function asserts it); the image is
        // read within its width × height at its stride, then destroyed.
        unsafe {
            let family = &*self.family;
            let image = sys::apriltag_to_image(self.family, id as i32);
            let im = &*image;
            let (w, h, stride) = (im.width as usize, im.height as usize, im.stride as usize);
            let buf = std::slice::from_raw_parts(im.buf, stride * h);
            let white = (0..h)
                .flat_map(|r| (0..w).map(move |c| (r, c)))
                .map(|(r, c)| buf[r * stride + c] > 127)
                .collect();
            sys::image_u8_destroy(image);
            Some(TagBitmap {
                total_width: family.total_width as u32,
                width_at_border: family.width_at_border as u32,
                white,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tag36h11_bitmaps_have_a_white_quiet_zone_and_a_black_border() {
        let family = Tag36h11::default();
        assert_eq!(family.count(), 587);
        let tag = family.bitmap(0).unwrap();
        assert_eq!((tag.total_width, tag.width_at_border), (10, 8));
        let at = |r: usize, c: usize| tag.white[r * 10 + c];
        for i in 0..10 {
            assert!(at(0, i) && at(9, i) && at(i, 0) && at(i, 9), "quiet zone");
        }
        for i in 1..9 {
            assert!(
                !at(1, i) && !at(8, i) && !at(i, 1) && !at(i, 8),
                "black border"
            );
        }
        assert!(family.bitmap(587).is_none());
        assert_ne!(family.bitmap(1).unwrap(), tag, "ids differ");
        // The centre of the black square's corner cell, and the quiet zone.
        assert_eq!(tag.white_at(-0.45, 0.45), Some(false));
        assert_eq!(tag.white_at(-0.6, 0.0), Some(true));
        assert_eq!(tag.white_at(-0.7, 0.0), None);
    }
}
