//! The visibility the accurate rungs trace once per object and atlas: the
//! environment rung's transfer (a bit per texel and direction) and the
//! bounces' texel-to-texel links. On a 55k-triangle object at 512² this is
//! a minute or more, so a run can trace it on a background thread
//! ([`Background`]) while frames are fused under a rung that needs none;
//! the backend adopts it when it arrives (docs/lighting-models.md,
//! "Background setup"). Where both are traced on one grid, they are
//! traced together, through the same bins; on two grids the transfer is
//! handed over as soon as it is done: the environment rung takes over
//! then, and its bounces when their links follow.

use crate::lighting::transfer::{Interreflection, LinksGrid, Transfer, links_block};
use crate::scene::{GeometryAtlas, Mesh, RayCaster};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError, sync_channel};
use std::time::Instant;

use super::adaptive::Rung;
use super::{LightingModel, Reconstruction, Unsupported};
use serde::{Deserialize, Serialize};

/// What a rung needs traced that a backend does not hold yet.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Needs {
    /// The transfer's direction grid width, where it is needed.
    pub transfer_grid: Option<u32>,
    /// The links' directions, where they are needed.
    pub links_grid: Option<LinksGrid>,
}

impl Needs {
    pub fn is_empty(&self) -> bool {
        self.transfer_grid.is_none() && self.links_grid.is_none()
    }

    /// What the pieces are called, for the log and the report.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(g) = self.transfer_grid {
            parts.push(format!("the environment's visibility ({g}-wide grid)"));
        }
        if let Some(g) = self.links_grid {
            parts.push(format!("the bounces' links ({g})"));
        }
        parts.join(" and ")
    }
}

/// Traced visibility, shared (it can be hundreds of MiB).
#[derive(Clone, Debug, Default)]
pub struct Prepared {
    pub transfer: Option<Arc<Transfer>>,
    pub interreflection: Option<Arc<Interreflection>>,
}

impl Prepared {
    /// Traces `needs` for `mesh` over an `atlas_size`² atlas; None when
    /// `stop` was set before it finished.
    pub fn trace(mesh: &Mesh, atlas_size: u32, needs: Needs, stop: &AtomicBool) -> Option<Self> {
        Self::trace_in_stages(mesh, atlas_size, needs, stop, |_| {})
    }

    /// As [`Prepared::trace`], handing the transfer to `staged` as soon as
    /// it is traced where the links are to follow (on another grid).
    fn trace_in_stages(
        mesh: &Mesh,
        atlas_size: u32,
        needs: Needs,
        stop: &AtomicBool,
        staged: impl FnOnce(Prepared),
    ) -> Option<Self> {
        if needs.is_empty() {
            return Some(Self::default());
        }
        let atlas = GeometryAtlas::build(mesh, atlas_size, atlas_size);
        let caster = RayCaster::new(mesh);
        if let (Some(g), Some(links)) = (needs.transfer_grid, needs.links_grid)
            && links.width == g
        {
            let block = links_block(atlas_size);
            let (transfer, interreflection) =
                Transfer::trace_with_links_until(&atlas, &caster, mesh, links, block, stop)?;
            return Some(Self {
                transfer: Some(Arc::new(transfer)),
                interreflection: Some(Arc::new(interreflection)),
            });
        }
        let transfer = match needs.transfer_grid {
            Some(g) => Some(Arc::new(Transfer::trace_until(&atlas, &caster, g, stop)?)),
            None => None,
        };
        if transfer.is_some() && needs.links_grid.is_some() {
            staged(Self {
                transfer: transfer.clone(),
                interreflection: None,
            });
        }
        let interreflection = match needs.links_grid {
            Some(g) => Some(Arc::new(Interreflection::trace_until(
                &atlas,
                &caster,
                mesh,
                g,
                links_block(atlas_size),
                stop,
            )?)),
            None => None,
        };
        Some(Self {
            transfer,
            interreflection,
        })
    }

    /// `other`'s pieces where this has none.
    pub fn merge(&mut self, other: &Prepared) {
        if self.transfer.is_none() {
            self.transfer.clone_from(&other.transfer);
        }
        if self.interreflection.is_none() {
            self.interreflection.clone_from(&other.interreflection);
        }
    }
}

/// What a [`Background`] trace hands over: the transfer alone while the
/// links are still being traced, then everything (None: it failed).
#[derive(Debug)]
pub enum Arrival {
    Staged(Prepared),
    Complete(Option<Prepared>),
}

/// A [`Prepared::trace`] running on its own thread. Dropping it stops the
/// trace (the thread gives up at its next texel).
#[derive(Debug)]
pub struct Background {
    pub needs: Needs,
    receiver: Receiver<Arrival>,
    stop: Arc<AtomicBool>,
    started: Instant,
    /// Once the transfer was handed over ahead of the links: the seconds
    /// it took.
    pub staged_secs: Option<f64>,
    /// Once it has arrived (or failed): the seconds it took.
    pub finished_secs: Option<f64>,
    /// An arrival [`Background::wait_for`] took in, for the next poll.
    held: Option<Arrival>,
}

impl Background {
    /// Starts tracing `needs` for `mesh` over an `atlas_size`² atlas.
    pub fn start(mesh: &Mesh, atlas_size: u32, needs: Needs) -> std::io::Result<Self> {
        // Room for both arrivals: the thread never waits on the run.
        let (sender, receiver) = sync_channel(2);
        let stop = Arc::new(AtomicBool::new(false));
        let (mesh, flag) = (mesh.clone(), stop.clone());
        // A pool of its own: in the frames' pool the trace's many small
        // tasks would be taken first and starve the frames (measured: the
        // first frame waited for the whole trace). As many threads as
        // cores: the OS shares them with the frames' pool, and the trace
        // has them all while no frame is being fused.
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("rhocap-setup-{i}"))
            .build()
            .map_err(std::io::Error::other)?;
        std::thread::Builder::new()
            .name("rhocap-setup".into())
            .spawn(move || {
                let prepared = pool.install(|| {
                    Prepared::trace_in_stages(&mesh, atlas_size, needs, &flag, |p| {
                        let _ = sender.send(Arrival::Staged(p));
                    })
                });
                // The run may have ended; then nobody is listening.
                let _ = sender.send(Arrival::Complete(prepared));
            })?;
        Ok(Self {
            needs,
            receiver,
            stop,
            started: Instant::now(),
            staged_secs: None,
            finished_secs: None,
            held: None,
        })
    }

    /// The next arrival, one at a time and in order, if there is one;
    /// never blocks.
    pub fn try_next(&mut self) -> Option<Arrival> {
        if let Some(a) = self.held.take() {
            return Some(a);
        }
        match self.receiver.try_recv() {
            Ok(a) => Some(self.arrived(a)),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(self.arrived(Arrival::Complete(None))),
        }
    }

    /// Waits for the next arrival.
    pub fn wait_next(&mut self) -> Arrival {
        if let Some(a) = self.held.take() {
            return a;
        }
        let a = self.receiver.recv().unwrap_or(Arrival::Complete(None));
        self.arrived(a)
    }

    /// Waits up to `timeout` for the next arrival, keeping it for the
    /// next [`Background::try_next`]; returns at once if one is there.
    pub fn wait_for(&mut self, timeout: std::time::Duration) {
        if self.held.is_some() {
            return;
        }
        match self.receiver.recv_timeout(timeout) {
            Ok(a) => self.held = Some(self.arrived(a)),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                self.held = Some(self.arrived(Arrival::Complete(None)));
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
        }
    }

    /// Seconds since the tracing started.
    pub fn elapsed_secs(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Waits for the whole traced visibility, past a staged transfer
    /// (None: the thread failed).
    pub fn wait(&mut self) -> Option<Prepared> {
        loop {
            if let Arrival::Complete(p) = self.wait_next() {
                return p;
            }
        }
    }

    fn arrived(&mut self, a: Arrival) -> Arrival {
        let secs = Some(self.started.elapsed().as_secs_f64());
        match a {
            Arrival::Staged(_) => self.staged_secs = self.staged_secs.or(secs),
            Arrival::Complete(_) => self.finished_secs = self.finished_secs.or(secs),
        }
        a
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// When the accurate rungs' tracing is done.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SetupMode {
    /// Before the first frame: a recording replays the same every time.
    #[default]
    Wait,
    /// On a background thread: frames are fused under an interim rung
    /// until the tracing arrives, then the estimate is re-lit.
    Background,
    /// As `Background`, but handed over before this frame exactly, waited
    /// for if it is not there yet (the same result on every machine:
    /// tests and benchmarks).
    ByFrame(usize),
}

impl std::str::FromStr for SetupMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "wait" => Ok(Self::Wait),
            "background" => Ok(Self::Background),
            _ => match s.strip_prefix("by-frame:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(Self::ByFrame(n)),
                _ => Err(format!(
                    "{s:?}: expected wait, background or by-frame:N (N a frame count)"
                )),
            },
        }
    }
}

impl std::fmt::Display for SetupMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Wait => f.write_str("wait"),
            Self::Background => f.write_str("background"),
            Self::ByFrame(n) => write!(f, "by-frame:{n}"),
        }
    }
}

/// What the report says of one background setup.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SetupRecord {
    pub mode: SetupMode,
    /// What was traced.
    pub traced: String,
    /// The rung it was traced for.
    pub target: Rung,
    /// The rung frames were fused under meanwhile.
    pub interim: Rung,
    /// Frames fused before it was asked for (the run's count).
    pub requested_after_frames: usize,
    /// Frames fused before the target rung took over (None: it never did).
    pub adopted_after_frames: Option<usize>,
    /// Where the environment rung took over ahead of its bounces' links
    /// (the transfer staged): frames fused before, and seconds of tracing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub staged: Option<StagedRecord>,
    /// Seconds the tracing took, where it finished.
    pub trace_secs: Option<f64>,
    /// Seconds the frames waited meanwhile so that the interim rung took
    /// at most its share of the time (`--interim-share`).
    #[serde(default)]
    pub paused_secs: f64,
    /// Why the target rung did not take over, where it did not (after a
    /// staged hand-over, the staged rung runs on).
    pub error: Option<String>,
}

/// The environment rung's early take-over while its bounces are traced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StagedRecord {
    pub rung: Rung,
    pub after_frames: usize,
    pub trace_secs: f64,
}

/// The run's setups: the rung switches that need tracing go through
/// here, which traces in the background where the mode says so.
#[derive(Debug)]
pub struct Setup {
    mode: SetupMode,
    mesh: Mesh,
    atlas_size: u32,
    job: Option<(Background, Rung)>,
    pub records: Vec<SetupRecord>,
    /// The share of the time the interim rung's frames may take while a
    /// background trace runs (1: no pacing).
    interim_share: f64,
    /// Seconds the interim rung's frames took since the trace started.
    interim_secs: f64,
}

/// The default of `--interim-share`: on two cores a frame under the
/// interim rung takes both for ~60 ms, and unpaced frames came back to
/// back, which left the tracing about half the machine (measured on the
/// object: the environment rung took over after 14.2 s of tracing
/// against 8.3 s alone).
pub const INTERIM_SHARE: f64 = 0.25;

impl Setup {
    pub fn new(mode: SetupMode, mesh: &Mesh, atlas_size: u32) -> Self {
        Self {
            mode,
            mesh: mesh.clone(),
            atlas_size,
            job: None,
            records: Vec::new(),
            interim_share: INTERIM_SHARE,
            interim_secs: 0.0,
        }
    }

    /// `share` of the time (0 < share ≤ 1) for the interim rung's frames
    /// while a background trace runs; the rest is the tracing's.
    pub fn with_interim_share(mut self, share: f64) -> Self {
        self.set_interim_share(share);
        self
    }

    /// As [`Setup::with_interim_share`], in place.
    pub fn set_interim_share(&mut self, share: f64) {
        self.interim_share = share.clamp(f64::MIN_POSITIVE, 1.0);
    }

    /// Before a frame, while a background trace runs: waits until the
    /// interim rung's frames have taken at most their share of the time
    /// since the trace started, or the trace arrives (frames are not
    /// dropped here: a recording waits, and a live link's bounded queue
    /// does what it does for any slow host). `by-frame:N` never waits:
    /// its hand-over is fixed by the frame count.
    pub fn pace(&mut self) {
        if self.mode != SetupMode::Background || self.interim_share >= 1.0 {
            return;
        }
        let Some((job, _)) = self.job.as_mut() else {
            return;
        };
        let due = self.interim_secs / self.interim_share - job.elapsed_secs();
        if due > 0.0 {
            let t = std::time::Instant::now();
            // A tiny share's wait overflows a Duration: then until the trace.
            let wait =
                std::time::Duration::try_from_secs_f64(due).unwrap_or(std::time::Duration::MAX);
            job.wait_for(wait);
            if let Some(r) = self.records.last_mut() {
                r.paused_secs += t.elapsed().as_secs_f64();
            }
        }
    }

    /// After a frame: the seconds it took, counted while a trace runs.
    pub fn fused_for(&mut self, secs: f64) {
        if self.job.is_some() {
            self.interim_secs += secs;
        }
    }

    /// Whether a backend should start on an interim rung instead of
    /// `target`: only the environment rung and the bounces trace.
    pub fn defers(&self, target: Rung) -> bool {
        self.mode != SetupMode::Wait
            && (target.model == LightingModel::Environment || target.bounces > 0)
    }

    /// The rung waiting for its tracing, if one is.
    pub fn pending(&self) -> Option<Rung> {
        self.job.as_ref().map(|(_, r)| *r)
    }

    /// Switches `backend` to `target`, or, where that needs tracing and the
    /// mode is not `Wait`, starts tracing it and keeps the rung in use
    /// (`frames_read`: frames fused so far).
    pub fn set_lighting(
        &mut self,
        backend: &mut dyn Reconstruction,
        target: Rung,
        frames_read: usize,
    ) -> Result<(), Unsupported> {
        let needs = backend.needs(target.model, target.bounces);
        if self.mode == SetupMode::Wait || needs.is_empty() {
            self.job = None;
            return backend.set_lighting(target.model, target.bounces);
        }
        if self.pending() == Some(target) {
            return Ok(());
        }
        let job =
            Background::start(&self.mesh, self.atlas_size, needs).map_err(|e| Unsupported {
                backend: "background setup",
                what: format!("a thread to trace on: {e}"),
            })?;
        tracing::info!(
            "tracing {} for {target} in the background; frames are fused under {} meanwhile",
            needs.describe(),
            backend_rung(backend)
        );
        self.records.push(SetupRecord {
            mode: self.mode,
            traced: needs.describe(),
            target,
            interim: backend_rung(backend),
            requested_after_frames: frames_read,
            adopted_after_frames: None,
            staged: None,
            trace_secs: None,
            paused_secs: 0.0,
            error: None,
        });
        self.interim_secs = 0.0;
        self.job = Some((job, target));
        Ok(())
    }

    /// Before each frame: once the tracing has arrived (waited for where
    /// the mode's frame is reached), hands it to `backend` and switches
    /// to its rung, which re-lights the estimate. In the background
    /// mode a transfer traced ahead of the bounces' links switches to the
    /// environment rung without them first. Returns the rung switched to.
    pub fn poll(&mut self, backend: &mut dyn Reconstruction, frames_read: usize) -> Option<Rung> {
        let (job, target) = self.job.as_mut()?;
        let target = *target;
        let arrived = match self.mode {
            SetupMode::ByFrame(n) if frames_read < n => return None,
            // Handed over at one frame, whole: the same on every machine.
            SetupMode::ByFrame(_) => job.wait(),
            _ => match job.try_next()? {
                Arrival::Staged(p) => return self.adopt_staged(backend, &p, frames_read),
                Arrival::Complete(p) => p,
            },
        };
        let finished = job.finished_secs?;
        self.job = None;
        let record = self.records.last_mut().expect("recorded when started");
        record.trace_secs = Some(finished);
        let result = match arrived {
            Some(p) => {
                backend.adopt(&p);
                backend
                    .set_lighting(target.model, target.bounces)
                    .map_err(|e| e.to_string())
            }
            None => Err("the tracing thread failed".to_string()),
        };
        match result {
            Ok(()) => {
                record.adopted_after_frames = Some(frames_read);
                tracing::info!(
                    "after {frames_read} frames: {target} takes over ({:.1} s of tracing)",
                    finished
                );
                Some(target)
            }
            Err(e) => {
                tracing::warn!("{target} cannot take over: {e}");
                record.error = Some(e);
                None
            }
        }
    }
}

impl Setup {
    /// The environment rung on a staged transfer, where the interim rung
    /// is a cheaper one (the target's bounces follow with their links).
    fn adopt_staged(
        &mut self,
        backend: &mut dyn Reconstruction,
        staged: &Prepared,
        frames_read: usize,
    ) -> Option<Rung> {
        let (job, target) = self.job.as_ref()?;
        let rung = Rung {
            model: target.model,
            bounces: 0,
        };
        if target.model != LightingModel::Environment || backend_rung(backend) == rung {
            return None;
        }
        backend.adopt(staged);
        if let Err(e) = backend.set_lighting(rung.model, rung.bounces) {
            tracing::warn!("{rung} cannot take over ahead of the bounces: {e}");
            return None;
        }
        let trace_secs = job.staged_secs.unwrap_or(f64::NAN);
        tracing::info!(
            "after {frames_read} frames: {rung} takes over ({trace_secs:.1} s of tracing); {target} follows with its links"
        );
        if let Some(r) = self.records.last_mut() {
            r.staged = Some(StagedRecord {
                rung,
                after_frames: frames_read,
                trace_secs,
            });
        }
        Some(rung)
    }
}

/// The rung `backend` runs while another is traced for. A switch that
/// traces always starts from a rung without bounces: a backend with
/// bounces already holds every link, and the environment's visibility.
fn backend_rung(backend: &dyn Reconstruction) -> Rung {
    Rung {
        model: backend.lighting(),
        bounces: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The transfer and the links on one grid (traced together).
    const BOTH_ON_ONE_GRID: Needs = Needs {
        transfer_grid: Some(16),
        links_grid: Some(LinksGrid {
            width: 16,
            quincunx: true,
        }),
    };

    /// The transfer and the links, on two small grids.
    const BOTH: Needs = Needs {
        transfer_grid: Some(16),
        links_grid: Some(LinksGrid {
            width: 8,
            quincunx: true,
        }),
    };

    #[test]
    fn a_background_trace_equals_the_one_traced_in_place() {
        let mesh = crate::scene::shapes::shader_ball(400);
        for needs in [BOTH, BOTH_ON_ONE_GRID] {
            let mut job = Background::start(&mesh, 32, needs).unwrap();
            let got = job.wait().expect("traced");
            let here = Prepared::trace(&mesh, 32, needs, &AtomicBool::new(false)).unwrap();
            let (a, b) = (got.transfer.unwrap(), here.transfer.unwrap());
            assert_eq!(a.masks(), b.masks());
            assert_eq!(a.texels(), b.texels());
            let (a, b) = (got.interreflection.unwrap(), here.interreflection.unwrap());
            assert_eq!(a.offsets(), b.offsets());
            assert_eq!(a.entries(), b.entries());
            assert!(job.finished_secs.is_some());
        }
    }

    /// With links to follow on another grid, the transfer arrives first,
    /// alone and equal to the whole one; a background setup for
    /// environment + bounces switches to the environment rung on it, then
    /// to the bounces.
    #[test]
    fn a_staged_transfer_hands_over_the_environment_before_its_bounces() {
        let mesh = crate::scene::shapes::shader_ball(400);
        let needs = BOTH;
        let mut job = Background::start(&mesh, 32, needs).unwrap();
        let Arrival::Staged(first) = job.wait_next() else {
            panic!("the whole first")
        };
        assert!(first.interreflection.is_none() && job.staged_secs.is_some());
        let Arrival::Complete(Some(all)) = job.wait_next() else {
            panic!("no whole trace")
        };
        let (a, b) = (first.transfer.unwrap(), all.transfer.unwrap());
        assert!(Arc::ptr_eq(&a, &b));
        assert!(all.interreflection.is_some() && job.finished_secs.is_some());

        // On an environment grid wider than the links' widest (64), they
        // are traced apart: the transfer is staged.
        let (switches, setup, backend) = background_switches(&mesh, 128);
        let environment = Rung {
            model: LightingModel::Environment,
            bounces: 0,
        };
        let target = Rung {
            bounces: 2,
            ..environment
        };
        assert_eq!(switches, [environment, target]);
        assert_eq!((backend.lighting(), backend.bounces()), (target.model, 2));
        let r = &setup.records[0];
        let staged = r.staged.as_ref().expect("staged");
        assert_eq!((staged.rung, staged.after_frames), (environment, 0));
        assert_eq!(r.adopted_after_frames, Some(1));
        assert!(staged.trace_secs <= r.trace_secs.unwrap());
    }

    /// On one grid the transfer and the links are traced together and
    /// arrive together: a background setup for environment + bounces
    /// switches to it at once, with nothing staged.
    #[test]
    fn on_one_grid_the_transfer_and_links_arrive_together() {
        let mesh = crate::scene::shapes::shader_ball(400);
        let mut job = Background::start(&mesh, 32, BOTH_ON_ONE_GRID).unwrap();
        let Arrival::Complete(Some(all)) = job.wait_next() else {
            panic!("staged, or no whole trace")
        };
        assert!(all.transfer.is_some() && all.interreflection.is_some());
        assert!(job.staged_secs.is_none());
        let (switches, setup, backend) = background_switches(&mesh, 16);
        let target = Rung {
            model: LightingModel::Environment,
            bounces: 2,
        };
        assert_eq!(switches, [target]);
        assert_eq!((backend.lighting(), backend.bounces()), (target.model, 2));
        let r = &setup.records[0];
        assert!(r.staged.is_none());
        assert_eq!(r.adopted_after_frames, Some(0));
    }

    /// A CPU backend on sun + SH9 set to environment + 2 bounces with a
    /// background setup on an `env_grid`-wide grid, polled until the setup
    /// has arrived: the rungs it switched to, in order.
    fn background_switches(
        mesh: &crate::scene::Mesh,
        env_grid: u32,
    ) -> (Vec<Rung>, Setup, Box<dyn Reconstruction>) {
        use crate::recon::Settings;
        use crate::recon::cpu::CpuReconstruction;
        let settings = Settings {
            lighting: Some(LightingModel::SunSh9),
            atlas_size: 32,
            env_grid,
            ..Settings::default()
        };
        let mut backend: Box<dyn Reconstruction> =
            Box::new(CpuReconstruction::new(mesh.clone(), settings));
        let mut setup = Setup::new(SetupMode::Background, mesh, 32);
        let target = Rung {
            model: LightingModel::Environment,
            bounces: 2,
        };
        setup.set_lighting(backend.as_mut(), target, 0).unwrap();
        assert_eq!(setup.pending(), Some(target));
        let mut switches = Vec::new();
        while setup.pending().is_some() {
            // One arrival a poll, in order, whenever they come.
            switches.extend(setup.poll(backend.as_mut(), switches.len()));
            std::thread::yield_now();
        }
        (switches, setup, backend)
    }

    /// While a background trace runs, `pace` holds the next frame until
    /// the frames fused meanwhile are within their share of the time, or
    /// until the trace arrives, which the next poll then adopts;
    /// `by-frame:N` and a share of 1 never hold a frame.
    #[test]
    fn frames_leave_a_background_trace_its_share_of_the_time() {
        use crate::recon::cpu::CpuReconstruction;
        use crate::recon::{LightingModel, Settings};
        let mesh = crate::scene::shapes::shader_ball(400);
        let settings = Settings {
            lighting: Some(LightingModel::SunSh9),
            atlas_size: 32,
            env_grid: 16,
            ..Settings::default()
        };
        let target = Rung {
            model: LightingModel::Environment,
            bounces: 0,
        };
        let start = |mode, share| {
            let mut cpu = CpuReconstruction::new(mesh.clone(), settings.clone());
            let mut setup = Setup::new(mode, &mesh, 32).with_interim_share(share);
            setup.set_lighting(&mut cpu, target, 0).unwrap();
            (cpu, setup)
        };
        // A frame's worth of debt: the wait lasts until the debt is paid
        // or the trace is there.
        let (mut cpu, mut setup) = start(SetupMode::Background, 0.5);
        setup.fused_for(0.05);
        setup.pace();
        let (job, _) = setup.job.as_ref().expect("still pending");
        assert!(job.held.is_some() || job.elapsed_secs() >= 0.1);
        // A debt no trace outlasts: the wait ends when the trace arrives,
        // and the next poll adopts it.
        setup.fused_for(1e6);
        setup.pace();
        assert!(setup.job.as_ref().unwrap().0.held.is_some());
        assert_eq!(setup.poll(&mut cpu, 1), Some(target));
        let r = &setup.records[0];
        assert!(r.paused_secs > 0.0 && r.paused_secs <= r.trace_secs.unwrap() + 1.0);
        // Nothing to pace after the hand-over.
        let paused = setup.records[0].paused_secs;
        setup.fused_for(1e6);
        setup.pace();
        assert_eq!(setup.records[0].paused_secs, paused);
        for (mode, share) in [(SetupMode::Background, 1.0), (SetupMode::ByFrame(3), 0.25)] {
            let (_, mut setup) = start(mode, share);
            setup.fused_for(1e6);
            setup.pace();
            assert_eq!(setup.records[0].paused_secs, 0.0, "{mode}");
        }
    }

    #[test]
    fn a_stopped_trace_gives_nothing() {
        let mesh = crate::scene::shapes::shader_ball(400);
        let needs = Needs {
            transfer_grid: Some(16),
            links_grid: None,
        };
        assert!(Prepared::trace(&mesh, 32, needs, &AtomicBool::new(true)).is_none());
        let stopped = Prepared::trace(&mesh, 32, BOTH_ON_ONE_GRID, &AtomicBool::new(true));
        assert!(stopped.is_none());
        let none = Needs::default();
        let p = Prepared::trace(&mesh, 32, none, &AtomicBool::new(true)).unwrap();
        assert!(p.transfer.is_none() && p.interreflection.is_none());
    }
}
