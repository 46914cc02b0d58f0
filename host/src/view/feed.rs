//! What the frame loop hands the window: a [`Progress`] that wraps the
//! terminal's, passes every frame's numbers on, and copies out a snapshot
//! only when the window has taken the previous one — the window drops
//! display updates, never frames.
//!
//! On a device shared with the GPU backend, the snapshot also carries a
//! GPU-side copy of the fused estimate (made here, on the frame loop's
//! thread, when the window wants the snapshot: one copy command, never a
//! wait), from which the window draws the albedo. The CPU atlases still
//! come too: the guidance (unobserved, σ above the threshold), the σ and
//! coverage panels and the plots need the total σ, whose resolution and
//! lighting terms the host computes.

use crate::image::RgbImage;
use crate::lighting::Environment;
use crate::pipeline::{Progress, Snapshot};
use crate::recon::{Atlases, FrameStats, FusedOnGpu, LightingModel};
use glam::DMat4;
use rhocap_shared::camera::Calibration;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::time::Instant;

/// Per-frame numbers the plots keep for every frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRecord {
    /// 1-based count of frames handled (fused or rejected).
    pub done: usize,
    pub index: usize,
    /// Seconds since the run started, when this frame was done.
    pub wall_secs: f64,
    /// `None`: the frame was rejected (the reason).
    pub stats: Result<FrameStats, String>,
    pub ingest_millis: f64,
    pub reconstruct_millis: f64,
}

/// The state after one fused frame, owned, for the window's thread.
#[derive(Clone, Debug)]
pub struct ViewFrame {
    pub frames_read: usize,
    pub index: usize,
    pub time_secs: f64,
    pub stats: FrameStats,
    pub lighting: LightingModel,
    pub atlases: Atlases,
    pub observation: RgbImage,
    pub replica: Option<RgbImage>,
    pub environment: Environment,
    pub camera: Calibration,
    pub world_from_camera: DMat4,
    /// The fused estimate at this snapshot, copied on the shared device (a
    /// buffer of its own per snapshot, so a later frame's copy never
    /// overwrites what the window has yet to draw); `None` on the
    /// window's own device or with the CPU backend.
    pub fused_on_gpu: Option<FusedOnGpu>,
}

/// The device and queue the window shares with the reconstruction.
#[derive(Clone, Debug)]
pub struct SharedDevice {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
}

impl SharedDevice {
    /// A copy of `fused` into a new buffer, submitted (not waited for);
    /// `None` when it lives on another device.
    fn copy(&self, fused: &FusedOnGpu) -> Option<FusedOnGpu> {
        if fused.device != self.device {
            return None;
        }
        let size = fused.mean.size();
        let mean = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view fused mean"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&fused.mean, 0, &mean, 0, size);
        self.queue.submit([enc.finish()]);
        Some(FusedOnGpu {
            mean,
            ..fused.clone()
        })
    }
}

impl ViewFrame {
    fn from_snapshot(s: &Snapshot<'_>, shared: Option<&SharedDevice>) -> Self {
        Self {
            frames_read: s.frames_read,
            index: s.frame.index,
            time_secs: s.frame.time_secs,
            stats: *s.stats,
            lighting: s.lighting,
            atlases: s.atlases.clone(),
            observation: s.frame.observation.clone(),
            replica: s.replica.cloned(),
            environment: s.frame.environment.clone(),
            camera: *s.frame.camera,
            world_from_camera: s.frame.world_from_camera,
            fused_on_gpu: shared
                .zip(s.fused_on_gpu.as_ref())
                .and_then(|(d, f)| d.copy(f)),
        }
    }
}

/// Everything but snapshots, in order.
#[derive(Clone, Debug)]
pub enum ViewEvent {
    Frame(FrameRecord),
    /// The run is over: one line that says how it ended, and the final
    /// atlases (the window may have skipped the last frames' snapshots).
    Finished {
        summary: String,
        frames_read: usize,
        atlases: Option<Box<Atlases>>,
    },
}

/// Frame records the window may lag behind by before new ones are dropped
/// (a window that stops drawing must not hold the run's memory).
pub const EVENT_QUEUE: usize = 1 << 16;

/// The window's end of the feed.
#[derive(Debug)]
pub struct ViewReceiver {
    pub events: Receiver<ViewEvent>,
    pub snapshots: Receiver<Box<ViewFrame>>,
    /// Set by the window when it wants the next snapshot.
    pub wanted: Arc<AtomicBool>,
}

/// The frame loop's end: a [`Progress`] around another one.
pub struct ViewFeed<'p> {
    inner: &'p mut dyn Progress,
    events: SyncSender<ViewEvent>,
    snapshots: SyncSender<Box<ViewFrame>>,
    wanted: Arc<AtomicBool>,
    /// Every frame's snapshot, waiting for the window to take each (the
    /// screenshot test: what it shows must not depend on timing).
    lockstep: bool,
    inner_due: bool,
    view_due: bool,
    timing: (f64, f64),
    started: Instant,
    shared: Option<SharedDevice>,
    /// Snapshots the window was not ready for (skipped, not queued).
    pub skipped_snapshots: usize,
}

impl std::fmt::Debug for ViewFeed<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewFeed")
            .field("lockstep", &self.lockstep)
            .field("skipped_snapshots", &self.skipped_snapshots)
            .finish_non_exhaustive()
    }
}

/// A feed and its receiver. `lockstep`: every fused frame is handed over,
/// and the loop waits for the window to take it. `shared`: the window runs
/// on this device, and snapshots carry a GPU-side copy of the estimate.
pub fn channel(
    inner: &mut dyn Progress,
    lockstep: bool,
    shared: Option<SharedDevice>,
) -> (ViewFeed<'_>, ViewReceiver) {
    let (events, events_rx) = std::sync::mpsc::sync_channel(EVENT_QUEUE);
    // Lockstep hands each snapshot over in person (a rendezvous), so the
    // loop is never more than the frame in hand ahead of the window.
    let (snapshots, snapshots_rx) = std::sync::mpsc::sync_channel(usize::from(!lockstep));
    // The first frame is always wanted: the window has nothing yet.
    let wanted = Arc::new(AtomicBool::new(true));
    (
        ViewFeed {
            inner,
            events,
            snapshots,
            wanted: wanted.clone(),
            lockstep,
            inner_due: false,
            view_due: false,
            timing: (0.0, 0.0),
            started: Instant::now(),
            shared,
            skipped_snapshots: 0,
        },
        ViewReceiver {
            events: events_rx,
            snapshots: snapshots_rx,
            wanted,
        },
    )
}

impl ViewFeed<'_> {
    /// What tells the window the run is over, once the feed is gone.
    pub fn finisher(&self) -> Finisher {
        Finisher(self.events.clone())
    }
}

/// Tells the window the run is over (after the outputs are written).
#[derive(Clone, Debug)]
pub struct Finisher(SyncSender<ViewEvent>);

impl Finisher {
    pub fn finished(&self, summary: String, frames_read: usize, atlases: Option<Atlases>) {
        // A closed window has nothing to be told.
        let _ = self.0.try_send(ViewEvent::Finished {
            summary,
            frames_read,
            atlases: atlases.map(Box::new),
        });
    }
}

impl Progress for ViewFeed<'_> {
    fn start(&mut self, frames: usize) {
        self.started = Instant::now();
        self.inner.start(frames);
    }
    fn timing(&mut self, ingest_millis: f64, reconstruct_millis: f64) {
        self.timing = (ingest_millis, reconstruct_millis);
        self.inner.timing(ingest_millis, reconstruct_millis);
    }
    fn frame(&mut self, done: usize, index: usize, stats: Result<&FrameStats, &str>) {
        self.inner.frame(done, index, stats);
        let record = FrameRecord {
            done,
            index,
            wall_secs: self.started.elapsed().as_secs_f64(),
            stats: stats.copied().map_err(str::to_owned),
            ingest_millis: self.timing.0,
            reconstruct_millis: self.timing.1,
        };
        self.timing = (0.0, 0.0);
        // Full: the window is far behind; its plots lose this point.
        let _ = self.events.try_send(ViewEvent::Frame(record));
    }
    fn finish(&mut self) {
        self.inner.finish();
    }
    fn snapshot_due(&mut self, frames_read: usize) -> bool {
        self.inner_due = self.inner.snapshot_due(frames_read);
        self.view_due = self.lockstep || self.wanted.load(Ordering::Acquire);
        self.inner_due || self.view_due
    }
    fn snapshot(&mut self, s: &Snapshot<'_>) {
        if self.inner_due {
            self.inner.snapshot(s);
        }
        if !self.view_due {
            return;
        }
        self.wanted.store(false, Ordering::Release);
        let frame = Box::new(ViewFrame::from_snapshot(s, self.shared.as_ref()));
        if self.lockstep {
            // Err: the window is closed; the run goes on without it.
            let _ = self.snapshots.send(frame);
        } else if let Err(TrySendError::Full(_)) = self.snapshots.try_send(frame) {
            self.skipped_snapshots += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Quiet;

    #[test]
    fn a_window_that_is_not_ready_costs_no_snapshot() {
        let mut quiet = Quiet;
        let (mut feed, rx) = channel(&mut quiet, false, None);
        // The first frame is wanted, the second is not until the window
        // asks again.
        assert!(feed.snapshot_due(1));
        rx.wanted.store(false, Ordering::Release);
        assert!(!feed.snapshot_due(2));
        rx.wanted.store(true, Ordering::Release);
        assert!(feed.snapshot_due(3));
        // Every frame's record arrives regardless.
        for i in 0..3 {
            feed.frame(i + 1, i, Ok(&FrameStats::default()));
        }
        feed.frame(4, 3, Err("bad pose"));
        feed.finisher().finished("done".into(), 3, None);
        let events: Vec<ViewEvent> = rx.events.try_iter().collect();
        assert_eq!(events.len(), 5);
        assert!(matches!(&events[3], ViewEvent::Frame(r) if r.stats == Err("bad pose".into())));
        assert!(matches!(
            &events[4],
            ViewEvent::Finished { summary, frames_read: 3, atlases: None } if summary == "done"
        ));
    }

    #[test]
    fn lockstep_wants_every_frame() {
        let mut quiet = Quiet;
        let (mut feed, rx) = channel(&mut quiet, true, None);
        rx.wanted.store(false, Ordering::Release);
        assert!(feed.snapshot_due(1) && feed.snapshot_due(2));
    }
}
