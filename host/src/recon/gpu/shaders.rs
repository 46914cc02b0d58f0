//! WGSL sources of the passes. Each pass's module is `common.wgsl` plus its
//! own file(s), assembled here so that the naga test validates exactly what
//! the device compiles.

macro_rules! wgsl {
    ($($file:literal),+) => { concat!($(include_str!(concat!("shaders/", $file)), "\n"),+) };
}

pub const GEOMETRY: &str = wgsl!("common.wgsl", "geometry.wgsl");
pub const ID_BUFFER: &str = wgsl!("common.wgsl", "idbuffer.wgsl");
pub const TEXTURING: &str = wgsl!("common.wgsl", "geometry.wgsl", "texturing.wgsl");
pub const SHADOW: &str = wgsl!("common.wgsl", "shadow.wgsl");
pub const IRRADIANCE: &str = wgsl!(
    "common.wgsl",
    "shadow_lookup.wgsl",
    "sh9.wgsl",
    "ray_trace.wgsl",
    "irradiance.wgsl",
    "texel_list.wgsl",
    "irradiance_plain.wgsl"
);
/// The irradiance pass where the device has subgroup operations (naga
/// takes subgroup built-ins without an `enable`; the device must have the
/// feature).
pub const IRRADIANCE_SUBGROUPS: &str = wgsl!(
    "common.wgsl",
    "shadow_lookup.wgsl",
    "sh9.wgsl",
    "ray_trace.wgsl",
    "irradiance.wgsl",
    "texel_list.wgsl",
    "irradiance_subgroups.wgsl"
);
pub const TEXELS: &str = wgsl!("texels.wgsl");
pub const TEXELS_SUBGROUPS: &str = wgsl!("texels.wgsl", "texels_subgroups.wgsl");
pub const IRRADIANCE_SH9: &str = wgsl!("sh9.wgsl", "irradiance_sh9.wgsl");
pub const IRRADIANCE_ENV: &str = wgsl!("irradiance_env.wgsl");
pub const BOUNCE: &str = wgsl!("bounce.wgsl");
pub const GATHER: &str = wgsl!("gather_params.wgsl", "gather.wgsl");
pub const SPREAD: &str = wgsl!("gather_params.wgsl", "spread.wgsl");
pub const LIGHT_TOTAL: &str = wgsl!("common.wgsl", "light_total.wgsl");
pub const FUSION: &str = wgsl!("texel_list.wgsl", "fusion.wgsl");
pub const FUSION_SUBGROUPS: &str = wgsl!("texel_list.wgsl", "fusion.wgsl", "fusion_subgroups.wgsl");
pub const MIP: &str = wgsl!("mip.wgsl");
pub const REPLICA: &str = wgsl!("common.wgsl", "shadow_lookup.wgsl", "replica.wgsl");

/// Every module, by name (for validation and error messages).
pub const ALL: &[(&str, &str)] = &[
    ("geometry", GEOMETRY),
    ("idbuffer", ID_BUFFER),
    ("texturing", TEXTURING),
    ("shadow", SHADOW),
    ("irradiance", IRRADIANCE),
    ("irradiance_subgroups", IRRADIANCE_SUBGROUPS),
    ("texels", TEXELS),
    ("texels_subgroups", TEXELS_SUBGROUPS),
    ("irradiance_sh9", IRRADIANCE_SH9),
    ("irradiance_env", IRRADIANCE_ENV),
    ("bounce", BOUNCE),
    ("gather", GATHER),
    ("spread", SPREAD),
    ("light_total", LIGHT_TOTAL),
    ("fusion", FUSION),
    ("fusion_subgroups", FUSION_SUBGROUPS),
    ("mip", MIP),
    ("replica", REPLICA),
];

#[cfg(test)]
mod tests {
    /// Every WGSL module parses and validates with naga, no device needed.
    #[test]
    fn every_wgsl_module_validates_with_naga() {
        for (name, source) in super::ALL {
            let module = naga::front::wgsl::parse_str(source)
                .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(source)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::all(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(source)));
        }
    }
}
