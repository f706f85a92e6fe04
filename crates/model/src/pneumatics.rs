//! Line pressure from adiabatic efflux through the control unit's throttle
//! (paper §"Time-dependence of the applied pressure").
//!
//! ζ = normalised line pressure, gauge p = 2 p0 (ζ − ½) (paper eq. `pressure`), so ζ = 0 is
//! −p0, ζ = ½ is vented (0 Pa) and ζ = 1 is +p0.
//! - Rising edge (paper eq. `p_up`, implicit): with u = √(1 − ζ^{2/7}) and
//!   F(u) = u − ⅔u³ + ⅕u⁵, F(u) = F(u0) − (A/7)(t − t0). F′(u) = (1 − u²)² ≥ 0, so F is
//!   monotone on [0, 1] and the root is found by Newton's method safeguarded by bisection.
//! - Falling edge (paper eq. `p_dn`, explicit): ζ = [1 − (√(1 − ζ0^{2/7}) + (A/7)(t − t0))²]^{7/2}.
//! - Edge durations (paper): Δt_up = (7/A) F(u0), Δt_dn = (7/A)(1 − √(1 − ζ0^{2/7})).
//!
//! Every switch starts from the ζ the line has at that instant, so an edge cut short by
//! the next switch continues without a jump.

use crate::constants::*;

/// Throttle and line: the quantities that make up A (paper eq. for A).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pneumatics {
    /// Specific gas constant R_z, J/(kg·K).
    pub gas_constant_j_per_kg_k: f64,
    /// Absolute temperature T_k, K.
    pub temperature_k: f64,
    /// Empirical coefficient b, (kg·K/J)^½.
    pub efflux_b: f64,
    /// Empirical coefficient μ̃.
    pub efflux_mu: f64,
    /// Throttle cross-section S̃, m².
    pub throttle_area_m2: f64,
    /// Line volume V, m³.
    pub line_volume_m3: f64,
}

impl Default for Pneumatics {
    fn default() -> Self {
        Pneumatics {
            gas_constant_j_per_kg_k: GAS_CONSTANT_AIR_J_PER_KG_K,
            temperature_k: AIR_TEMPERATURE_K,
            efflux_b: EFFLUX_B_SQRT_KG_K_PER_J,
            efflux_mu: EFFLUX_MU,
            throttle_area_m2: THROTTLE_AREA_M2,
            line_volume_m3: LINE_VOLUME_M3,
        }
    }
}

impl Pneumatics {
    /// A = R_z √T_k b S̃ μ̃ / V, s⁻¹.
    pub fn rate_per_s(&self) -> f64 {
        self.gas_constant_j_per_kg_k
            * self.temperature_k.sqrt()
            * self.efflux_b
            * self.throttle_area_m2
            * self.efflux_mu
            / self.line_volume_m3
    }
}

/// F(u) = u − ⅔u³ + ⅕u⁵.
#[inline]
pub fn f_up(u: f64) -> f64 {
    let u2 = u * u;
    u * (1.0 + u2 * (-2.0 / 3.0 + 0.2 * u2))
}

/// u = √(1 − ζ^{2/7}).
#[inline]
pub fn u_from_zeta(zeta: f64) -> f64 {
    (1.0 - zeta.clamp(0.0, 1.0).powf(2.0 / 7.0)).max(0.0).sqrt()
}

/// ζ = (1 − u²)^{7/2}.
#[inline]
pub fn zeta_from_u(u: f64) -> f64 {
    let s = (1.0 - u * u).max(0.0);
    s * s * s * s.sqrt()
}

/// Solves F(u) = target for u ∈ [0, hi] (F monotone), starting from `guess`.
pub fn solve_f_up(target: f64, hi: f64, guess: f64) -> f64 {
    if target <= 0.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0, hi);
    let mut u = guess.clamp(lo, hi);
    for _ in 0..60 {
        let r = f_up(u) - target;
        if r == 0.0 {
            return u;
        }
        if r > 0.0 {
            hi = u;
        } else {
            lo = u;
        }
        let d = (1.0 - u * u).powi(2);
        let mut next = if d > 0.0 { u - r / d } else { 0.5 * (lo + hi) };
        if !(next > lo && next < hi) {
            next = 0.5 * (lo + hi);
        }
        if (next - u).abs() <= 4.0 * f64::EPSILON * u.max(f64::MIN_POSITIVE) {
            return next;
        }
        u = next;
    }
    u
}

/// Rising-edge duration from ζ0 to 1, s: (7/A) F(u0).
pub fn edge_up_s(a_per_s: f64, zeta0: f64) -> f64 {
    7.0 / a_per_s * f_up(u_from_zeta(zeta0))
}

/// Falling-edge duration from ζ0 to 0, s: (7/A)(1 − u0).
pub fn edge_dn_s(a_per_s: f64, zeta0: f64) -> f64 {
    7.0 / a_per_s * (1.0 - u_from_zeta(zeta0))
}

/// What a line is doing since its last switch.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Holding ζ.
    Hold,
    /// Rising towards ζ = 1: F(u) = f0 − (A/7)(t − t0).
    Rising { f0: f64, u0: f64 },
    /// Falling towards ζ = 0: u = u0 + (A/7)(t − t0).
    Falling { u0: f64 },
}

/// One pneumatic line's pressure, a streaming closed-form evaluator.
#[derive(Debug, Clone)]
pub struct Line {
    a_per_s: f64,
    p0_pa: f64,
    /// Time and ζ of the last switch.
    t0_s: f64,
    zeta0: f64,
    phase: Phase,
    /// Last u found on a rising edge (warm start for Newton).
    u_guess: f64,
    /// Commanded state: Some(true) = +p0, Some(false) = −p0, None = never commanded.
    commanded: Option<bool>,
    /// The current edge's breakpoints ([`Line::next_breakpoint`]): its end and its
    /// crossing of 0 Pa (∞: none), fixed from the switch on.
    breaks: [f64; 2],
}

impl Line {
    /// A line at gauge 0 (ζ = ½) at t = 0.
    pub fn new(a_per_s: f64, p0_pa: f64) -> Self {
        Line {
            a_per_s,
            p0_pa,
            t0_s: 0.0,
            zeta0: 0.5,
            phase: Phase::Hold,
            u_guess: 0.0,
            commanded: None,
            breaks: [f64::INFINITY; 2],
        }
    }

    /// The supply pressure p0, Pa.
    pub fn p0_pa(&self) -> f64 {
        self.p0_pa
    }

    /// The state last commanded (true = +p0).
    pub fn commanded(&self) -> Option<bool> {
        self.commanded
    }

    /// ζ at time t ≥ the last switch.
    pub fn zeta(&mut self, t_s: f64) -> f64 {
        let dt = (t_s - self.t0_s).max(0.0);
        match self.phase {
            Phase::Hold => self.zeta0,
            Phase::Rising { f0, u0 } => {
                let target = f0 - self.a_per_s / 7.0 * dt;
                if target <= 0.0 {
                    return 1.0;
                }
                let u = solve_f_up(target, u0, self.u_guess);
                self.u_guess = u;
                zeta_from_u(u)
            }
            Phase::Falling { u0 } => {
                let u = u0 + self.a_per_s / 7.0 * dt;
                if u >= 1.0 {
                    0.0
                } else {
                    zeta_from_u(u)
                }
            }
        }
    }

    /// Gauge pressure at t, Pa: 2 p0 (ζ − ½).
    pub fn pressure_pa(&mut self, t_s: f64) -> f64 {
        2.0 * self.p0_pa * (self.zeta(t_s) - 0.5)
    }

    /// Commands the line to +p0 (`high`) or −p0 at time t (≥ the previous switch).
    /// Repeating the current command changes nothing.
    pub fn command(&mut self, t_s: f64, high: bool) {
        if self.commanded == Some(high) {
            return;
        }
        let zeta = self.zeta(t_s);
        self.commanded = Some(high);
        self.t0_s = t_s;
        self.zeta0 = zeta;
        let u0 = u_from_zeta(zeta);
        self.u_guess = u0;
        self.phase = if high {
            if zeta >= 1.0 {
                Phase::Hold
            } else {
                Phase::Rising { f0: f_up(u0), u0 }
            }
        } else if zeta <= 0.0 {
            Phase::Hold
        } else {
            Phase::Falling { u0 }
        };
        self.breaks = self.edge_breakpoints();
    }

    /// The end of the current edge and its crossing of 0 Pa (∞ where there is none).
    fn edge_breakpoints(&self) -> [f64; 2] {
        let k = 7.0 / self.a_per_s;
        let u_half = u_from_zeta(0.5);
        let mut cands = [f64::INFINITY; 2];
        match self.phase {
            Phase::Hold => {}
            Phase::Rising { f0, .. } => {
                cands[0] = self.t0_s + k * f0;
                if self.zeta0 < 0.5 {
                    cands[1] = self.t0_s + k * (f0 - f_up(u_half));
                }
            }
            Phase::Falling { u0 } => {
                cands[0] = self.t0_s + k * (1.0 - u0);
                if self.zeta0 > 0.5 {
                    cands[1] = self.t0_s + k * (u_half - u0);
                }
            }
        }
        cands
    }

    /// Times after `after_s` where p(t) has a kink or a jump in a derivative that the
    /// integrator must land on: the end of the current edge and, when `gauge_zero` is
    /// set, the crossing of 0 Pa (where a valve's clamp to p ≤ 0 acts).
    pub fn next_breakpoint(&self, after_s: f64, gauge_zero: bool) -> Option<f64> {
        // Both are fixed at the switch (`edge_breakpoints`); the crossing counts only for
        // `gauge_zero`.
        let cands = [
            self.breaks[0],
            if gauge_zero {
                self.breaks[1]
            } else {
                f64::INFINITY
            },
        ];
        cands
            .into_iter()
            .filter(|&t| t > after_s && t.is_finite())
            .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.min(t))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a() -> f64 {
        Pneumatics::default().rate_per_s()
    }

    #[test]
    fn rate_constant_from_paper_values() {
        // 287·√298·0.155·0.8·(0.28 mm²)/(2261 mm³), with mm²/mm³ = 1e3 m⁻¹.
        let expected = 287.0 * 298f64.sqrt() * 0.155 * 0.8 * 0.28 / 2261.0 * 1e3;
        assert!((a() - expected).abs() < 1e-12 * expected);
        assert!(
            (a() - 76.0).abs() < 0.2,
            "A ≈ 76 s⁻¹ (docs/MODEL.md §\"Pneumatics\"), got {}",
            a()
        );
    }

    #[test]
    fn rising_edge_satisfies_the_ode() {
        // dζ/dt = A ζ^{2/7} √(ζ^{-2/7} − 1), checked by central differences.
        let mut line = Line::new(a(), 30e3);
        line.command(0.0, true);
        for i in 1..30 {
            let t = i as f64 * 1e-3;
            let e = 1e-7;
            let z = line.zeta(t);
            let dz = (line.zeta(t + e) - line.zeta(t - e)) / (2.0 * e);
            let rhs = a() * z.powf(2.0 / 7.0) * (z.powf(-2.0 / 7.0) - 1.0).sqrt();
            assert!(
                (dz - rhs).abs() < 1e-5 * rhs.abs().max(1.0),
                "t={t}: {dz} vs {rhs}"
            );
        }
    }

    #[test]
    fn falling_edge_satisfies_the_ode() {
        let mut line = Line::new(a(), 30e3);
        line.command(0.0, false);
        for i in 1..50 {
            let t = i as f64 * 1e-3;
            let e = 1e-7;
            let z = line.zeta(t);
            let dz = (line.zeta(t + e) - line.zeta(t - e)) / (2.0 * e);
            let rhs = -a() * z.powf(5.0 / 7.0) * (1.0 - z.powf(2.0 / 7.0)).sqrt();
            assert!(
                (dz - rhs).abs() < 1e-5 * rhs.abs().max(1.0),
                "t={t}: {dz} vs {rhs}"
            );
        }
    }

    #[test]
    fn edges_end_where_the_formulas_say() {
        let t_up = edge_up_s(a(), 0.5);
        let t_dn = edge_dn_s(a(), 0.5);
        let mut up = Line::new(a(), 30e3);
        up.command(0.0, true);
        assert!(up.zeta(t_up * (1.0 - 1e-6)) < 1.0 && up.zeta(t_up * (1.0 + 1e-9)) == 1.0);
        let mut dn = Line::new(a(), 30e3);
        dn.command(0.0, false);
        assert!(dn.zeta(t_dn * (1.0 - 1e-6)) > 0.0 && dn.zeta(t_dn * (1.0 + 1e-9)) == 0.0);
        assert_eq!(up.next_breakpoint(0.0, false), Some(t_up));
        // Full swings take longer than swings from vented.
        assert!(edge_up_s(a(), 0.0) > t_up && edge_dn_s(a(), 1.0) > t_dn);
        assert!((edge_dn_s(a(), 1.0) - 7.0 / a()).abs() < 1e-15);
    }

    #[test]
    fn interrupted_edges_are_continuous() {
        let mut line = Line::new(a(), 50e3);
        line.command(0.0, true);
        let t1 = 0.01; // mid-edge
        let before = line.pressure_pa(t1);
        line.command(t1, false);
        let after = line.pressure_pa(t1);
        assert!((before - after).abs() < 1e-9, "{before} vs {after}");
        let t2 = 0.02;
        let before = line.pressure_pa(t2);
        line.command(t2, true);
        assert!((before - line.pressure_pa(t2)).abs() < 1e-9);
        // Still monotone after the switch.
        assert!(line.pressure_pa(t2 + 1e-3) > before);
    }

    #[test]
    fn zero_crossing_breakpoint_is_at_zero_gauge() {
        let mut line = Line::new(a(), 50e3);
        line.command(0.0, false);
        let t_end = edge_dn_s(a(), 0.5);
        line.command(t_end + 0.01, true); // from ζ = 0
        let tz = line.next_breakpoint(t_end + 0.01, true).unwrap();
        assert!(
            line.pressure_pa(tz).abs() < 1e-6,
            "p at crossing {}",
            line.pressure_pa(tz)
        );
    }

    #[test]
    fn newton_solver_inverts_f_everywhere() {
        for i in 0..=100 {
            let u = i as f64 / 100.0;
            let got = solve_f_up(f_up(u), 1.0, 1.0 - u);
            // F′(1) = 0: near u = 1 only the residual is well conditioned.
            assert!(
                (f_up(got) - f_up(u)).abs() <= 4.0 * f64::EPSILON,
                "u={u} got {got}"
            );
            if u <= 0.9 {
                assert!((got - u).abs() < 1e-12, "u={u} got {got}");
            }
        }
    }
}
