//! The pump and the model options of a run or a model evaluation: a preset, then a config
//! file, then overrides (SI units), validated.

use super::{RunRequest, RunRequestError};
use pumpbench_model::{
    constants::PA_PER_KPA,
    modes::LoadCoefficient,
    pump::{ConfigFile, FlowArea, ModelOptions, Preset, Pump},
    sequence::Sequence,
};
use std::path::{Path, PathBuf};

/// The pump and the model options asked for: a preset, a config file (TOML: pump,
/// material, pneumatics, sequence and model keys) and overrides, in SI units.
#[derive(Debug, Clone, Default, PartialEq)]
#[non_exhaustive]
pub struct PumpRequest {
    /// The preset (`--pump`); None: the config file's, or [`Preset::I`].
    pub preset: Option<Preset>,
    /// The config file (`--config`).
    pub config: Option<PathBuf>,
    /// Young modulus E, Pa (`--e-kpa`).
    pub youngs_modulus_pa: Option<f64>,
    /// PDMS viscosity η, Pa·s (`--eta-kpa-s`).
    pub viscosity_pa_s: Option<f64>,
    /// Poisson ratio ν (`--nu`).
    pub poisson_ratio: Option<f64>,
    /// PDMS density ρ, kg/m³ (`--rho-kg-m3`).
    pub density_kg_m3: Option<f64>,
    /// Hydrodynamic resistance at the chamber, Pa·s/m³ (`--r-hyd-chamber-pa-s-per-mm3`).
    pub r_hyd_chamber_pa_s_per_m3: Option<f64>,
    /// Hydrodynamic resistance at each valve, Pa·s/m³ (`--r-hyd-valve-pa-s-per-mm3`).
    pub r_hyd_valve_pa_s_per_m3: Option<f64>,
    /// Throttle orifice cross-section S̃, m² (`--throttle-area-mm2`).
    pub throttle_area_m2: Option<f64>,
    /// Channel height z0, m (`--channel-height-um`).
    pub channel_height_m: Option<f64>,
    /// Modes in the eigen-expansion (`--modes`).
    pub modes: Option<usize>,
    /// The L_n form (`--ln`).
    pub load: Option<LoadCoefficient>,
    /// The flow integral's form (`--flow-area`).
    pub flow_area: Option<FlowArea>,
    /// Divide the viscous term by (1 − ν²) (`--viscous-poisson`).
    pub viscous_poisson: bool,
}

/// The validated configuration a model evaluation or a run uses.
#[derive(Debug, Clone)]
pub struct ModelConfig {
    /// Pump.
    pub pump: Pump,
    /// Options.
    pub options: ModelOptions,
    /// Sequence.
    pub sequence: Sequence,
    /// p0 from the config file, Pa.
    pub p0_pa: Option<f64>,
    /// f from the config file, Hz.
    pub freq_hz: Option<f64>,
}

impl PumpRequest {
    /// The sim-only overrides given, by flag (they describe the simulated pump's truth).
    pub(crate) fn truth_overrides(&self) -> [(&'static str, bool); 8] {
        [
            ("--e-kpa", self.youngs_modulus_pa.is_some()),
            ("--eta-kpa-s", self.viscosity_pa_s.is_some()),
            ("--nu", self.poisson_ratio.is_some()),
            ("--rho-kg-m3", self.density_kg_m3.is_some()),
            (
                "--r-hyd-chamber-pa-s-per-mm3",
                self.r_hyd_chamber_pa_s_per_m3.is_some(),
            ),
            (
                "--r-hyd-valve-pa-s-per-mm3",
                self.r_hyd_valve_pa_s_per_m3.is_some(),
            ),
            ("--throttle-area-mm2", self.throttle_area_m2.is_some()),
            ("--channel-height-um", self.channel_height_m.is_some()),
        ]
    }

    /// The preset, the config file, then the overrides, validated.
    pub fn build(&self) -> Result<ModelConfig, RunRequestError> {
        let mut pump = Pump::preset(self.preset.unwrap_or(Preset::I));
        let mut options = ModelOptions::default();
        let mut sequence = Sequence::default();
        let (mut p0_pa, mut freq_hz) = (None, None);
        if let Some(path) = &self.config {
            let cfg = read_config(path, "reading config", "parsing config")?;
            if self.preset.is_some() && cfg.pump.is_some() {
                return Err(RunRequestError::refused(
                    "--pump",
                    format!(
                        "both --pump and `pump` in {} name a preset; keep one",
                        path.display()
                    ),
                ));
            }
            cfg.apply(&mut pump, &mut sequence, &mut options)
                .map_err(|e| {
                    RunRequestError::within("--config", format!("in {}", path.display()), e)
                })?;
            p0_pa = cfg.p0_kpa.map(|v| v * PA_PER_KPA);
            freq_hz = cfg.freq_hz;
        }
        self.apply_overrides(&mut pump, &mut options);
        pump.validate()?;
        options.validate()?;
        Ok(ModelConfig {
            pump,
            options,
            sequence,
            p0_pa,
            freq_hz,
        })
    }

    /// The host's nominal pump: the preset and the config file, without the overrides
    /// (which describe the simulated pump's truth).
    pub(crate) fn nominal(&self, options: ModelOptions) -> Result<Pump, RunRequestError> {
        let mut p = Pump::preset(self.preset.unwrap_or(Preset::I));
        if let Some(path) = &self.config {
            let file = read_config(path, "reading config", "parsing config")?;
            let (mut seq, mut opt) = (Sequence::default(), options);
            file.apply(&mut p, &mut seq, &mut opt)?;
        }
        Ok(p)
    }

    fn apply_overrides(&self, pump: &mut Pump, options: &mut ModelOptions) {
        let m = &mut pump.material;
        if let Some(v) = self.youngs_modulus_pa {
            m.youngs_modulus_pa = v;
        }
        if let Some(v) = self.viscosity_pa_s {
            m.viscosity_pa_s = v;
        }
        if let Some(v) = self.poisson_ratio {
            m.poisson_ratio = v;
        }
        if let Some(v) = self.density_kg_m3 {
            m.density_kg_m3 = v;
        }
        if let Some(v) = self.r_hyd_chamber_pa_s_per_m3 {
            pump.membranes[1].r_hyd_pa_s_per_m3 = v;
        }
        if let Some(v) = self.r_hyd_valve_pa_s_per_m3 {
            pump.membranes[0].r_hyd_pa_s_per_m3 = v;
            pump.membranes[2].r_hyd_pa_s_per_m3 = v;
        }
        if let Some(v) = self.throttle_area_m2 {
            pump.pneumatics.throttle_area_m2 = v;
        }
        if let Some(v) = self.channel_height_m {
            pump.channel_height_m = v;
        }
        if let Some(n) = self.modes {
            options.modes = n;
        }
        if let Some(l) = self.load {
            options.load = l;
        }
        if let Some(f) = self.flow_area {
            options.flow_area = f;
        }
        if self.viscous_poisson {
            options.viscous_poisson = true;
        }
    }
}

/// Reads and parses a pump config file.
fn read_config(path: &Path, reading: &str, parsing: &str) -> Result<ConfigFile, RunRequestError> {
    let text = std::fs::read_to_string(path).map_err(|source| RunRequestError::Read {
        field: "--config",
        context: format!("{reading} {}", path.display()),
        source,
    })?;
    ConfigFile::parse(&text).map_err(|e| {
        RunRequestError::within("--config", format!("{parsing} {}", path.display()), e)
    })
}

/// The simulated pump's truth: the nominal pump with the overrides (`model.pump`), then
/// the `--truth` file (pump keys only), validated.
pub(crate) fn truth(r: &RunRequest, model: &ModelConfig) -> Result<Pump, RunRequestError> {
    let mut truth = model.pump.clone();
    let Some(path) = &r.truth else {
        return Ok(truth);
    };
    let text = std::fs::read_to_string(path).map_err(|source| RunRequestError::Read {
        field: "--truth",
        context: format!("reading {}", path.display()),
        source,
    })?;
    let file = ConfigFile::parse(&text).map_err(|e| {
        RunRequestError::within("--truth", format!("parsing {}", path.display()), e)
    })?;
    refuse_non_pump_keys(&file, path)?;
    let (mut seq, mut opt) = (Sequence::default(), model.options);
    file.apply(&mut truth, &mut seq, &mut opt)
        .map_err(|e| RunRequestError::within("--truth", format!("in {}", path.display()), e))?;
    truth.validate()?;
    Ok(truth)
}

/// `--truth` describes the simulated pump only: keys for the drive or the model options
/// would be ignored there, so they are refused.
fn refuse_non_pump_keys(file: &ConfigFile, path: &Path) -> Result<(), RunRequestError> {
    let m = &file.model;
    let found = [
        ("p0_kpa", file.p0_kpa.is_some()),
        ("freq_hz", file.freq_hz.is_some()),
        ("[sequence]", file.sequence.is_some()),
        (
            "[model]",
            m.modes.is_some()
                || m.ln.is_some()
                || m.flow_area.is_some()
                || m.viscous_poisson.is_some(),
        ),
    ];
    if let Some((key, _)) = found.iter().find(|(_, f)| *f) {
        return Err(RunRequestError::refused(
            "--truth",
            format!(
                "--truth {}: `{key}` does not describe the pump (the truth file takes `pump` and the [material], [valve1], [chamber], [valve2], [channel] and [pneumatics] tables); give it with --config or the flags",
                path.display()
            ),
        ));
    }
    Ok(())
}
