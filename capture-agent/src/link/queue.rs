//! The bounded queue between capture and link.
//!
//! Capture must never wait for the link: `push` never blocks. When the link
//! is slower than the cameras the queue sheds load by kind:
//! - observation frames: at most `max_observation_frames` wait; beyond, the
//!   oldest is dropped (the freshest view is the most useful live);
//! - light frames: at most `max_light_frames` wait; beyond, the oldest is
//!   dropped, so the latest is never dropped (a bound rather than "only the
//!   newest" keeps each observation's contemporary light frame when the
//!   link is merely a little behind);
//! - small messages (poses, calibrations, errors): kept, up to
//!   `max_small_messages`; beyond, the oldest pose goes (only a link that
//!   is down for very long gets there).
//!
//! Memory is therefore bounded by the limits times a frame's size.

use rhocap_shared::wire::{LinkStatsV1, Message};
use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QueueLimits {
    pub max_observation_frames: usize,
    pub max_light_frames: usize,
    pub max_small_messages: usize,
}

impl Default for QueueLimits {
    fn default() -> Self {
        Self {
            max_observation_frames: 4,
            max_light_frames: 4,
            max_small_messages: 4096,
        }
    }
}

#[derive(Debug, Default)]
struct State {
    items: VecDeque<Message>,
    observations: usize,
    lights: usize,
    closed: bool,
    stats: LinkStatsV1,
    /// Largest number of frames (both kinds) that ever waited at once.
    peak_frames: usize,
}

/// What [`SendQueue::pop`] found.
// A message moves through once; boxing it would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, PartialEq)]
pub enum Popped {
    Message(Message),
    /// Nothing within the timeout; the queue is still open.
    Empty,
    /// Closed and drained.
    Closed,
}

#[derive(Debug)]
pub struct SendQueue {
    limits: QueueLimits,
    state: Mutex<State>,
    ready: Condvar,
}

impl SendQueue {
    pub fn new(limits: QueueLimits) -> Self {
        Self {
            limits: QueueLimits {
                max_observation_frames: limits.max_observation_frames.max(1),
                max_light_frames: limits.max_light_frames.max(1),
                max_small_messages: limits.max_small_messages.max(1),
            },
            state: Mutex::new(State::default()),
            ready: Condvar::new(),
        }
    }

    /// Queues a message; never blocks (see the module docs for what is dropped).
    pub fn push(&self, message: Message) {
        let mut s = self.state.lock().unwrap();
        match &message {
            m if is_observation(m) => {
                s.stats.observation_frames_captured += 1;
                if s.observations >= self.limits.max_observation_frames {
                    let oldest = s.items.iter().position(is_observation).expect("counted");
                    s.items.remove(oldest);
                    s.observations -= 1;
                    s.stats.observation_frames_dropped += 1;
                }
                s.observations += 1;
                s.items.push_back(message);
            }
            Message::EnvironmentFrameV1(_) => {
                s.stats.light_frames_captured += 1;
                if s.lights >= self.limits.max_light_frames {
                    let oldest = s
                        .items
                        .iter()
                        .position(|m| matches!(m, Message::EnvironmentFrameV1(_)))
                        .expect("counted");
                    s.items.remove(oldest);
                    s.lights -= 1;
                    s.stats.light_frames_superseded += 1;
                }
                s.lights += 1;
                s.items.push_back(message);
            }
            _ => {
                let small = s.items.iter().filter(|m| !is_frame(m)).count();
                if small >= self.limits.max_small_messages
                    && let Some(pose) = s.items.iter().position(|m| matches!(m, Message::PoseV1(_)))
                {
                    s.items.remove(pose);
                    s.stats.other_messages_dropped += 1;
                }
                s.items.push_back(message);
            }
        }
        let frames = s.items.iter().filter(|m| is_frame(m)).count();
        s.peak_frames = s.peak_frames.max(frames);
        drop(s);
        self.ready.notify_one();
    }

    /// Takes the oldest message, waiting at most `timeout`.
    pub fn pop(&self, timeout: Duration) -> Popped {
        let s = self.state.lock().unwrap();
        let (mut s, _) = self
            .ready
            .wait_timeout_while(s, timeout, |s| s.items.is_empty() && !s.closed)
            .unwrap();
        match s.items.pop_front() {
            Some(m) => {
                match m {
                    Message::EnvironmentFrameV1(_) => s.lights -= 1,
                    ref m if is_observation(m) => s.observations -= 1,
                    _ => {}
                }
                Popped::Message(m)
            }
            None if s.closed => Popped::Closed,
            None => Popped::Empty,
        }
    }

    /// No more pushes; `pop` drains what is left, then says `Closed`.
    pub fn close(&self) {
        self.state.lock().unwrap().closed = true;
        self.ready.notify_all();
    }

    /// The counters (messages_sent and reconnects are the sender's).
    pub fn stats(&self) -> LinkStatsV1 {
        self.state.lock().unwrap().stats
    }

    pub fn peak_frames(&self) -> usize {
        self.state.lock().unwrap().peak_frames
    }

    pub fn len(&self) -> usize {
        self.state.lock().unwrap().items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// An observation frame of either version (half floats or codes).
fn is_observation(m: &Message) -> bool {
    matches!(
        m,
        Message::ObservationFrameV1(_) | Message::ObservationFrameV2(_)
    )
}

fn is_frame(m: &Message) -> bool {
    is_observation(m) || matches!(m, Message::EnvironmentFrameV1(_))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::wire::{EnvironmentFrameV1, ObservationFrameV1, PixelsV1, PoseV1};

    pub(crate) fn obs(i: u32) -> Message {
        Message::ObservationFrameV1(ObservationFrameV1 {
            frame_index: i,
            capture_time_micros: i as u64,
            width: 1,
            height: 1,
            pixels: PixelsV1::F32 {
                values: vec![0.0; 3],
            },
            exposure_scale: 1.0,
        })
    }

    pub(crate) fn env(i: u32) -> Message {
        Message::EnvironmentFrameV1(EnvironmentFrameV1 {
            frame_index: i,
            capture_time_micros: i as u64,
            width: 1,
            height: 1,
            pixels: PixelsV1::F32 {
                values: vec![0.0; 3],
            },
            exposure_scale: 1.0,
            valid_mask: None,
        })
    }

    fn pose(t: u64) -> Message {
        Message::PoseV1(PoseV1 {
            capture_time_micros: t,
            world_from_camera_rows: [[0.0; 4]; 4],
            reprojection_error_px: 0.0,
            markers_used: 0,
        })
    }

    fn drain(q: &SendQueue) -> Vec<Message> {
        q.close();
        let mut out = Vec::new();
        while let Popped::Message(m) = q.pop(Duration::ZERO) {
            out.push(m);
        }
        out
    }

    #[test]
    fn a_stalled_link_drops_old_observations_and_keeps_the_newest_light_frame() {
        let q = SendQueue::new(QueueLimits {
            max_observation_frames: 3,
            max_light_frames: 2,
            max_small_messages: 100,
        });
        for i in 0..10 {
            q.push(pose(i as u64));
            q.push(env(i));
            q.push(obs(i));
        }
        let s = q.stats();
        assert_eq!(
            (s.observation_frames_captured, s.observation_frames_dropped),
            (10, 7)
        );
        assert_eq!(
            (s.light_frames_captured, s.light_frames_superseded),
            (10, 8)
        );
        assert_eq!(q.peak_frames(), 5);
        let out = drain(&q);
        // Every pose, the two newest light frames, the three newest observations.
        assert_eq!(
            out.iter()
                .filter(|m| matches!(m, Message::PoseV1(_)))
                .count(),
            10
        );
        let frames: Vec<_> = out
            .iter()
            .filter_map(|m| match m {
                Message::EnvironmentFrameV1(e) => Some(("env", e.frame_index)),
                Message::ObservationFrameV1(o) => Some(("obs", o.frame_index)),
                _ => None,
            })
            .collect();
        assert_eq!(
            frames,
            [("obs", 7), ("env", 8), ("obs", 8), ("env", 9), ("obs", 9)]
        );
        assert_eq!(q.pop(Duration::ZERO), Popped::Closed);
    }

    #[test]
    fn small_messages_are_bounded_too_and_calibrations_are_kept() {
        let q = SendQueue::new(QueueLimits {
            max_observation_frames: 1,
            max_light_frames: 1,
            max_small_messages: 3,
        });
        q.push(Message::ByeV1);
        for t in 0..5 {
            q.push(pose(t));
        }
        assert_eq!(q.len(), 3);
        assert_eq!(q.stats().other_messages_dropped, 3);
        let out = drain(&q);
        assert_eq!(out[0], Message::ByeV1);
        assert_eq!(out[1..], [pose(3), pose(4)]);
    }

    #[test]
    fn pop_waits_for_a_push_from_another_thread() {
        let q = std::sync::Arc::new(SendQueue::new(QueueLimits::default()));
        assert_eq!(q.pop(Duration::from_millis(1)), Popped::Empty);
        let q2 = q.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            q2.push(obs(1));
        });
        assert_eq!(q.pop(Duration::from_secs(10)), Popped::Message(obs(1)));
        t.join().unwrap();
    }

    #[test]
    fn frames_of_codes_are_observation_frames_to_the_queue() {
        use rhocap_shared::codes::PixelRegion;
        use rhocap_shared::wire::{CodesV1, ObservationFrameV2};
        let codes = |i: u32| {
            Message::ObservationFrameV2(ObservationFrameV2 {
                frame_index: i,
                capture_time_micros: i as u64,
                width: 1,
                height: 1,
                region: PixelRegion::whole(1, 1),
                channels: 1,
                codes: CodesV1::U16 { bytes: vec![0, 0] },
                radiance_scale: 1.0,
            })
        };
        let q = SendQueue::new(QueueLimits {
            max_observation_frames: 2,
            max_light_frames: 1,
            max_small_messages: 100,
        });
        q.push(obs(0));
        for i in 1..5 {
            q.push(codes(i));
        }
        let s = q.stats();
        assert_eq!(
            (s.observation_frames_captured, s.observation_frames_dropped),
            (5, 3)
        );
        assert_eq!(q.peak_frames(), 2);
        assert_eq!(drain(&q), [codes(3), codes(4)]);
    }
}
