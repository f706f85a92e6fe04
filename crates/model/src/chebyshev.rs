//! Chebyshev series on ξ ∈ [0, 1] (mapped to t = 2ξ − 1), used to evaluate the mode
//! shapes in the model's hot loop without calling Bessel functions. Even functions of ξ
//! (the mode shapes f_n = J0(λξ) − c I0(λξ) and their tail integrals ∫_ξ¹ f_n s ds) are
//! expanded in u = 2ξ² − 1 instead ([`ChebEven`]): they are entire functions of ξ², so the
//! series in u needs about half the terms for the same accuracy.
//!
//! Coefficients come from sampling the exact function at the Chebyshev–Gauss nodes
//! (discrete cosine transform, Trefethen, *Approximation Theory and Approximation
//! Practice*, ch. 3); the series is evaluated with Clenshaw's recurrence.

/// Number of sample nodes and the largest number of coefficients kept.
pub const CHEB_LEN: usize = 64;

/// A truncated Chebyshev series on ξ ∈ [0, 1].
#[derive(Debug, Clone)]
pub struct Cheb {
    /// Coefficients c_k of T_k(2ξ − 1); c_0 already halved. Zero beyond `len`.
    pub coeffs: [f64; CHEB_LEN],
    /// Number of significant coefficients.
    pub len: usize,
}

impl Cheb {
    /// Samples `f` at the CHEB_LEN Chebyshev–Gauss nodes and truncates the trailing
    /// coefficients below `5e-16 ×` the largest (rounding noise).
    pub fn fit(f: impl Fn(f64) -> f64) -> Self {
        let n = CHEB_LEN;
        let mut values = [0.0; CHEB_LEN];
        for (j, v) in values.iter_mut().enumerate() {
            let t = (core::f64::consts::PI * (j as f64 + 0.5) / n as f64).cos();
            *v = f(0.5 * (t + 1.0));
        }
        // cos(π m/(2n)) for m = 0..4n: every angle of the transform, reduced exactly.
        let mut cos_table = [0.0; 4 * CHEB_LEN];
        for (m, c) in cos_table.iter_mut().enumerate() {
            *c = (core::f64::consts::PI * m as f64 / (2 * n) as f64).cos();
        }
        let mut coeffs = [0.0; CHEB_LEN];
        for (k, c) in coeffs.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, v) in values.iter().enumerate() {
                // cos(πk(j + ½)/n) with the angle reduced exactly modulo 2π first.
                let m = (k * (2 * j + 1)) % (4 * n);
                s += v * cos_table[m];
            }
            *c = 2.0 * s / n as f64;
        }
        coeffs[0] *= 0.5;
        let max = coeffs.iter().fold(0.0_f64, |m, c| m.max(c.abs()));
        let mut len = n;
        while len > 1 && coeffs[len - 1].abs() <= 5e-16 * max {
            coeffs[len - 1] = 0.0;
            len -= 1;
        }
        Cheb { coeffs, len }
    }

    /// Value at ξ.
    #[inline]
    pub fn eval(&self, xi: f64) -> f64 {
        clenshaw(&self.coeffs[..self.len], xi)
    }
}

/// A truncated Chebyshev series of an even function of ξ ∈ [0, 1], in u = 2ξ² − 1.
#[derive(Debug, Clone)]
pub struct ChebEven {
    /// Coefficients c_k of T_k(2ξ² − 1); c_0 already halved. Zero beyond `len`.
    pub coeffs: [f64; CHEB_LEN],
    /// Number of significant coefficients.
    pub len: usize,
}

impl ChebEven {
    /// Fits `f` (even in ξ) as a series in u = 2ξ² − 1: `f(√((u + 1)/2))` sampled at the
    /// Chebyshev–Gauss nodes in u, truncated as [`Cheb::fit`].
    pub fn fit(f: impl Fn(f64) -> f64) -> Self {
        let c = Cheb::fit(|x| f((x).max(0.0).sqrt()));
        ChebEven {
            coeffs: c.coeffs,
            len: c.len,
        }
    }

    /// Value at ξ.
    #[inline]
    pub fn eval(&self, xi: f64) -> f64 {
        clenshaw_t(&self.coeffs[..self.len], u_of_xi(xi))
    }
}

/// u = 2ξ² − 1, the variable of [`ChebEven`] series.
#[inline]
pub fn u_of_xi(xi: f64) -> f64 {
    2.0 * xi * xi - 1.0
}

/// ξ = √((u + 1)/2) ∈ [0, 1].
#[inline]
pub fn xi_of_u(u: f64) -> f64 {
    (0.5 * (u + 1.0)).clamp(0.0, 1.0).sqrt()
}

/// Clenshaw's recurrence for Σ c_k T_k(2ξ − 1) (c_0 already halved).
#[inline]
pub fn clenshaw(coeffs: &[f64], xi: f64) -> f64 {
    clenshaw_t(coeffs, 2.0 * xi - 1.0)
}

/// Clenshaw's recurrence for Σ c_k T_k(t), t ∈ [−1, 1] (c_0 already halved).
#[inline]
pub fn clenshaw_t(coeffs: &[f64], t: f64) -> f64 {
    let t2 = 2.0 * t;
    let mut b1 = 0.0;
    let mut b2 = 0.0;
    for &c in coeffs.iter().skip(1).rev() {
        let b0 = c + t2 * b1 - b2;
        b2 = b1;
        b1 = b0;
    }
    coeffs.first().copied().unwrap_or(0.0) + t * b1 - b2
}

/// Two series (same length) at the same t ∈ [−1, 1], interleaved so their recurrences
/// overlap.
#[inline]
pub fn clenshaw_pair_t(a: &[f64], b: &[f64], t: f64) -> (f64, f64) {
    let t2 = 2.0 * t;
    let (mut a1, mut a2, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0);
    for k in (1..a.len().min(b.len())).rev() {
        let a0 = a[k] + t2 * a1 - a2;
        a2 = a1;
        a1 = a0;
        let b0 = b[k] + t2 * b1 - b2;
        b2 = b1;
        b1 = b0;
    }
    let fa = a.first().copied().unwrap_or(0.0) + t * a1 - a2;
    let fb = b.first().copied().unwrap_or(0.0) + t * b1 - b2;
    (fa, fb)
}

/// Value and ξ-derivative of Σ c_k T_k(2ξ − 1) in one pass (d/dξ = 2 d/dt).
#[inline]
pub fn clenshaw_with_derivative(coeffs: &[f64], xi: f64) -> (f64, f64) {
    let (v, d) = clenshaw_with_derivative_t(coeffs, 2.0 * xi - 1.0);
    (v, 2.0 * d)
}

/// Value and t-derivative of Σ c_k T_k(t) in one pass: the value by Clenshaw on T_k, the
/// derivative Σ k c_k U_{k−1}(t) by Clenshaw on U_k, interleaved.
#[inline]
pub fn clenshaw_with_derivative_t(coeffs: &[f64], t: f64) -> (f64, f64) {
    let t2 = 2.0 * t;
    let (mut b1, mut b2) = (0.0, 0.0);
    let (mut d1, mut d2) = (0.0, 0.0);
    let n = coeffs.len();
    for k in (1..n).rev() {
        let b0 = coeffs[k] + t2 * b1 - b2;
        b2 = b1;
        b1 = b0;
        // a_{k-1} = k c_k multiplies U_{k-1}.
        let d0 = k as f64 * coeffs[k] + t2 * d1 - d2;
        d2 = d1;
        d1 = d0;
    }
    let value = coeffs.first().copied().unwrap_or(0.0) + t * b1 - b2;
    // After the loop d1 = Σ_{k≥1} k c_k U_{k-1}(t) evaluated by the U recurrence (S = b_0).
    (value, d1)
}

#[cfg(test)]
mod tests {
    #[test]
    fn derivative_pass_matches_finite_differences() {
        let f = |x: f64| (5.0 * x).cos() * (2.0 * x).exp();
        let c = Cheb::fit(f);
        for i in 1..50 {
            let x = i as f64 / 50.0;
            let (v, d) = clenshaw_with_derivative(&c.coeffs[..c.len], x);
            let e = 1e-6;
            let fd = (f(x + e) - f(x - e)) / (2.0 * e);
            assert!((v - f(x)).abs() < 1e-13);
            assert!((d - fd).abs() < 1e-7 * fd.abs().max(1.0), "{d} vs {fd}");
        }
    }

    use super::*;

    #[test]
    fn fits_smooth_functions_to_rounding() {
        let f = |x: f64| (7.0 * x).sin() * (-(3.0 * x)).exp();
        let c = Cheb::fit(f);
        assert!(c.len < CHEB_LEN, "series should truncate, len {}", c.len);
        for i in 0..=200 {
            let x = i as f64 / 200.0;
            assert!((c.eval(x) - f(x)).abs() < 1e-14, "at {x}");
        }
    }

    #[test]
    fn even_series_fit_in_u_with_fewer_terms() {
        // An even entire function: J0-like cos(λξ) with a growing cosh.
        let f = |x: f64| (12.0 * x).cos() - 1e-5 * (12.0 * x).cosh();
        let (plain, even) = (Cheb::fit(f), ChebEven::fit(f));
        assert!(
            5 * even.len <= 4 * plain.len,
            "{} terms in u vs {} in ξ",
            even.len,
            plain.len
        );
        for i in 0..=200 {
            let x = i as f64 / 200.0;
            assert!((even.eval(x) - f(x)).abs() < 1e-13, "at {x}");
        }
        // The derivative in u, against d/du = (d/dξ)/(4ξ).
        for i in 1..50 {
            let x = i as f64 / 50.0;
            let (_, du) = clenshaw_with_derivative_t(&even.coeffs[..even.len], u_of_xi(x));
            let e = 1e-6;
            let dxi = (f(x + e) - f(x - e)) / (2.0 * e);
            assert!(
                (du - dxi / (4.0 * x)).abs() < 1e-6 * du.abs().max(1.0),
                "{du} at {x}"
            );
        }
        assert!((xi_of_u(u_of_xi(0.3)) - 0.3).abs() < 1e-15);
    }

    #[test]
    fn polynomial_is_exact_with_few_terms() {
        let c = Cheb::fit(|x| 1.0 + 2.0 * x - 3.0 * x * x);
        assert!(c.len <= 3, "len {}", c.len);
        assert!((c.eval(0.3) - (1.0 + 0.6 - 0.27)).abs() < 1e-15);
    }
}
