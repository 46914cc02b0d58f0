//! rhocap's host library. See ARCHITECTURE.md for the code map.
pub mod cli;
pub mod eval;
pub mod image;
pub mod ingest;
pub mod lighting;
pub mod live;
pub mod output;
pub mod pipeline;
pub mod recon;
pub mod render;
pub mod scene;
pub mod view;
