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
    /// Validates every field (names and ranges as in the TOML file, [`PUMP_PARAMS`]).
    pub fn validate(&self) -> Result<(), ParamError> {
        for p in PUMP_PARAMS {
            let (lo, lo_inclusive) = p.lo;
            check(
                &p.name(),
                (p.get)(self),
                p.si_per_unit,
                lo,
                lo_inclusive,
                (p.hi)(self),
                p.hi_inclusive,
            )?;
        }
        Ok(())
    }

    /// The pump as the TOML configuration file reads it ([`ConfigFile`]): `pump` for a
    /// preset's name, then every parameter of [`PUMP_PARAMS`] in its section and unit;
    /// `header` lines become `#` comments at the top. Reading it back gives the same pump.
    pub fn to_toml(&self, header: &[String]) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        for h in header {
            let _ = writeln!(s, "# {h}");
        }
        if matches!(self.name.as_str(), "I" | "II" | "III") {
            let _ = writeln!(s, "pump = \"{}\"", self.name);
        }
        let mut section = "";
        for p in PUMP_PARAMS {
            if p.section != section {
                section = p.section;
                let _ = writeln!(s, "\n[{section}]");
            }
            let _ = writeln!(s, "{} = {:?}", p.key, (p.get)(self) * (1.0 / p.si_per_unit));
        }
        s
    }
}

/// One pump parameter: its place in the TOML file, its unit, its range and where it sits
/// in [`Pump`]. [`PUMP_PARAMS`] is the one list of them: the file's reader
/// ([`ConfigFile::apply`]), its writer ([`Pump::to_toml`]) and [`Pump::validate`] all
/// follow it, so a new parameter is one entry here (and its field in the struct).
#[derive(Debug, Clone, Copy)]
pub struct PumpParam {
    /// The file's `[section]`.
    pub section: &'static str,
    /// The key, with its unit (`radius_mm`).
    pub key: &'static str,
    /// SI value of one unit of the key (1e-3 for mm).
    pub si_per_unit: f64,
    /// Lower bound in the key's unit, and whether it is allowed.
    pub lo: (f64, bool),
    /// Upper bound in the key's unit (it may depend on other parameters: a membrane is no
    /// thicker than its radius).
    pub hi: fn(&Pump) -> f64,
    /// Whether the upper bound is allowed.
    pub hi_inclusive: bool,
    /// The SI value.
    pub get: fn(&Pump) -> f64,
    /// Sets the SI value.
    pub set: fn(&mut Pump, f64),
}

impl PumpParam {
    /// `section.key`, as error messages name it.
    pub fn name(&self) -> String {
        format!("{}.{}", self.section, self.key)
    }

    /// The parameter at `section`.`key`, if there is one.
    pub fn find(section: &str, key: &str) -> Option<&'static PumpParam> {
        PUMP_PARAMS
            .iter()
            .find(|p| p.section == section && p.key == key)
    }
}

/// The `[section]`s of pump parameters, in file order.
pub const PUMP_SECTIONS: [&str; 6] = [
    "material",
    "valve1",
    "chamber",
    "valve2",
    "channel",
    "pneumatics",
];

/// One membrane's three parameters in `[section]` for membrane `i`.
macro_rules! membrane_params {
    ($section:literal, $i:literal) => {
        [
            PumpParam {
                section: $section,
                key: "radius_mm",
                si_per_unit: 1e-3,
                lo: (0.0, false),
                hi: |_| 100.0,
                hi_inclusive: true,
                get: |p| p.membranes[$i].radius_m,
                set: |p, v| p.membranes[$i].radius_m = v,
            },
            PumpParam {
                section: $section,
                key: "thickness_um",
                si_per_unit: 1e-6,
                lo: (0.0, false),
                hi: |p| p.membranes[$i].radius_m / 1e-6,
                hi_inclusive: true,
                get: |p| p.membranes[$i].thickness_m,
                set: |p, v| p.membranes[$i].thickness_m = v,
            },
            PumpParam {
                section: $section,
                key: "r_hyd_pa_s_per_mm3",
                si_per_unit: 1e9,
                lo: (0.0, true),
                hi: |_| 1e9,
                hi_inclusive: true,
                get: |p| p.membranes[$i].r_hyd_pa_s_per_m3,
                set: |p, v| p.membranes[$i].r_hyd_pa_s_per_m3 = v,
            },
        ]
    };
}

const VALVE1_PARAMS: [PumpParam; 3] = membrane_params!("valve1", 0);
const CHAMBER_PARAMS: [PumpParam; 3] = membrane_params!("chamber", 1);
const VALVE2_PARAMS: [PumpParam; 3] = membrane_params!("valve2", 2);

/// A parameter with constant bounds.
const fn param(
    section: &'static str,
    key: &'static str,
    si_per_unit: f64,
    lo: (f64, bool),
    hi: fn(&Pump) -> f64,
    get: fn(&Pump) -> f64,
    set: fn(&mut Pump, f64),
) -> PumpParam {
    PumpParam {
        section,
        key,
        si_per_unit,
        lo,
        hi,
        hi_inclusive: true,
        get,
        set,
    }
}

/// Every pump parameter, in file order (sections as [`PUMP_SECTIONS`]).
pub const PUMP_PARAMS: &[PumpParam] = &[
    param(
        "material",
        "youngs_modulus_kpa",
        1e3,
        (0.0, false),
        |_| 1e6,
        |p| p.material.youngs_modulus_pa,
        |p, v| p.material.youngs_modulus_pa = v,
    ),
    PumpParam {
        section: "material",
        key: "poisson_ratio",
        si_per_unit: 1.0,
        lo: (0.0, true),
        hi: |_| 0.5,
        hi_inclusive: false,
        get: |p| p.material.poisson_ratio,
        set: |p, v| p.material.poisson_ratio = v,
    },
    param(
        "material",
        "viscosity_kpa_s",
        1e3,
        (0.0, true),
        |_| 1e6,
        |p| p.material.viscosity_pa_s,
        |p, v| p.material.viscosity_pa_s = v,
    ),
    param(
        "material",
        "density_kg_m3",
        1.0,
        (0.0, false),
        |_| 1e5,
        |p| p.material.density_kg_m3,
        |p, v| p.material.density_kg_m3 = v,
    ),
    VALVE1_PARAMS[0],
    VALVE1_PARAMS[1],
    VALVE1_PARAMS[2],
    CHAMBER_PARAMS[0],
    CHAMBER_PARAMS[1],
    CHAMBER_PARAMS[2],
    VALVE2_PARAMS[0],
    VALVE2_PARAMS[1],
    VALVE2_PARAMS[2],
    param(
        "channel",
        "height_um",
        1e-6,
        (0.0, false),
        |_| 1e5,
        |p| p.channel_height_m,
        |p, v| p.channel_height_m = v,
    ),
    param(
        "pneumatics",
        "throttle_area_mm2",
        1e-6,
        (0.0, false),
        |_| 1e4,
        |p| p.pneumatics.throttle_area_m2,
        |p, v| p.pneumatics.throttle_area_m2 = v,
    ),
    param(
        "pneumatics",
        "line_volume_mm3",
        1e-9,
        (0.0, false),
        |_| 1e9,
        |p| p.pneumatics.line_volume_m3,
        |p, v| p.pneumatics.line_volume_m3 = v,
    ),
    param(
        "pneumatics",
        "temperature_k",
        1.0,
        (0.0, false),
        |_| 1e4,
        |p| p.pneumatics.temperature_k,
        |p, v| p.pneumatics.temperature_k = v,
    ),
    param(
        "pneumatics",
        "gas_constant_j_per_kg_k",
        1.0,
        (0.0, false),
        |_| 1e5,
        |p| p.pneumatics.gas_constant_j_per_kg_k,
        |p, v| p.pneumatics.gas_constant_j_per_kg_k = v,
    ),
    param(
        "pneumatics",
        "efflux_b",
        1.0,
        (0.0, false),
        |_| 1e3,
        |p| p.pneumatics.efflux_b,
        |p, v| p.pneumatics.efflux_b = v,
    ),
    param(
        "pneumatics",
        "efflux_mu",
        1.0,
        (0.0, false),
        |_| 1.0,
        |p| p.pneumatics.efflux_mu,
        |p, v| p.pneumatics.efflux_mu = v,
    ),
];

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
    pub material: Section,
    /// `[valve1]`.
    #[serde(default)]
    pub valve1: Section,
    /// `[chamber]`.
    #[serde(default)]
    pub chamber: Section,
    /// `[valve2]`.
    #[serde(default)]
    pub valve2: Section,
    /// `[channel]`.
    #[serde(default)]
    pub channel: Section,
    /// `[pneumatics]`.
    #[serde(default)]
    pub pneumatics: Section,
    /// `[sequence]`.
    pub sequence: Option<SequenceFile>,
    /// `[model]`.
    #[serde(default)]
    pub model: ModelFile,
}

/// One `[section]` of pump parameters: key → value in the key's unit (the keys are those
/// of [`PUMP_PARAMS`]; [`ConfigFile::parse`] refuses any other).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(transparent)]
pub struct Section(pub std::collections::BTreeMap<String, f64>);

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

impl ConfigFile {
    /// Parses TOML text; a key that is no pump parameter of its section is refused.
    pub fn parse(text: &str) -> Result<Self, toml::de::Error> {
        let file: ConfigFile = toml::from_str(text)?;
        for (section, keys) in file.sections() {
            if let Some(key) = keys
                .0
                .keys()
                .find(|k| PumpParam::find(section, k).is_none())
            {
                let allowed: Vec<&str> = PUMP_PARAMS
                    .iter()
                    .filter(|p| p.section == section)
                    .map(|p| p.key)
                    .collect();
                return Err(<toml::de::Error as serde::de::Error>::custom(format!(
                    "unknown key `{key}` in [{section}]; expected one of {}",
                    allowed.join(", ")
                )));
            }
        }
        Ok(file)
    }

    /// The pump parameters' sections with their names, in file order.
    fn sections(&self) -> [(&'static str, &Section); 6] {
        [
            (PUMP_SECTIONS[0], &self.material),
            (PUMP_SECTIONS[1], &self.valve1),
            (PUMP_SECTIONS[2], &self.chamber),
            (PUMP_SECTIONS[3], &self.valve2),
            (PUMP_SECTIONS[4], &self.channel),
            (PUMP_SECTIONS[5], &self.pneumatics),
        ]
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
        // In file order, so that a file that sets a radius and a thickness applies both.
        for p in PUMP_PARAMS {
            let section = self
                .sections()
                .into_iter()
                .find_map(|(name, sec)| (name == p.section).then_some(sec));
            if let Some(v) = section.and_then(|sec| sec.0.get(p.key)) {
                (p.set)(pump, v * p.si_per_unit);
            }
        }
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
        [&self.valve1, &self.chamber, &self.valve2]
            .iter()
            .any(|m| !m.0.is_empty())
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

    #[test]
    fn every_parameter_is_read_written_and_validated_from_the_one_table() {
        // A distinct in-range value for each parameter, written, read back, applied.
        let mut p = Pump::preset(Preset::II);
        for (i, param) in PUMP_PARAMS.iter().enumerate() {
            let v = (param.get)(&p) * (1.0 + 0.01 * (i as f64 + 1.0));
            let v = if param.key == "poisson_ratio" {
                0.41
            } else {
                v
            };
            (param.set)(&mut p, v);
        }
        p.validate().unwrap();
        let text = p.to_toml(&["a test".into()]);
        assert!(text.starts_with("# a test\npump = \"II\"\n"), "{text}");
        for section in PUMP_SECTIONS {
            assert_eq!(text.matches(&format!("[{section}]")).count(), 1, "{text}");
        }
        assert_eq!(
            text.lines().filter(|l| l.contains(" = ")).count(),
            PUMP_PARAMS.len() + 1,
            "every parameter written once: {text}"
        );
        let file = ConfigFile::parse(&text).unwrap();
        let mut back = Pump::preset(Preset::I);
        let (mut s, mut o) = (Sequence::default(), ModelOptions::default());
        file.apply(&mut back, &mut s, &mut o).unwrap();
        for param in PUMP_PARAMS {
            let (a, b) = ((param.get)(&p), (param.get)(&back));
            assert!(
                (a - b).abs() <= 1e-15 * a.abs(),
                "{}: {a} vs {b}",
                param.name()
            );
        }
        // Each parameter below its lower bound is refused by its own name and unit.
        for param in PUMP_PARAMS {
            let mut bad = Pump::preset(Preset::I);
            (param.set)(&mut bad, -param.si_per_unit);
            let e = bad.validate().unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("{} = -1 is out of range; allowed ", param.name())),
                "{e}"
            );
        }
    }

    #[test]
    fn unknown_keys_and_sections_are_refused_by_name() {
        let e = ConfigFile::parse("[chamber]\nradius = 1\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown key `radius` in [chamber]; expected one of radius_mm, thickness_um, r_hyd_pa_s_per_mm3"),
            "{e}"
        );
        let e = ConfigFile::parse("[membrane]\nradius_mm = 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("membrane"), "{e}");
        let e = ConfigFile::parse("[material]\nyoungs_modulus_kpa = \"soft\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("youngs_modulus_kpa") || e.contains("invalid type"),
            "{e}"
        );
    }
}
