//! The link's rate budget (`--max-mbit`): a token bucket whose clock is
//! the messages' capture time, not the wall clock.
//!
//! The bucket holds a quarter of a second of the rate ([`BURST_SECONDS`])
//! and fills as capture time advances. An observation frame goes only if
//! the bucket holds its framed bytes, or is full (a frame larger than the
//! whole bucket then goes into debt, rather than never going); otherwise
//! it is shed before it is sent
//! (no sequence number is used up, so the host sees no loss, only the
//! counter). Everything else — light frames, poses, calibrations,
//! counters — always goes and is charged, so the bucket may go into debt,
//! which the following observation frames repay.
//!
//! On capture time the decisions depend only on the stream itself:
//! replaying a recording through any link, fast or slow, sheds the same
//! frames, and on a live camera capture time is wall time.

use rhocap_shared::wire::Message;

/// The bucket's depth, in seconds of the rate: about the latency a full
/// bucket can add on a link that runs exactly at the rate.
pub const BURST_SECONDS: f64 = 0.25;

#[derive(Clone, Debug, PartialEq)]
pub struct RateBudget {
    bits_per_sec: f64,
    bytes_per_sec: f64,
    burst_bytes: f64,
    tokens: f64,
    /// The latest capture time seen: the bucket's clock.
    clock_micros: Option<u64>,
    /// Observation frames shed.
    pub shed: u64,
}

impl RateBudget {
    pub fn new(bits_per_sec: f64) -> Self {
        let bytes_per_sec = bits_per_sec / 8.0;
        let burst_bytes = bytes_per_sec * BURST_SECONDS;
        Self {
            bits_per_sec,
            bytes_per_sec,
            burst_bytes,
            tokens: burst_bytes,
            clock_micros: None,
            shed: 0,
        }
    }

    pub fn mbit_per_sec(&self) -> f64 {
        self.bits_per_sec * 1e-6
    }

    /// Whether `message`, framed as `bytes`, goes: always, unless it is an
    /// observation frame the bucket cannot pay for (then it is counted as
    /// shed). What goes is charged.
    pub fn admit(&mut self, message: &Message, bytes: usize) -> bool {
        if let Some(t) = capture_time_micros(message) {
            self.advance(t);
        }
        let bytes = bytes as f64;
        let full = self.tokens >= self.burst_bytes;
        if is_observation(message) && self.tokens < bytes && !full {
            self.shed += 1;
            return false;
        }
        self.tokens -= bytes;
        true
    }

    /// Moves the clock on to `t` (never back: messages of the two cameras
    /// interleave a little out of order).
    fn advance(&mut self, t: u64) {
        match self.clock_micros {
            Some(c) if t > c => {
                self.tokens = (self.tokens + (t - c) as f64 * 1e-6 * self.bytes_per_sec)
                    .min(self.burst_bytes);
                self.clock_micros = Some(t);
            }
            Some(_) => {}
            None => self.clock_micros = Some(t),
        }
    }
}

fn is_observation(m: &Message) -> bool {
    matches!(
        m,
        Message::ObservationFrameV1(_) | Message::ObservationFrameV2(_)
    )
}

/// A message's capture time; `None` for those without one, and for the
/// counters, whose clock is the agent's wall clock.
fn capture_time_micros(m: &Message) -> Option<u64> {
    match m {
        Message::ObservationFrameV1(f) => Some(f.capture_time_micros),
        Message::ObservationFrameV2(f) => Some(f.capture_time_micros),
        Message::EnvironmentFrameV1(f) => Some(f.capture_time_micros),
        Message::PoseV1(p) => Some(p.capture_time_micros),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::codes::PixelRegion;
    use rhocap_shared::wire::{CodesV1, EnvironmentFrameV1, ObservationFrameV2, PixelsV1};

    fn observation(t: u64) -> Message {
        Message::ObservationFrameV2(ObservationFrameV2 {
            frame_index: 0,
            capture_time_micros: t,
            width: 1,
            height: 1,
            region: PixelRegion::whole(1, 1),
            channels: 1,
            codes: CodesV1::PlanarZstd { bytes: vec![] },
            radiance_scale: 1.0,
        })
    }

    fn light(t: u64) -> Message {
        Message::EnvironmentFrameV1(EnvironmentFrameV1 {
            frame_index: 0,
            capture_time_micros: t,
            width: 2,
            height: 1,
            pixels: PixelsV1::F32 { values: vec![] },
            exposure_scale: 1.0,
            valid_mask: None,
        })
    }

    /// (capture time µs, bytes) of observation frames → which went.
    fn check(bits_per_sec: f64, frames: &[(u64, usize)], expect: &[bool]) {
        let mut b = RateBudget::new(bits_per_sec);
        let went: Vec<bool> = frames
            .iter()
            .map(|&(t, n)| b.admit(&observation(t), n))
            .collect();
        assert_eq!(went, expect, "{frames:?}");
        assert_eq!(b.shed as usize, expect.iter().filter(|w| !**w).count());
    }

    #[test]
    fn frames_go_while_the_rate_holds_and_are_shed_beyond_it() {
        // 8 kbit/s = 1000 B/s, a 250 B bucket; a frame larger than the
        // bucket goes when it is full, and its debt sheds the next.
        check(
            8e3,
            &[(0, 600), (0, 600), (1_000_000, 600)],
            &[true, false, true],
        );
        // 10 frames/s of 100 B fit 1000 B/s exactly, for ever.
        let steady: Vec<(u64, usize)> = (0..50).map(|i| (i * 100_000, 100)).collect();
        check(8e3, &steady, &[true; 50]);
        // 20 frames/s of 100 B: after the burst, every other frame.
        let over: Vec<(u64, usize)> = (0..40).map(|i| (i * 50_000, 100)).collect();
        let mut b = RateBudget::new(8e3);
        let went = over
            .iter()
            .filter(|&&(t, n)| b.admit(&observation(t), n))
            .count();
        // 2 s of capture: 250 B of burst + 1950 B of rate → 21 frames.
        assert_eq!(went, 21);
        // The debt of a frame larger than the bucket is repaid first.
        check(
            8e3,
            &[(0, 1001), (500_000, 10), (1_001_000, 10)],
            &[true, false, true],
        );
    }

    #[test]
    fn light_frames_always_go_and_their_debt_sheds_the_next_observations() {
        let mut b = RateBudget::new(8e3);
        assert!(b.admit(&light(0), 3000));
        assert!(!b.admit(&observation(0), 10));
        // 2 s repay 2000 B of the 2750 B of debt.
        assert!(!b.admit(&observation(2_000_000), 10));
        assert!(b.admit(&observation(3_000_000), 10));
        assert_eq!(b.shed, 2);
    }

    #[test]
    fn the_clock_never_runs_back_and_messages_without_a_time_do_not_move_it() {
        let mut b = RateBudget::new(8e3);
        assert!(b.admit(&observation(1_000_000), 250));
        // Earlier times (the other camera's) add nothing.
        assert!(!b.admit(&observation(500_000), 1));
        assert!(b.admit(&Message::ByeV1, 0));
        assert!(b.admit(&observation(1_001_000), 1));
        assert!((b.mbit_per_sec() - 0.008).abs() < 1e-12);
    }
}
