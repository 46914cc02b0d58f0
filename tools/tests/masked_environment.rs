//! The light camera's blind spots, on a synthetic scene's recording whose
//! environment frames are masked as the agent masks them, the masked
//! texels holding NaN (which must not be read as light):
//!
//! - a sector of azimuth hidden in every latitude band (a mast, a second
//!   camera): the host fills it from the rest of each band, and the albedo
//!   stays as close to the truth as the unmasked run's, while the same
//!   sector as black light (zeros, no mask) overestimates ρ;
//! - a fisheye's blind cap (every direction more than 95° from up, 45.6 %
//!   of the sphere): no band there has a valid texel, the fill is the
//!   nearest band's mean, an extrapolation. The texels that face the cap
//!   are still estimated (black light withholds them); the report gives
//!   the masked share, and warns when more than half the sphere is masked;
//! - a frame masked entirely is refused, naming it.

use rhocap_host::ingest::capture::read_capture;
use rhocap_host::ingest::recording::{recording_source, write_recording};
use rhocap_host::pipeline::{Backend, Outcome, Quiet, RunOptions, capture_source, reconstruct};
use rhocap_host::recon::Settings;
use rhocap_host::scene::Mesh;
use rhocap_shared::envmap::texel_direction;
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::recording::{RecordingDecoder, recording_header};
use rhocap_shared::wire::{Message, PixelsV1, pack_mask};
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

const FRAMES: u32 = 12;

/// What a blind spot becomes in the rewritten recording.
#[derive(Clone, Copy, PartialEq)]
enum Blind {
    /// NaN pixels, masked.
    Masked,
    /// Zero pixels, no mask: black light.
    Black,
}

/// Copies a recording with the texels where `unseen(col, row, w, h)` rewritten.
fn rewrite(from: &Path, to: &Path, blind: Blind, unseen: impl Fn(u32, u32, u32, u32) -> bool) {
    let bytes = std::fs::read(from).unwrap();
    let mut out = recording_header().to_vec();
    let mut decoder = RecordingDecoder::new(256 << 20);
    decoder
        .push(&bytes, |m| {
            let mut env = m.unwrap();
            if let Message::EnvironmentFrameV1(e) = &mut env.message {
                let (w, h) = (e.width, e.height);
                let mut values = e.pixels.to_radiance(e.exposure_scale);
                let mut valid = vec![true; (w * h) as usize];
                for r in 0..h {
                    for c in 0..w {
                        let i = (r * w + c) as usize;
                        if unseen(c, r, w, h) {
                            valid[i] = false;
                            let v = if blind == Blind::Black { 0.0 } else { f32::NAN };
                            values[3 * i..3 * i + 3].fill(v);
                        }
                    }
                }
                e.pixels = PixelsV1::F32 { values };
                e.exposure_scale = 1.0;
                e.valid_mask = (blind == Blind::Masked).then(|| pack_mask(&valid));
            }
            out.extend(encode_envelope(&env));
        })
        .unwrap();
    std::fs::write(to, out).unwrap();
}

/// More than `degrees` from up: what a fisheye looking up with that half
/// field does not see.
fn beyond(degrees: f64) -> impl Fn(u32, u32, u32, u32) -> bool {
    move |c, r, w, h| texel_direction(c, r, w, h).y < degrees.to_radians().cos()
}

struct Scene {
    dir: tempfile::TempDir,
    whole: PathBuf,
    mesh: Mesh,
    truth: rhocap_host::image::RgbaImage,
}

fn scene(kind: SceneKind, atlas_size: u32, frames: u32) -> Scene {
    let dir = tempfile::tempdir().unwrap();
    let cap_dir = dir.path().join("capture");
    let opts = SynthOptions {
        atlas_size,
        frames,
        ..SynthOptions::new(kind)
    };
    synthesize(&opts, &cap_dir).unwrap();
    let capture = read_capture(&cap_dir).unwrap();
    let truth = capture_source(&capture, None).unwrap().truth.unwrap();
    let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
    let whole = dir.path().join("whole.rhorec");
    write_recording(&capture, &whole).unwrap();
    Scene {
        dir,
        whole,
        mesh,
        truth,
    }
}

struct Run {
    outcome: Outcome,
    mae: f64,
    coverage: f64,
    /// Mean signed error of ρ over the texels estimated (all channels).
    bias: f64,
}

impl Scene {
    fn run(&self, rec: &Path) -> Run {
        let mut source = recording_source(rec, None).unwrap();
        source.truth = Some(self.truth.clone());
        let options = RunOptions {
            backend: Some(Backend::Cpu),
            atlas_size: None,
            settings: Settings::default(),
            max_frames: None,
            replica: false,
            setup: Default::default(),
        };
        let outcome = reconstruct(
            &self.mesh,
            source,
            &options,
            &mut Quiet,
            &AtomicBool::new(false),
        )
        .unwrap();
        let (mut sum, mut n) = (0.0, 0usize);
        for (e, t) in outcome.atlases.albedo.pixels.iter().zip(&self.truth.pixels) {
            if e[3] > 0.0 && t[3] > 0.0 {
                for c in 0..3 {
                    sum += f64::from(e[c] - t[c]);
                }
                n += 3;
            }
        }
        let m = outcome.report.error.expect("the truth was given");
        Run {
            mae: m.mae,
            coverage: m.coverage,
            bias: sum / n.max(1) as f64,
            outcome,
        }
    }

    fn rewritten(
        &self,
        name: &str,
        blind: Blind,
        unseen: impl Fn(u32, u32, u32, u32) -> bool,
    ) -> Run {
        let p = self.dir.path().join(format!("{name}.rhorec"));
        rewrite(&self.whole, &p, blind, unseen);
        self.run(&p)
    }
}

fn line(what: &str, r: &Run) -> String {
    format!(
        "{what}: MAE {:.4}, bias {:+.4}, coverage {:.3}",
        r.mae, r.bias, r.coverage
    )
}

#[test]
fn a_masked_sector_is_filled_from_its_bands_not_read_as_black_light() {
    let s = scene(SceneKind::Convex, 64, FRAMES);
    // One sixth of the azimuth, at every latitude.
    let sector = |c: u32, _: u32, w: u32, _: u32| c < w / 6;
    let unmasked = s.run(&s.whole);
    let masked = s.rewritten("sector-masked", Blind::Masked, sector);
    let black = s.rewritten("sector-black", Blind::Black, sector);
    eprintln!(
        "convex sphere, {FRAMES} frames, 64², a sixth of the azimuth hidden:\n  {}\n  {}\n  {}",
        line("unmasked", &unmasked),
        line("masked, filled", &masked),
        line("black light", &black)
    );
    for r in [&unmasked, &masked, &black] {
        assert_eq!(r.outcome.report.frames_read, FRAMES as usize);
    }
    // The NaNs under the mask were not light; the fill is close to the
    // light that was there (the environment turns, so the sector hides
    // different parts of it frame by frame).
    assert!(
        masked.mae < unmasked.mae + 0.01 && masked.bias.abs() < 0.01,
        "masked {} (bias {}) vs unmasked {}",
        masked.mae,
        masked.bias,
        unmasked.mae
    );
    assert!(masked.coverage >= unmasked.coverage - 1e-9);
    // Black light: a sixth of the light missing, ρ too large.
    assert!(black.bias > 0.03, "black-light bias {}", black.bias);
    assert!(black.mae > masked.mae + 0.02);
    let m = masked.outcome.report.environment_masked.clone().unwrap();
    assert_eq!(m.frames, FRAMES as usize);
    // 21 of the 128 columns of synth's maps.
    assert!((m.max_fraction - 21.0 / 128.0).abs() < 1e-9, "{m:?}");
    assert_eq!(m.max_extrapolated_fraction, 0.0, "every band saw some sky");
    assert!(unmasked.outcome.report.environment_masked.is_none());
}

#[test]
fn a_fisheyes_blind_cap_is_extrapolated_reported_and_warned_about_when_large() {
    let s = scene(SceneKind::Convex, 64, FRAMES);
    let unmasked = s.run(&s.whole);
    let masked = s.rewritten("cap-masked", Blind::Masked, beyond(95.0));
    let black = s.rewritten("cap-black", Blind::Black, beyond(95.0));
    eprintln!(
        "convex sphere, {FRAMES} frames, 64², blind beyond 95° from up:\n  {}\n  {}\n  {}",
        line("unmasked", &unmasked),
        line("masked, extrapolated", &masked),
        line("black light", &black)
    );
    // Under black light the lower half of the sphere has (almost) no
    // irradiance and is withheld; with the fill it is estimated.
    assert!(
        (masked.coverage - unmasked.coverage).abs() < 1e-9,
        "{} vs {}",
        masked.coverage,
        unmasked.coverage
    );
    assert!(
        black.coverage < unmasked.coverage - 0.1,
        "{}",
        black.coverage
    );
    // The report: the cap, (1 + cos 95°)/2 of the sphere, to the texels'
    // resolution; below the warning limit, as a normal fisheye is.
    let m = masked.outcome.report.environment_masked.clone().unwrap();
    let cap = (1.0 + 95f64.to_radians().cos()) / 2.0;
    assert_eq!(m.frames, FRAMES as usize);
    assert!(
        (m.mean_fraction - cap).abs() < 0.02 && (m.max_fraction - m.mean_fraction).abs() < 1e-9,
        "{m:?} vs {cap}"
    );
    let warned = |r: &Run| {
        r.outcome
            .report
            .warnings
            .iter()
            .find(|w| w.contains("of the sphere was masked"))
            .cloned()
    };
    assert_eq!(warned(&masked), None);
    // All of it is whole bands unseen: extrapolated.
    assert!(
        (m.max_extrapolated_fraction - m.max_fraction).abs() < 1e-9,
        "{m:?}"
    );
    // A narrower lens, 80°: (1 + cos 80°)/2 = 59 % masked, warned about.
    let narrow = s.rewritten("cap-80", Blind::Masked, beyond(80.0));
    let w = warned(&narrow).expect("a warning above half the sphere");
    let n = narrow.outcome.report.environment_masked.clone().unwrap();
    let cap = (1.0 + 80f64.to_radians().cos()) / 2.0;
    assert!((n.max_fraction - cap).abs() < 0.02, "{n:?} vs {cap}");
    assert!(
        w.starts_with("frame 0: ")
            && w.contains(&format!(
                "{:.0} % of the sphere was masked",
                n.max_fraction * 100.0
            )),
        "{w}"
    );
}

#[test]
fn an_environment_masked_entirely_is_refused_naming_the_frames() {
    let s = scene(SceneKind::Checker, 16, 2);
    let blind = s.dir.path().join("blind.rhorec");
    rewrite(&s.whole, &blind, Blind::Masked, |_, _, _, _| true);
    let mut source = recording_source(&blind, None).unwrap();
    let warnings = source.warnings.clone();
    let mut reasons = Vec::new();
    for (i, f) in source.frames.by_ref() {
        reasons.push((i, f.map(|_| ()).unwrap_err().to_string()));
    }
    assert_eq!(reasons.len(), 2);
    for (i, reason) in reasons {
        assert!(
            reason.contains(&format!(
                "frame {i}: its environment frame {i}: every texel is masked"
            )),
            "{reason}"
        );
    }
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("environment frame 0: every texel is masked")),
        "{warnings:?}"
    );
}
