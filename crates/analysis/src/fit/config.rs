//! The fitted pump as a TOML configuration (the format `--config` and `run --truth` read,
//! [`pumpbench_model::pump::ConfigFile`]): every pump parameter written out, in the file's units.

use pumpbench_model::{
    pump::{ConfigFile, ModelOptions, Pump},
    sequence::Sequence,
};
use std::fmt::Write;

/// The TOML text of `pump`; `header` lines become `#` comments at the top.
pub fn pump_toml(pump: &Pump, header: &[String]) -> String {
    let mut s = String::new();
    for h in header {
        let _ = writeln!(s, "# {h}");
    }
    if matches!(pump.name.as_str(), "I" | "II" | "III") {
        let _ = writeln!(s, "pump = \"{}\"", pump.name);
    }
    let m = &pump.material;
    let _ = writeln!(s, "\n[material]");
    let _ = writeln!(s, "youngs_modulus_kpa = {:?}", m.youngs_modulus_pa * 1e-3);
    let _ = writeln!(s, "poisson_ratio = {:?}", m.poisson_ratio);
    let _ = writeln!(s, "viscosity_kpa_s = {:?}", m.viscosity_pa_s * 1e-3);
    let _ = writeln!(s, "density_kg_m3 = {:?}", m.density_kg_m3);
    for (name, mb) in ["valve1", "chamber", "valve2"].iter().zip(&pump.membranes) {
        let _ = writeln!(s, "\n[{name}]");
        let _ = writeln!(s, "radius_mm = {:?}", mb.radius_m * 1e3);
        let _ = writeln!(s, "thickness_um = {:?}", mb.thickness_m * 1e6);
        let _ = writeln!(s, "r_hyd_pa_s_per_mm3 = {:?}", mb.r_hyd_pa_s_per_m3 * 1e-9);
    }
    let _ = writeln!(s, "\n[channel]");
    let _ = writeln!(s, "height_um = {:?}", pump.channel_height_m * 1e6);
    let p = &pump.pneumatics;
    let _ = writeln!(s, "\n[pneumatics]");
    let _ = writeln!(s, "throttle_area_mm2 = {:?}", p.throttle_area_m2 * 1e6);
    let _ = writeln!(s, "line_volume_mm3 = {:?}", p.line_volume_m3 * 1e9);
    let _ = writeln!(s, "temperature_k = {:?}", p.temperature_k);
    let _ = writeln!(
        s,
        "gas_constant_j_per_kg_k = {:?}",
        p.gas_constant_j_per_kg_k
    );
    let _ = writeln!(s, "efflux_b = {:?}", p.efflux_b);
    let _ = writeln!(s, "efflux_mu = {:?}", p.efflux_mu);
    s
}

/// Reads a pump from TOML text (as `--config`), starting from `base`.
pub fn pump_from_toml(text: &str, base: &Pump) -> Result<Pump, PumpFileError> {
    let file = ConfigFile::parse(text)?;
    let mut pump = base.clone();
    let (mut seq, mut opt) = (Sequence::default(), ModelOptions::default());
    file.apply(&mut pump, &mut seq, &mut opt)?;
    pump.validate()?;
    Ok(pump)
}

/// A pump file that could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PumpFileError {
    /// Not valid TOML for a configuration.
    #[error(transparent)]
    Toml(#[from] toml::de::Error),
    /// A value out of range.
    #[error(transparent)]
    Param(#[from] pumpbench_model::pump::ParamError),
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_model::pump::Preset;

    #[test]
    fn a_written_pump_reads_back_the_same() {
        let mut p = Pump::preset(Preset::III);
        p.material.youngs_modulus_pa = 912.345e3;
        p.membranes[1].r_hyd_pa_s_per_m3 *= 1.2;
        let text = pump_toml(&p, &["fitted".into()]);
        let back = pump_from_toml(&text, &Pump::preset(Preset::I)).unwrap();
        assert_eq!(back.name, "III");
        for (a, b) in [
            (
                back.material.youngs_modulus_pa,
                p.material.youngs_modulus_pa,
            ),
            (
                back.membranes[1].r_hyd_pa_s_per_m3,
                p.membranes[1].r_hyd_pa_s_per_m3,
            ),
            (
                back.pneumatics.throttle_area_m2,
                p.pneumatics.throttle_area_m2,
            ),
            (back.channel_height_m, p.channel_height_m),
        ] {
            assert!((a / b - 1.0).abs() < 1e-12, "{a} vs {b}");
        }
    }
}
