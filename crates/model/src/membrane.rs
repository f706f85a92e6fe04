//! One membrane: the modal expansion of the clamped Kelvin–Voigt plate driven by its
//! line pressure (paper §"Membrane motion") and its volume flow (paper §"Volume flow rate").
//!
//! w(ξ, t) = Σ_n f_n(ξ) g_n(t) (paper eq. `expansion`) with, per mode,
//!   g̈ + 2β_n ġ + ω0n² g = −(L_n/(ρh)) p(t)   (paper eq. `Cauchy_eq`),
//!   β_n = η h² λ⁴/(24 R⁴ ρ) + γ/(2ρh), ω0n = √(D/(ρh)) (λ_n/R)², γ = R_hyd π R², D = Eh³/(12(1 − ν²)).
//! Each mode advances with the exact exponential integrator of [`crate::oscillator`]
//! over steps of at most `max_step_s`, split at the line's breakpoints (switches, edge
//! ends, and for valves the 0 Pa crossing where the clamp p ≤ 0 acts), so the quadratic
//! hold of p(t) only ever sees a smooth pressure.
//!
//! Flow (sign: positive when the membrane moves down and pushes fluid out): points with
//! w < −z0 lie on the channel bottom and get zero velocity; ξ0 solves w(ξ0) = −z0 (the
//! contact region is taken to be the disc ξ < ξ0, which holds while the deflection is
//! largest at the centre). Default (projected area): Q = −2πR² ∫_{ξ0}^1 ẇ ξ dξ, which is
//! exactly the rate of the displaced volume V = −2πR² ∫₀¹ max(w, −z0) ξ dξ. Option
//! `surface`: the paper's eq. `flowrate`, Q = −2πR ∫_{ξ0}^1 ẇ ξ √(R² + w_ξ²) dξ, whose
//! volume is then the running trapezoid integral of Q.
//!
//! The hot loop (`advance_to`, `flow_m3_s`) does no allocation: all state lives in
//! fixed arrays sized [`MAX_MODES`] and [`CHEB_LEN`].

use crate::{
    chebyshev::{clenshaw, clenshaw_t, clenshaw_with_derivative_t, u_of_xi, xi_of_u, CHEB_LEN},
    modes::{Mode, MAX_MODES},
    oscillator::Propagator,
    pneumatics::Line,
    pump::{FlowArea, Material, Membrane, ModelOptions},
    quadrature::GL8,
};
use std::f64::consts::PI;

/// Modal constants of one membrane.
#[derive(Debug, Clone, Copy, Default)]
pub struct ModeConstants {
    /// β_n, s⁻¹.
    pub beta_per_s: f64,
    /// ω0n, rad/s.
    pub omega0_rad_s: f64,
    /// −L_n/(ρh), m²/kg: the forcing per pascal.
    pub gain: f64,
}

/// Computes β_n, ω0n and the forcing gain for each mode.
pub fn mode_constants(
    mb: &Membrane,
    mat: &Material,
    opt: &ModelOptions,
    modes: &[Mode],
) -> Vec<ModeConstants> {
    let (r, h) = (mb.radius_m, mb.thickness_m);
    let nu2 = 1.0 - mat.poisson_ratio * mat.poisson_ratio;
    let d = mat.youngs_modulus_pa * h.powi(3) / (12.0 * nu2);
    let eta = if opt.viscous_poisson {
        mat.viscosity_pa_s / nu2
    } else {
        mat.viscosity_pa_s
    };
    let gamma = mb.r_hyd_pa_s_per_m3 * PI * r * r;
    let rho_h = mat.density_kg_m3 * h;
    modes
        .iter()
        .map(|m| {
            let l4 = m.lambda.powi(4);
            ModeConstants {
                beta_per_s: eta * h * h * l4 / (24.0 * r.powi(4) * mat.density_kg_m3)
                    + gamma / (2.0 * rho_h),
                omega0_rad_s: (d / rho_h).sqrt() * (m.lambda / r).powi(2),
                gain: -m.load_coefficient(opt.load) / rho_h,
            }
        })
        .collect()
}

/// Everything observable about a membrane at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MembraneState {
    /// Pressure acting on it (after the valve clamp), Pa.
    pub pressure_pa: f64,
    /// Line pressure before the clamp, Pa.
    pub line_pressure_pa: f64,
    /// Centre deflection w(0), m (negative = down).
    pub w_center_m: f64,
    /// Volume flow, m³/s (positive = pushed out).
    pub q_m3_s: f64,
    /// Displaced volume, m³ (its rate is `q_m3_s`).
    pub volume_m3: f64,
    /// Contact radius ξ0 (0 when not touching the channel bottom).
    pub contact_xi: f64,
}

/// The streaming model of one membrane and its pneumatic line.
#[derive(Debug, Clone)]
pub struct MembraneModel {
    radius_m: f64,
    channel_height_m: f64,
    clamp_positive: bool,
    flow_area: FlowArea,
    n: usize,
    consts: [ModeConstants; MAX_MODES],
    nominal: [Propagator; MAX_MODES],
    nominal_step_s: f64,
    g: [f64; MAX_MODES],
    v: [f64; MAX_MODES],
    center: [f64; MAX_MODES],
    integral: [f64; MAX_MODES],
    /// f_n and ∫_ξ¹ f_n s ds as series in u = 2ξ² − 1 (`even_len` terms).
    shape: [[f64; CHEB_LEN]; MAX_MODES],
    tail: [[f64; CHEB_LEN]; MAX_MODES],
    even_len: usize,
    /// f_n′ as series in 2ξ − 1 (`slope_len` terms; the surface option only).
    slope: [[f64; CHEB_LEN]; MAX_MODES],
    slope_len: usize,
    line: Line,
    t_s: f64,
    p_now: f64,
    contact_xi: f64,
    /// The contact radius as u0 = 2ξ0² − 1 (−1: no contact).
    contact_u: f64,
    /// Whether `contact_xi` and the tail sums belong to the current state.
    contact_fresh: bool,
    /// Σ v_n ∫_{ξ0}^1 f_n ξ dξ and Σ g_n ∫_{ξ0}^1 f_n ξ dξ at the current state.
    tail_v: f64,
    tail_g: f64,
    /// Whether `tail_g` belongs to the current state (the flow needs only `tail_v`, so a
    /// contact solve leaves `tail_g` to the first volume read).
    tail_g_fresh: bool,
    /// The last two contact radii (as u) with their times, for the Newton start.
    contact_history: [(f64, f64); 2],
    /// Line pressure (before the clamp) at `t_s`, Pa.
    line_p_now: f64,
    /// Running ∫Q dt for the surface option (trapezoid over the internal steps).
    surface_volume_m3: f64,
    q_last: f64,
    /// Steps that needed a propagator of their own (a breakpoint, the end of a call).
    fresh_propagators: u64,
}

impl MembraneModel {
    /// A membrane at rest at t = 0 with its line at 0 Pa.
    ///
    /// `clamp_positive`: replace positive pressure by 0 (valves, docs/MODEL.md §"Valves").
    /// `max_step_s`: the internal step (the output step or less; at most 1 ms is advised).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        mb: &Membrane,
        mat: &Material,
        opt: &ModelOptions,
        modes: &[Mode],
        channel_height_m: f64,
        a_per_s: f64,
        p0_pa: f64,
        clamp_positive: bool,
        max_step_s: f64,
    ) -> Self {
        let n = opt.modes.min(modes.len()).min(MAX_MODES);
        let list = mode_constants(mb, mat, opt, &modes[..n]);
        let mut consts = [ModeConstants::default(); MAX_MODES];
        let mut nominal = [Propagator::default(); MAX_MODES];
        let mut center = [0.0; MAX_MODES];
        let mut integral = [0.0; MAX_MODES];
        let mut shape = [[0.0; CHEB_LEN]; MAX_MODES];
        let mut slope = [[0.0; CHEB_LEN]; MAX_MODES];
        let mut tail = [[0.0; CHEB_LEN]; MAX_MODES];
        let (mut even_len, mut slope_len) = (1, 1);
        for i in 0..n {
            consts[i] = list[i];
            nominal[i] = Propagator::new(
                list[i].beta_per_s,
                list[i].omega0_rad_s,
                list[i].gain,
                max_step_s,
            );
            center[i] = modes[i].center;
            integral[i] = modes[i].integral;
            shape[i] = modes[i].shape.coeffs;
            slope[i] = modes[i].slope.coeffs;
            tail[i] = modes[i].tail_integral.coeffs;
            even_len = even_len
                .max(modes[i].shape.len)
                .max(modes[i].tail_integral.len);
            slope_len = slope_len.max(modes[i].slope.len);
        }
        MembraneModel {
            radius_m: mb.radius_m,
            channel_height_m,
            clamp_positive,
            flow_area: opt.flow_area,
            n,
            consts,
            nominal,
            nominal_step_s: max_step_s,
            g: [0.0; MAX_MODES],
            v: [0.0; MAX_MODES],
            center,
            integral,
            shape,
            tail,
            even_len,
            slope,
            slope_len,
            line: Line::new(a_per_s, p0_pa),
            t_s: 0.0,
            p_now: 0.0,
            contact_xi: 0.0,
            contact_u: -1.0,
            contact_fresh: true,
            tail_v: 0.0,
            tail_g: 0.0,
            tail_g_fresh: true,
            contact_history: [(f64::NAN, 0.0); 2],
            line_p_now: 0.0,
            surface_volume_m3: 0.0,
            q_last: 0.0,
            fresh_propagators: 0,
        }
    }

    /// The modal constants in use.
    pub fn constants(&self) -> &[ModeConstants] {
        &self.consts[..self.n]
    }

    /// Current time, s.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Moves the clock of a membrane that was never commanded (at rest, its line at 0 Pa)
    /// to `t_s`: the same membrane built at a later time origin. A commanded membrane is
    /// left as it is.
    pub fn start_at(&mut self, t_s: f64) {
        if self.line.commanded().is_none() && t_s.is_finite() {
            self.t_s = t_s;
            self.contact_history = [(f64::NAN, 0.0); 2];
        }
    }

    /// Modal amplitudes g_n, m.
    pub fn amplitudes(&self) -> &[f64] {
        &self.g[..self.n]
    }

    /// The line, e.g. for its commanded state.
    pub fn line(&self) -> &Line {
        &self.line
    }

    fn applied(&self, p: f64) -> f64 {
        if self.clamp_positive {
            p.min(0.0)
        } else {
            p
        }
    }

    /// Commands the line to +p0 (`high`) or −p0 now.
    pub fn command(&mut self, high: bool) {
        self.line.command(self.t_s, high);
    }

    /// Mode steps that needed a propagator of their own, so far (a line breakpoint or the
    /// end of a call falls inside a nominal step; the cost of a step is then ~10×).
    pub fn fresh_propagators(&self) -> u64 {
        self.fresh_propagators
    }

    /// Advances to `t_end_s` (no-op if not later than now).
    pub fn advance_to(&mut self, t_end_s: f64) {
        let h_nom = self.nominal_step_s;
        // Differences below this are rounding of t, not time: 1e-9 h (ps), or 2 ulp of t,
        // which grows with t (2.3e-13 s at 512 s, 3.9e-11 s after a day).
        let tol = 1e-9 * h_nom + 2.0 * f64::EPSILON * t_end_s.abs();
        while self.t_s < t_end_s {
            let mut next = self.t_s + h_nom;
            if next > t_end_s || t_end_s - next < tol {
                next = t_end_s;
            }
            if let Some(b) = self.line.next_breakpoint(self.t_s, self.clamp_positive) {
                if b < next {
                    next = b;
                }
            }
            let h = next - self.t_s;
            let pm = self.line.pressure_pa(self.t_s + 0.5 * h);
            let p1 = self.line.pressure_pa(next);
            let p = [self.p_now, self.applied(pm), self.applied(p1)];
            // Steps that differ from the nominal one only by rounding of t reuse its
            // propagator. With 1e-9 h alone, a 10 kHz run recomputed it at nearly every
            // step after 512 s of run time and its CPU cost grew fivefold (issue 13).
            let exact = (h - h_nom).abs() <= tol;
            for i in 0..self.n {
                let (g, v) = if exact {
                    self.nominal[i].step(self.g[i], self.v[i], p)
                } else {
                    let c = &self.consts[i];
                    self.fresh_propagators += 1;
                    Propagator::new(c.beta_per_s, c.omega0_rad_s, c.gain, h)
                        .step(self.g[i], self.v[i], p)
                };
                self.g[i] = g;
                self.v[i] = v;
            }
            self.t_s = next;
            self.p_now = p[2];
            self.line_p_now = p1;
            self.contact_fresh = false;
            if self.flow_area == FlowArea::Surface {
                let q = self.flow_m3_s();
                self.surface_volume_m3 += 0.5 * h * (q + self.q_last);
                self.q_last = q;
            }
        }
    }

    /// w(0), m.
    pub fn w_center_m(&self) -> f64 {
        (0..self.n).map(|i| self.g[i] * self.center[i]).sum()
    }

    fn combine(
        &self,
        weights: &[f64; MAX_MODES],
        table: &[[f64; CHEB_LEN]; MAX_MODES],
        len: usize,
        out: &mut [f64; CHEB_LEN],
    ) {
        out[..len].fill(0.0);
        for i in 0..self.n {
            let wi = weights[i];
            for (o, c) in out[..len].iter_mut().zip(table[i][..len].iter()) {
                *o += wi * c;
            }
        }
    }

    /// Finds the contact radius ξ0 (0 if the centre is above the channel bottom) and the
    /// tail sums Σ v_n T_n(ξ0), Σ g_n T_n(ξ0) with T_n(ξ) = ∫_ξ¹ f_n s ds, once per state.
    fn update_contact(&mut self) -> f64 {
        if self.contact_fresh {
            return self.contact_xi;
        }
        self.contact_fresh = true;
        let z0 = self.channel_height_m;
        let n = self.n;
        if self.w_center_m() >= -z0 {
            self.contact_xi = 0.0;
            self.contact_u = -1.0;
            self.contact_history = [(f64::NAN, 0.0); 2];
            self.tail_v = (0..n).map(|i| self.v[i] * self.integral[i]).sum();
            self.tail_g = (0..n).map(|i| self.g[i] * self.integral[i]).sum();
            self.tail_g_fresh = true;
            return 0.0;
        }
        // One pass over the tables: w and the velocity's tail series, in u = 2ξ² − 1 (the
        // deflection's tail series waits for a volume read: `tail_g`).
        let len = self.even_len;
        let mut cw = [0.0; CHEB_LEN];
        let mut ctv = [0.0; CHEB_LEN];
        for i in 0..n {
            let (gi, vi) = (self.g[i], self.v[i]);
            let (shape, tail) = (&self.shape[i][..len], &self.tail[i][..len]);
            for ((w, tv), (&s, &t)) in cw[..len]
                .iter_mut()
                .zip(ctv[..len].iter_mut())
                .zip(shape.iter().zip(tail.iter()))
            {
                *w += gi * s;
                *tv += vi * t;
            }
        }
        // r(u) = w(u) + z0: r(−1) < 0 (centre), r(1) = z0 > 0 (rim). Newton safeguarded by
        // bisection, started from the last radius extrapolated linearly in time.
        let [(x0, t0), (x1, t1)] = self.contact_history;
        let mut x = if x1.is_nan() {
            -0.5
        } else if !x0.is_nan() && t1 > t0 {
            (x1 + (x1 - x0) * (self.t_s - t1) / (t1 - t0)).clamp(-1.0 + 1e-9, 1.0 - 1e-9)
        } else {
            x1
        };
        let (mut lo, mut hi) = (-1.0, 1.0);
        for _ in 0..60 {
            let (w, d) = clenshaw_with_derivative_t(&cw[..len], x);
            let r = w + z0;
            // |r| at the rounding level of w: ξ0 is then known to ~1e-12.
            if r.abs() <= 1e-12 * z0 {
                break;
            }
            if r < 0.0 {
                lo = x;
            } else {
                hi = x;
            }
            let newton = x - r / d;
            if newton > lo && newton < hi {
                // Quadratic convergence: after a step below 1e-7 the error is ~1e-13.
                let small = (newton - x).abs() < 1e-7;
                x = newton;
                if small {
                    break;
                }
            } else {
                x = 0.5 * (lo + hi);
                if hi - lo <= 1e-13 {
                    break;
                }
            }
        }
        self.contact_u = x;
        self.contact_xi = xi_of_u(x);
        self.contact_history = [self.contact_history[1], (x, self.t_s)];
        self.tail_v = clenshaw_t(&ctv[..len], x);
        self.tail_g_fresh = false;
        self.contact_xi
    }

    /// Σ g_n ∫_{ξ0}^1 f_n ξ dξ at the current state (after [`Self::update_contact`]).
    fn tail_g(&mut self) -> f64 {
        self.update_contact();
        if !self.tail_g_fresh {
            let len = self.even_len;
            let mut ctg = [0.0; CHEB_LEN];
            for i in 0..self.n {
                let gi = self.g[i];
                for (tg, &t) in ctg[..len].iter_mut().zip(self.tail[i][..len].iter()) {
                    *tg += gi * t;
                }
            }
            self.tail_g = clenshaw_t(&ctg[..len], self.contact_u);
            self.tail_g_fresh = true;
        }
        self.tail_g
    }

    /// Volume flow Q_m at the current time, m³/s (positive = pushed out of the membrane's
    /// section of the channel).
    pub fn flow_m3_s(&mut self) -> f64 {
        let xi0 = self.update_contact();
        let r = self.radius_m;
        match self.flow_area {
            FlowArea::Projected => -2.0 * PI * r * r * self.tail_v,
            FlowArea::Surface => {
                let mut cv = [0.0; CHEB_LEN];
                let mut cs = [0.0; CHEB_LEN];
                let (g, v) = (self.g, self.v);
                let (le, ls) = (self.even_len, self.slope_len);
                self.combine(&v, &self.shape, le, &mut cv);
                self.combine(&g, &self.slope, ls, &mut cs);
                let panels = 3;
                let width = (1.0 - xi0) / panels as f64;
                let mut s = 0.0;
                for p in 0..panels {
                    let a = xi0 + p as f64 * width;
                    for (node, wt) in GL8 {
                        let xi = a + 0.5 * width * (node + 1.0);
                        let wdot = clenshaw_t(&cv[..le], u_of_xi(xi));
                        let wxi = clenshaw(&cs[..ls], xi);
                        s += wt * wdot * xi * (r * r + wxi * wxi).sqrt();
                    }
                }
                -2.0 * PI * r * 0.5 * width * s
            }
        }
    }

    /// Displaced volume, m³: −2πR² ∫₀¹ max(w, −z0) ξ dξ (projected area), or the running
    /// integral of Q (surface option).
    pub fn volume_m3(&mut self) -> f64 {
        if self.flow_area == FlowArea::Surface {
            return self.surface_volume_m3;
        }
        let tail_g = self.tail_g();
        let r = self.radius_m;
        // ξ0² = (u0 + 1)/2, exactly from u0 (0 without contact).
        let xi0_sq = 0.5 * (self.contact_u + 1.0);
        let s = tail_g - self.channel_height_m * 0.5 * xi0_sq;
        -2.0 * PI * r * r * s
    }

    /// Everything observable now.
    pub fn state(&mut self) -> MembraneState {
        let line_pressure_pa = self.line_p_now;
        let q = self.flow_m3_s();
        MembraneState {
            pressure_pa: self.applied(line_pressure_pa),
            line_pressure_pa,
            w_center_m: self.w_center_m(),
            q_m3_s: q,
            volume_m3: self.volume_m3(),
            contact_xi: self.contact_xi,
        }
    }
}
