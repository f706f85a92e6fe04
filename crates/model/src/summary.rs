//! The figures the `model` command reports, in display units (names carry the unit).

use crate::{
    constants::{M3_PER_NL, M3_PER_UL},
    modes::{eigenvalues, LoadCoefficient},
    pneumatics::{edge_dn_s, edge_up_s},
    pump::{Drive, FlowArea, ModelOptions, Pump},
    sim::{SimResult, SimSettings},
};
use serde::Serialize;

/// The settings a summary was computed with.
#[derive(Debug, Clone, Serialize)]
pub struct SummarySettings {
    /// Pump name.
    pub pump: String,
    /// p0, kPa.
    pub p0_kpa: f64,
    /// f, Hz.
    pub freq_hz: f64,
    /// Evaluated cycles.
    pub cycles: usize,
    /// Cycles discarded after the warm-up.
    pub settle_cycles: usize,
    /// Output step, ms.
    pub dt_ms: f64,
    /// Modes.
    pub modes: usize,
    /// L_n form.
    pub ln: LoadCoefficient,
    /// Flow integral.
    pub flow_area: FlowArea,
    /// Viscous Poisson factor.
    pub viscous_poisson: bool,
    /// E, kPa.
    pub youngs_modulus_kpa: f64,
    /// ν.
    pub poisson_ratio: f64,
    /// η, kPa·s.
    pub viscosity_kpa_s: f64,
    /// ρ, kg/m³.
    pub density_kg_m3: f64,
    /// z0, µm.
    pub channel_height_um: f64,
    /// S̃, mm².
    pub throttle_area_mm2: f64,
    /// V, mm³.
    pub line_volume_mm3: f64,
    /// [V1, C, V2] radii, mm.
    pub radius_mm: [f64; 3],
    /// [V1, C, V2] thicknesses, µm.
    pub thickness_um: [f64; 3],
    /// [V1, C, V2] hydrodynamic resistances, Pa·s/mm³.
    pub r_hyd_pa_s_per_mm3: [f64; 3],
    /// The step table as 0/1 [V1, C, V2].
    pub sequence: Vec<[u8; 3]>,
}

/// The `model --json` object. Field names are a public interface.
#[derive(Debug, Clone, Serialize)]
pub struct ModelSummary {
    /// Average outlet flow over the evaluated cycles, µL/s.
    pub q_av_ul_s: f64,
    /// Largest outlet flow sample, µL/s.
    pub q_out_peak_ul_s: f64,
    /// Smallest outlet flow sample (backflow is negative), µL/s.
    pub q_out_min_ul_s: f64,
    /// Chamber stroke volume, nL.
    pub stroke_nl: f64,
    /// Average flow pushed back out of the inlet, µL/s.
    pub q_in_av_ul_s: f64,
    /// Net volumes over the evaluated cycles, nL.
    pub volume_outlet_nl: f64,
    /// Net volume to the inlet, nL.
    pub volume_inlet_nl: f64,
    /// Net trapped volume, nL.
    pub volume_trapped_nl: f64,
    /// Net unrouted volume, nL.
    pub volume_unrouted_nl: f64,
    /// A, s⁻¹.
    pub a_per_s: f64,
    /// Rising edge from 0 Pa to +p0, ms.
    pub edge_up_ms: f64,
    /// Falling edge from 0 Pa to −p0, ms.
    pub edge_dn_ms: f64,
    /// Rising edge from −p0 to +p0, ms.
    pub edge_up_full_ms: f64,
    /// Falling edge from +p0 to −p0, ms.
    pub edge_dn_full_ms: f64,
    /// λ_n of the modes used.
    pub lambdas: Vec<f64>,
    /// Chamber: slowest relaxation time constant (mode 1), ms.
    pub chamber_tau_ms: f64,
    /// Settings used.
    pub settings: SummarySettings,
}

impl ModelSummary {
    /// Builds the summary of a run.
    pub fn new(
        pump: &Pump,
        drive: &Drive,
        options: &ModelOptions,
        settings: &SimSettings,
        r: &SimResult,
    ) -> Self {
        let (peak, min) = (r.q_out_peak_m3_s, r.q_out_min_m3_s);
        let a = r.a_per_s;
        let dur = r.t_end_s - r.t_start_s;
        let tau = {
            let table = crate::modes::modes(1);
            let c = crate::membrane::mode_constants(
                &pump.membranes[1],
                &pump.material,
                options,
                &table,
            )[0];
            let (s1, _, _) = crate::oscillator::roots(c.beta_per_s, c.omega0_rad_s);
            -1.0 / s1.re * 1e3
        };
        ModelSummary {
            q_av_ul_s: r.q_av_m3_s / M3_PER_UL,
            q_out_peak_ul_s: peak / M3_PER_UL,
            q_out_min_ul_s: min / M3_PER_UL,
            stroke_nl: r.stroke_m3 / M3_PER_NL,
            q_in_av_ul_s: r.volumes.inlet_m3 / dur / M3_PER_UL,
            volume_outlet_nl: r.volumes.outlet_m3 / M3_PER_NL,
            volume_inlet_nl: r.volumes.inlet_m3 / M3_PER_NL,
            volume_trapped_nl: r.volumes.trapped_m3 / M3_PER_NL,
            volume_unrouted_nl: r.volumes.unrouted_m3 / M3_PER_NL,
            a_per_s: a,
            edge_up_ms: edge_up_s(a, 0.5) * 1e3,
            edge_dn_ms: edge_dn_s(a, 0.5) * 1e3,
            edge_up_full_ms: edge_up_s(a, 0.0) * 1e3,
            edge_dn_full_ms: edge_dn_s(a, 1.0) * 1e3,
            lambdas: eigenvalues(options.modes),
            chamber_tau_ms: tau,
            settings: SummarySettings {
                pump: pump.name.clone(),
                p0_kpa: drive.p0_pa / 1e3,
                freq_hz: drive.freq_hz,
                cycles: settings.cycles,
                settle_cycles: settings.settle_cycles,
                dt_ms: settings.dt_s * 1e3,
                modes: options.modes,
                ln: options.load,
                flow_area: options.flow_area,
                viscous_poisson: options.viscous_poisson,
                youngs_modulus_kpa: pump.material.youngs_modulus_pa / 1e3,
                poisson_ratio: pump.material.poisson_ratio,
                viscosity_kpa_s: pump.material.viscosity_pa_s / 1e3,
                density_kg_m3: pump.material.density_kg_m3,
                channel_height_um: pump.channel_height_m * 1e6,
                throttle_area_mm2: pump.pneumatics.throttle_area_m2 * 1e6,
                line_volume_mm3: pump.pneumatics.line_volume_m3 * 1e9,
                radius_mm: pump.membranes.map(|m| m.radius_m * 1e3),
                thickness_um: pump.membranes.map(|m| m.thickness_m * 1e6),
                r_hyd_pa_s_per_mm3: pump.membranes.map(|m| m.r_hyd_pa_s_per_m3 / 1e9),
                sequence: drive.sequence.to_bits(),
            },
        }
    }
}
