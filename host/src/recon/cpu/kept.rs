//! Direct irradiance kept per texel while the frames' lights stay the
//! same. A light camera on a tripod under a static sky, or lights given
//! once, give the same lights frame after frame, and with them the same
//! shadows: rays are deterministic, and shadow maps are kept while their
//! lights do not turn ([`super::shadowmap::REUSE_TEXELS`]). A texel seen
//! again then takes the E it had instead of a shadow test per light (on
//! the 55k-triangle object, 64 lookups or rays per texel).
//!
//! The lights must be equal, not close: a kept E is the E this frame
//! would compute, bit for bit. A sky that changes at all (a moving sun,
//! a light camera's noise) starts a new set.

use super::shadowmap::ShadowMaps;
use crate::lighting::extract::Extractor;
use crate::lighting::{DirectionalLight, Environment};
use crate::recon::LightingModel;
use rayon::prelude::*;

/// One set of lights' direct E, per atlas texel where a frame computed it.
#[derive(Debug)]
pub struct KeptIrradiance {
    model: LightingModel,
    lights: Vec<DirectionalLight>,
    /// Per texel, E and the set it was computed for: a new set only
    /// counts on, so that a moving sky does not clear (or fault in) a
    /// megabyte-sized table every frame.
    irradiance: Vec<([f64; 3], u32)>,
    set: u32,
}

/// A run of texels' slots in the kept set: their E, where the set holds
/// one.
#[derive(Debug)]
pub struct Slots<'a> {
    entries: &'a mut [([f64; 3], u32)],
    set: u32,
}

impl Slots<'_> {
    /// The kept E of the run's texel `k`, where the set holds one.
    pub fn kept(&self, k: usize) -> Option<[f64; 3]> {
        let (e, set) = self.entries[k];
        (set == self.set).then_some(e)
    }

    /// Keeps `e` as the run's texel `k`'s.
    pub fn keep(&mut self, k: usize, e: [f64; 3]) {
        self.entries[k] = (e, self.set);
    }
}

impl KeptIrradiance {
    /// The set for `lights` under `model` over `texels` atlas texels:
    /// `kept` where it holds E for the same, else an empty one. `maps`:
    /// the frame's shadow maps, where the model has them; a set of maps
    /// that is not wholly the last frame's (a light turned, or the maps
    /// were drawn for another light in between) starts a new set.
    pub fn renew(
        kept: Option<Self>,
        model: LightingModel,
        lights: &[DirectionalLight],
        maps: Option<&ShadowMaps>,
        texels: usize,
    ) -> Self {
        match kept {
            Some(k)
                if k.model == model
                    && k.lights == lights
                    && k.irradiance.len() == texels
                    && maps.is_none_or(ShadowMaps::all_kept) =>
            {
                k
            }
            // Another set in the same table.
            Some(mut k) if k.irradiance.len() == texels && k.set < u32::MAX => {
                k.model = model;
                k.lights = lights.to_vec();
                k.set += 1;
                k
            }
            // Set 0 is no set's: every slot starts empty.
            _ => Self {
                model,
                lights: lights.to_vec(),
                irradiance: vec![([0.0; 3], 0); texels],
                set: 1,
            },
        }
    }

    /// The texels' slots in runs of `run` (the last one shorter).
    pub fn runs(&mut self, run: usize) -> impl IndexedParallelIterator<Item = Slots<'_>> {
        let set = self.set;
        self.irradiance
            .par_chunks_mut(run)
            .map(move |entries| Slots { entries, set })
    }

    /// How many texels have a kept E.
    pub fn known(&self) -> usize {
        self.irradiance.iter().filter(|e| e.1 == self.set).count()
    }
}

/// The lights last extracted, and what they were extracted from: an
/// environment image equal to the last one (the same frame file, a still
/// sky given once) gives the same lights without extracting them again
/// (on the object's bench, a few milliseconds of a 30 ms frame). Equal
/// means bit for bit, as for the kept E: a light camera's noise extracts
/// afresh.
#[derive(Debug, Default)]
pub struct KeptLights {
    last: std::sync::Mutex<Option<Extracted>>,
}

/// Lights and what they were extracted from.
#[derive(Debug)]
struct Extracted {
    env: Environment,
    count: usize,
    extractor: Extractor,
    lights: Vec<DirectionalLight>,
}

impl KeptLights {
    /// `count` lights of `env` by `extractor`: the kept ones where they
    /// came from the same, else `extract`'s (then kept).
    pub fn get_or_extract(
        &self,
        env: &Environment,
        count: usize,
        extractor: Extractor,
        extract: impl FnOnce() -> Vec<DirectionalLight>,
    ) -> Vec<DirectionalLight> {
        let mut last = self
            .last
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(e) = last.as_ref()
            && e.count == count
            && e.extractor == extractor
            && e.env.world_from_environment == env.world_from_environment
            && (std::sync::Arc::ptr_eq(&e.env.image, &env.image) || e.env.image == env.image)
        {
            return e.lights.clone();
        }
        let lights = extract();
        *last = Some(Extracted {
            env: env.clone(),
            count,
            extractor,
            lights: lights.clone(),
        });
        lights
    }
}

#[cfg(test)]
mod tests {
    use crate::cli::bench::procedural_sky;
    use crate::image::RgbImage;
    use crate::lighting::Environment;
    use crate::recon::cpu::CpuReconstruction;
    use crate::recon::{Frame, LightingModel, Reconstruction, Settings};
    use glam::DVec3;
    use rhocap_shared::camera::Calibration;

    /// The frames' direct E where the frame computed one, and how many
    /// texels the kept set held before each frame.
    fn run(
        cpu: &mut CpuReconstruction,
        frames: &[(Environment, f64)],
    ) -> (Vec<Vec<[f64; 3]>>, Vec<usize>) {
        let camera = Calibration::pinhole(160, 128, 150.0, 150.0, 80.0, 64.0);
        let observation = RgbImage::from_fn(160, 128, |_, _| [0.1; 3]);
        let (mut e, mut known) = (Vec::new(), Vec::new());
        for (i, (environment, azimuth)) in frames.iter().enumerate() {
            known.push(cpu.kept_irradiance.as_ref().map_or(0, |k| k.known()));
            let eye = DVec3::new(azimuth.cos(), 0.5, -azimuth.sin()) * 3.0;
            cpu.process(&Frame {
                index: i,
                time_secs: i as f64 / 30.0,
                observation: &observation,
                camera: &camera,
                environment,
                world_from_camera: rhocap_shared::pose::world_from_camera_looking_at(
                    eye,
                    DVec3::ZERO,
                ),
                observed_region: None,
            });
            e.push(cpu.last.as_ref().expect("a frame").irradiance.clone());
        }
        (e, known)
    }

    /// Under lights that stay the same, a texel seen again takes the E it
    /// had, and that E is the one the frame computes afresh, bit for bit
    /// (a reconstruction that sees only this frame); a light that turns
    /// starts a new set. For each N-lights rung: no shadows, shadow maps,
    /// shadow rays.
    fn check(model: LightingModel) {
        let mesh = crate::scene::shapes::shader_ball(3_000);
        let settings = Settings {
            atlas_size: 64,
            lights: 16,
            shadow_tile: 64,
            lighting: Some(model),
            ..Settings::default()
        };
        let still = procedural_sky(64, 0.3);
        // Turned by 10°: every light moves.
        let turned = procedural_sky(64, 0.3 + 10f64.to_radians());
        let azimuths = [0.0, 0.4, 0.8];
        let mut frames: Vec<_> = azimuths.iter().map(|a| (still.clone(), *a)).collect();
        frames.push((turned.clone(), 1.2));
        let mut cpu = CpuReconstruction::new(mesh.clone(), settings.clone());
        let (e, known) = run(&mut cpu, &frames);
        // Frame k's E, computed by a reconstruction that sees it alone.
        for (k, frame) in frames.iter().enumerate() {
            let mut fresh = CpuReconstruction::new(mesh.clone(), settings.clone());
            let (alone, _) = run(&mut fresh, std::slice::from_ref(frame));
            assert!(
                e[k] == alone[0],
                "{model:?}: frame {k}'s E differs from its own"
            );
        }
        let computed = |e: &[[f64; 3]]| e.iter().filter(|e| **e != [0.0; 3]).count();
        // Frames 1 and 2 find what the frames before them computed (the
        // camera turns by 23° a frame: they share texels).
        assert_eq!(known[1], computed(&e[0]), "{model:?}");
        assert!(known[2] > known[1], "{model:?}: {known:?}");
        let shared = e[1]
            .iter()
            .zip(&e[0])
            .filter(|(a, b)| **a != [0.0; 3] && **b != [0.0; 3])
            .count();
        assert!(shared > 0, "{model:?}: frames 0 and 1 share no texel");
        // The turned sky: a new set, holding only the last frame's.
        let k = cpu.kept_irradiance.as_ref().expect("kept");
        assert_eq!(k.known(), computed(&e[3]), "{model:?}");
    }

    /// The same image (even read again into another allocation) keeps
    /// its lights; a changed pixel, a turned light camera or another
    /// count extracts afresh, and gets what extraction gives.
    #[test]
    fn lights_are_extracted_again_only_for_another_environment() {
        use super::KeptLights;
        use crate::lighting::extract::{Extractor, extract_lights};
        use std::sync::Arc;
        let sky = procedural_sky(64, 0.3);
        let kept = KeptLights::default();
        let calls = std::cell::Cell::new(0);
        let get = |env: &Environment, count| {
            kept.get_or_extract(env, count, Extractor::Inversion, || {
                calls.set(calls.get() + 1);
                extract_lights(env, count, Extractor::Inversion)
            })
        };
        let first = get(&sky, 16);
        let copy = Environment::new(Arc::new((*sky.image).clone()), sky.world_from_environment);
        assert_eq!(get(&copy, 16), first);
        assert_eq!(get(&sky, 16), first);
        assert_eq!(calls.get(), 1);
        let mut image = (*sky.image).clone();
        let brightest = (0..image.pixels.len())
            .max_by(|a, b| image.pixels[*a][0].total_cmp(&image.pixels[*b][0]))
            .expect("pixels");
        image.pixels[brightest][0] *= 2.0;
        let brighter = Environment::new(Arc::new(image), sky.world_from_environment);
        let lights = get(&brighter, 16);
        assert_eq!(calls.get(), 2);
        assert_eq!(lights, extract_lights(&brighter, 16, Extractor::Inversion));
        assert_ne!(lights, first);
        let turned = Environment::new(
            sky.image.clone(),
            glam::DMat3::from_rotation_y(0.1) * sky.world_from_environment,
        );
        assert_eq!(
            get(&turned, 16),
            extract_lights(&turned, 16, Extractor::Inversion)
        );
        assert_eq!(calls.get(), 3);
        assert_eq!(get(&turned, 8).len(), 8);
        assert_eq!(calls.get(), 4);
    }

    #[test]
    fn a_texel_seen_again_under_the_same_lights_keeps_the_e_it_would_compute() {
        for model in [
            LightingModel::Lights,
            LightingModel::ShadowMaps,
            LightingModel::RayTraced,
        ] {
            check(model);
        }
    }
}
