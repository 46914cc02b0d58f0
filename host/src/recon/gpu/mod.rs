//! The GPU backend (wgpu, WGSL): the paper's passes on the graphics card.

pub mod context;

pub use context::{GpuContext, GpuError};
