//! The window: egui through eframe on wgpu. It runs on a thread of its own
//! (the frame loop keeps the main thread), takes a snapshot when it has
//! drawn the last one, and makes its pictures itself.
//!
//! What reaches it how: on a device shared with the GPU backend, the
//! albedo (the atlas panel and the 3-D panel's texture) by GPU: a copy of
//! the fused estimate on the device, made into sRGB pictures by
//! `albedo::AlbedoPass`. By CPU, through the snapshot: the atlases'
//! uncertainty and coverage (the σ and coverage panels, the guidance's
//! classes, which the albedo pass takes as one byte per texel, the next
//! view, the plots and the MAE need the total σ, whose resolution and
//! lighting terms the host computes), the observation, replica and
//! environment. On its own device (the CPU backend) everything comes by
//! CPU, as pictures uploaded per snapshot.

use super::albedo::{self, AlbedoPass};
use super::feed::{FrameRecord, ViewEvent, ViewFrame, ViewReceiver};
use super::guidance::{self, NeedCounts, NextView, TexelNeed};
use super::images::{
    self, MARK_CAMERA, MARK_NEXT, PLOT_COVERAGE, PLOT_FUSED, PLOT_INGEST, PLOT_MAE,
    PLOT_RECONSTRUCT, PLOT_SIGMA, Picture,
};
use super::orbit::{ObjectView, OrbitCamera, panel_point};
use super::{ViewError, ViewerOptions};
use crate::image::RgbaImage;
use crate::scene::{GeometryAtlas, Mesh, RayCaster};
use eframe::egui;
use glam::{DMat4, DVec2, DVec3};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::TryRecvError;
use std::sync::{Arc, Mutex};

fn colour(c: [u8; 3]) -> egui::Color32 {
    egui::Color32::from_rgb(c[0], c[1], c[2])
}

/// Painted frames between a new picture and its screenshot, so every
/// texture upload and the 3-D pass are in the frame that is captured.
const SETTLE_FRAMES: u32 = 3;

/// A point of the plots that needs the atlases (taken at snapshots).
#[derive(Clone, Copy, Debug)]
struct AtlasPoint {
    frames_read: usize,
    coverage: f64,
    mean_sigma: f64,
    mae: Option<f64>,
}

/// The pictures of the latest snapshot, as egui textures.
struct Panels {
    frames_read: usize,
    index: usize,
    lighting: String,
    counts: NeedCounts,
    next: Option<NextView>,
    /// Centre → current camera, and its distance.
    camera_direction: DVec3,
    camera_distance: f64,
    textures: Textures,
    /// The atlas panel's texture (the albedo pass's, or the CPU picture's)
    /// and its size.
    atlas: (egui::TextureId, [usize; 2]),
    lights: Vec<([f32; 2], f32)>,
    /// The next view's camera in the observation image (pixels of the
    /// composite), or the image-plane direction towards it.
    next_in_image: Option<NextInImage>,
    composite_size: [usize; 2],
}

/// One snapshot's pictures, before they become textures.
struct Pictures {
    composite: Picture,
    /// None where the albedo pass draws them on the GPU.
    albedo: Option<Picture>,
    /// The albedo on the 3-D view (tinted where asked).
    object: Option<Picture>,
    uncertainty: Picture,
    coverage: Picture,
    environment: Picture,
    /// The lights on the environment picture: where, and their share.
    lights: Vec<([f32; 2], f32)>,
}

/// The panels' textures, replaced in place from one snapshot to the next.
struct Textures {
    composite: egui::TextureHandle,
    /// None where the albedo pass draws the atlas on the GPU.
    atlas: Option<egui::TextureHandle>,
    uncertainty: egui::TextureHandle,
    coverage: egui::TextureHandle,
    environment: egui::TextureHandle,
}

impl Textures {
    fn upload(ctx: &egui::Context, old: Option<Textures>, p: &Pictures) -> Self {
        let tex = |name: &str, p: &Picture, old: Option<egui::TextureHandle>| {
            let img = egui::ColorImage::from_rgb([p.width as usize, p.height as usize], &p.rgb);
            match old {
                Some(mut t) => {
                    t.set(img, egui::TextureOptions::NEAREST);
                    t
                }
                None => ctx.load_texture(name, img, egui::TextureOptions::NEAREST),
            }
        };
        let (c, a, u, cov, e) = match old {
            Some(t) => (
                Some(t.composite),
                Some(t.atlas),
                Some(t.uncertainty),
                Some(t.coverage),
                Some(t.environment),
            ),
            None => (None, None, None, None, None),
        };
        Self {
            composite: tex("composite", &p.composite, c),
            atlas: match &p.albedo {
                Some(albedo) => Some(tex("atlas", albedo, a.flatten())),
                None => a.flatten(),
            },
            uncertainty: tex("uncertainty", &p.uncertainty, u),
            coverage: tex("coverage", &p.coverage, cov),
            environment: tex("environment", &p.environment, e),
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum NextInImage {
    /// In front of the camera, inside the image: this point, in [0, 1]².
    Point([f32; 2]),
    /// Elsewhere: move this way (unit, y down).
    Direction([f32; 2]),
}

enum Shot {
    /// Waiting for a first snapshot.
    First,
    /// Painting the first snapshot until it settles.
    SettlingFirst(u32),
    WaitingFirst,
    /// Taking snapshots until the run ends.
    Running,
    SettlingLast(u32),
    WaitingLast,
    Done,
}

struct Screenshots {
    dir: PathBuf,
    state: Shot,
    saved: Arc<Mutex<Vec<Result<PathBuf, String>>>>,
}

pub(super) struct App {
    rx: ViewReceiver,
    stop: Arc<AtomicBool>,
    options: ViewerOptions,
    mesh: Arc<Mesh>,
    caster: RayCaster,
    truth: Option<RgbaImage>,
    geometry: Option<GeometryAtlas>,
    object: Option<ObjectView>,
    object_texture: Option<egui::TextureId>,
    orbit: Option<OrbitCamera>,
    object_dirty: bool,
    clip_from_local: DMat4,
    shading: bool,
    tint: bool,
    panels: Option<Panels>,
    records: Vec<FrameRecord>,
    points: Vec<AtlasPoint>,
    finished: Option<String>,
    /// The run's final atlases, shown once every snapshot has been.
    final_atlases: Option<(usize, Box<crate::recon::Atlases>)>,
    /// The snapshot shown last (the final atlases are shown over it).
    last_frame: Option<Box<ViewFrame>>,
    shots: Option<Screenshots>,
    /// Where each panel's picture was drawn last, in physical pixels.
    layout: BTreeMap<&'static str, egui::Rect>,
    /// The status lines drawn last (into layout.json with the screenshots).
    status_lines: Vec<String>,
    failures: Vec<String>,
    /// When the window took its last snapshot; it asks for the next one
    /// `options.repaint_interval` later (each snapshot costs the frame loop
    /// an atlas readback and, for the total σ, the lighting term).
    taken_at: Option<std::time::Instant>,
    /// The adapter the window runs on.
    pub(super) adapter_name: String,
    /// On the GPU backend's device: the albedo panels come from the
    /// estimate on the device, drawn by this pass.
    albedo_pass: Option<AlbedoPass>,
    /// The albedo pass's atlas picture as an egui texture.
    atlas_native: Option<egui::TextureId>,
    /// Whether the snapshots come with the estimate on this device (false
    /// once one came without: the run is not on the GPU backend).
    reconstruction_on_device: bool,
}

impl App {
    pub(super) fn new(
        cc: &eframe::CreationContext<'_>,
        rx: ViewReceiver,
        stop: Arc<AtomicBool>,
        options: ViewerOptions,
        mesh: Arc<Mesh>,
        truth: Option<RgbaImage>,
        shared: bool,
    ) -> Result<Self, ViewError> {
        let state = cc.wgpu_render_state.as_ref().ok_or(ViewError::NoWgpu)?;
        let albedo_pass = shared.then(|| AlbedoPass::new(&state.device));
        let object = ObjectView::new(&state.device, &mesh);
        let object_texture = state.renderer.write().register_native_texture(
            &state.device,
            &object.target.create_view(&Default::default()),
            eframe::wgpu::FilterMode::Linear,
        );
        cc.egui_ctx.set_visuals(egui::Visuals::dark());
        let shots = options.screenshots.clone().map(|dir| Screenshots {
            dir,
            state: Shot::First,
            saved: Arc::default(),
        });
        Ok(Self {
            caster: RayCaster::new(&mesh),
            rx,
            stop,
            options,
            mesh,
            truth,
            geometry: None,
            object: Some(object),
            object_texture: Some(object_texture),
            orbit: None,
            object_dirty: false,
            clip_from_local: DMat4::IDENTITY,
            shading: false,
            tint: true,
            panels: None,
            records: Vec::new(),
            points: Vec::new(),
            finished: None,
            final_atlases: None,
            last_frame: None,
            shots,
            layout: BTreeMap::new(),
            status_lines: Vec::new(),
            failures: Vec::new(),
            taken_at: None,
            adapter_name: super::adapter_name(&state.adapter),
            albedo_pass,
            atlas_native: None,
            reconstruction_on_device: shared,
        })
    }

    /// Whether the window may take the next snapshot now.
    fn may_take_snapshot(&self) -> bool {
        match &self.shots {
            None => true,
            Some(s) => matches!(s.state, Shot::First | Shot::Running),
        }
    }

    fn intake(&mut self, ctx: &egui::Context, render: Option<&egui_wgpu_state::State<'_>>) {
        for e in self.rx.events.try_iter() {
            match e {
                ViewEvent::Frame(r) => self.records.push(r),
                ViewEvent::Finished {
                    summary,
                    frames_read,
                    atlases,
                } => {
                    self.finished = Some(summary);
                    self.final_atlases = atlases.map(|a| (frames_read, a));
                }
            }
        }
        if !self.may_take_snapshot() {
            return;
        }
        // Ask for the next snapshot once the interval is over (the lockstep
        // of --screenshots hands over every frame regardless).
        if self
            .taken_at
            .is_some_and(|t| t.elapsed() >= self.options.repaint_interval)
        {
            self.taken_at = None;
            self.rx.wanted.store(true, Ordering::Release);
        }
        match self.rx.snapshots.try_recv() {
            Ok(frame) => {
                if frame.fused_on_gpu.is_none() {
                    self.reconstruction_on_device = false;
                }
                self.show(ctx, render, &frame);
                self.last_frame = Some(frame);
                self.taken_at = Some(std::time::Instant::now());
                if let Some(s) = &mut self.shots
                    && matches!(s.state, Shot::First)
                {
                    s.state = Shot::SettlingFirst(SETTLE_FRAMES);
                }
            }
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => {
                // Every snapshot is shown: the final atlases go over the
                // last one (a window that was behind skipped the last
                // frames' snapshots).
                if let (Some((frames_read, atlases)), Some(last)) =
                    (self.final_atlases.take(), self.last_frame.as_ref())
                {
                    let mut f = (**last).clone();
                    f.frames_read = frames_read;
                    f.atlases = *atlases;
                    // The backend is gone: these atlases come by CPU.
                    f.fused_on_gpu = None;
                    self.show(ctx, render, &f);
                }
                // The run is over and its last state is shown.
                if let Some(s) = &mut self.shots
                    && matches!(s.state, Shot::Running)
                    && self.finished.is_some()
                {
                    s.state = Shot::SettlingLast(SETTLE_FRAMES);
                }
            }
        }
    }

    /// Makes the pictures of one snapshot.
    fn show(
        &mut self,
        ctx: &egui::Context,
        render: Option<&egui_wgpu_state::State<'_>>,
        f: &ViewFrame,
    ) {
        let (w, h) = (f.atlases.albedo.width, f.atlases.albedo.height);
        if self
            .geometry
            .as_ref()
            .is_none_or(|g| (g.width, g.height) != (w, h))
        {
            self.geometry = Some(GeometryAtlas::build(&self.mesh, w, h));
        }
        let geometry = self.geometry.as_ref().expect("built above");
        let needs = guidance::texel_needs(
            geometry,
            &f.atlases.albedo,
            &f.atlases.uncertainty,
            self.options.uncertain_above,
        );
        let counts = guidance::count_needs(&needs);
        let next = guidance::next_view(&self.mesh, geometry, &needs, DVec3::Y);
        let (centre, _) = self.mesh.bounding_sphere();
        let eye = f.world_from_camera.transform_point3(DVec3::ZERO);
        let camera_direction = (eye - centre).normalize_or(DVec3::Z);
        let camera_distance = (eye - centre).length();
        let point = self.atlas_point(f, &needs, counts);
        self.points.push(point);
        // On the shared device the albedo is drawn from the estimate there
        // (or, for the final atlases, from the CPU's, written to it once).
        let gpu_mean = match (&self.albedo_pass, render) {
            (Some(_), Some(r)) => Some(
                f.fused_on_gpu
                    .as_ref()
                    .filter(|g| (g.width, g.height) == (w, h))
                    .map_or_else(
                        || albedo::mean_from_albedo(r.device, &f.atlases.albedo),
                        |g| g.mean.clone(),
                    ),
            ),
            _ => None,
        };
        let pictures = self.pictures(f, &needs, gpu_mean.is_none());
        if let (Some(mean), Some(r), Some(pass), Some(object)) = (
            gpu_mean.as_ref(),
            render,
            self.albedo_pass.as_mut(),
            self.object.as_mut(),
        ) {
            let target = object.albedo_texture(r.device, w, h);
            if pass.draw(r.device, r.queue, mean, &needs, (w, h), self.tint, target) {
                let view = pass
                    .atlas
                    .as_ref()
                    .expect("drawn")
                    .create_view(&Default::default());
                let mut renderer = r.renderer.write();
                let filter = eframe::wgpu::FilterMode::Nearest;
                match self.atlas_native {
                    Some(id) => {
                        renderer.update_egui_texture_from_wgpu_texture(r.device, &view, filter, id)
                    }
                    None => {
                        self.atlas_native =
                            Some(renderer.register_native_texture(r.device, &view, filter));
                    }
                }
            }
        }
        let next_in_image =
            next.map(|n| next_in_image(f, centre + n.direction_world * camera_distance));
        let old = self.panels.take().map(|p| p.textures);
        let textures = Textures::upload(ctx, old, &pictures);
        let atlas = match (&gpu_mean, self.atlas_native, &textures.atlas) {
            (Some(_), Some(id), _) => (id, [w as usize, h as usize]),
            (_, _, Some(t)) => (t.id(), t.resolution()),
            // No picture at all (cannot happen: one of the two is made).
            _ => (egui::TextureId::default(), [1, 1]),
        };
        self.panels = Some(Panels {
            frames_read: f.frames_read,
            index: f.index,
            lighting: f.lighting.to_string(),
            counts,
            next,
            camera_direction,
            camera_distance,
            composite_size: [
                pictures.composite.width as usize,
                pictures.composite.height as usize,
            ],
            textures,
            atlas,
            lights: pictures.lights,
            next_in_image,
        });
        if self.orbit.is_none() {
            // First look: from the next view, where what is missing faces
            // the operator (the composite already shows the camera's side).
            let from = next.map_or(camera_direction, |n| n.direction_world);
            self.orbit = Some(OrbitCamera::from_direction(from));
        }
        if let (Some(object), Some(r), Some(p)) = (self.object.as_mut(), render, &pictures.object) {
            object.set_albedo(r.device, r.queue, p.width, p.height, &p.rgba());
        }
        self.object_dirty = true;
    }

    /// The atlas-level numbers for the plots: coverage, mean σ over the
    /// observed texels, and the MAE against the truth where there is one.
    fn atlas_point(&self, f: &ViewFrame, needs: &[TexelNeed], counts: NeedCounts) -> AtlasPoint {
        let (w, h) = (f.atlases.albedo.width, f.atlases.albedo.height);
        let (mut sigma_sum, mut estimated, mut err_sum, mut err_n) = (0.0, 0usize, 0.0, 0usize);
        let truth = self
            .truth
            .as_ref()
            .filter(|t| (t.width, t.height) == (w, h));
        for (i, n) in needs.iter().enumerate() {
            if matches!(n, TexelNeed::Outside | TexelNeed::Unobserved) {
                continue;
            }
            let s = f.atlases.uncertainty.pixels[i];
            let sigma = (s[0] + s[1] + s[2]) as f64 / 3.0;
            if sigma.is_finite() {
                sigma_sum += sigma;
                estimated += 1;
            }
            if let Some(t) = truth {
                let (a, t) = (f.atlases.albedo.pixels[i], t.pixels[i]);
                if t[3] > 0.0 {
                    err_sum += (0..3).map(|k| (a[k] - t[k]).abs() as f64).sum::<f64>() / 3.0;
                    err_n += 1;
                }
            }
        }
        AtlasPoint {
            frames_read: f.frames_read,
            coverage: (counts.layout - counts.unobserved) as f64 / counts.layout.max(1) as f64,
            mean_sigma: sigma_sum / estimated.max(1) as f64,
            mae: (err_n > 0).then(|| err_sum / err_n as f64),
        }
    }

    /// The snapshot's pictures, marked with what each texel still needs
    /// (the albedo's only with `albedo`: else the albedo pass draws them).
    fn pictures(&self, f: &ViewFrame, needs: &[TexelNeed], albedo: bool) -> Pictures {
        let atlas_size = (f.atlases.albedo.width, f.atlases.albedo.height);
        let image = f.replica.as_ref().unwrap_or(&f.observation);
        let composite = images::composite_picture(
            image,
            &f.camera,
            f.world_from_camera,
            &self.mesh,
            &self.caster,
            needs,
            atlas_size,
            self.options.composite_width,
        );
        let lights = crate::lighting::extract_lights(
            &f.environment,
            self.options.lights,
            self.options.extractor,
        );
        Pictures {
            composite,
            albedo: albedo.then(|| images::albedo_picture(&f.atlases.albedo, needs, false)),
            object: albedo.then(|| images::albedo_picture(&f.atlases.albedo, needs, self.tint)),
            uncertainty: images::uncertainty_picture(&f.atlases.uncertainty, needs),
            coverage: images::coverage_picture(&f.atlases.confidence, needs),
            environment: images::environment_picture(&f.environment, 512),
            lights: images::light_marks(&f.environment, &lights),
        }
    }

    fn status(&mut self, ui: &mut egui::Ui) {
        let fused: Vec<&FrameRecord> = self.records.iter().filter(|r| r.stats.is_ok()).collect();
        let fps = match (fused.first(), fused.last()) {
            (Some(a), Some(b)) if fused.len() > 1 && b.wall_secs > a.wall_secs => {
                Some((fused.len() - 1) as f64 / (b.wall_secs - a.wall_secs))
            }
            _ => None,
        };
        let rejected = self.records.len() - fused.len();
        let mut line = format!("frames {} fused, {} rejected", fused.len(), rejected);
        if let Some(fps) = fps {
            line += &format!(" · {fps:.1} fps");
        }
        if let Some(p) = &self.panels {
            line += &format!(
                " · shown: frame #{} ({} read) · lighting {}",
                p.index, p.frames_read, p.lighting
            );
            let c = p.counts;
            line += &format!(
                " · {:.1} % observed, {} texels unobserved, {} with σ > {}",
                100.0 * (c.layout - c.unobserved) as f64 / c.layout.max(1) as f64,
                c.unobserved,
                c.uncertain,
                self.options.uncertain_above
            );
        }
        if let Some(pt) = self.points.last() {
            line += &format!(" · mean σ {:.4}", pt.mean_sigma);
            if let Some(m) = pt.mae {
                line += &format!(" · MAE vs truth {m:.4}");
            }
        }
        self.status_lines.clear();
        self.status_lines.push(line.clone());
        ui.label(line);
        let mut hint = match self.panels.as_ref().and_then(|p| p.next.map(|n| (p, n))) {
            Some((p, n)) => format!(
                "next view: {:.0}° from the camera's direction, facing {:.0} % of what is missing",
                guidance::angle_deg(p.camera_direction, n.direction_world),
                n.share_faced * 100.0
            ),
            None if self.panels.is_some() => "next view: every texel observed and certain".into(),
            None => "waiting for the first frame".into(),
        };
        hint += &format!(
            " · window device: {}",
            super::device_label(
                self.albedo_pass.is_some() && self.reconstruction_on_device,
                &self.adapter_name
            )
        );
        if let Some(s) = &self.finished {
            hint += &format!(" · finished: {s}");
        }
        self.status_lines.push(hint.clone());
        ui.label(hint);
        if let Some(status) = &self.options.link_status {
            let items = status();
            if !items.is_empty() {
                let line = items
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(" · ");
                self.status_lines.push(line.clone());
                ui.label(line);
            }
        }
        for f in &self.failures {
            ui.colored_label(egui::Color32::LIGHT_RED, f);
        }
        ui.horizontal(|ui| {
            ui.checkbox(&mut self.tint, "tint unobserved/uncertain on the object");
            if ui.checkbox(&mut self.shading, "shade the object").changed() {
                self.object_dirty = true;
            }
            let next = self.panels.as_ref().and_then(|p| p.next);
            if ui
                .add_enabled(next.is_some(), egui::Button::new("look from the next view"))
                .clicked()
                && let Some(n) = next
            {
                self.orbit = Some(OrbitCamera::from_direction(n.direction_world));
                self.object_dirty = true;
            }
        });
    }

    /// A titled picture fitted into `size`; returns where it was drawn.
    fn picture(
        ui: &mut egui::Ui,
        title: &str,
        texture: egui::TextureId,
        aspect: f32,
        size: egui::Vec2,
        sense: egui::Sense,
    ) -> (egui::Rect, egui::Response) {
        ui.vertical(|ui| {
            ui.label(title);
            let avail = egui::vec2(size.x, (size.y - 20.0).max(10.0));
            let fit = if avail.x / avail.y > aspect {
                egui::vec2(avail.y * aspect, avail.y)
            } else {
                egui::vec2(avail.x, avail.x / aspect)
            };
            let (rect, response) = ui.allocate_exact_size(fit, sense);
            ui.painter().image(
                texture,
                rect,
                egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)),
                egui::Color32::WHITE,
            );
            (rect, response)
        })
        .inner
    }

    fn panels(&mut self, ui: &mut egui::Ui, render: Option<&egui_wgpu_state::State<'_>>) {
        let Some(p) = &self.panels else {
            ui.label("waiting for the first fused frame…");
            return;
        };
        let ppp = ui.ctx().pixels_per_point();
        let (drawn, orbit_response) = self.draw_pictures(ui, p);
        for (name, rect) in &drawn {
            // Marks stay inside their panel.
            let painter = ui.painter_at(*rect);
            match *name {
                "environment" => mark_lights(&painter, *rect, &p.lights),
                "composite" => mark_next_in_composite(&painter, *rect, p.next_in_image),
                "object" => self.mark_object(&painter, *rect, p),
                _ => {}
            }
        }
        for (name, rect) in drawn {
            self.layout.insert(name, rect * ppp);
        }
        if let Some(resp) = orbit_response {
            self.orbit_input(ui, &resp);
        }
        if self.object_dirty
            && let (Some(object), Some(orbit), Some(r)) =
                (self.object.as_ref(), self.orbit.as_ref(), render)
        {
            self.clip_from_local = object.render(
                r.device,
                r.queue,
                orbit,
                if self.shading { 1.0 } else { 0.0 },
            );
            self.object_dirty = false;
            ui.ctx().request_repaint();
        }
    }

    /// The six pictures in two rows; returns where each was drawn, and the
    /// 3-D view's response for the orbit.
    fn draw_pictures(
        &self,
        ui: &mut egui::Ui,
        p: &Panels,
    ) -> (Vec<(&'static str, egui::Rect)>, Option<egui::Response>) {
        let avail = ui.available_size();
        let cell = egui::vec2(avail.x / 3.0 - 8.0, avail.y / 2.0 - 8.0);
        let mut drawn: Vec<(&'static str, egui::Rect)> = Vec::new();
        let mut orbit_response = None;
        let composite_aspect = p.composite_size[0] as f32 / p.composite_size[1].max(1) as f32;
        let textures = &p.textures;
        ui.horizontal(|ui| {
            let (r, _) = Self::picture(
                ui,
                "AR composite: replica over the observation, missing surface tinted",
                textures.composite.id(),
                composite_aspect,
                cell,
                egui::Sense::hover(),
            );
            drawn.push(("composite", r));
            if let Some(t) = self.object_texture {
                let (r, resp) = Self::picture(
                    ui,
                    "object: current albedo (drag to orbit, scroll to zoom)",
                    t,
                    1.0,
                    cell,
                    egui::Sense::drag(),
                );
                drawn.push(("object", r));
                orbit_response = Some(resp);
            }
            let (r, _) = Self::picture(
                ui,
                "environment and its lights",
                textures.environment.id(),
                2.0,
                cell,
                egui::Sense::hover(),
            );
            drawn.push(("environment", r));
        });
        ui.horizontal(|ui| {
            for (name, title, (id, size)) in [
                ("atlas", "albedo atlas", p.atlas),
                (
                    "uncertainty",
                    "uncertainty σ (log, 1e-4 … 0.1)",
                    (textures.uncertainty.id(), textures.uncertainty.resolution()),
                ),
                (
                    "coverage",
                    "coverage: observations per texel",
                    (textures.coverage.id(), textures.coverage.resolution()),
                ),
            ] {
                let (r, _) = Self::picture(
                    ui,
                    title,
                    id,
                    size[0] as f32 / size[1].max(1) as f32,
                    cell,
                    egui::Sense::hover(),
                );
                drawn.push((name, r));
            }
        });
        (drawn, orbit_response)
    }

    /// On the 3-D view: the current camera, and a ring where the next
    /// view's axis leaves the object with an arrow to it.
    fn mark_object(&self, painter: &egui::Painter, rect: egui::Rect, p: &Panels) {
        let object = self.object.as_ref().expect("object view exists");
        let (centre, radius) = (object.centre, object.radius);
        let cam = centre + p.camera_direction * p.camera_distance.max(radius * 1.1);
        if let Some(uv) = panel_point(self.clip_from_local, centre, cam) {
            painter.circle_filled(at(rect, uv), 6.0, colour(MARK_CAMERA));
        }
        if let Some(n) = p.next {
            // No arrow where the next view faces us.
            let from = panel_point(self.clip_from_local, centre, centre);
            let to = panel_point(
                self.clip_from_local,
                centre,
                centre + n.direction_world * radius,
            );
            let stroke = egui::Stroke::new(3.0, colour(MARK_NEXT));
            if let (Some(a), Some(b)) = (from, to) {
                let (a, b) = (at(rect, a), at(rect, b));
                painter.circle_stroke(b, 9.0, stroke);
                if (b - a).length() > 20.0 {
                    painter.arrow(a, (b - a) * 0.9, stroke);
                }
            }
        }
    }

    /// Drag orbits the 3-D view and scroll zooms it.
    fn orbit_input(&mut self, ui: &egui::Ui, resp: &egui::Response) {
        let Some(orbit) = self.orbit.as_mut() else {
            return;
        };
        let d = resp.drag_delta();
        if d != egui::Vec2::ZERO {
            orbit.drag(d.x as f64, d.y as f64, resp.rect.width() as f64);
            self.object_dirty = true;
        }
        if resp.hovered() {
            let scroll = ui.ctx().input(|i| i.smooth_scroll_delta.y);
            if scroll != 0.0 {
                orbit.zoom(scroll as f64);
                self.object_dirty = true;
            }
        }
    }

    fn plots(&self, ui: &mut egui::Ui) {
        use egui_plot::{Legend, Line, Plot, PlotPoints};
        let layout = self.panels.as_ref().map_or(1, |p| p.counts.layout.max(1)) as f64;
        let width = ui.available_width() / 3.0 - 8.0;
        let height = ui.available_height().max(60.0);
        let line = |name: &str, pts: Vec<[f64; 2]>, c: [u8; 3]| {
            Line::new(name.to_owned(), PlotPoints::from(pts))
                .color(colour(c))
                .width(2.0)
        };
        ui.horizontal(|ui| {
            ui.allocate_ui(egui::vec2(width, height), |ui| {
                Plot::new("coverage")
                    .legend(Legend::default())
                    .include_y(0.0)
                    .include_y(100.0)
                    .x_axis_label("frames")
                    .y_axis_label("% of the layout")
                    .show(ui, |pl| {
                        pl.line(line(
                            "observed",
                            self.points
                                .iter()
                                .map(|p| [p.frames_read as f64, 100.0 * p.coverage])
                                .collect(),
                            PLOT_COVERAGE,
                        ));
                        pl.line(line(
                            "fused this frame",
                            self.fused_points()
                                .map(|(x, s)| [x, 100.0 * s.fused as f64 / layout])
                                .collect(),
                            PLOT_FUSED,
                        ));
                    });
            });
            ui.allocate_ui(egui::vec2(width, height), |ui| {
                Plot::new("error")
                    .legend(Legend::default())
                    .include_y(0.0)
                    .x_axis_label("frames")
                    .y_axis_label("reflectance")
                    .show(ui, |pl| {
                        pl.line(line(
                            "mean σ",
                            self.points
                                .iter()
                                .map(|p| [p.frames_read as f64, p.mean_sigma])
                                .collect(),
                            PLOT_SIGMA,
                        ));
                        let mae: Vec<[f64; 2]> = self
                            .points
                            .iter()
                            .filter_map(|p| p.mae.map(|m| [p.frames_read as f64, m]))
                            .collect();
                        if !mae.is_empty() {
                            pl.line(line("MAE vs truth", mae, PLOT_MAE));
                        }
                    });
            });
            ui.allocate_ui(egui::vec2(width, height), |ui| {
                Plot::new("timing")
                    .legend(Legend::default())
                    .include_y(0.0)
                    .x_axis_label("frames")
                    .y_axis_label("ms per frame")
                    .show(ui, |pl| {
                        let fused: Vec<&FrameRecord> =
                            self.records.iter().filter(|r| r.stats.is_ok()).collect();
                        pl.line(line(
                            "reconstruct",
                            fused
                                .iter()
                                .enumerate()
                                .map(|(i, r)| [i as f64 + 1.0, r.reconstruct_millis])
                                .collect(),
                            PLOT_RECONSTRUCT,
                        ));
                        pl.line(line(
                            "ingest",
                            fused
                                .iter()
                                .enumerate()
                                .map(|(i, r)| [i as f64 + 1.0, r.ingest_millis])
                                .collect(),
                            PLOT_INGEST,
                        ));
                    });
            });
        });
    }

    /// (frames fused so far, stats) of every fused frame.
    fn fused_points(&self) -> impl Iterator<Item = (f64, &crate::recon::FrameStats)> {
        self.records
            .iter()
            .filter_map(|r| r.stats.as_ref().ok())
            .enumerate()
            .map(|(i, s)| (i as f64 + 1.0, s))
    }

    /// Advances the screenshot plan by one painted frame.
    fn screenshots(&mut self, ctx: &egui::Context) {
        let Some(s) = &mut self.shots else {
            return;
        };
        let saved: Vec<Result<PathBuf, String>> = std::mem::take(&mut *s.saved.lock().unwrap());
        for r in &saved {
            if let Err(e) = r {
                self.failures.push(e.clone());
            }
        }
        let request = |name: &'static str, dir: &PathBuf, saved: &Arc<Mutex<Vec<_>>>| {
            let (path, saved) = (dir.join(format!("{name}.png")), saved.clone());
            let ctx2 = ctx.clone();
            ctx.send_viewport_cmd(egui::ViewportCommand::Screenshot(
                egui::ScreenshotCallback::new(move |image| {
                    saved
                        .lock()
                        .unwrap()
                        .push(write_png(&path, &image).map(|()| path));
                    ctx2.request_repaint();
                }),
            ));
        };
        s.state = match std::mem::replace(&mut s.state, Shot::Done) {
            Shot::SettlingFirst(0) => {
                request("first", &s.dir, &s.saved);
                Shot::WaitingFirst
            }
            Shot::SettlingFirst(n) => Shot::SettlingFirst(n - 1),
            Shot::WaitingFirst if !saved.is_empty() => Shot::Running,
            Shot::SettlingLast(0) => {
                request("last", &s.dir, &s.saved);
                Shot::WaitingLast
            }
            Shot::SettlingLast(n) => Shot::SettlingLast(n - 1),
            Shot::WaitingLast if !saved.is_empty() => {
                let centre = self.object.as_ref().map_or(DVec3::ZERO, |o| o.centre);
                if let Err(e) = write_layout(
                    &s.dir.join("layout.json"),
                    &self.layout,
                    &self.status_lines,
                    self.clip_from_local,
                    centre,
                ) {
                    self.failures.push(e);
                }
                ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                Shot::Done
            }
            other => other,
        };
        ctx.request_repaint();
    }
}

/// What the window needs of the wgpu state, borrowed for one frame.
mod egui_wgpu_state {
    pub struct State<'a> {
        pub device: &'a eframe::wgpu::Device,
        pub queue: &'a eframe::wgpu::Queue,
        pub renderer: &'a std::sync::Arc<eframe::egui::mutex::RwLock<eframe::egui_wgpu::Renderer>>,
    }
}

/// `uv` in [0, 1]² of `rect` as a point on the screen.
fn at(rect: egui::Rect, uv: [f32; 2]) -> egui::Pos2 {
    rect.min + egui::vec2(uv[0] * rect.width(), uv[1] * rect.height())
}

/// On the environment: a ring per light, larger for a larger share.
fn mark_lights(painter: &egui::Painter, rect: egui::Rect, lights: &[([f32; 2], f32)]) {
    for (uv, share) in lights {
        painter.circle_stroke(
            at(rect, *uv),
            2.0 + 8.0 * share.sqrt(),
            egui::Stroke::new(1.5, colour(images::LIGHT_MARKER)),
        );
    }
}

/// On the composite: an arrow from the centre to the next view's camera,
/// or towards it when it is outside the image.
fn mark_next_in_composite(painter: &egui::Painter, rect: egui::Rect, next: Option<NextInImage>) {
    let stroke = egui::Stroke::new(3.0, colour(MARK_NEXT));
    let c = rect.center();
    match next {
        Some(NextInImage::Point(uv)) => {
            let q = at(rect, uv);
            painter.arrow(c, q - c, stroke);
        }
        Some(NextInImage::Direction(d)) => {
            let len = 0.35 * rect.width().min(rect.height());
            painter.arrow(c, egui::vec2(d[0], d[1]) * len, stroke);
        }
        None => {}
    }
}

/// Where `target` (world) lies in the snapshot's observation image.
fn next_in_image(f: &ViewFrame, target: DVec3) -> NextInImage {
    let in_camera = f.world_from_camera.inverse().transform_point3(target);
    match f.camera.project(in_camera) {
        Some(p)
            if in_camera.z < 0.0
                && p.x >= 0.0
                && p.y >= 0.0
                && p.x < f.camera.width as f64
                && p.y < f.camera.height as f64 =>
        {
            NextInImage::Point([
                (p.x / f.camera.width as f64) as f32,
                (p.y / f.camera.height as f64) as f32,
            ])
        }
        _ => {
            // Camera axes: x right, y up; the image's y is down.
            let d = DVec2::new(in_camera.x, -in_camera.y).normalize_or(DVec2::X);
            NextInImage::Direction([d.x as f32, d.y as f32])
        }
    }
}

fn write_png(path: &std::path::Path, image: &egui::ColorImage) -> Result<(), String> {
    let [w, h] = image.resolution();
    let rgb: Vec<u8> = image
        .pixels()
        .iter()
        .flat_map(|c| [c.r(), c.g(), c.b()])
        .collect();
    crate::render::write_png(path, w as u32, h as u32, &rgb)
        .map_err(|e| format!("{}: cannot write the screenshot: {e}", path.display()))
}

/// The panels' rectangles (physical pixels), the status lines, and the 3-D
/// panel's camera so a test can trace what each of its pixels shows.
fn write_layout(
    path: &std::path::Path,
    layout: &BTreeMap<&str, egui::Rect>,
    status: &[String],
    clip_from_local: DMat4,
    centre: DVec3,
) -> Result<(), String> {
    let panels: serde_json::Map<String, serde_json::Value> = layout
        .iter()
        .map(|(k, r)| {
            (
                (*k).to_owned(),
                serde_json::json!({
                    "x": r.min.x, "y": r.min.y, "width": r.width(), "height": r.height()
                }),
            )
        })
        .collect();
    let text = serde_json::to_string_pretty(&serde_json::json!({
        "panels": panels,
        "status": status,
        "object_view": {
            "clip_from_local_cols": clip_from_local.to_cols_array(),
            "centre": centre.to_array(),
        },
    }))
    .map_err(|e| e.to_string())?;
    std::fs::write(path, text).map_err(|e| format!("{}: cannot write: {e}", path.display()))
}

impl eframe::App for App {
    fn ui(&mut self, ui: &mut egui::Ui, frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        let render = frame.wgpu_render_state().map(|r| egui_wgpu_state::State {
            device: &r.device,
            queue: &r.queue,
            renderer: &r.renderer,
        });
        self.intake(&ctx, render.as_ref());
        egui::Panel::top("status").show(ui, |ui| self.status(ui));
        egui::Panel::bottom("plots")
            .exact_size(190.0)
            .show(ui, |ui| self.plots(ui));
        egui::CentralPanel::default().show(ui, |ui| self.panels(ui, render.as_ref()));
        self.screenshots(&ctx);
        if ctx.input(|i| i.viewport().close_requested()) {
            // Closing the window ends the run as Ctrl-C does: what has been
            // fused is written.
            self.stop.store(true, Ordering::SeqCst);
        } else if self.finished.is_some() && self.stop.load(Ordering::SeqCst) {
            // Ctrl-C once the run is over (the flag is cleared before the
            // window hears of the end): close, so the window's thread ends
            // before the process does.
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
        // New frames arrive from another thread; look again soon.
        ctx.request_repaint_after(self.options.repaint_interval);
    }
}
