//! Re-lighting a fused estimate from one rung into another, for a backend
//! that has no E model of its own on the host: the CPU reference's E
//! stands in (docs/lighting-models.md, "Background setup").

use super::adaptive::Rung;
use super::cpu::CpuReconstruction;
use super::fusion::TexelAccumulator;
use super::prepare::Prepared;
use super::{LightingModel, Reconstruction, Settings, Unsupported};
use crate::lighting::{DirectionalLight, EnvironmentMean};
use crate::scene::Mesh;

/// The CPU reference kept on the rung a backend switches to.
#[derive(Debug)]
pub struct Relighter {
    reference: Box<CpuReconstruction>,
}

impl Relighter {
    /// For `mesh` and a backend's `settings` (its atlas, lights and rules).
    pub fn new(mesh: &Mesh, settings: &Settings) -> Self {
        // SH9 traces nothing; the rungs switched to bring their own.
        let settings = Settings {
            lighting: Some(LightingModel::Sh9),
            bounces: 0,
            ..settings.clone()
        };
        Self {
            reference: Box::new(CpuReconstruction::new(mesh.clone(), settings)),
        }
    }

    /// `accumulators` (in the atlas's layout), fused under `from`, re-lit
    /// into `to` under `environment_mean`; `prepared` and `fixed_lights`
    /// are the backend's.
    pub fn relight(
        &mut self,
        accumulators: Vec<TexelAccumulator>,
        environment_mean: &EnvironmentMean,
        (from, to): (Rung, Rung),
        (prepared, fixed_lights): (&Prepared, Option<&[DirectionalLight]>),
    ) -> Result<Vec<TexelAccumulator>, Unsupported> {
        let r = &mut self.reference;
        r.fixed_lights = fixed_lights.map(<[DirectionalLight]>::to_vec);
        r.adopt(prepared);
        r.set_lighting(to.model, to.bounces)?;
        Ok(r.relight_accumulators(accumulators, environment_mean, from))
    }
}
