//! Progress: a bar on a terminal, one plain line per frame otherwise (logs, CI).

use crate::pipeline::Progress;
use crate::recon::FrameStats;
use std::io::IsTerminal as _;

pub fn for_terminal() -> Box<dyn Progress> {
    if std::io::stderr().is_terminal() {
        Box::new(Bar(None))
    } else {
        Box::new(Lines { frames: 0 })
    }
}

struct Bar(Option<indicatif::ProgressBar>);

impl Progress for Bar {
    fn start(&mut self, frames: usize) {
        let bar = indicatif::ProgressBar::new(frames as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames ({per_sec}, eta {eta}) {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        self.0 = Some(bar);
    }
    fn frame(&mut self, done: usize, index: usize, stats: Result<&FrameStats, &str>) {
        if let Some(bar) = &self.0 {
            bar.set_position(done as u64);
            match stats {
                Ok(s) => bar.set_message(format!("{} texels fused", s.fused)),
                Err(e) => bar.println(format!("frame {index} skipped: {e}")),
            }
        }
    }
    fn finish(&mut self) {
        if let Some(bar) = self.0.take() {
            bar.finish_and_clear();
        }
    }
}

struct Lines {
    frames: usize,
}

impl Progress for Lines {
    fn start(&mut self, frames: usize) {
        self.frames = frames;
    }
    fn frame(&mut self, done: usize, index: usize, stats: Result<&FrameStats, &str>) {
        match stats {
            Ok(s) => eprintln!(
                "frame {done}/{} (#{index}): {} observed, {} fused, {} withheld, {} lights",
                self.frames,
                s.observed,
                s.fused,
                s.withheld_low_irradiance + s.withheld_implausible,
                s.lights
            ),
            Err(e) => eprintln!("frame {done}/{} (#{index}) skipped: {e}", self.frames),
        }
    }
    fn finish(&mut self) {}
}
