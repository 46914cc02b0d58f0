//! ρ_t = πL/E per channel, with the rules for the two ends:
//! - **small E**: where irradiance is below `min_irradiance_fraction` of the
//!   frame's largest possible irradiance (all lights at normal incidence),
//!   the ratio is dominated by noise and light-model error: the estimate is
//!   withheld, never a huge number;
//! - **ρ > 1**: up to `reject_above`, sensor noise or a slightly low E; the
//!   estimate is clamped to 1 as in the paper. Beyond it the simulation has
//!   clearly missed something (a shadow, a highlight): withheld.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReflectanceRules {
    pub min_irradiance_fraction: f64,
    pub reject_above: f64,
}

impl Default for ReflectanceRules {
    fn default() -> Self {
        Self {
            min_irradiance_fraction: 1e-3,
            reject_above: 1.5,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Ratio {
    Estimate { rho: [f64; 3], clamped: bool },
    LowIrradiance,
    Implausible,
}

impl ReflectanceRules {
    /// `max_irradiance`: per channel, the frame's largest possible E.
    pub fn ratio(
        &self,
        radiance: [f64; 3],
        irradiance: [f64; 3],
        max_irradiance: [f64; 3],
    ) -> Ratio {
        let mut rho = [0.0; 3];
        let mut clamped = false;
        for c in 0..3 {
            let floor = (max_irradiance[c] * self.min_irradiance_fraction).max(f64::MIN_POSITIVE);
            if !(irradiance[c] > floor) {
                return Ratio::LowIrradiance;
            }
            let r = std::f64::consts::PI * radiance[c] / irradiance[c];
            if !r.is_finite() || r > self.reject_above {
                return Ratio::Implausible;
            }
            if r > 1.0 {
                clamped = true;
            }
            rho[c] = r.clamp(0.0, 1.0);
        }
        Ratio::Estimate { rho, clamped }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn ratio_rules_at_the_extremes() {
        let r = ReflectanceRules::default();
        let max = [10.0; 3];
        let check = |l: f64, e: f64| r.ratio([l; 3], [e; 3], max);
        assert_eq!(
            check(0.5 * 4.0 / PI, 4.0),
            Ratio::Estimate {
                rho: [0.5; 3],
                clamped: false
            }
        );
        // E → 0: withheld, not huge.
        assert_eq!(check(1.0, 1e-300), Ratio::LowIrradiance);
        assert_eq!(check(1.0, 0.0), Ratio::LowIrradiance);
        assert_eq!(check(1.0, f64::NAN), Ratio::LowIrradiance);
        assert_eq!(check(1e-9, 0.009), Ratio::LowIrradiance);
        // Slightly above 1: clamped; far above: withheld.
        assert_eq!(
            check(1.2 / PI, 1.0),
            Ratio::Estimate {
                rho: [1.0; 3],
                clamped: true
            }
        );
        assert_eq!(check(3.0 / PI, 1.0), Ratio::Implausible);
        assert_eq!(check(f64::INFINITY, 1.0), Ratio::Implausible);
        // Sun-bright but consistent values give the same ρ as dim ones.
        assert_eq!(
            r.ratio([0.25e9 / PI; 3], [1e9; 3], [2e9; 3]),
            Ratio::Estimate {
                rho: [0.25; 3],
                clamped: false
            }
        );
    }
}
