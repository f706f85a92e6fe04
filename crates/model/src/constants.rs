//! Physical constants and the paper's parameters, each with its source, in SI units.
//!
//! "Paper" is Gerasimenko et al., *Modelling and characterization of a pneumatically
//! actuated peristaltic micropump* (full reference in `docs/MODEL.md`); "MODEL" is
//! `docs/MODEL.md`, which fixes the values the paper leaves open.

/// Specific gas constant of dry air R_z, J/(kg·K). Paper §"Time-dependence of the applied pressure".
pub const GAS_CONSTANT_AIR_J_PER_KG_K: f64 = 287.0;
/// Absolute air temperature T_k, K. Paper §"Time-dependence of the applied pressure".
pub const AIR_TEMPERATURE_K: f64 = 298.0;
/// Empirical efflux coefficient b, (kg·K/J)^½ (paper, after Kolovsky 1999).
pub const EFFLUX_B_SQRT_KG_K_PER_J: f64 = 0.155;
/// Empirical discharge coefficient μ̃ (paper, after Kolovsky 1999).
pub const EFFLUX_MU: f64 = 0.8;
/// Cross-section S̃ of the control unit's throttle orifice, m² (paper: 0.28 mm²).
pub const THROTTLE_AREA_M2: f64 = 0.28e-6;
/// Volume V of a pneumatic tube and its connection, m³ (paper: 2261 mm³).
pub const LINE_VOLUME_M3: f64 = 2261e-9;

/// PDMS Young modulus E, Pa (paper §2: 760 ± 140 kPa from the static deflection fit).
pub const YOUNGS_MODULUS_PA: f64 = 760e3;
/// PDMS Poisson ratio ν (paper §2, after Johnston 2014).
pub const POISSON_RATIO: f64 = 0.499;
/// PDMS Kelvin–Voigt viscosity η, Pa·s (paper §"Results", after Swallow 2002: 32 kPa·s).
pub const VISCOSITY_PA_S: f64 = 32e3;
/// PDMS density ρ, kg/m³. Not given by the paper; docs/MODEL.md §"Parameters" fixes 965 kg/m³ (Sylgard 184).
pub const DENSITY_KG_M3: f64 = 965.0;
/// Channel height z0, m (paper §2: 100 µm for all pumps).
pub const CHANNEL_HEIGHT_M: f64 = 100e-6;
/// Hydrodynamic resistance seen by the chamber, Pa·s/m³ (paper §"Results": 280 Pa·s/mm³).
pub const R_HYD_CHAMBER_PA_S_PER_M3: f64 = 280e9;
/// Hydrodynamic resistance seen by each valve, Pa·s/m³ (paper §"Results": 220 Pa·s/mm³).
pub const R_HYD_VALVE_PA_S_PER_M3: f64 = 220e9;

/// Chamber membrane radius of all pumps, m (paper §2: diameter 2.5 mm).
pub const CHAMBER_RADIUS_M: f64 = 1.25e-3;
/// Valve radius of pumps I and III, m (paper §2: diameter 2.5 mm).
pub const VALVE_RADIUS_LARGE_M: f64 = 1.25e-3;
/// Valve radius of pump II, m (paper §2: diameter 2 mm).
pub const VALVE_RADIUS_SMALL_M: f64 = 1.0e-3;
/// Membrane thickness of all valves and of the chambers of pumps I and II, m (paper §2: 530 µm).
pub const THICKNESS_THICK_M: f64 = 530e-6;
/// Chamber membrane thickness of pump III, m (paper §2: 440 µm).
pub const THICKNESS_THIN_M: f64 = 440e-6;

/// Water density at 20 °C, kg/m³ (docs/MODEL.md §"Sensors and calibration").
pub const WATER_DENSITY_20C_KG_M3: f64 = 998.2;

/// One pascal per kilopascal.
pub const PA_PER_KPA: f64 = 1e3;
/// Cubic metres per microlitre.
pub const M3_PER_UL: f64 = 1e-9;
/// Cubic metres per nanolitre.
pub const M3_PER_NL: f64 = 1e-12;
