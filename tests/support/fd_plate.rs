//! Independent finite-difference reference solver for the axisymmetric,
//! viscoelastic (Kelvin–Voigt), clamped circular plate
//!
//! ```text
//!   (D/R⁴) ∇⁴w + (η_eff h³/(12 R⁴)) ∇⁴ẇ + ρ h ẅ = −p(t) − γ ẇ ,
//!   ∇⁴ = L², L = (1/ξ) d/dξ (ξ d/dξ),  ξ = r/R ∈ [0, 1],
//!   D = E h³ / (12 (1−ν²)),  η_eff = η  or  η/(1−ν²) (`viscous_poisson`),
//!   w(1) = w'(1) = 0 (clamped),  w'(0) = 0 (regular centre),  w = ẇ = 0 at t = 0.
//! ```
//!
//! It deliberately uses *no* Bessel functions and *no* eigenfunction
//! expansion, so that it can serve as an independent check of a modal solver.
//!
//! # Space discretisation
//!
//! Uniform vertex grid ξ_i = i·Δ, Δ = 1/N, i = 0..N. The unknowns are
//! w_0..w_{N−1}; w_N = 0 is the clamped Dirichlet condition.
//!
//! * `L` is discretised in conservative (finite-volume) flux form,
//!   `(L w)_i = [ξ_{i+½}(w_{i+1}−w_i) − ξ_{i−½}(w_i−w_{i−1})] / (ξ_i Δ²)`.
//!   At the centre the control volume is the disc ξ < Δ/2 whose inner flux is
//!   zero (ξ_{−½} = 0 is the regularity condition w'(0) = 0), giving
//!   `(L w)_0 = 4 (w_1 − w_0)/Δ²`, i.e. the exact limit L w(0) = 2 w''(0) of
//!   the symmetric extension w(−ξ) = w(ξ). No division by ξ = 0 ever occurs.
//! * ∇⁴ is L applied twice: u = L w on nodes 0..N, then ∇⁴w = L u on nodes
//!   0..N−1. Evaluating u_N needs one ghost value w_{N+1}; the clamped slope
//!   condition w'(1) = 0 with a central difference gives w_{N+1} = w_{N−1}
//!   (so u_N = 2 w_{N−1}/Δ² ≈ w''(1), which is exact for L at a clamped edge).
//! * With the control-volume "mass" weights M_0 = Δ²/8, M_i = ξ_i Δ, the matrix
//!   S = M·B (B the discrete ∇⁴) is symmetric positive definite and
//!   pentadiagonal: S = K M⁻¹ K + (2 ξ_{N−½}/Δ³) e_{N−1} e_{N−1}ᵀ with K the
//!   flux stiffness matrix. Hence every discrete mode is a damped oscillator
//!   with real positive stiffness and damping, like the continuous problem.
//!   The scheme is second-order accurate (verified in the self-tests: the
//!   error drops 4× when N doubles); the clamped ghost point has an O(Δ³)
//!   local error which, as usual for biharmonic problems, still yields global
//!   O(Δ²) convergence.
//! * Volume and flow use the trapezoid rule on ξ·w (resp. ξ·ẇ); its
//!   Euler–Maclaurin expansion only contains even powers of Δ, so Richardson
//!   extrapolation in N stays valid.
//!
//! # Time integration
//!
//! The semi-discrete system is the first-order system for y = (w, v = ẇ)
//! (inertia is kept): `m M v̇ = −c_D S w − c_η S v − γ M v − p(t) M 1`, with
//! `m = ρh`, `c_D = D/R⁴`, `c_η = η_eff h³/(12R⁴)`.
//! It is extremely stiff (fast real roots ~ −1e7…−1e17 s⁻¹ next to slow roots
//! ~ −30 s⁻¹), so an **L-stable, stiffly accurate** integrator is used:
//! TR-BDF2 (Bank et al. 1985; Hosea & Shampine 1996) with γ = 2 − √2,
//! second order. With this γ both implicit stages use the same matrix
//! `I − (γ/2)Δt A`, so there is one factorisation per step size. L-stability
//! (R(∞) = 0) annihilates the unresolved fast components in a single step
//! instead of letting them ring as the trapezoid rule would.
//!
//! Each implicit stage `(I − θA) y = r` (θ = γΔt/2) is reduced by eliminating
//! w = r_w + θ v to a single SPD pentadiagonal system
//! `[(m + θγ) M + (θ c_η + θ² c_D) S] v = m M r_v − θ c_D S r_w`, solved by a
//! banded LDLᵀ factorisation (no pivoting needed because the matrix is SPD).
//! Only products with S (never M⁻¹S) appear, so there is no ill-conditioned
//! explicit evaluation of the stiff operator.
//!
//! The integrator lands exactly on every output time and every breakpoint
//! (kinks of p), splitting each interval between such times into equal
//! sub-steps of at most `dt_max`. Because TR-BDF2 is a one-step method and the
//! forcing is smooth within each step, the global time error has a regular
//! expansion C·Δt² + O(Δt³), which `simulate_extrapolated` removes by
//! Richardson extrapolation together with the O(Δ²) spatial error.
#![allow(dead_code, clippy::needless_range_loop, clippy::too_many_arguments)]

/// Physical parameters (SI units).
#[derive(Debug, Clone)]
pub struct PlateParams {
    pub radius_m: f64,
    pub thickness_m: f64,
    pub youngs_modulus_pa: f64,
    pub poisson_ratio: f64,
    pub viscosity_pa_s: f64,
    pub density_kg_m3: f64,
    /// γ in the PDE (Pa·s/m), e.g. R_hyd · π R².
    pub damping_pa_s_per_m: f64,
    /// If set, η_eff = η/(1−ν²) instead of η.
    pub viscous_poisson: bool,
}

/// One output sample.
#[derive(Debug, Clone, Copy)]
pub struct FdSample {
    pub t_s: f64,
    /// Centre deflection w(0, t) (negative when pushed down by p > 0).
    pub w_center_m: f64,
    /// Displaced volume V = −2πR² ∫₀¹ w ξ dξ.
    pub volume_m3: f64,
    /// Flow Q = dV/dt = −2πR² ∫₀¹ ẇ ξ dξ, computed from the velocity state.
    pub q_m3_s: f64,
}

impl PlateParams {
    /// Flexural rigidity D = E h³ / (12 (1−ν²)).
    pub fn flexural_rigidity(&self) -> f64 {
        let h = self.thickness_m;
        self.youngs_modulus_pa * h * h * h
            / (12.0 * (1.0 - self.poisson_ratio * self.poisson_ratio))
    }
    /// Effective viscosity entering the bending-rate term.
    pub fn eta_eff(&self) -> f64 {
        if self.viscous_poisson {
            self.viscosity_pa_s / (1.0 - self.poisson_ratio * self.poisson_ratio)
        } else {
            self.viscosity_pa_s
        }
    }
}

/// Symmetric pentadiagonal matrix (main, first and second super-diagonals).
#[derive(Clone)]
struct Penta {
    d0: Vec<f64>,
    d1: Vec<f64>,
    d2: Vec<f64>,
}

impl Penta {
    fn mul(&self, x: &[f64], y: &mut [f64]) {
        let n = x.len();
        for i in 0..n {
            let mut s = self.d0[i] * x[i];
            if i + 1 < n {
                s += self.d1[i] * x[i + 1];
            }
            if i + 2 < n {
                s += self.d2[i] * x[i + 2];
            }
            if i >= 1 {
                s += self.d1[i - 1] * x[i - 1];
            }
            if i >= 2 {
                s += self.d2[i - 2] * x[i - 2];
            }
            y[i] = s;
        }
    }
}

/// Banded LDLᵀ factorisation of an SPD pentadiagonal matrix.
struct PentaLdl {
    d: Vec<f64>,
    l1: Vec<f64>,
    l2: Vec<f64>,
}

impl PentaLdl {
    fn factor(a: &Penta) -> Self {
        let n = a.d0.len();
        let mut d = vec![0.0; n];
        let mut l1 = vec![0.0; n];
        let mut l2 = vec![0.0; n];
        for i in 0..n {
            let mut di = a.d0[i];
            if i >= 1 {
                di -= l1[i - 1] * l1[i - 1] * d[i - 1];
            }
            if i >= 2 {
                di -= l2[i - 2] * l2[i - 2] * d[i - 2];
            }
            assert!(di > 0.0, "fd_plate: matrix not positive definite");
            d[i] = di;
            if i + 1 < n {
                let mut s = a.d1[i];
                if i >= 1 {
                    s -= l2[i - 1] * l1[i - 1] * d[i - 1];
                }
                l1[i] = s / di;
            }
            if i + 2 < n {
                l2[i] = a.d2[i] / di;
            }
        }
        PentaLdl { d, l1, l2 }
    }

    fn solve(&self, b: &mut [f64]) {
        let n = b.len();
        for i in 0..n {
            let mut s = b[i];
            if i >= 1 {
                s -= self.l1[i - 1] * b[i - 1];
            }
            if i >= 2 {
                s -= self.l2[i - 2] * b[i - 2];
            }
            b[i] = s;
        }
        for i in 0..n {
            b[i] /= self.d[i];
        }
        for i in (0..n).rev() {
            let mut s = b[i];
            if i + 1 < n {
                s -= self.l1[i] * b[i + 1];
            }
            if i + 2 < n {
                s -= self.l2[i] * b[i + 2];
            }
            b[i] = s;
        }
    }
}

/// The spatial discretisation: grid, mass weights and S = M·∇⁴_h.
struct Grid {
    n: usize,
    dx: f64,
    /// Control-volume weights M_i (M_0 = Δ²/8, M_i = ξ_i Δ).
    mass: Vec<f64>,
    /// Trapezoid weights for ∫₀¹ f ξ dξ (including the factor ξ_i).
    quad: Vec<f64>,
    s: Penta,
}

impl Grid {
    fn new(n_cells: usize) -> Self {
        assert!(n_cells >= 4, "fd_plate: need at least 4 radial cells");
        let n = n_cells;
        let dx = 1.0 / n as f64;
        let xi = |i: usize| i as f64 * dx;
        let mut mass = vec![0.0; n];
        mass[0] = dx * dx / 8.0;
        for (i, m) in mass.iter_mut().enumerate().skip(1) {
            *m = xi(i) * dx;
        }
        let mut quad = vec![0.0; n];
        for (i, q) in quad.iter_mut().enumerate().skip(1) {
            *q = xi(i) * dx; // trapezoid: endpoints contribute 0 (ξ=0 and w(1)=0)
        }
        // Build S column by column from the operator (only rows j-2..=j+2 are
        // non-zero); this keeps the matrix literally identical to the stencil
        // described in the module docs.
        let mut d0 = vec![0.0; n];
        let mut d1 = vec![0.0; n];
        let mut d2 = vec![0.0; n];
        let mut e = vec![0.0; n];
        for j in 0..n {
            e[j] = 1.0;
            for i in j.saturating_sub(2)..=(j + 2).min(n - 1) {
                let sij = mass[i] * bih_row(&e, i, dx);
                if i == j {
                    d0[j] = sij;
                } else if i == j + 1 {
                    d1[j] = sij; // S[j+1][j] == S[j][j+1] by symmetry
                } else if i == j + 2 {
                    d2[j] = sij;
                } else if i + 1 == j {
                    // S[j-1][j] must equal S[j][j-1] (= d1[j-1]) — check symmetry.
                    debug_assert!((sij - d1[i]).abs() <= 1e-9 * sij.abs().max(d1[i].abs()));
                } else if i + 2 == j {
                    debug_assert!((sij - d2[i]).abs() <= 1e-9 * sij.abs().max(d2[i].abs()));
                }
            }
            e[j] = 0.0;
        }
        Grid {
            n,
            dx,
            mass,
            quad,
            s: Penta { d0, d1, d2 },
        }
    }
}

/// w_k with the symmetric extension w_{−k} = w_k, the clamped value w_N = 0
/// and the clamped ghost w_{N+1} = w_{N−1}.
#[inline]
fn w_ext(w: &[f64], k: isize) -> f64 {
    let n = w.len() as isize;
    let k = k.abs();
    if k < n {
        w[k as usize]
    } else if k == n {
        0.0
    } else if k == n + 1 {
        w[(n - 1) as usize]
    } else {
        unreachable!("stencil out of range")
    }
}

/// (L w)_i for i = 0..=N (flux form; centre limit 4(w_1−w_0)/Δ²).
#[inline]
fn lap_at(w: &[f64], i: isize, dx: f64) -> f64 {
    let i = i.abs(); // u is even as well
    if i == 0 {
        return 4.0 * (w_ext(w, 1) - w_ext(w, 0)) / (dx * dx);
    }
    let fi = i as f64;
    let (wm, w0, wp) = (w_ext(w, i - 1), w_ext(w, i), w_ext(w, i + 1));
    ((fi + 0.5) * (wp - w0) - (fi - 0.5) * (w0 - wm)) / (fi * dx * dx)
}

/// (∇⁴_h w)_i = (L u)_i with u = L w, for i = 0..N−1.
fn bih_row(w: &[f64], i: usize, dx: f64) -> f64 {
    let ii = i as isize;
    if i == 0 {
        return 4.0 * (lap_at(w, 1, dx) - lap_at(w, 0, dx)) / (dx * dx);
    }
    let fi = i as f64;
    let (um, u0, up) = (
        lap_at(w, ii - 1, dx),
        lap_at(w, ii, dx),
        lap_at(w, ii + 1, dx),
    );
    ((fi + 0.5) * (up - u0) - (fi - 0.5) * (u0 - um)) / (fi * dx * dx)
}

/// TR-BDF2 constants.
const GAMMA: f64 = 2.0 - std::f64::consts::SQRT_2;

/// Build the list of times the integrator must land on: all output times
/// k·dt_out (k = 1..=n_out) and all breakpoints in (0, t_last). Returns
/// (time, Some(output index) | None).
fn landing_times(breakpoints: &[f64], n_out: usize, dt_out: f64) -> Vec<(f64, Option<usize>)> {
    let t_last = n_out as f64 * dt_out;
    let tol = 1e-9 * dt_out;
    let mut ev: Vec<(f64, Option<usize>)> =
        (1..=n_out).map(|k| (k as f64 * dt_out, Some(k))).collect();
    let mut bps: Vec<f64> = breakpoints
        .iter()
        .copied()
        .filter(|b| b.is_finite() && *b > tol && *b < t_last - tol)
        .collect();
    bps.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let mut last_bp = f64::NEG_INFINITY;
    for b in bps {
        let k = (b / dt_out).round();
        if (b - k * dt_out).abs() <= tol || b - last_bp <= tol {
            continue; // coincides with an output time or a previous breakpoint
        }
        last_bp = b;
        ev.push((b, None));
    }
    ev.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
    ev
}

/// Core integrator. `refine` multiplies the number of sub-steps in every
/// interval (refine = 2 gives exactly halved steps, as Richardson needs).
fn simulate_impl(
    params: &PlateParams,
    pressure_pa: &dyn Fn(f64) -> f64,
    breakpoints_s: &[f64],
    t_end_s: f64,
    dt_out_s: f64,
    dt_max_s: f64,
    n_radial: usize,
    refine: usize,
) -> Vec<FdSample> {
    assert!(dt_out_s > 0.0 && dt_max_s > 0.0 && t_end_s >= 0.0);
    let g = Grid::new(n_radial);
    let n = g.n;
    let r = params.radius_m;
    let r4 = r * r * r * r;
    let h = params.thickness_m;
    let m = params.density_kg_m3 * h;
    let c_d = params.flexural_rigidity() / r4;
    let c_eta = params.eta_eff() * h * h * h / (12.0 * r4);
    let gam = params.damping_pa_s_per_m;
    let vol_fac = -2.0 * std::f64::consts::PI * r * r;

    let n_out = (t_end_s / dt_out_s + 1e-9).floor() as usize;
    let events = landing_times(breakpoints_s, n_out, dt_out_s);

    let mut w = vec![0.0; n];
    let mut v = vec![0.0; n];
    let mut wg = vec![0.0; n];
    let mut vg = vec![0.0; n];
    let mut tmp = vec![0.0; n];
    let mut sx = vec![0.0; n];
    let mut rw = vec![0.0; n];

    let sample = |t: f64, w: &[f64], v: &[f64]| {
        let mut vw = 0.0;
        let mut vq = 0.0;
        for i in 0..n {
            vw += g.quad[i] * w[i];
            vq += g.quad[i] * v[i];
        }
        FdSample {
            t_s: t,
            w_center_m: w[0],
            volume_m3: vol_fac * vw,
            q_m3_s: vol_fac * vq,
        }
    };

    let mut out = Vec::with_capacity(n_out + 1);
    out.push(sample(0.0, &w, &v));

    let a_c = 1.0 / (GAMMA * (2.0 - GAMMA));
    let b_c = (1.0 - GAMMA) * (1.0 - GAMMA) / (GAMMA * (2.0 - GAMMA));

    let mut cached: Option<(f64, PentaLdl)> = None;
    let mut t = 0.0;
    for &(t_target, out_idx) in &events {
        let span = t_target - t;
        if span > 0.0 {
            let n_sub = refine * ((span / dt_max_s - 1e-9).ceil().max(1.0) as usize);
            let dt = span / n_sub as f64;
            let theta = 0.5 * GAMMA * dt;
            if cached.as_ref().is_none_or(|(d, _)| *d != dt) {
                let am = m + theta * gam;
                let bs = theta * c_eta + theta * theta * c_d;
                let mat = Penta {
                    d0: (0..n).map(|i| am * g.mass[i] + bs * g.s.d0[i]).collect(),
                    d1: g.s.d1.iter().map(|x| bs * x).collect(),
                    d2: g.s.d2.iter().map(|x| bs * x).collect(),
                };
                cached = Some((dt, PentaLdl::factor(&mat)));
            }
            let ldl = &cached.as_ref().unwrap().1;
            for j in 0..n_sub {
                let t0 = t + j as f64 * dt;
                let t1 = if j + 1 == n_sub {
                    t_target
                } else {
                    t + (j + 1) as f64 * dt
                };
                let p0 = pressure_pa(t0);
                let pg = pressure_pa(t0 + GAMMA * dt);
                let p1 = pressure_pa(t1);

                // Stage 1 (trapezoid to t0 + γΔt):
                // r_w = w + θv, r_v = v + θ F_v(t0) − θ p_g/m;
                // rhs = m M v − θ S(2 c_D w + (c_η + θ c_D) v) − θ γ M v − θ (p0+pg) M1.
                for i in 0..n {
                    tmp[i] = 2.0 * c_d * w[i] + (c_eta + theta * c_d) * v[i];
                }
                g.s.mul(&tmp, &mut sx);
                for i in 0..n {
                    rw[i] = w[i] + theta * v[i];
                    vg[i] = (m - theta * gam) * g.mass[i] * v[i]
                        - theta * sx[i]
                        - theta * (p0 + pg) * g.mass[i];
                }
                ldl.solve(&mut vg);
                for i in 0..n {
                    wg[i] = rw[i] + theta * vg[i];
                }

                // Stage 2 (BDF2 to t1): r = a y_g − b y_n + θ f(t1).
                for i in 0..n {
                    rw[i] = a_c * wg[i] - b_c * w[i];
                }
                g.s.mul(&rw, &mut sx);
                for i in 0..n {
                    let rv = a_c * vg[i] - b_c * v[i];
                    v[i] = m * g.mass[i] * rv - theta * p1 * g.mass[i] - theta * c_d * sx[i];
                }
                ldl.solve(&mut v);
                for i in 0..n {
                    w[i] = rw[i] + theta * v[i];
                }
            }
            t = t_target;
        }
        if out_idx.is_some() {
            out.push(sample(t_target, &w, &v));
        }
    }
    out
}

/// Integrate from t = 0 to t_end with output every dt_out (outputs at
/// k·dt_out, k = 0..=n, n = ⌊t_end/dt_out⌋), using `n_radial` grid cells and
/// TR-BDF2 steps of at most `dt_max` (the integrator also lands exactly on
/// every time in `breakpoints_s`). Accuracy: O(Δξ²) + O(Δt²).
pub fn simulate(
    params: &PlateParams,
    pressure_pa: &dyn Fn(f64) -> f64,
    breakpoints_s: &[f64],
    t_end_s: f64,
    dt_out_s: f64,
    dt_max_s: f64,
    n_radial: usize,
) -> Vec<FdSample> {
    simulate_impl(
        params,
        pressure_pa,
        breakpoints_s,
        t_end_s,
        dt_out_s,
        dt_max_s,
        n_radial,
        1,
    )
}

/// Same as [`simulate`], Richardson-extrapolated in space and time.
///
/// With S(N, k) the result on N cells with the step sequence refined k times,
/// and the error model  e = a Δξ² + b Δt² + (higher order),
///
/// ```text
///   X ≈ S(2N,2) + [S(2N,2) − S(2N,1)]/3 + [S(2N,1) − S(N,1)]/3
/// ```
///
/// cancels both leading terms (three runs, cost ≈ 7× a single run at N).
/// The remaining error is O(Δξ³..Δξ⁴) + O(Δt³) + O(Δξ²Δt²).
pub fn simulate_extrapolated(
    params: &PlateParams,
    pressure_pa: &dyn Fn(f64) -> f64,
    breakpoints_s: &[f64],
    t_end_s: f64,
    dt_out_s: f64,
    dt_max_s: f64,
    n_radial: usize,
) -> Vec<FdSample> {
    let a = simulate_impl(
        params,
        pressure_pa,
        breakpoints_s,
        t_end_s,
        dt_out_s,
        dt_max_s,
        n_radial,
        1,
    );
    let b = simulate_impl(
        params,
        pressure_pa,
        breakpoints_s,
        t_end_s,
        dt_out_s,
        dt_max_s,
        2 * n_radial,
        1,
    );
    let c = simulate_impl(
        params,
        pressure_pa,
        breakpoints_s,
        t_end_s,
        dt_out_s,
        dt_max_s,
        2 * n_radial,
        2,
    );
    let comb = |x: f64, y: f64, z: f64| z + (z - y) / 3.0 + (y - x) / 3.0;
    a.iter()
        .zip(&b)
        .zip(&c)
        .map(|((x, y), z)| FdSample {
            t_s: z.t_s,
            w_center_m: comb(x.w_center_m, y.w_center_m, z.w_center_m),
            volume_m3: comb(x.volume_m3, y.volume_m3, z.volume_m3),
            q_m3_s: comb(x.q_m3_s, y.q_m3_s, z.q_m3_s),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(eta: f64, with_gamma: bool) -> PlateParams {
        let r = 1.25e-3;
        PlateParams {
            radius_m: r,
            thickness_m: 530e-6,
            youngs_modulus_pa: 760e3,
            poisson_ratio: 0.499,
            viscosity_pa_s: eta,
            density_kg_m3: 965.0,
            damping_pa_s_per_m: if with_gamma {
                280e9 * std::f64::consts::PI * r * r
            } else {
                0.0
            },
            viscous_poisson: false,
        }
    }

    fn static_exact(p: &PlateParams, p0: f64) -> (f64, f64) {
        let r = p.radius_m;
        let w0 = -p0 * r.powi(4) / (64.0 * p.flexural_rigidity());
        (w0, std::f64::consts::PI * r * r * w0.abs() / 3.0)
    }

    #[test]
    fn static_limit_second_order_and_extrapolated() {
        let p = params(32e3, true);
        let p0 = 20e3;
        let pr = move |_t: f64| p0;
        let (w_ex, v_ex) = static_exact(&p, p0);
        // slow time constant ≈ 34 ms → 1 s is ~29 time constants.
        let (t_end, dt_out, dt_max) = (1.0, 0.25, 2e-3);
        let mut ew = Vec::new();
        let mut ev = Vec::new();
        for nr in [16usize, 32, 64] {
            let s = *simulate(&p, &pr, &[], t_end, dt_out, dt_max, nr)
                .last()
                .unwrap();
            ew.push((s.w_center_m / w_ex - 1.0).abs());
            ev.push((s.volume_m3 / v_ex - 1.0).abs());
            assert!(
                s.q_m3_s.abs() < 1e-9 * v_ex,
                "not at rest: q = {}",
                s.q_m3_s
            );
        }
        eprintln!("static rel errors N=16,32,64: w0 {ew:?}, V {ev:?}");
        for k in 0..2 {
            let rw = ew[k] / ew[k + 1];
            let rv = ev[k] / ev[k + 1];
            assert!((3.6..4.4).contains(&rw), "w0 ratio {rw} errs {ew:?}");
            assert!((3.6..4.4).contains(&rv), "V ratio {rv} errs {ev:?}");
        }
        let s = *simulate_extrapolated(&p, &pr, &[], t_end, dt_out, dt_max, 32)
            .last()
            .unwrap();
        eprintln!(
            "static extrapolated (32/64): w0 {:.2e}, V {:.2e}",
            s.w_center_m / w_ex - 1.0,
            s.volume_m3 / v_ex - 1.0
        );
        assert!(
            (s.w_center_m / w_ex - 1.0).abs() < 1e-6,
            "extrap w0 {}",
            s.w_center_m / w_ex - 1.0
        );
        assert!(
            (s.volume_m3 / v_ex - 1.0).abs() < 1e-6,
            "extrap V {}",
            s.volume_m3 / v_ex - 1.0
        );
    }

    #[test]
    fn volume_consistency() {
        for (eta, with_gamma) in [(32e3, true), (0.0, true), (32e3, false)] {
            let p = params(eta, with_gamma);
            let pr = |t: f64| 50e3 * (t / 0.04).min(1.0);
            let dt_out = 1e-4;
            let s = simulate(&p, &pr, &[0.04], 0.15, dt_out, 1e-4, 32);
            let mut integral = 0.0;
            for k in 1..s.len() {
                integral += 0.5 * (s[k].q_m3_s + s[k - 1].q_m3_s) * (s[k].t_s - s[k - 1].t_s);
            }
            let dv = s.last().unwrap().volume_m3 - s[0].volume_m3;
            let rel = (integral / dv - 1.0).abs();
            eprintln!("volume consistency eta={eta} gamma={with_gamma}: rel {rel:.2e}");
            assert!(dv > 0.0);
            assert!(
                rel < 1e-6,
                "eta {eta} gamma {with_gamma}: ∫q dt vs ΔV rel err {rel}"
            );
        }
    }

    #[test]
    fn step_relaxation_time_constant() {
        // Quasi-static estimate for the fundamental clamped mode (λ⁴ = 104.363):
        //   τ = (η_eff h³/12 + γ R⁴/λ⁴) / D  (inertia correction ~1e-4 here).
        let lam4 = 3.196_220_616_582_144_f64.powi(4);
        for (eta, with_gamma) in [(32e3, true), (0.0, true), (32e3, false)] {
            let p = params(eta, with_gamma);
            let h = p.thickness_m;
            let tau = (p.eta_eff() * h * h * h / 12.0
                + p.damping_pa_s_per_m * p.radius_m.powi(4) / lam4)
                / p.flexural_rigidity();
            let pr = |_t: f64| 10e3;
            let (t1, t2) = (3.0 * tau, 6.0 * tau);
            let dt_out = tau / 100.0;
            let s = simulate(&p, &pr, &[], t2 + 1e-9, dt_out, tau / 400.0, 32);
            let q1 = s[300].q_m3_s;
            let q2 = s[600].q_m3_s;
            let rate = (q1 / q2).ln() / (t2 - t1);
            let rel = (rate * tau - 1.0).abs();
            eprintln!("relaxation eta={eta} gamma={with_gamma}: tau={tau:.4e} s, |rate·tau−1| = {rel:.2e}");
            assert!(
                rel < 5e-3,
                "eta {eta} gamma {with_gamma}: rate·τ − 1 = {rel}"
            );
        }
    }
}
