//! Gauss–Legendre nodes (Abramowitz & Stegun table 25.4) for the few integrals the
//! model evaluates numerically.

/// 8-point Gauss–Legendre (node on [−1, 1], weight).
pub const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
];

/// ∫_a^b f with `panels` panels of 8-point Gauss–Legendre.
pub fn integrate(f: impl Fn(f64) -> f64, a: f64, b: f64, panels: usize) -> f64 {
    let h = (b - a) / panels as f64;
    let mut s = 0.0;
    for p in 0..panels {
        let lo = a + p as f64 * h;
        for (x, w) in GL8 {
            s += w * f(lo + 0.5 * h * (x + 1.0));
        }
    }
    0.5 * h * s
}

#[cfg(test)]
mod tests {
    #[test]
    fn integrates_polynomials_and_exponentials() {
        let weights: f64 = super::GL8.iter().map(|n| n.1).sum();
        assert!((weights - 2.0).abs() < 1e-15);
        let v = super::integrate(|x| x.powi(15), 0.0, 1.0, 1);
        assert!((v - 1.0 / 16.0).abs() < 1e-15);
        let e = super::integrate(f64::exp, 0.0, 3.0, 4);
        assert!((e - (3f64.exp() - 1.0)).abs() < 1e-12);
    }
}
