//! Chebyshev series on ξ ∈ [0, 1] (mapped to t = 2ξ − 1), used to evaluate the mode
//! shapes in the model's hot loop without calling Bessel functions.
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
        let mut coeffs = [0.0; CHEB_LEN];
        for (k, c) in coeffs.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, v) in values.iter().enumerate() {
                // cos(πk(j + ½)/n) with the angle reduced exactly modulo 2π first.
                let m = (k * (2 * j + 1)) % (4 * n);
                s += v * (core::f64::consts::PI * m as f64 / (2 * n) as f64).cos();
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

/// Clenshaw's recurrence for Σ c_k T_k(2ξ − 1) (c_0 already halved).
#[inline]
pub fn clenshaw(coeffs: &[f64], xi: f64) -> f64 {
    let t = 2.0 * xi - 1.0;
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

#[cfg(test)]
mod tests {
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
    fn polynomial_is_exact_with_few_terms() {
        let c = Cheb::fit(|x| 1.0 + 2.0 * x - 3.0 * x * x);
        assert!(c.len <= 3, "len {}", c.len);
        assert!((c.eval(0.3) - (1.0 + 0.6 - 0.27)).abs() < 1e-15);
    }
}
