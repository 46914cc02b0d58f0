//! The capture agent's library: what runs on the camera board between the
//! sensors and the link. `linearise` (sensor codes → radiance, flagged
//! ends, half floats with an exposure scale) and `reparam` (fisheye →
//! lat-long lookup table, masked where the lens does not see). Camera
//! sources, pose and the link are the agent issue's next steps.

pub mod linearise;
pub mod reparam;
