//! The fitted pump as a TOML configuration (the format `--config` and `run --truth` read,
//! [`pumpbench_model::pump::ConfigFile`]): every pump parameter written out, in the file's units.

use pumpbench_model::{
    pump::{ConfigFile, ModelOptions, Pump},
    sequence::Sequence,
};

/// The TOML text of `pump` ([`Pump::to_toml`]); `header` lines become `#` comments at the
/// top.
pub fn pump_toml(pump: &Pump, header: &[String]) -> String {
    pump.to_toml(header)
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
