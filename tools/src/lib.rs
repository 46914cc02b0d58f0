//! rhocap's tools: ground-truth synthesis, the demo, and (later) the
//! benchmarks and the speed/accuracy sweep. Programs that use the
//! libraries, never the other way round.

pub mod demo;
pub mod synth;
