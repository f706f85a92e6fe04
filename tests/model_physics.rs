//! The model against closed-form limits, an independent PDE solver and the paper's claims.

mod support {
    pub mod fd_plate;
}

use pumpbench_model::{
    constants::M3_PER_UL,
    membrane::MembraneModel,
    modes::{modes, LoadCoefficient},
    pneumatics::{edge_up_s, Line},
    pump::{Drive, FlowArea, ModelOptions, Preset, Pump},
    sequence::{Sequence, C},
    sim::{simulate, SimSettings},
};
use std::f64::consts::PI;
use support::fd_plate::{simulate_extrapolated, PlateParams};

fn chamber_model(pump: &Pump, opt: &ModelOptions, p0: f64, dt: f64) -> MembraneModel {
    let table = modes(opt.modes);
    MembraneModel::new(
        &pump.membranes[C],
        &pump.material,
        opt,
        &table,
        pump.channel_height_m,
        pump.pneumatics.rate_per_s(),
        p0,
        false,
        dt,
    )
}

fn flexural_rigidity(pump: &Pump, h: f64) -> f64 {
    let m = &pump.material;
    m.youngs_modulus_pa * h.powi(3) / (12.0 * (1.0 - m.poisson_ratio.powi(2)))
}

#[test]
fn static_limit_centre_deflection_and_volume() {
    let mut pump = Pump::preset(Preset::I);
    pump.channel_height_m = 0.05; // no contact
    let p0 = 20e3;
    let mb = pump.membranes[C];
    let w0_exact = -p0 * mb.radius_m.powi(4) / (64.0 * flexural_rigidity(&pump, mb.thickness_m));
    let v_exact = PI * mb.radius_m.powi(2) * w0_exact.abs() / 3.0;
    let mut errors = Vec::new();
    for n in [1, 2, 4, 8, 12] {
        let opt = ModelOptions {
            modes: n,
            ..Default::default()
        };
        let mut m = chamber_model(&pump, &opt, p0, 1e-3);
        m.command(true);
        m.advance_to(2.0); // ≈ 60 slow time constants
        let s = m.state();
        let ew = (s.w_center_m - w0_exact) / w0_exact;
        let ev = (s.volume_m3 - v_exact) / v_exact;
        eprintln!(
            "modes {n:2}: w0 error {ew:+.3e}, volume error {ev:+.3e}, q {:.3e}",
            s.q_m3_s
        );
        assert!(s.q_m3_s.abs() < 1e-12 * v_exact, "settled");
        errors.push((ew.abs(), ev.abs()));
    }
    // Converges with the number of modes; 12 modes reach 1e-4 (w0) and 1e-6 (volume).
    for w in errors.windows(2) {
        assert!(w[1].0 < w[0].0 && w[1].1 < w[0].1, "{errors:?}");
    }
    let (ew12, ev12) = errors[errors.len() - 1];
    assert!(ew12 < 1e-4 && ev12 < 2e-6, "{errors:?}");
}

#[test]
fn printed_load_coefficient_breaks_the_static_limit() {
    let mut pump = Pump::preset(Preset::I);
    pump.channel_height_m = 0.05;
    let mb = pump.membranes[C];
    let v_exact = PI * mb.radius_m.powi(2) * 20e3 * mb.radius_m.powi(4)
        / (64.0 * flexural_rigidity(&pump, mb.thickness_m))
        / 3.0;
    let opt = ModelOptions {
        modes: 12,
        load: LoadCoefficient::Paper,
        ..Default::default()
    };
    let mut m = chamber_model(&pump, &opt, 20e3, 1e-3);
    m.command(true);
    m.advance_to(2.0);
    let ratio = m.volume_m3() / v_exact;
    eprintln!("paper L_n: static volume / exact = {ratio:.4}");
    assert!(
        ratio > 1.2,
        "the printed L_n inflates the static volume: {ratio}"
    );
}

/// Simpson-free check: trapezoid ∫Q dt on a fine grid equals the change of displaced volume.
#[test]
fn volume_is_conserved_including_contact() {
    let pump = Pump::preset(Preset::III);
    let drive = Drive {
        p0_pa: 50e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    let settings = SimSettings {
        cycles: 1,
        settle_cycles: 0,
        dt_s: 1e-4,
    };
    let r = simulate(&pump, &drive, &ModelOptions::default(), &settings).unwrap();
    assert!(
        r.samples.iter().any(|s| s.membranes[C].contact_xi > 0.3),
        "the chamber reaches the bottom"
    );
    for m in 0..3 {
        let mut integral = 0.0;
        let mut swing: f64 = 0.0;
        for w in r.samples.windows(2) {
            integral +=
                0.5 * (w[1].t_s - w[0].t_s) * (w[0].membranes[m].q_m3_s + w[1].membranes[m].q_m3_s);
            swing = swing.max(w[1].membranes[m].volume_m3.abs());
        }
        let dv =
            r.samples.last().unwrap().membranes[m].volume_m3 - r.samples[0].membranes[m].volume_m3;
        // Trapezoid on a 0.1 ms grid: its error is small against the volume swing.
        eprintln!("membrane {m}: ∫Q dt = {integral:.6e}, ΔV = {dv:.6e}, swing {swing:.3e}");
        assert!(
            (integral - dv).abs() < 2e-4 * swing,
            "membrane {m}: {integral} vs {dv}"
        );
    }
}

fn compare_with_fd(eta_pa_s: f64, modes_n: usize) -> (f64, f64) {
    let mut pump = Pump::preset(Preset::III);
    pump.channel_height_m = 0.05; // the FD solver has no contact
    pump.material.viscosity_pa_s = eta_pa_s;
    let mb = pump.membranes[C];
    let a = pump.pneumatics.rate_per_s();
    let p0 = 30e3;
    // Pressure: up at 0, down at 0.15 s (cut short? no: edges are ≤ 92 ms), up again at 0.3 s.
    let switches = [(0.0, true), (0.15, false), (0.30, true)];
    let t_end = 0.45;
    let opt = ModelOptions {
        modes: modes_n,
        ..Default::default()
    };
    let mut m = chamber_model(&pump, &opt, p0, 1e-3);
    let mut modal = Vec::new();
    let mut k_sw = 0;
    for i in 0..=450 {
        let t = i as f64 * 1e-3;
        while k_sw < switches.len() && switches[k_sw].0 <= t + 1e-12 {
            m.advance_to(switches[k_sw].0);
            m.command(switches[k_sw].1);
            k_sw += 1;
        }
        m.advance_to(t);
        let s = m.state();
        modal.push((s.volume_m3, s.q_m3_s));
    }
    // The same pressure for the FD solver, from a separate line evaluator.
    // Stateless (the FD solver revisits times for its extrapolation runs).
    let pressure = |t: f64| {
        let mut l = Line::new(a, p0);
        for &(ts, up) in switches.iter().filter(|s| s.0 <= t) {
            l.command(ts, up);
        }
        l.pressure_pa(t)
    };
    let mut breakpoints = vec![0.15, 0.30];
    for &(t, up) in &switches {
        let zeta0 = if t == 0.0 {
            0.5
        } else if up {
            0.0
        } else {
            1.0
        };
        let d = if up {
            edge_up_s(a, zeta0)
        } else {
            pumpbench_model::pneumatics::edge_dn_s(a, zeta0)
        };
        breakpoints.push(t + d);
    }
    breakpoints.sort_by(f64::total_cmp);
    let params = PlateParams {
        radius_m: mb.radius_m,
        thickness_m: mb.thickness_m,
        youngs_modulus_pa: pump.material.youngs_modulus_pa,
        poisson_ratio: pump.material.poisson_ratio,
        viscosity_pa_s: pump.material.viscosity_pa_s,
        density_kg_m3: pump.material.density_kg_m3,
        damping_pa_s_per_m: mb.r_hyd_pa_s_per_m3 * PI * mb.radius_m.powi(2),
        viscous_poisson: false,
    };
    let fd = simulate_extrapolated(&params, &pressure, &breakpoints, t_end, 1e-3, 2e-4, 32);
    assert_eq!(fd.len(), modal.len());
    let v_peak = fd.iter().map(|s| s.volume_m3.abs()).fold(0.0, f64::max);
    let q_peak = fd.iter().map(|s| s.q_m3_s.abs()).fold(0.0, f64::max);
    let (mut ev, mut eq) = (0.0_f64, 0.0_f64);
    for (f, &(v, q)) in fd.iter().zip(modal.iter()) {
        ev = ev.max((f.volume_m3 - v).abs() / v_peak);
        eq = eq.max((f.q_m3_s - q).abs() / q_peak);
    }
    eprintln!("η = {eta_pa_s} Pa·s, {modes_n} modes vs FD: max |ΔV|/V_peak = {ev:.2e}, max |ΔQ|/Q_peak = {eq:.2e} (Q_peak {:.3} µL/s)", q_peak / M3_PER_UL);
    (ev, eq)
}

#[test]
fn modal_solution_agrees_with_an_independent_finite_difference_solver() {
    // Viscoelastic (paper's η) and Hookean; 12 modes to isolate the integrator, 4 as used.
    let (ev, eq) = compare_with_fd(32e3, 12);
    assert!(ev < 3e-5 && eq < 3e-5, "η = 32 kPa·s, 12 modes: {ev} {eq}");
    let (ev, eq) = compare_with_fd(0.0, 12);
    assert!(ev < 1e-4 && eq < 5e-4, "Hookean, 12 modes: {ev} {eq}");
    let (ev4, eq4) = compare_with_fd(32e3, 4);
    assert!(
        ev4 < 1e-3 && eq4 < 1e-3,
        "η = 32 kPa·s, 4 modes: {ev4} {eq4}"
    );
}

fn q_av(pump: Preset, p0_kpa: f64, f: f64) -> f64 {
    let drive = Drive {
        p0_pa: p0_kpa * 1e3,
        freq_hz: f,
        sequence: Sequence::default(),
    };
    let settings = SimSettings {
        cycles: 3,
        settle_cycles: 1,
        dt_s: 1e-3,
    };
    simulate(
        &Pump::preset(pump),
        &drive,
        &ModelOptions::default(),
        &settings,
    )
    .unwrap()
    .q_av_m3_s
        / M3_PER_UL
}

#[test]
fn pumps_i_and_ii_give_the_same_average_flow_at_low_frequency() {
    let (i1, ii1) = (q_av(Preset::I, 30.0, 1.0), q_av(Preset::II, 30.0, 1.0));
    let (i5, ii5) = (q_av(Preset::I, 30.0, 5.0), q_av(Preset::II, 30.0, 5.0));
    let d1 = (i1 - ii1).abs() / i1;
    let d5 = (i5 - ii5).abs() / i5;
    eprintln!("Q_av I vs II: 1 Hz {i1:.5} vs {ii1:.5} ({d1:.2e}); 5 Hz {i5:.5} vs {ii5:.5} ({d5:.2e}) µL/s");
    assert!(d1 < 1e-3, "1 Hz: {d1}");
    assert!(d5 < 2e-2, "5 Hz: {d5}");
}

#[test]
fn average_flow_is_proportional_to_p0_until_contact_then_sublinear() {
    let (q5, q10, q25, q50) = (
        q_av(Preset::I, 5.0, 2.0),
        q_av(Preset::I, 10.0, 2.0),
        q_av(Preset::I, 25.0, 2.0),
        q_av(Preset::I, 50.0, 2.0),
    );
    eprintln!(
        "Q_av(p0) pump I, 2 Hz: 5 kPa {q5:.5}, 10 kPa {q10:.5}, 25 kPa {q25:.5}, 50 kPa {q50:.5}"
    );
    assert!(
        (q10 / q5 - 2.0).abs() < 1e-9,
        "linear below contact: {:.12}",
        q10 / q5
    );
    assert!(
        (q25 / q5 - 5.0).abs() < 1e-9,
        "still linear at 25 kPa (no contact): {}",
        q25 / q5
    );
    assert!(
        q50 / q25 < 1.98,
        "contact makes it sub-linear: {}",
        q50 / q25
    );
}

#[test]
fn average_flow_is_proportional_to_f_while_steps_are_long() {
    let (q1, q2, q4) = (
        q_av(Preset::III, 30.0, 1.0),
        q_av(Preset::III, 30.0, 2.0),
        q_av(Preset::III, 30.0, 4.0),
    );
    let q40 = q_av(Preset::III, 30.0, 40.0);
    eprintln!("Q_av(f) pump III, 30 kPa: 1 Hz {q1:.5}, 2 Hz {q2:.5}, 4 Hz {q4:.5}, 40 Hz {q40:.5}");
    assert!((q2 / q1 - 2.0).abs() < 2e-3, "{}", q2 / q1);
    assert!((q4 / q1 - 4.0).abs() < 2e-2, "{}", q4 / q1);
    assert!(
        q40 / q1 < 0.6 * 40.0,
        "edges longer than a step: {}",
        q40 / q1
    );
}

/// Full width at half maximum of the chamber's push peak (step 4) in the first evaluated cycle, s.
fn chamber_peak_width(eta_pa_s: f64) -> f64 {
    let mut pump = Pump::preset(Preset::III);
    pump.material.viscosity_pa_s = eta_pa_s;
    let drive = Drive {
        p0_pa: 30e3,
        freq_hz: 2.0,
        sequence: Sequence::default(),
    };
    let settings = SimSettings {
        cycles: 1,
        settle_cycles: 1,
        dt_s: 1e-4,
    };
    let r = simulate(&pump, &drive, &ModelOptions::default(), &settings).unwrap();
    let q: Vec<(f64, f64)> = r
        .samples
        .iter()
        .map(|s| (s.t_s, s.membranes[C].q_m3_s))
        .collect();
    let peak = q.iter().map(|x| x.1).fold(f64::MIN, f64::max);
    let above: Vec<f64> = q
        .iter()
        .filter(|x| x.1 >= 0.5 * peak)
        .map(|x| x.0)
        .collect();
    above.last().unwrap() - above.first().unwrap()
}

#[test]
fn hookean_peaks_are_as_narrow_as_the_pressure_edges_and_viscous_ones_wider() {
    let hookean = chamber_peak_width(0.0);
    let viscous = chamber_peak_width(32e3);
    let a = Pump::preset(Preset::III).pneumatics.rate_per_s();
    let edge = edge_up_s(a, 0.0);
    eprintln!(
        "chamber peak FWHM: η = 0 → {:.1} ms, η = 32 kPa·s → {:.1} ms; full rising edge {:.1} ms",
        hookean * 1e3,
        viscous * 1e3,
        edge * 1e3
    );
    assert!(hookean < edge, "Hookean peak within the edge");
    assert!(viscous > 1.5 * hookean, "viscoelastic peak clearly wider");
}

#[test]
fn surface_option_differs_by_a_few_percent_and_viscous_poisson_lowers_q_av() {
    let pump = Pump::preset(Preset::III);
    let drive = Drive {
        p0_pa: 50e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    let settings = SimSettings {
        cycles: 2,
        settle_cycles: 1,
        dt_s: 1e-3,
    };
    let base = simulate(&pump, &drive, &ModelOptions::default(), &settings)
        .unwrap()
        .q_av_m3_s;
    let surface = simulate(
        &pump,
        &drive,
        &ModelOptions {
            flow_area: FlowArea::Surface,
            ..Default::default()
        },
        &settings,
    )
    .unwrap()
    .q_av_m3_s;
    let vp = simulate(
        &pump,
        &drive,
        &ModelOptions {
            viscous_poisson: true,
            ..Default::default()
        },
        &settings,
    )
    .unwrap()
    .q_av_m3_s;
    let paper = simulate(
        &pump,
        &drive,
        &ModelOptions {
            load: LoadCoefficient::Paper,
            ..Default::default()
        },
        &settings,
    )
    .unwrap()
    .q_av_m3_s;
    eprintln!(
        "pump III 50 kPa 5 Hz Q_av: default {:.4}, surface {:+.2} %, viscous Poisson {:+.2} %, paper L_n {:+.2} %",
        base / M3_PER_UL,
        (surface / base - 1.0) * 100.0,
        (vp / base - 1.0) * 100.0,
        (paper / base - 1.0) * 100.0
    );
    assert!(surface > base && surface < 1.1 * base);
    assert!(vp < base && vp > 0.95 * base);
    assert!(paper > 1.05 * base);
}

/// Hours into a run the nominal step's propagator is still reused: t + h rounds by more
/// than 1e-9 h after 512 s at h = 0.1 ms (10 kHz), and recomputing the propagator at every
/// step made a 10 kHz run five times as costly after its first 8.5 minutes (issue 13).
#[test]
fn nominal_propagator_is_reused_late_in_a_long_run() {
    let pump = Pump::preset(Preset::I);
    let mut m = chamber_model(&pump, &ModelOptions::default(), 30e3, 1e-4);
    m.command(true);
    // The edge's breakpoints come early; afterwards only whole nominal steps.
    m.advance_to(1.0);
    let early = m.fresh_propagators();
    // 600 s of 0.1 ms steps, advanced as the host core does (one call per sample).
    let mut t = 1.0;
    for k in 1..=6_000_000u64 {
        t = 1.0 + k as f64 * 1e-4;
        m.advance_to(t);
    }
    assert!((m.time_s() - t).abs() < 1e-9);
    let late = m.fresh_propagators() - early;
    assert!(
        late < 1_000,
        "{late} mode steps recomputed their propagator"
    );
}
