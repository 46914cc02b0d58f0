//! The operator's window (`rhocap view`, `--view` on `reconstruct` and
//! `live`): the AR composite of the current frame, the object in 3-D with
//! its current albedo, the atlas with its uncertainty and coverage, the
//! environment with its lights; the guidance (what is still unobserved or
//! uncertain, and where to film next); plots of the run.
//!
//! The frame loop stays where it is and hands snapshots through [`feed`];
//! the window runs on its own thread and takes the next snapshot only when
//! it has drawn the last, so a slow display drops display updates, never
//! frames. `guidance` and `images` are plain functions of a snapshot; the
//! 3-D panel is drawn by wgpu on the window's device (`orbit`).
//!
//! The window's device: with the GPU backend, the reconstruction's own
//! ([`SharedGpu`]; the albedo panels are then drawn from a GPU-side copy of
//! the fused estimate by `albedo`), else one eframe makes.

pub mod albedo;
pub mod feed;
pub mod guidance;
pub mod images;
pub mod orbit;
mod window;

/// The window's WGSL passes parse and validate with naga, no device
/// needed (each pass's test calls this).
#[cfg(test)]
fn assert_wgsl_validates(name: &str, source: &str) {
    let module = naga::front::wgsl::parse_str(source)
        .unwrap_or_else(|e| panic!("{name} does not parse: {e}"));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name} does not validate: {e:?}"));
}

use crate::image::RgbaImage;
use crate::lighting::Extractor;
use crate::scene::Mesh;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// What the window is told at start.
#[derive(Clone)]
pub struct ViewerOptions {
    pub title: String,
    /// σ (reflectance units, the worst channel) above which an estimated
    /// texel is shown as uncertain.
    pub uncertain_above: f64,
    /// Take a screenshot after the first and after the last frame into this
    /// folder (first.png, last.png, layout.json with each panel's
    /// rectangle), then close. The frame loop waits for the window at every
    /// frame, so the pictures do not depend on timing.
    pub screenshots: Option<PathBuf>,
    /// Window size, logical pixels.
    pub size: [f32; 2],
    /// The composite's width at most, pixels (the observation is averaged
    /// down to it).
    pub composite_width: u32,
    /// The lights marked on the environment (as the run extracts them).
    pub lights: usize,
    pub extractor: Extractor,
    /// Counters to show (the live link's), asked at every repaint.
    pub link_status: Option<LinkStatus>,
    /// How often the window asks for a snapshot and redraws: each snapshot
    /// costs the frame loop an atlas readback, and the drawing shares the
    /// machine with it.
    pub repaint_interval: std::time::Duration,
}

/// The GPU backend's device, for the window to run on (eframe's
/// `WgpuSetup::Existing`) instead of making its own.
#[derive(Clone, Debug)]
pub struct SharedGpu {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
}

impl SharedGpu {
    /// The feed's end: what the frame loop copies the estimate with.
    pub fn feed_device(&self) -> feed::SharedDevice {
        feed::SharedDevice {
            device: self.device.clone(),
            queue: self.queue.clone(),
        }
    }
}

/// "name (backend)" of an adapter.
fn adapter_name(adapter: &wgpu::Adapter) -> String {
    let info = adapter.get_info();
    format!("{} ({:?})", info.name, info.backend)
}

/// Labelled values the window shows, asked for at every repaint.
pub type LinkStatus = Arc<dyn Fn() -> Vec<(String, String)> + Send + Sync>;

impl std::fmt::Debug for ViewerOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewerOptions")
            .field("title", &self.title)
            .field("uncertain_above", &self.uncertain_above)
            .field("screenshots", &self.screenshots)
            .finish_non_exhaustive()
    }
}

impl Default for ViewerOptions {
    fn default() -> Self {
        Self {
            title: "rhocap".into(),
            uncertain_above: 0.02,
            screenshots: None,
            size: [1400.0, 900.0],
            composite_width: 400,
            lights: 64,
            extractor: Extractor::Inversion,
            link_status: None,
            repaint_interval: std::time::Duration::from_millis(250),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(
        "cannot open the window: {0} (is there a display? DISPLAY or WAYLAND_DISPLAY must be set; headless, run under xvfb-run)"
    )]
    Open(String),
    #[error("the window has no wgpu device (eframe started without its wgpu renderer)")]
    NoWgpu,
    #[error("the window's thread ended without a word")]
    Vanished,
    #[error("{path}: cannot create the screenshot folder: {source}")]
    Screenshots {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// A window running on its own thread.
#[derive(Debug)]
pub struct Viewer {
    thread: std::thread::JoinHandle<Result<(), ViewError>>,
    device: String,
    shared: bool,
}

impl Viewer {
    /// Opens the window for a run over `mesh` (with the capture's `truth`,
    /// where it has one) and waits until it is up. Closing it sets `stop`.
    /// `gpu`: the device to run on (the GPU backend's), else its own.
    pub fn open(
        options: ViewerOptions,
        mesh: Arc<Mesh>,
        truth: Option<RgbaImage>,
        rx: feed::ViewReceiver,
        stop: Arc<AtomicBool>,
        gpu: Option<SharedGpu>,
    ) -> Result<Self, ViewError> {
        if let Some(dir) = &options.screenshots {
            std::fs::create_dir_all(dir).map_err(|source| ViewError::Screenshots {
                path: dir.clone(),
                source,
            })?;
        }
        // Up: the adapter the window runs on.
        let (up_tx, up_rx) = std::sync::mpsc::sync_channel::<Result<String, ViewError>>(1);
        let shared = gpu.is_some();
        let thread = std::thread::Builder::new()
            .name("rhocap-view".into())
            .spawn(move || {
                // eframe destroys its instance when the window closes.
                crate::recon::keep_driver_loaded();
                let mut native = eframe::NativeOptions {
                    viewport: eframe::egui::ViewportBuilder::default()
                        .with_title(options.title.clone())
                        .with_inner_size(options.size),
                    renderer: eframe::Renderer::Wgpu,
                    // Exact colours in screenshots: what the panels show is
                    // measured.
                    dithering: false,
                    event_loop_builder: Some(Box::new(|b| {
                        // The frame loop owns the main thread.
                        winit::platform::x11::EventLoopBuilderExtX11::with_any_thread(b, true);
                        winit::platform::wayland::EventLoopBuilderExtWayland::with_any_thread(
                            b, true,
                        );
                    })),
                    ..Default::default()
                };
                if let Some(g) = gpu {
                    native.wgpu_options.wgpu_setup = eframe::egui_wgpu::WgpuSetup::Existing(
                        eframe::egui_wgpu::WgpuSetupExisting {
                            instance: g.instance,
                            adapter: g.adapter,
                            device: g.device,
                            queue: g.queue,
                        },
                    );
                }
                let up = up_tx.clone();
                let result = eframe::run_native(
                    "rhocap",
                    native,
                    Box::new(move |cc| {
                        match window::App::new(cc, rx, stop, options, mesh, truth, shared) {
                            Ok(app) => {
                                let _ = up.send(Ok(app.adapter_name.clone()));
                                Ok(Box::new(app))
                            }
                            Err(e) => {
                                let text = e.to_string();
                                let _ = up.send(Err(e));
                                Err(text.into())
                            }
                        }
                    }),
                );
                match result {
                    Ok(()) => Ok(()),
                    Err(e) => {
                        let e = ViewError::Open(e.to_string());
                        // Before the window was up: the opener hears it.
                        let _ = up_tx.try_send(Err(ViewError::Open(e.to_string())));
                        Err(e)
                    }
                }
            })
            .map_err(|e| ViewError::Open(e.to_string()))?;
        match up_rx.recv() {
            Ok(Ok(adapter)) => Ok(Self {
                thread,
                device: adapter,
                shared,
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => Err(match thread.join() {
                Ok(Err(e)) => e,
                _ => ViewError::Vanished,
            }),
        }
    }

    /// Which device the window runs on, for the report: "shared with the
    /// reconstruction (adapter)" where it runs on the GPU backend's
    /// (`reconstructing_on_it`: the backend did run there), else "own
    /// (adapter)".
    pub fn device(&self, reconstructing_on_it: bool) -> String {
        device_label(self.shared && reconstructing_on_it, &self.device)
    }

    /// Waits for the window to be closed (by the person, or after the last
    /// screenshot).
    pub fn wait(self) -> Result<(), ViewError> {
        self.thread.join().unwrap_or(Err(ViewError::Vanished))
    }
}

/// What the report and the status line say of the window's device.
fn device_label(shared: bool, adapter: &str) -> String {
    if shared {
        format!("shared with the reconstruction ({adapter})")
    } else {
        format!("own ({adapter})")
    }
}
