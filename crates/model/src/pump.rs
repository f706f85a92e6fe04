//! Pump geometry and material: the presets I, II, III (paper §2, docs/MODEL.md §"Pumps") and
//! custom values from a TOML file, validated with errors that name the field.

use crate::{
    constants::*,
    modes::{LoadCoefficient, MAX_MODES},
    pneumatics::Pneumatics,
    sequence::{Sequence, SequenceError},
};
use serde::{Deserialize, Serialize};

/// PDMS properties (Kelvin–Voigt solid).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Material {
    /// Young modulus E, Pa.
    pub youngs_modulus_pa: f64,
    /// Poisson ratio ν.
    pub poisson_ratio: f64,
    /// Viscosity η, Pa·s.
    pub viscosity_pa_s: f64,
    /// Density ρ, kg/m³.
    pub density_kg_m3: f64,
}

impl Default for Material {
    fn default() -> Self {
        Material {
            youngs_modulus_pa: YOUNGS_MODULUS_PA,
            poisson_ratio: POISSON_RATIO,
            viscosity_pa_s: VISCOSITY_PA_S,
            density_kg_m3: DENSITY_KG_M3,
        }
    }
}

/// One membrane: a clamped circular plate over the channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Membrane {
    /// Radius R, m.
    pub radius_m: f64,
    /// Thickness h, m.
    pub thickness_m: f64,
    /// Hydrodynamic resistance of the channel it drives, Pa·s/m³ (γ = R_hyd π R²).
    pub r_hyd_pa_s_per_m3: f64,
}

/// The whole pump.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pump {
    /// Preset name or "custom".
    pub name: String,
    /// Membrane material.
    pub material: Material,
    /// Membranes in channel order [V1, C, V2].
    pub membranes: [Membrane; 3],
    /// Channel height z0, m.
    pub channel_height_m: f64,
    /// Throttle and line volume.
    pub pneumatics: Pneumatics,
}

/// The paper's three pumps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// Valves and chamber 2.5 mm diameter, all 530 µm thick.
    #[serde(rename = "I")]
    I,
    /// Valves 2.0 mm diameter, all 530 µm thick.
    #[serde(rename = "II")]
    II,
    /// Valves 2.5 mm, chamber 440 µm thick, valves 530 µm.
    #[serde(rename = "III")]
    III,
}

/// A name that is not one of the allowed values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{given}` is not one of {allowed}")]
pub struct UnknownName {
    /// What was given.
    pub given: String,
    /// The allowed names.
    pub allowed: &'static str,
}

impl std::str::FromStr for Preset {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "I" | "i" | "1" => Ok(Preset::I),
            "II" | "ii" | "2" => Ok(Preset::II),
            "III" | "iii" | "3" => Ok(Preset::III),
            _ => Err(UnknownName {
                given: s.to_string(),
                allowed: "I, II, III",
            }),
        }
    }
}

impl std::str::FromStr for FlowArea {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "projected" => Ok(FlowArea::Projected),
            "surface" => Ok(FlowArea::Surface),
            _ => Err(UnknownName {
                given: s.to_string(),
                allowed: "projected, surface",
            }),
        }
    }
}

impl Preset {
    /// Its name as in the paper.
    pub fn name(self) -> &'static str {
        match self {
            Preset::I => "I",
            Preset::II => "II",
            Preset::III => "III",
        }
    }
}

impl Pump {
    /// A preset with the paper's parameters.
    pub fn preset(p: Preset) -> Self {
        let (valve_r, chamber_h) = match p {
            Preset::I => (VALVE_RADIUS_LARGE_M, THICKNESS_THICK_M),
            Preset::II => (VALVE_RADIUS_SMALL_M, THICKNESS_THICK_M),
            Preset::III => (VALVE_RADIUS_LARGE_M, THICKNESS_THIN_M),
        };
        let valve = Membrane {
            radius_m: valve_r,
            thickness_m: THICKNESS_THICK_M,
            r_hyd_pa_s_per_m3: R_HYD_VALVE_PA_S_PER_M3,
        };
        let chamber = Membrane {
            radius_m: CHAMBER_RADIUS_M,
            thickness_m: chamber_h,
            r_hyd_pa_s_per_m3: R_HYD_CHAMBER_PA_S_PER_M3,
        };
        Pump {
            name: p.name().to_string(),
            material: Material::default(),
            membranes: [valve, chamber, valve],
            channel_height_m: CHANNEL_HEIGHT_M,
            pneumatics: Pneumatics::default(),
        }
    }
}

/// Flow integral (docs/MODEL.md §"Flow of one membrane"): the projected area (volume-conserving) or the paper's surface element.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlowArea {
    /// Q_m = −2πR² ∫_{ξ0}^1 ẇ ξ dξ (default).
    #[default]
    Projected,
    /// The paper's eq. `flowrate`: Q_m = −2πR ∫_{ξ0}^1 ẇ ξ √(R² + w′²) dξ.
    Surface,
}

/// Numerical and modelling options.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelOptions {
    /// Modes in the expansion (paper: 4).
    pub modes: usize,
    /// L_n form.
    pub load: LoadCoefficient,
    /// Flow integral form.
    pub flow_area: FlowArea,
    /// Divide the viscous term by (1 − ν²) like D.
    pub viscous_poisson: bool,
}

impl Default for ModelOptions {
    fn default() -> Self {
        ModelOptions {
            modes: 4,
            load: LoadCoefficient::Projection,
            flow_area: FlowArea::Projected,
            viscous_poisson: false,
        }
    }
}

/// How the unit drives the lines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Drive {
    /// Supply pressure magnitude p0, Pa.
    pub p0_pa: f64,
    /// Step rate f (one step lasts 1/f), Hz.
    pub freq_hz: f64,
    /// The step table.
    pub sequence: Sequence,
}

/// A parameter outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ParamError {
    /// A number outside its range (both in the field's own unit).
    #[error("{field} = {value} is out of range; allowed {allowed}")]
    OutOfRange {
        /// Field name with its unit, as in the config file.
        field: String,
        /// The value given, in the field's unit.
        value: f64,
        /// The allowed range, in the field's unit.
        allowed: String,
    },
    /// A bad sequence.
    #[error(transparent)]
    Sequence(#[from] SequenceError),
    /// A run longer than the stated budget.
    #[error("{what} = {value:.3e}; at most {limit:.2e} ({hint})")]
    Budget {
        /// What is counted, with its unit.
        what: String,
        /// How many the settings ask for.
        value: f64,
        /// The budget.
        limit: f64,
        /// Which settings to change.
        hint: String,
    },
}

/// Checks lo < v ≤ hi (or lo ≤ v when `lo_inclusive`), reporting in the user's unit.
fn check(
    field: &str,
    si: f64,
    per_unit: f64,
    lo: f64,
    lo_inclusive: bool,
    hi: f64,
    hi_inclusive: bool,
) -> Result<(), ParamError> {
    let v = si / per_unit;
    let ok_lo = if lo_inclusive { v >= lo } else { v > lo };
    let ok_hi = if hi_inclusive { v <= hi } else { v < hi };
    if v.is_finite() && ok_lo && ok_hi {
        Ok(())
    } else {
        Err(ParamError::OutOfRange {
            field: field.to_string(),
            value: v,
            allowed: format!(
                "{}{lo}, {hi}{}",
                if lo_inclusive { "[" } else { "(" },
                if hi_inclusive { "]" } else { ")" }
            ),
        })
    }
}

impl Pump {
    /// Validates every field (names and ranges as in the TOML file).
    pub fn validate(&self) -> Result<(), ParamError> {
        let m = &self.material;
        check(
            "material.youngs_modulus_kpa",
            m.youngs_modulus_pa,
            1e3,
            0.0,
            false,
            1e6,
            true,
        )?;
        check(
            "material.poisson_ratio",
            m.poisson_ratio,
            1.0,
            0.0,
            true,
            0.5,
            false,
        )?;
        check(
            "material.viscosity_kpa_s",
            m.viscosity_pa_s,
            1e3,
            0.0,
            true,
            1e6,
            true,
        )?;
        check(
            "material.density_kg_m3",
            m.density_kg_m3,
            1.0,
            0.0,
            false,
            1e5,
            true,
        )?;
        for (name, mb) in ["valve1", "chamber", "valve2"]
            .iter()
            .zip(self.membranes.iter())
        {
            check(
                &format!("{name}.radius_mm"),
                mb.radius_m,
                1e-3,
                0.0,
                false,
                100.0,
                true,
            )?;
            check(
                &format!("{name}.thickness_um"),
                mb.thickness_m,
                1e-6,
                0.0,
                false,
                mb.radius_m / 1e-6,
                true,
            )?;
            check(
                &format!("{name}.r_hyd_pa_s_per_mm3"),
                mb.r_hyd_pa_s_per_m3,
                1e9,
                0.0,
                true,
                1e9,
                true,
            )?;
        }
        check(
            "channel.height_um",
            self.channel_height_m,
            1e-6,
            0.0,
            false,
            1e5,
            true,
        )?;
        let p = &self.pneumatics;
        check(
            "pneumatics.throttle_area_mm2",
            p.throttle_area_m2,
            1e-6,
            0.0,
            false,
            1e4,
            true,
        )?;
        check(
            "pneumatics.line_volume_mm3",
            p.line_volume_m3,
            1e-9,
            0.0,
            false,
            1e9,
            true,
        )?;
        check(
            "pneumatics.temperature_k",
            p.temperature_k,
            1.0,
            0.0,
            false,
            1e4,
            true,
        )?;
        check(
            "pneumatics.gas_constant_j_per_kg_k",
            p.gas_constant_j_per_kg_k,
            1.0,
            0.0,
            false,
            1e5,
            true,
        )?;
        check(
            "pneumatics.efflux_b",
            p.efflux_b,
            1.0,
            0.0,
            false,
            1e3,
            true,
        )?;
        check(
            "pneumatics.efflux_mu",
            p.efflux_mu,
            1.0,
            0.0,
            false,
            1.0,
            true,
        )?;
        Ok(())
    }
}

impl Drive {
    /// Validates p0 and f.
    pub fn validate(&self) -> Result<(), ParamError> {
        check("p0_kpa", self.p0_pa, 1e3, 0.0, false, 1000.0, true)?;
        check("freq_hz", self.freq_hz, 1.0, 0.0, false, 1000.0, true)?;
        Ok(())
    }
}

impl ModelOptions {
    /// Validates the mode count.
    pub fn validate(&self) -> Result<(), ParamError> {
        check(
            "modes",
            self.modes as f64,
            1.0,
            1.0,
            true,
            MAX_MODES as f64,
            true,
        )
    }
}

/// The TOML configuration file: every key carries its unit; every key is optional and
/// overrides the preset named by `pump` (default I).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    /// Preset the file starts from: "I", "II" or "III".
    pub pump: Option<Preset>,
    /// Supply pressure, kPa.
    pub p0_kpa: Option<f64>,
    /// Step rate, Hz.
    pub freq_hz: Option<f64>,
    /// `[material]`.
    #[serde(default)]
    pub material: MaterialFile,
    /// `[valve1]`.
    #[serde(default)]
    pub valve1: MembraneFile,
    /// `[chamber]`.
    #[serde(default)]
    pub chamber: MembraneFile,
    /// `[valve2]`.
    #[serde(default)]
    pub valve2: MembraneFile,
    /// `[channel]`.
    #[serde(default)]
    pub channel: ChannelFile,
    /// `[pneumatics]`.
    #[serde(default)]
    pub pneumatics: PneumaticsFile,
    /// `[sequence]`.
    pub sequence: Option<SequenceFile>,
    /// `[model]`.
    #[serde(default)]
    pub model: ModelFile,
}

/// `[material]` keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialFile {
    /// E, kPa.
    pub youngs_modulus_kpa: Option<f64>,
    /// ν.
    pub poisson_ratio: Option<f64>,
    /// η, kPa·s.
    pub viscosity_kpa_s: Option<f64>,
    /// ρ, kg/m³.
    pub density_kg_m3: Option<f64>,
}

/// `[valve1]`, `[chamber]`, `[valve2]` keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MembraneFile {
    /// R, mm.
    pub radius_mm: Option<f64>,
    /// h, µm.
    pub thickness_um: Option<f64>,
    /// R_hyd, Pa·s/mm³.
    pub r_hyd_pa_s_per_mm3: Option<f64>,
}

/// `[channel]` keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelFile {
    /// z0, µm.
    pub height_um: Option<f64>,
}

/// `[pneumatics]` keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PneumaticsFile {
    /// S̃, mm².
    pub throttle_area_mm2: Option<f64>,
    /// V, mm³.
    pub line_volume_mm3: Option<f64>,
    /// T_k, K.
    pub temperature_k: Option<f64>,
    /// R_z, J/(kg·K).
    pub gas_constant_j_per_kg_k: Option<f64>,
    /// b, (kg·K/J)^½.
    pub efflux_b: Option<f64>,
    /// μ̃.
    pub efflux_mu: Option<f64>,
}

/// `[sequence]` keys.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceFile {
    /// `[[V1, C, V2], ...]` with 0/1 states.
    pub steps: Vec<[i64; 3]>,
}

/// `[model]` keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    /// Number of modes.
    pub modes: Option<usize>,
    /// "projection" or "paper".
    pub ln: Option<LoadCoefficient>,
    /// "projected" or "surface".
    pub flow_area: Option<FlowArea>,
    /// Add 1/(1 − ν²) to the viscous term.
    pub viscous_poisson: Option<bool>,
}

fn set(target: &mut f64, value: Option<f64>, per_unit: f64) {
    if let Some(v) = value {
        *target = v * per_unit;
    }
}

impl MembraneFile {
    fn apply(&self, m: &mut Membrane) {
        set(&mut m.radius_m, self.radius_mm, 1e-3);
        set(&mut m.thickness_m, self.thickness_um, 1e-6);
        set(&mut m.r_hyd_pa_s_per_m3, self.r_hyd_pa_s_per_mm3, 1e9);
    }
}

impl ConfigFile {
    /// Parses TOML text.
    pub fn parse(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }

    /// Applies the file to a pump (starting from its preset if `pump` is set), sequence and options.
    pub fn apply(
        &self,
        pump: &mut Pump,
        sequence: &mut Sequence,
        options: &mut ModelOptions,
    ) -> Result<(), ParamError> {
        if let Some(p) = self.pump {
            *pump = Pump::preset(p);
        }
        let m = &mut pump.material;
        set(
            &mut m.youngs_modulus_pa,
            self.material.youngs_modulus_kpa,
            1e3,
        );
        set(&mut m.poisson_ratio, self.material.poisson_ratio, 1.0);
        set(&mut m.viscosity_pa_s, self.material.viscosity_kpa_s, 1e3);
        set(&mut m.density_kg_m3, self.material.density_kg_m3, 1.0);
        self.valve1.apply(&mut pump.membranes[0]);
        self.chamber.apply(&mut pump.membranes[1]);
        self.valve2.apply(&mut pump.membranes[2]);
        set(&mut pump.channel_height_m, self.channel.height_um, 1e-6);
        let pn = &mut pump.pneumatics;
        set(
            &mut pn.throttle_area_m2,
            self.pneumatics.throttle_area_mm2,
            1e-6,
        );
        set(
            &mut pn.line_volume_m3,
            self.pneumatics.line_volume_mm3,
            1e-9,
        );
        set(&mut pn.temperature_k, self.pneumatics.temperature_k, 1.0);
        set(
            &mut pn.gas_constant_j_per_kg_k,
            self.pneumatics.gas_constant_j_per_kg_k,
            1.0,
        );
        set(&mut pn.efflux_b, self.pneumatics.efflux_b, 1.0);
        set(&mut pn.efflux_mu, self.pneumatics.efflux_mu, 1.0);
        if let Some(s) = &self.sequence {
            *sequence = Sequence::from_bits(&s.steps)?;
        }
        if let Some(n) = self.model.modes {
            options.modes = n;
        }
        if let Some(l) = self.model.ln {
            options.load = l;
        }
        if let Some(f) = self.model.flow_area {
            options.flow_area = f;
        }
        if let Some(v) = self.model.viscous_poisson {
            options.viscous_poisson = v;
        }
        if self.pump.is_none() && self.has_geometry() {
            pump.name = "custom".into();
        }
        Ok(())
    }

    fn has_geometry(&self) -> bool {
        [&self.valve1, &self.chamber, &self.valve2].iter().any(|m| {
            m.radius_mm.is_some() || m.thickness_um.is_some() || m.r_hyd_pa_s_per_mm3.is_some()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_follow_the_paper() {
        let i = Pump::preset(Preset::I);
        let ii = Pump::preset(Preset::II);
        let iii = Pump::preset(Preset::III);
        assert_eq!(ii.membranes[0].radius_m, 1.0e-3);
        assert_eq!(iii.membranes[1].thickness_m, 440e-6);
        assert_eq!(i.membranes[1], ii.membranes[1]);
        for p in [i, ii, iii] {
            p.validate().unwrap();
        }
    }

    #[test]
    fn config_file_overrides_and_validates() {
        let text = r#"
            pump = "III"
            [material]
            youngs_modulus_kpa = 900
            [chamber]
            radius_mm = 1.5
            [sequence]
            steps = [[1, 0, 0], [0, 1, 1]]
        "#;
        let cfg = ConfigFile::parse(text).unwrap();
        let (mut p, mut s, mut o) = (
            Pump::preset(Preset::I),
            Sequence::default(),
            ModelOptions::default(),
        );
        cfg.apply(&mut p, &mut s, &mut o).unwrap();
        assert_eq!(p.material.youngs_modulus_pa, 900e3);
        assert_eq!(p.membranes[1].radius_m, 1.5e-3);
        assert_eq!(p.membranes[1].thickness_m, 440e-6);
        assert_eq!(s.len(), 2);

        let bad = ConfigFile::parse("[chamber]\nradius_mm = -1\n").unwrap();
        let mut p = Pump::preset(Preset::I);
        bad.apply(&mut p, &mut s, &mut o).unwrap();
        let e = p.validate().unwrap_err().to_string();
        assert_eq!(
            e,
            "chamber.radius_mm = -1 is out of range; allowed (0, 100]"
        );

        let mut p = Pump::preset(Preset::I);
        p.material.poisson_ratio = 0.5;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("material.poisson_ratio = 0.5"));
        assert!(
            ConfigFile::parse("[chamber]\nradius = 1\n").is_err(),
            "unknown keys are refused"
        );
        let d = Drive {
            p0_pa: 30e3,
            freq_hz: 0.0,
            sequence: Sequence::default(),
        };
        assert!(d
            .validate()
            .unwrap_err()
            .to_string()
            .starts_with("freq_hz = 0 is out of range"));
    }
}
