//! Light from the environment: the lat-long map in world coordinates, and the
//! directional lights extracted from it (importance inversion, median cut).

pub mod envmap;
pub mod extract;
pub mod mask;
pub mod sh;
pub mod sun;
pub mod transfer;

pub use envmap::{Environment, EnvironmentMean};
pub use extract::{DirectionalLight, Extractor, extract_lights};
