//! Exact integration of one mode's damped oscillator (paper eq. `Cauchy_eq`):
//!
//!   g̈ + 2β ġ + ω0² g = F(t),
//!
//! over a step h with F(t) replaced by its quadratic interpolant through t, t + h/2 and
//! t + h (an exponential integrator with a second-order hold: exact for any forcing that
//! is quadratic on the step, and exact for the oscillator however stiff it is).
//!
//! With the impulse response k(σ) = (e^{s1 σ} − e^{s2 σ})/(s1 − s2) (k(0) = 0, k′(0) = 1),
//!   g(h) = (k′ + 2βk) g0 + k v0 + Σ_i W_i F_i,   v(h) = −ω0² k g0 + k′ v0 + Σ_i V_i F_i,
//! where W_i, V_i are moments M_j = ∫₀ʰ k(σ)(1 − σ/h)^j dσ = h j! φ_{j+1}[s1, s2] combined with
//! the Lagrange weights. Every quantity is a divided difference f[s1, s2] of an entire
//! function of s, computed
//! - directly as (f(s1) − f(s2))/(s1 − s2) when |s1 − s2| h ≥ 1 (no cancellation), and
//! - by the Hermite–Genocchi formula f[s1, s2] = ∫₀¹ f′(s2 + θ(s1 − s2)) dθ with 8-point
//!   Gauss–Legendre otherwise (near-critical damping, tiny steps; exact at s1 = s2).
//!
//! The roots are computed without cancellation: overdamped (β > ω0, the paper's case with
//! β ~ 1e7 s⁻¹ ≫ ω0 ~ 1e4 s⁻¹) s2 = −(β + ω), s1 = −ω0²/(β + ω) with
//! ω = √((β − ω0)(β + ω0)); underdamped s = −β ± iω; critical s1 = s2 = −β.

use crate::quadrature::GL8;
use num_complex::Complex64 as C;

/// Damping regime of a mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Damping {
    /// Two distinct real roots.
    Overdamped,
    /// A repeated real root.
    Critical,
    /// A complex-conjugate pair.
    Underdamped,
}

/// The two characteristic roots of s² + 2βs + ω0² = 0 and the regime.
pub fn roots(beta: f64, omega0: f64) -> (C, C, Damping) {
    let disc = (beta - omega0) * (beta + omega0);
    if disc > 0.0 {
        let w = disc.sqrt();
        let s2 = -(beta + w);
        let s1 = -omega0 * omega0 / (beta + w);
        (C::new(s1, 0.0), C::new(s2, 0.0), Damping::Overdamped)
    } else if disc < 0.0 {
        let w = (-disc).sqrt();
        (C::new(-beta, w), C::new(-beta, -w), Damping::Underdamped)
    } else {
        (C::new(-beta, 0.0), C::new(-beta, 0.0), Damping::Critical)
    }
}

/// φ_j(z) = Σ_m z^m/(m+j)! for j = 0..=4, (φ0 = e^z, φ_{j+1} = (φ_j − 1/j!)/z).
fn phis(z: C) -> [C; 5] {
    let mut out = [C::new(0.0, 0.0); 5];
    if z.norm() < 2.0 {
        // φ4 by its series (24 terms bound the error by 2^24/28! ≈ 5e-23), then the stable
        // downward recurrence φ_j = z φ_{j+1} + 1/j!.
        let mut term = C::new(1.0 / 24.0, 0.0);
        let mut s = term;
        for m in 1..24 {
            term = term * z / (m + 4) as f64;
            s += term;
        }
        out[4] = s;
        let inv_fact = [1.0, 1.0, 0.5, 1.0 / 6.0];
        for j in (0..4).rev() {
            out[j] = z * out[j + 1] + inv_fact[j];
        }
    } else {
        out[0] = z.exp();
        let mut inv_fact = 1.0;
        for j in 0..4 {
            out[j + 1] = (out[j] - inv_fact) / z;
            inv_fact /= (j + 1) as f64;
        }
    }
    out
}

/// The five functions whose divided differences give the propagator, and their
/// s-derivatives, at s for step h: [e^{sh}, s e^{sh}, h φ1(sh), h φ2(sh), 2h φ3(sh)].
fn kernel_functions(s: C, h: f64) -> ([C; 5], [C; 5]) {
    let p = phis(s * h);
    let e = p[0];
    let f = [e, s * e, p[1] * h, p[2] * h, p[3] * (2.0 * h)];
    // d/ds φ_j(sh) = h (φ_j − j φ_{j+1})(sh); d/ds e^{sh} = h e^{sh}; d/ds (s e^{sh}) = (1 + sh) e^{sh}.
    let d = [
        e * h,
        e * (s * h + 1.0),
        (p[1] - p[2]) * (h * h),
        (p[2] - p[3] * 2.0) * (h * h),
        (p[3] - p[4] * 3.0) * (2.0 * h * h),
    ];
    (f, d)
}

/// Divided differences [k, k′, M0, M1, M2] over (s1, s2) for step h.
fn divided_differences(s1: C, s2: C, h: f64) -> [f64; 5] {
    let delta = s1 - s2;
    let mut out = [0.0; 5];
    if delta.norm() * h >= 1.0 {
        let (f1, _) = kernel_functions(s1, h);
        let (f2, _) = kernel_functions(s2, h);
        for i in 0..5 {
            out[i] = ((f1[i] - f2[i]) / delta).re;
        }
    } else {
        let mut acc = [C::new(0.0, 0.0); 5];
        for (x, w) in GL8 {
            let theta = 0.5 * (x + 1.0);
            let (_, d) = kernel_functions(s2 + delta * theta, h);
            for i in 0..5 {
                acc[i] += d[i] * (0.5 * w);
            }
        }
        for i in 0..5 {
            out[i] = acc[i].re;
        }
    }
    out
}

/// The one-step propagator of one mode for a fixed step h, with the load factor folded
/// into the forcing weights (so they multiply the pressure in Pa directly).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Propagator {
    /// State matrix [[a_gg, a_gv], [a_vg, a_vv]].
    pub a_gg: f64,
    /// ∂g(h)/∂v0 = k(h).
    pub a_gv: f64,
    /// ∂v(h)/∂g0 = −ω0² k(h).
    pub a_vg: f64,
    /// ∂v(h)/∂v0 = k′(h).
    pub a_vv: f64,
    /// Weights of p(t), p(t + h/2), p(t + h) in g(h).
    pub w: [f64; 3],
    /// Weights of p(t), p(t + h/2), p(t + h) in v(h).
    pub v: [f64; 3],
}

impl Propagator {
    /// Propagator for g̈ + 2βġ + ω0² g = gain · p(t) over step `h` (s).
    pub fn new(beta: f64, omega0: f64, gain: f64, h: f64) -> Self {
        let (s1, s2, _) = roots(beta, omega0);
        let [k, kp, m0, m1, m2] = divided_differences(s1, s2, h);
        // Lagrange basis on u = τ/h ∈ {0, ½, 1}: ℓ0 = 1 − 3u + 2u², ℓ1 = 4u − 4u², ℓ2 = −u + 2u².
        let w = [
            m0 - 3.0 * m1 + 2.0 * m2,
            4.0 * m1 - 4.0 * m2,
            -m1 + 2.0 * m2,
        ];
        // ∫ k′(h − τ) u^j dτ: N0 = k, N1 = M0/h, N2 = 2 M1/h.
        let (n0, n1, n2) = (k, m0 / h, 2.0 * m1 / h);
        let v = [
            n0 - 3.0 * n1 + 2.0 * n2,
            4.0 * n1 - 4.0 * n2,
            -n1 + 2.0 * n2,
        ];
        Propagator {
            a_gg: kp + 2.0 * beta * k,
            a_gv: k,
            a_vg: -omega0 * omega0 * k,
            a_vv: kp,
            w: w.map(|x| x * gain),
            v: v.map(|x| x * gain),
        }
    }

    /// Advances (g, v) by one step with the pressures at the start, middle and end.
    #[inline]
    pub fn step(&self, g: f64, v: f64, p: [f64; 3]) -> (f64, f64) {
        let g1 =
            self.a_gg * g + self.a_gv * v + self.w[0] * p[0] + self.w[1] * p[1] + self.w[2] * p[2];
        let v1 =
            self.a_vg * g + self.a_vv * v + self.v[0] * p[0] + self.v[1] * p[1] + self.v[2] * p[2];
        (g1, v1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference: RK4 with tiny steps on a non-stiff oscillator, forcing F(t) = a + bt + ct².
    fn rk4(beta: f64, w0: f64, f: impl Fn(f64) -> f64, g0: f64, v0: f64, h: f64) -> (f64, f64) {
        let n = 200_000;
        let dt = h / n as f64;
        let (mut g, mut v) = (g0, v0);
        let rhs = |t: f64, g: f64, v: f64| (v, f(t) - 2.0 * beta * v - w0 * w0 * g);
        for i in 0..n {
            let t = i as f64 * dt;
            let k1 = rhs(t, g, v);
            let k2 = rhs(t + dt / 2.0, g + dt / 2.0 * k1.0, v + dt / 2.0 * k1.1);
            let k3 = rhs(t + dt / 2.0, g + dt / 2.0 * k2.0, v + dt / 2.0 * k2.1);
            let k4 = rhs(t + dt, g + dt * k3.0, v + dt * k3.1);
            g += dt / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
            v += dt / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
        }
        (g, v)
    }

    #[test]
    fn exact_for_quadratic_forcing_in_all_regimes() {
        let forcing = |t: f64| 3.0 - 40.0 * t + 900.0 * t * t;
        // (β, ω0): over-, nearly critically (both sides), exactly critically, under-, undamped.
        for &(beta, w0) in &[
            (300.0, 100.0),
            (100.0 + 1e-7, 100.0),
            (100.0, 100.0),
            (100.0 - 1e-7, 100.0),
            (20.0, 150.0),
            (0.0, 80.0),
        ] {
            for &h in &[1e-3, 2e-2, 0.1] {
                let p = Propagator::new(beta, w0, 1.0, h);
                let (g, v) = p.step(0.2, -1.5, [forcing(0.0), forcing(h / 2.0), forcing(h)]);
                let (gr, vr) = rk4(beta, w0, forcing, 0.2, -1.5, h);
                assert!(
                    (g - gr).abs() < 1e-9 * (1.0 + gr.abs()),
                    "β={beta} ω0={w0} h={h}: g {g} vs {gr}"
                );
                assert!(
                    (v - vr).abs() < 1e-8 * (1.0 + vr.abs()),
                    "β={beta} ω0={w0} h={h}: v {v} vs {vr}"
                );
            }
        }
    }

    #[test]
    fn stiff_overdamped_step_is_finite_and_matches_quasi_static_limit() {
        // The paper's chamber mode 1: β ≈ 1.8e7 s⁻¹, ω0 ≈ 3.2e4 s⁻¹.
        let (beta, w0) = (1.8e7, 3.2e4);
        let p = Propagator::new(beta, w0, 1.0, 1e-3);
        for x in [
            p.a_gg, p.a_gv, p.a_vg, p.a_vv, p.w[0], p.w[1], p.w[2], p.v[0], p.v[1], p.v[2],
        ] {
            assert!(x.is_finite());
        }
        // Constant unit forcing for many steps: g → 1/ω0².
        let (mut g, mut v) = (0.0, 0.0);
        for _ in 0..20_000 {
            (g, v) = p.step(g, v, [1.0; 3]);
        }
        assert!((g * w0 * w0 - 1.0).abs() < 1e-12, "g ω0² = {}", g * w0 * w0);
        assert!(v.abs() < 1e-12 / (w0 * w0));
        // The slow root: relaxation rate ω0²/(β + ω).
        let (s1, s2, regime) = roots(beta, w0);
        assert_eq!(regime, Damping::Overdamped);
        assert!((s1.re * s2.re - w0 * w0).abs() < 1e-9 * w0 * w0);
        assert!((s1.re + s2.re + 2.0 * beta).abs() < 1e-9 * beta);
    }

    #[test]
    fn composing_two_half_steps_equals_one_step_for_linear_forcing() {
        let (beta, w0, h) = (5e6, 2e4, 1e-3);
        let f = |t: f64| 1e4 + 3e6 * t;
        let full = Propagator::new(beta, w0, -2.0, h);
        let half = Propagator::new(beta, w0, -2.0, h / 2.0);
        let a = full.step(1e-5, 2e-4, [f(0.0), f(h / 2.0), f(h)]);
        let m = half.step(1e-5, 2e-4, [f(0.0), f(h / 4.0), f(h / 2.0)]);
        let b = half.step(m.0, m.1, [f(h / 2.0), f(3.0 * h / 4.0), f(h)]);
        assert!((a.0 - b.0).abs() < 1e-12 * a.0.abs(), "{a:?} {b:?}");
        assert!((a.1 - b.1).abs() < 1e-9 * (a.1.abs() + 1e-3), "{a:?} {b:?}");
    }
}
