//! The clamped circular plate's eigenfunctions (paper §"Membrane motion").
//!
//! f_n(ξ) = J0(λ_n ξ) − (J0(λ_n)/I0(λ_n)) I0(λ_n ξ)  (paper eq. `eigenfunc`), with λ_n the
//! positive roots of the frequency equation J0(λ) I1(λ) + I0(λ) J1(λ) = 0.
//!
//! Closed forms used below (from d/dx[x J1(x)] = x J0(x), d/dx[x I1(x)] = x I0(x) and the
//! frequency equation, c = J0(λ)/I0(λ) ⇒ c I1(λ) = −J1(λ)):
//! - ⟨1, f_n⟩ = ∫₀¹ f_n ξ dξ = 2 J1(λ)/λ,
//! - ⟨f_n, f_n⟩ = ∫₀¹ f_n² ξ dξ = J0(λ)²  (checked by quadrature in the tests),
//! - ∫_ξ¹ f_n s ds = 2J1(λ)/λ − ξ [J1(λξ) − c I1(λξ)]/λ,
//! - f_n′(ξ) = −λ [J1(λξ) + c I1(λξ)].

use crate::{
    bessel::{i0, i1, j0, j1},
    chebyshev::{Cheb, ChebEven},
};

/// Most modes the model supports.
pub const MAX_MODES: usize = 12;

/// How the load coefficient L_n of a uniform pressure is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LoadCoefficient {
    /// The projection ⟨1, f_n⟩/⟨f_n, f_n⟩ = 2 J1(λ)/(λ J0(λ)²) (the consistent default, docs/MODEL.md §"Where the printed paper is inconsistent").
    #[default]
    Projection,
    /// The paper's printed L_n, which reduces to 2/(λ J1(λ)).
    Paper,
}

/// The frequency equation scaled by 1/I0(λ): J0(λ) I1(λ)/I0(λ) + J1(λ).
pub fn frequency_equation_scaled(lambda: f64) -> f64 {
    j0(lambda) * i1(lambda) / i0(lambda) + j1(lambda)
}

/// The first `count` roots λ_n of J0 I1 + I0 J1 = 0, by bracketing on a 0.05 grid and a
/// safeguarded secant/bisection refinement to a bracket of a few ulp.
pub fn eigenvalues(count: usize) -> Vec<f64> {
    let mut roots = Vec::with_capacity(count);
    let step = 0.05;
    let mut a = 0.5;
    let mut fa = frequency_equation_scaled(a);
    while roots.len() < count {
        let b = a + step;
        let fb = frequency_equation_scaled(b);
        if fa == 0.0 {
            roots.push(a);
        } else if fa * fb < 0.0 {
            roots.push(refine_root(frequency_equation_scaled, a, b, fa, fb));
        }
        a = b;
        fa = fb;
    }
    roots
}

/// Safeguarded secant with bisection fallback on a sign-changing bracket [a, b].
pub fn refine_root(
    f: impl Fn(f64) -> f64,
    mut a: f64,
    mut b: f64,
    mut fa: f64,
    mut fb: f64,
) -> f64 {
    for _ in 0..200 {
        if (b - a).abs() <= 4.0 * f64::EPSILON * b.abs().max(a.abs()) {
            break;
        }
        let secant = b - fb * (b - a) / (fb - fa);
        let mid = 0.5 * (a + b);
        // Accept the secant point only well inside the bracket.
        let lo = a.min(b) + 0.05 * (b - a).abs();
        let hi = a.max(b) - 0.05 * (b - a).abs();
        let x = if secant.is_finite() && secant > lo && secant < hi {
            secant
        } else {
            mid
        };
        let fx = f(x);
        if fx == 0.0 {
            return x;
        }
        if fa * fx < 0.0 {
            b = x;
            fb = fx;
        } else {
            a = x;
            fa = fx;
        }
        // Bisect as well when the secant shrinks the bracket too slowly.
        let m = 0.5 * (a + b);
        let fm = f(m);
        if fm == 0.0 {
            return m;
        }
        if fa * fm < 0.0 {
            b = m;
            fb = fm;
        } else {
            a = m;
            fa = fm;
        }
    }
    if fa.abs() < fb.abs() {
        a
    } else {
        b
    }
}

/// One eigenfunction with its precomputed constants and Chebyshev tables.
#[derive(Debug, Clone)]
pub struct Mode {
    /// λ_n.
    pub lambda: f64,
    /// c_n = J0(λ_n)/I0(λ_n).
    pub c: f64,
    /// ⟨1, f_n⟩ = ∫₀¹ f_n ξ dξ = 2 J1(λ)/λ.
    pub integral: f64,
    /// ⟨f_n, f_n⟩ = J0(λ)².
    pub norm: f64,
    /// f_n(0) = 1 − c_n.
    pub center: f64,
    /// Chebyshev series of f_n(ξ) (even: in u = 2ξ² − 1).
    pub shape: ChebEven,
    /// Chebyshev series of f_n′(ξ) (odd: in 2ξ − 1).
    pub slope: Cheb,
    /// Chebyshev series of ∫_ξ¹ f_n(s) s ds (even: in u = 2ξ² − 1).
    pub tail_integral: ChebEven,
}

impl Mode {
    /// Builds mode `lambda` (a root of the frequency equation).
    pub fn new(lambda: f64) -> Self {
        let c = j0(lambda) / i0(lambda);
        let integral = 2.0 * j1(lambda) / lambda;
        let shape = ChebEven::fit(|x| shape_exact(lambda, c, x));
        let slope = Cheb::fit(|x| slope_exact(lambda, c, x));
        let tail_integral = ChebEven::fit(|x| tail_integral_exact(lambda, c, x));
        Mode {
            lambda,
            c,
            integral,
            norm: j0(lambda).powi(2),
            center: 1.0 - c,
            shape,
            slope,
            tail_integral,
        }
    }

    /// L_n: the expansion coefficient of a uniform unit load in f_n.
    pub fn load_coefficient(&self, form: LoadCoefficient) -> f64 {
        match form {
            LoadCoefficient::Projection => self.integral / self.norm,
            LoadCoefficient::Paper => paper_load_coefficient(self.lambda),
        }
    }

    /// f_n(ξ) from Bessel functions.
    pub fn shape_exact(&self, xi: f64) -> f64 {
        shape_exact(self.lambda, self.c, xi)
    }

    /// f_n′(ξ) from Bessel functions.
    pub fn slope_exact(&self, xi: f64) -> f64 {
        slope_exact(self.lambda, self.c, xi)
    }

    /// ∫_ξ¹ f_n(s) s ds from Bessel functions.
    pub fn tail_integral_exact(&self, xi: f64) -> f64 {
        tail_integral_exact(self.lambda, self.c, xi)
    }
}

fn shape_exact(lambda: f64, c: f64, xi: f64) -> f64 {
    j0(lambda * xi) - c * i0(lambda * xi)
}

fn slope_exact(lambda: f64, c: f64, xi: f64) -> f64 {
    -lambda * (j1(lambda * xi) + c * i1(lambda * xi))
}

fn tail_integral_exact(lambda: f64, c: f64, xi: f64) -> f64 {
    let x = lambda * xi;
    (j1(lambda) - c * i1(lambda) - xi * (j1(x) - c * i1(x))) / lambda
}

/// The paper's printed L_n = (2/λ)(J1 − c I1)/(J1² + c² I1²), evaluated as printed.
pub fn paper_load_coefficient(lambda: f64) -> f64 {
    let c = j0(lambda) / i0(lambda);
    let (j1v, i1v) = (j1(lambda), i1(lambda));
    2.0 / lambda * (j1v - c * i1v) / (j1v * j1v + c * c * i1v * i1v)
}

/// The first `count` modes.
pub fn modes(count: usize) -> Vec<Mode> {
    eigenvalues(count).into_iter().map(Mode::new).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Roots of J0(λ)I1(λ) + I0(λ)J1(λ) = 0 computed with mpmath.findroot at 30 digits
    /// (kept to 22 digits as printed; f64 rounds them).
    #[allow(clippy::excessive_precision)]
    pub const LAMBDA_REF: [f64; 12] = [
        3.196220616582541093981,
        6.306437047688423715892,
        9.439499137876404905104,
        12.57713064043065382791,
        15.71643852680748501578,
        18.85654552222951552531,
        21.99709515760647924681,
        25.13791540603748810328,
        28.27891310951824652571,
        31.42003344728259412346,
        34.56124206185011587386,
        37.70251632913348587062,
    ];

    /// Gauss–Legendre on [0, 1] with many panels, for independent inner products.
    fn integrate(f: impl Fn(f64) -> f64) -> f64 {
        let nodes = [
            (-0.906179845938664, 0.236926885056189),
            (-0.538469310105683, 0.478628670499366),
            (0.0, 0.568888888888889),
            (0.538469310105683, 0.478628670499366),
            (0.906179845938664, 0.236926885056189),
        ];
        let panels = 400;
        let mut s = 0.0;
        for p in 0..panels {
            let a = p as f64 / panels as f64;
            let h = 1.0 / panels as f64;
            for (x, w) in nodes {
                s += w * 0.5 * h * f(a + 0.5 * h * (x + 1.0));
            }
        }
        s
    }

    #[test]
    fn eigenvalues_match_high_precision_values() {
        let l = eigenvalues(12);
        for (n, (&got, &want)) in l.iter().zip(LAMBDA_REF.iter()).enumerate() {
            assert!(
                ((got - want) / want).abs() < 1e-13,
                "λ{} = {got} vs {want}",
                n + 1
            );
        }
    }

    #[test]
    fn frequency_equation_satisfied_to_1e12() {
        for l in eigenvalues(12) {
            let scale = (j0(l) * i1(l)).abs() + (i0(l) * j1(l)).abs();
            let residual = j0(l) * i1(l) + i0(l) * j1(l);
            assert!(
                residual.abs() <= 1e-12 * scale,
                "λ = {l}: residual {residual} scale {scale}"
            );
        }
    }

    #[test]
    fn modes_satisfy_boundary_conditions_and_are_orthogonal() {
        let ms = modes(6);
        for m in &ms {
            assert!(m.shape_exact(1.0).abs() < 1e-13, "f(1)");
            assert!(m.slope_exact(1.0).abs() < 1e-12 * m.lambda, "f'(1)");
            assert_eq!(m.slope_exact(0.0), 0.0);
        }
        for (a, ma) in ms.iter().enumerate() {
            for (b, mb) in ms.iter().enumerate() {
                let ip = integrate(|x| ma.shape_exact(x) * mb.shape_exact(x) * x);
                if a == b {
                    assert!(
                        ((ip - ma.norm) / ma.norm).abs() < 1e-10,
                        "norm {a}: {ip} vs {}",
                        ma.norm
                    );
                } else {
                    assert!(ip.abs() < 1e-11, "<f{a}, f{b}> = {ip}");
                }
            }
            let one = integrate(|x| ma.shape_exact(x) * x);
            assert!((one - ma.integral).abs() < 1e-12, "<1, f{a}>");
        }
    }

    #[test]
    fn paper_load_coefficient_reduces_to_two_over_lambda_j1() {
        for m in modes(8) {
            let printed = paper_load_coefficient(m.lambda);
            let reduced = 2.0 / (m.lambda * j1(m.lambda));
            assert!(((printed - reduced) / reduced).abs() < 1e-10);
        }
        // Mode 1 is inflated by J0²/J1² ≈ 1.47 (docs/MODEL.md §"Where the printed paper is inconsistent").
        let m = Mode::new(LAMBDA_REF[0]);
        let ratio = m.load_coefficient(LoadCoefficient::Paper)
            / m.load_coefficient(LoadCoefficient::Projection);
        assert!((ratio - 1.4746).abs() < 5e-3, "ratio {ratio}");
    }

    #[test]
    fn uniform_load_expansion_converges_to_one() {
        // Σ L_n f_n(ξ) → 1 in L²: the error norm falls as modes are added.
        let ms = modes(12);
        let err = |k: usize| {
            integrate(|x| {
                let s: f64 = ms[..k]
                    .iter()
                    .map(|m| m.load_coefficient(LoadCoefficient::Projection) * m.shape_exact(x))
                    .sum();
                (s - 1.0).powi(2) * x
            })
        };
        let (e2, e6, e12) = (err(2), err(6), err(12));
        assert!(e6 < 0.5 * e2 && e12 < 0.6 * e6, "{e2} {e6} {e12}");
    }

    #[test]
    fn chebyshev_tables_match_bessel_forms() {
        for m in modes(MAX_MODES) {
            for i in 0..=300 {
                let x = i as f64 / 300.0;
                let s = 1.0 + m.c.abs() * i0(m.lambda * x);
                assert!(
                    (m.shape.eval(x) - m.shape_exact(x)).abs() < 1e-13 * s,
                    "f λ={} ξ={x}",
                    m.lambda
                );
                assert!(
                    (m.slope.eval(x) - m.slope_exact(x)).abs() < 1e-13 * s * m.lambda,
                    "f' λ={}",
                    m.lambda
                );
                assert!(
                    (m.tail_integral.eval(x) - m.tail_integral_exact(x)).abs() < 1e-13 * s,
                    "∫ λ={}",
                    m.lambda
                );
            }
            assert!(
                m.tail_integral_exact(0.0) == m.integral
                    || (m.tail_integral_exact(0.0) - m.integral).abs() < 1e-15
            );
        }
    }
}
