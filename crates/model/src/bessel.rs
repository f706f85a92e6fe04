//! Bessel functions J0, J1 and modified Bessel functions I0, I1 of real argument.
//!
//! One small module so the implementation can be swapped and tested alone.
//! - J0, J1: the `libm` crate (rust-lang's port of the FreeBSD/musl msun routines:
//!   rational approximations below x = 2, Hankel asymptotic forms with P/Q
//!   rational fits above, absolute error of a few ulp).
//! - I0, I1: the ascending series of Abramowitz & Stegun 9.6.10,
//!   I_ν(x) = (x/2)^ν Σ_k (x²/4)^k / (k! Γ(ν+k+1)), whose terms are all positive, so it
//!   has no cancellation and a relative error of a few ulp times the number of terms; it
//!   is used for |x| ≤ 40 (at most ~60 terms). Above that the Hankel asymptotic
//!   expansion A&S 9.7.1 is used (terms decrease until k ≈ 2x, far beyond the 1e-17
//!   needed here).
//!
//! The model evaluates these for arguments up to λ_n, below 40 for the first 12 modes.

/// Bessel function of the first kind of order 0.
pub fn j0(x: f64) -> f64 {
    libm::j0(x)
}

/// Bessel function of the first kind of order 1.
pub fn j1(x: f64) -> f64 {
    libm::j1(x)
}

const SERIES_LIMIT: f64 = 40.0;

/// Modified Bessel function of the first kind of order 0.
pub fn i0(x: f64) -> f64 {
    let ax = x.abs();
    if ax <= SERIES_LIMIT {
        let t = 0.25 * ax * ax;
        let mut term = 1.0;
        let mut sum = 1.0;
        let mut k = 1.0;
        while term > 1e-17 * sum {
            term *= t / (k * k);
            sum += term;
            k += 1.0;
        }
        sum
    } else {
        hankel_i(0.0, ax)
    }
}

/// Modified Bessel function of the first kind of order 1.
pub fn i1(x: f64) -> f64 {
    let ax = x.abs();
    let value = if ax <= SERIES_LIMIT {
        let t = 0.25 * ax * ax;
        let mut term = 1.0;
        let mut sum = 1.0;
        let mut k = 1.0;
        while term > 1e-17 * sum {
            term *= t / (k * (k + 1.0));
            sum += term;
            k += 1.0;
        }
        0.5 * ax * sum
    } else {
        hankel_i(1.0, ax)
    };
    if x < 0.0 {
        -value
    } else {
        value
    }
}

/// A&S 9.7.1: I_ν(x) ~ e^x/√(2πx) Σ_k (−1)^k a_k(ν)/x^k, a_k = Π_{j=1..k} (4ν² − (2j−1)²)/(8j).
fn hankel_i(nu: f64, x: f64) -> f64 {
    let mu = 4.0 * nu * nu;
    let mut term = 1.0;
    let mut sum = 1.0;
    for j in 1..60 {
        let jf = j as f64;
        let next = -term * (mu - (2.0 * jf - 1.0).powi(2)) / (8.0 * jf * x);
        if next.abs() >= term.abs() {
            break;
        }
        term = next;
        sum += term;
        if term.abs() < 1e-17 * sum.abs() {
            break;
        }
    }
    x.exp() / (2.0 * core::f64::consts::PI * x).sqrt() * sum
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference values computed with mpmath at 30 digits (besselj, besseli).
    const REF: &[(f64, f64, f64, f64, f64)] = &[
        // x, J0, J1, I0, I1
        (
            0.5,
            0.9384698072408129,
            0.2422684576748739,
            1.0634833707413236,
            0.2578943053908963,
        ),
        (
            1.0,
            0.7651976865579666,
            0.4400505857449335,
            1.2660658777520084,
            0.565159103992485,
        ),
        (
            3.196220616582,
            -0.3191975842941174,
            0.2628612335949633,
            5.729345071523111,
            4.718151976369967,
        ),
        (
            7.5,
            0.2663396578803784,
            0.1352484275797055,
            268.16131151518937,
            249.58436542268814,
        ),
        (
            12.57713,
            0.1591601914891724,
            -0.15269575414963604,
            32945.9242989181,
            31607.753128970824,
        ),
        (
            25.0,
            0.09626678327595811,
            -0.1253502495802899,
            5774560606.4663105,
            5657865129.878701,
        ),
        (
            39.5,
            0.06726809850975386,
            0.10851994640114158,
            9091504908730678.0,
            8975674988589335.0,
        ),
        (
            45.0,
            0.11581867067325632,
            0.028348854376424527,
            2.0834140751773148e+18,
            2.0601334620815772e+18,
        ),
    ];

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn modified_bessel_matches_reference_to_1e13() {
        for &(x, _, _, ri0, ri1) in REF {
            assert!(rel(i0(x), ri0) < 1e-13, "I0({x}) = {} vs {ri0}", i0(x));
            assert!(rel(i1(x), ri1) < 1e-13, "I1({x}) = {} vs {ri1}", i1(x));
        }
    }

    #[test]
    fn bessel_j_matches_reference_to_1e13() {
        for &(x, rj0, rj1, _, _) in REF {
            assert!(rel(j0(x), rj0) < 1e-13, "J0({x}) = {} vs {rj0}", j0(x));
            assert!(rel(j1(x), rj1) < 1e-13, "J1({x}) = {} vs {rj1}", j1(x));
        }
    }

    #[test]
    fn wronskian_like_identities_hold() {
        // I0' = I1 and J0' = -J1, checked by central differences.
        for x in [0.3, 2.0, 9.0, 20.0, 35.0] {
            let e = 1e-5 * x;
            let di0 = (i0(x + e) - i0(x - e)) / (2.0 * e);
            let dj0 = (j0(x + e) - j0(x - e)) / (2.0 * e);
            assert!(rel(di0, i1(x)) < 1e-7, "I0'({x})");
            assert!((dj0 + j1(x)).abs() < 1e-8, "J0'({x})");
        }
        assert_eq!(i1(-2.0), -i1(2.0));
        assert_eq!(i0(-2.0), i0(2.0));
    }
}
