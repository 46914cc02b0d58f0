//! Several sources as one: on a rig, the observation camera, the light
//! camera and the poses need not come from one device. `--source` given
//! more than once merges them: each camera role is taken from the first
//! source that has a camera of that role, the poses from the first source
//! that yields any ([`CameraSource::yields_poses`]); what another source
//! has of the same role is not used.
//!
//! The host pairs an observation with the environment frame at or before
//! it and with the pose around it, by capture time, so the merged stream
//! is in capture-time order: every source's next item is held until each
//! other source has one at least as late, and at equal times poses and
//! light frames go before observations (which need them). The sources
//! must therefore share a clock (a GenICam camera's PTP time, or a fake
//! camera stamping frames with the scene's time); a large offset between
//! their first items is warned about once.
//!
//! The merged source ends when any of its sources ends (a replay's last
//! frame): what the others hold that is not later than that source's last
//! item is delivered first, the rest could never be paired. A source's
//! error (a lost camera) ends it the same way, then is returned.

use super::{CameraInfo, CameraSource, SourceError, SourceItem};
use rhocap_shared::wire::CameraRole;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel, sync_channel};
use std::time::{Duration, Instant};

/// Sources whose first items are further apart than this are warned about.
const CLOCK_OFFSET_WARNING_MICROS: u64 = 60_000_000;

/// How long a dropped merge waits for its sources to close: a device
/// gives up its control channel when its source is dropped, so the next
/// program to open it gets frames (a source blocked past this is left to
/// the process's exit, as before).
const CLOSE_WAIT: Duration = Duration::from_secs(5);

/// What a source's reader thread hands over.
type Next = Result<Option<SourceItem>, SourceError>;

#[derive(Debug)]
struct Input {
    name: String,
    rx: Receiver<Next>,
    head: Option<SourceItem>,
    /// Capture time of the last item delivered from this source.
    last_micros: Option<u64>,
    ended: bool,
}

/// Several [`CameraSource`]s as one, in capture-time order.
#[derive(Debug)]
pub struct MergedSource {
    name: String,
    cameras: Vec<CameraInfo>,
    yields_poses: bool,
    inputs: Vec<Input>,
    /// Once a source has ended: deliver held items up to this time, then
    /// end (with the error, if that is how it ended).
    ending: Option<(Option<u64>, Option<SourceError>)>,
    clock_checked: bool,
    /// The reader threads, and word from each once its source is closed.
    readers: Vec<std::thread::JoinHandle<()>>,
    closed: Receiver<()>,
    /// Set when the merge is dropped: a reader whose items are filtered
    /// out would never learn it from a failed send.
    dropped: Arc<AtomicBool>,
}

/// A reader thread's work: `source`'s items of its `roles` (and poses,
/// where `poses`) to `tx` until it ends or the merge is dropped; then the
/// source is dropped, which closes its device.
fn read(
    mut source: Box<dyn CameraSource>,
    roles: &[CameraRole],
    poses: bool,
    tx: &std::sync::mpsc::SyncSender<Next>,
    dropped: &AtomicBool,
) {
    loop {
        let next = source.next_item();
        if dropped.load(Ordering::SeqCst) {
            return;
        }
        let keep = match &next {
            Ok(Some(SourceItem::Frame(f))) => roles.contains(&f.role),
            Ok(Some(SourceItem::Pose(_))) => poses,
            Ok(None) | Err(_) => true,
        };
        let last = !matches!(next, Ok(Some(_)));
        // The merged source was dropped: stop reading.
        if (keep && tx.send(next).is_err()) || last {
            return;
        }
    }
}

impl Drop for MergedSource {
    fn drop(&mut self) {
        // The receivers first: a reader blocked handing an item over is
        // let go, one reading lets go at its next item.
        self.dropped.store(true, Ordering::SeqCst);
        self.inputs.clear();
        let deadline = Instant::now() + CLOSE_WAIT;
        let mut open = self.readers.len();
        while open > 0 {
            let left = deadline.saturating_duration_since(Instant::now());
            if self.closed.recv_timeout(left).is_err() {
                return;
            }
            open -= 1;
        }
        for reader in self.readers.drain(..) {
            let _ = reader.join();
        }
    }
}

fn micros(item: &SourceItem) -> u64 {
    match item {
        SourceItem::Frame(f) => f.capture_time_micros,
        SourceItem::Pose(p) => p.capture_time_micros,
    }
}

/// At equal times: what an observation is paired with goes first.
fn rank(item: &SourceItem) -> u8 {
    match item {
        SourceItem::Pose(_) => 0,
        SourceItem::Frame(f) if f.role == CameraRole::Light => 1,
        SourceItem::Frame(_) => 2,
    }
}

impl MergedSource {
    /// Merges `sources` (in `--source` order, which decides who provides a
    /// role). A source that would contribute nothing is refused by name.
    pub fn new(sources: Vec<Box<dyn CameraSource>>) -> Result<Self, SourceError> {
        let name = format!(
            "merge({})",
            sources
                .iter()
                .map(|s| s.name().to_owned())
                .collect::<Vec<_>>()
                .join(" + ")
        );
        let mut cameras: Vec<CameraInfo> = Vec::new();
        let mut pose_owner = None;
        let mut owned: Vec<(Vec<CameraRole>, bool)> = Vec::new();
        for (i, s) in sources.iter().enumerate() {
            let mut roles = Vec::new();
            for c in s.cameras() {
                if !cameras.iter().any(|k| k.role == c.role) {
                    cameras.push(c.clone());
                    roles.push(c.role);
                }
            }
            let poses = pose_owner.is_none() && s.yields_poses();
            if poses {
                pose_owner = Some(i);
            }
            if roles.is_empty() && !poses {
                return Err(SourceError::Format {
                    name: s.name().to_owned(),
                    reason: format!(
                        "merged with earlier sources, it contributes nothing: its cameras ({:?}) come from them{}",
                        s.cameras().iter().map(|c| c.role).collect::<Vec<_>>(),
                        if s.yields_poses() {
                            ", and so do the poses"
                        } else {
                            ""
                        }
                    ),
                });
            }
            owned.push((roles, poses));
        }
        let mut inputs = Vec::new();
        let mut readers = Vec::new();
        let (closing, closed) = channel::<()>();
        let dropped = Arc::new(AtomicBool::new(false));
        for (source, (roles, poses)) in sources.into_iter().zip(owned) {
            let (tx, rx) = sync_channel::<Next>(1);
            let source_name = source.name().to_owned();
            let closing: Sender<()> = closing.clone();
            let stop = dropped.clone();
            let reader = std::thread::Builder::new()
                .name("rhocap-merge".into())
                .spawn(move || {
                    read(source, &roles, poses, &tx, &stop);
                    // Closed (the device released): say so.
                    let _ = closing.send(());
                })
                .map_err(|e| SourceError::Open {
                    name: source_name.clone(),
                    reason: format!("cannot start its reader thread: {e}"),
                })?;
            readers.push(reader);
            inputs.push(Input {
                name: source_name,
                rx,
                head: None,
                last_micros: None,
                ended: false,
            });
        }
        Ok(Self {
            name,
            cameras,
            yields_poses: pose_owner.is_some(),
            inputs,
            ending: None,
            clock_checked: false,
            readers,
            closed,
            dropped,
        })
    }

    /// Waits until every source has a next item (or one ends).
    fn fill_heads(&mut self) {
        for input in &mut self.inputs {
            if input.head.is_some() || input.ended {
                continue;
            }
            let next = input.rx.recv().unwrap_or_else(|_| {
                Err(SourceError::Lost {
                    name: input.name.clone(),
                    frames: 0,
                    reason: "its reader thread ended".into(),
                })
            });
            match next {
                Ok(Some(item)) => input.head = Some(item),
                Ok(None) => {
                    input.ended = true;
                    self.ending.get_or_insert((input.last_micros, None));
                }
                Err(e) => {
                    input.ended = true;
                    match &mut self.ending {
                        None => self.ending = Some((input.last_micros, Some(e))),
                        Some((_, error @ None)) => *error = Some(e),
                        Some(_) => {}
                    }
                }
            }
            if self.ending.is_some() {
                return;
            }
        }
    }

    fn check_clocks(&mut self) {
        if self.clock_checked || self.inputs.iter().any(|i| i.head.is_none()) {
            return;
        }
        self.clock_checked = true;
        let times: Vec<u64> = self
            .inputs
            .iter()
            .filter_map(|i| i.head.as_ref().map(micros))
            .collect();
        let (lo, hi) = (
            times.iter().min().copied().unwrap_or(0),
            times.iter().max().copied().unwrap_or(0),
        );
        if hi - lo > CLOCK_OFFSET_WARNING_MICROS {
            tracing::warn!(
                "{}: the sources' first items are {:.0} s apart; frames are paired by capture time, so the sources must share a clock",
                self.name,
                (hi - lo) as f64 * 1e-6
            );
        }
    }

    /// The earliest held item (ties: poses, light, observation; then order).
    fn take_earliest(&mut self, not_after: Option<u64>) -> Option<SourceItem> {
        let i = self
            .inputs
            .iter()
            .enumerate()
            .filter_map(|(i, input)| input.head.as_ref().map(|h| (i, h)))
            .filter(|(_, h)| not_after.is_none_or(|t| micros(h) <= t))
            .min_by_key(|(i, h)| (micros(h), rank(h), *i))
            .map(|(i, _)| i)?;
        let input = &mut self.inputs[i];
        let item = input.head.take()?;
        input.last_micros = Some(micros(&item));
        Some(item)
    }
}

impl CameraSource for MergedSource {
    fn name(&self) -> &str {
        &self.name
    }

    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn yields_poses(&self) -> bool {
        self.yields_poses
    }

    fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
        if self.ending.is_none() {
            self.fill_heads();
            self.check_clocks();
        }
        match &mut self.ending {
            None => Ok(self.take_earliest(None)),
            Some((cutoff, _)) => {
                // Nothing of the ended source's: nothing else can pair.
                let Some(cutoff) = *cutoff else {
                    return self.finish();
                };
                match self.take_earliest(Some(cutoff)) {
                    Some(item) => Ok(Some(item)),
                    None => self.finish(),
                }
            }
        }
    }
}

impl MergedSource {
    fn finish(&mut self) -> Result<Option<SourceItem>, SourceError> {
        for input in &mut self.inputs {
            input.head = None;
        }
        match self.ending.as_mut().and_then(|(_, e)| e.take()) {
            Some(e) => Err(e),
            None => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::{FramePixels, RawFrame};
    use rhocap_shared::wire::{PixelsV1, PoseV1};
    use std::collections::VecDeque;

    struct Script {
        name: &'static str,
        cameras: Vec<CameraInfo>,
        poses: bool,
        items: VecDeque<Next>,
    }

    impl CameraSource for Script {
        fn name(&self) -> &str {
            self.name
        }
        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }
        fn yields_poses(&self) -> bool {
            self.poses
        }
        fn next_item(&mut self) -> Next {
            self.items.pop_front().unwrap_or(Ok(None))
        }
    }

    fn camera(role: CameraRole) -> CameraInfo {
        CameraInfo {
            role,
            calibration: None,
            response: None,
        }
    }

    fn frame(role: CameraRole, index: u32, t: u64) -> Next {
        Ok(Some(SourceItem::Frame(RawFrame {
            role,
            frame_index: index,
            capture_time_micros: t,
            exposure: None,
            width: 1,
            height: 1,
            pixels: FramePixels::Radiance {
                pixels: PixelsV1::F32 {
                    values: vec![0.5; 3],
                },
                exposure_scale: 1.0,
                valid_mask: None,
            },
        })))
    }

    fn pose(t: u64) -> Next {
        Ok(Some(SourceItem::Pose(PoseV1 {
            capture_time_micros: t,
            world_from_camera_rows: [[0.0; 4]; 4],
            reprojection_error_px: 0.0,
            markers_used: 0,
        })))
    }

    /// A replay: both cameras and poses, per frame pose, light, observation.
    fn replay(times: &[u64]) -> Box<dyn CameraSource> {
        let items = times
            .iter()
            .enumerate()
            .flat_map(|(i, &t)| {
                [
                    pose(t),
                    frame(CameraRole::Light, i as u32, t),
                    frame(CameraRole::Observation, 100 + i as u32, t),
                ]
            })
            .collect();
        Box::new(Script {
            name: "replay",
            cameras: vec![camera(CameraRole::Observation), camera(CameraRole::Light)],
            poses: true,
            items,
        })
    }

    fn device(items: Vec<Next>) -> Box<dyn CameraSource> {
        Box::new(Script {
            name: "device",
            cameras: vec![camera(CameraRole::Observation)],
            poses: false,
            items: items.into(),
        })
    }

    /// (kind, frame index or 0, time) of every item to the end.
    fn drain(s: &mut MergedSource) -> (Vec<(char, u32, u64)>, Option<SourceError>) {
        let mut out = Vec::new();
        loop {
            match s.next_item() {
                Ok(Some(SourceItem::Pose(p))) => out.push(('p', 0, p.capture_time_micros)),
                Ok(Some(SourceItem::Frame(f))) => out.push((
                    if f.role == CameraRole::Light {
                        'l'
                    } else {
                        'o'
                    },
                    f.frame_index,
                    f.capture_time_micros,
                )),
                Ok(None) => return (out, None),
                Err(e) => return (out, Some(e)),
            }
        }
    }

    #[test]
    fn a_device_observation_comes_after_the_replays_pose_and_light_at_its_time() {
        // The device's frames 1..=3 at the replay's times, one of them
        // (t = 200) lost; a fourth after the replay's end.
        let dev = device(vec![
            frame(CameraRole::Observation, 1, 0),
            frame(CameraRole::Observation, 3, 400),
            frame(CameraRole::Observation, 4, 600),
        ]);
        let mut m = MergedSource::new(vec![dev, replay(&[0, 200, 400])]).unwrap();
        let roles: Vec<_> = m.cameras().iter().map(|c| c.role).collect();
        assert_eq!(roles, [CameraRole::Observation, CameraRole::Light]);
        assert!(m.yields_poses());
        let (items, err) = drain(&mut m);
        assert!(err.is_none());
        // The replay's own observations (100…) are not used; the device's
        // frame at 600 is later than anything it could be paired with.
        assert_eq!(
            items,
            [
                ('p', 0, 0),
                ('l', 0, 0),
                ('o', 1, 0),
                ('p', 0, 200),
                ('l', 1, 200),
                ('p', 0, 400),
                ('l', 2, 400),
                ('o', 3, 400),
            ]
        );
    }

    #[test]
    fn a_lost_camera_ends_the_merge_after_what_pairs_with_its_frames() {
        let dev = device(vec![
            frame(CameraRole::Observation, 1, 0),
            Err(SourceError::Lost {
                name: "device".into(),
                frames: 1,
                reason: "unplugged".into(),
            }),
        ]);
        let mut m = MergedSource::new(vec![dev, replay(&[0, 200])]).unwrap();
        let (items, err) = drain(&mut m);
        assert_eq!(items, [('p', 0, 0), ('l', 0, 0), ('o', 1, 0)]);
        let e = err.expect("the loss is passed on");
        assert!(e.to_string().contains("unplugged"), "{e}");
    }

    /// A device that films on until it is dropped, which it records.
    struct Filming {
        cameras: Vec<CameraInfo>,
        frames: u32,
        closed: std::sync::Arc<std::sync::atomic::AtomicBool>,
    }

    impl CameraSource for Filming {
        fn name(&self) -> &str {
            "filming"
        }
        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }
        fn next_item(&mut self) -> Next {
            self.frames += 1;
            frame(self.cameras[0].role, self.frames, u64::from(self.frames))
        }
    }

    impl Drop for Filming {
        fn drop(&mut self) {
            self.closed.store(true, std::sync::atomic::Ordering::SeqCst);
        }
    }

    /// Dropping the merge closes every source before it returns (a
    /// device's control channel is released then, so a program run right
    /// after can open it): one its reader is blocked handing an item over
    /// from, and one whose items are all left out (its light camera's
    /// role is the first source's), which never hands anything over.
    #[test]
    fn dropping_the_merge_closes_its_sources() {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, Ordering};
        let check = |rigs: &[&[CameraRole]], read: usize| {
            let flags: Vec<_> = rigs
                .iter()
                .map(|_| Arc::new(AtomicBool::new(false)))
                .collect();
            let sources: Vec<Box<dyn CameraSource>> = rigs
                .iter()
                .zip(&flags)
                .map(|(roles, closed)| {
                    Box::new(Filming {
                        cameras: roles.iter().map(|&r| camera(r)).collect(),
                        frames: 0,
                        closed: closed.clone(),
                    }) as Box<dyn CameraSource>
                })
                .collect();
            let mut merged = MergedSource::new(sources).unwrap();
            for _ in 0..read {
                assert!(merged.next_item().unwrap().is_some());
            }
            drop(merged);
            for (i, f) in flags.iter().enumerate() {
                assert!(f.load(Ordering::SeqCst), "{rigs:?}: source {i} still open");
            }
        };
        use CameraRole::{Light, Observation};
        check(&[&[Light], &[Observation]], 5);
        check(&[&[Light], &[Light, Observation]], 0);
    }

    #[test]
    fn a_source_that_contributes_nothing_is_refused_by_name() {
        let e = MergedSource::new(vec![replay(&[0]), device(vec![])]).unwrap_err();
        let text = e.to_string();
        assert!(
            text.starts_with("device: merged with earlier sources, it contributes nothing"),
            "{text}"
        );
    }
}
