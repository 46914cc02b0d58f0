//! The object: its mesh (loaded with tobj), a ray caster over it (obvhs BVH),
//! and the geometry atlas (world position and normal per atlas texel).

pub mod atlas;
pub mod caster;
pub mod cones;
pub mod mesh;
pub mod raycast;
pub mod shapes;

pub use atlas::GeometryAtlas;
pub use caster::ShadowCaster;
pub use cones::{UnoccludedCone, unoccluded_cones};
pub use mesh::{Closure, Mesh, MeshError};
pub use raycast::{Hit, PixelRect, RayCaster, drawn_distance, ray_length2};
