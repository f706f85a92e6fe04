//! Standard errors of a fit whose residuals are correlated in time: the cluster-robust
//! ("sandwich") covariance with the pump's whole cycles as clusters, plus the balance's own
//! standard error propagated through the Q_av term and the calibration scale.
//!
//! Why this method: the residual of one sample is strongly correlated with its neighbours
//! (the calibration, the sensor chain's filtering and any model mismatch are smooth within
//! a cycle) while different cycles are nearly independent. Treating the samples as
//! independent would shrink the errors by the square root of the correlation length. The
//! sandwich with cycles as blocks is the linearised limit of a bootstrap that resamples
//! whole cycles (it makes no assumption about the correlation inside a cycle), costs no
//! extra replays beyond the Jacobian (2 per parameter and recording), and gives the
//! correlation matrix directly. The fit varies x = ln(parameter/nominal), so intervals are
//! built in x, with Student's t for (cycles − 1) degrees of freedom, and mapped back: they
//! are asymmetric and never include non-positive values.
//!
//! The objective is Σ_r [ (1/N_r) Σ_i e_ri² + w·d_r² ] with e = Q_measured − Q_model at the
//! compared samples and d = Q_av,model − Q_av,balance. With J = ∂e/∂x and G = ∂d/∂x:
//! H = Σ_r [ (1/N_r) Σ_i J_i J_iᵀ + w G Gᵀ ], the score of cycle c is
//! s_c = (1/N_r) Σ_{i∈c} e_i J_i, and the balance's error σ_b moves the score by
//! u_r = (1/N_r) Σ_i (q_i/b) J_i − w G (the measured Q is scaled by b). Then
//! Cov(x) = H⁻¹ [ Σ_r C_r/(C_r − 1) Σ_c (s_c − s̄_r)(s_c − s̄_r)ᵀ + Σ_r σ_b,r² u_r u_rᵀ ] H⁻¹.

/// One recording's linearisation at the fitted point.
#[derive(Debug, Clone, Default)]
pub struct Terms {
    /// Residuals e_i = measured − model, µL/s.
    pub residual: Vec<f64>,
    /// Measured Q_i, µL/s (for the calibration scale's sensitivity).
    pub measured: Vec<f64>,
    /// Cycle of each sample, 0-based ascending.
    pub cycle: Vec<usize>,
    /// ∂e_i/∂x_j, row-major (samples × parameters), µL/s.
    pub jacobian: Vec<f64>,
    /// ∂Q_av,model/∂x_j, µL/s (empty: no Q_av term).
    pub q_av_gradient: Vec<f64>,
    /// w of the objective's Q_av term.
    pub q_av_weight: f64,
    /// The balance's Q_av and its standard error, µL/s.
    pub balance: Option<(f64, f64)>,
}

/// The covariance of the fitted x = ln(parameter/nominal).
#[derive(Debug, Clone, PartialEq)]
pub struct Covariance {
    /// Cov(x), parameters × parameters.
    pub cov: Vec<Vec<f64>>,
    /// Whole cycles used (all recordings).
    pub cycles: usize,
    /// Degrees of freedom of the t quantile (cycles − 1).
    pub dof: usize,
}

/// Why no covariance could be formed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum UncertaintyError {
    /// The data do not constrain some combination of the parameters.
    #[error("the fit's curvature matrix is singular: some combination of the parameters is not determined by the data")]
    Singular,
    /// Inconsistent lengths (a bug, not bad input).
    #[error("inconsistent linearisation: {0}")]
    Shape(&'static str),
    /// Fewer than two cycles.
    #[error("{0} whole steady cycle(s): at least 2 are needed for standard errors")]
    TooFewCycles(usize),
}

impl Covariance {
    /// Standard errors of x.
    pub fn stderr(&self) -> Vec<f64> {
        (0..self.cov.len())
            .map(|i| self.cov[i][i].max(0.0).sqrt())
            .collect()
    }

    /// The correlation matrix (NaN where a standard error is 0).
    pub fn correlation(&self) -> Vec<Vec<f64>> {
        let se = self.stderr();
        let n = se.len();
        (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| {
                        if i == j {
                            1.0
                        } else {
                            let r = self.cov[i][j] / (se[i] * se[j]);
                            if r.is_finite() {
                                r.clamp(-1.0, 1.0)
                            } else {
                                f64::NAN
                            }
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// The two-sided 95 % quantile of Student's t for [`Covariance::dof`].
    pub fn t95(&self) -> f64 {
        student_t_975(self.dof.max(1) as f64)
    }
}

/// The sandwich covariance for `p` parameters from each recording's terms.
pub fn sandwich(terms: &[Terms], p: usize) -> Result<Covariance, UncertaintyError> {
    let mut h = vec![vec![0.0; p]; p];
    let mut meat = vec![vec![0.0; p]; p];
    let mut cycles = 0usize;
    for t in terms {
        let n = t.residual.len();
        if t.jacobian.len() != n * p || t.measured.len() != n || t.cycle.len() != n {
            return Err(UncertaintyError::Shape("samples"));
        }
        if !t.q_av_gradient.is_empty() && t.q_av_gradient.len() != p {
            return Err(UncertaintyError::Shape("Q_av gradient"));
        }
        if n == 0 {
            continue;
        }
        let a = 1.0 / n as f64;
        let n_cycles = t.cycle.last().map_or(0, |c| c + 1);
        let mut scores = vec![vec![0.0; p]; n_cycles];
        let mut counts = vec![0usize; n_cycles];
        let mut u = vec![0.0; p];
        for i in 0..n {
            let row = &t.jacobian[i * p..(i + 1) * p];
            let c = t.cycle[i];
            if c >= n_cycles {
                return Err(UncertaintyError::Shape("cycle index"));
            }
            counts[c] += 1;
            for j in 0..p {
                scores[c][j] += a * t.residual[i] * row[j];
                for k in 0..p {
                    h[j][k] += a * row[j] * row[k];
                }
            }
            if let Some((b, _)) = t.balance {
                if b != 0.0 {
                    for j in 0..p {
                        u[j] += a * t.measured[i] / b * row[j];
                    }
                }
            }
        }
        if !t.q_av_gradient.is_empty() {
            let g = &t.q_av_gradient;
            for j in 0..p {
                u[j] -= t.q_av_weight * g[j];
                for k in 0..p {
                    h[j][k] += t.q_av_weight * g[j] * g[k];
                }
            }
        }
        // Cycles holding no compared sample do not count.
        let used: Vec<&Vec<f64>> = scores
            .iter()
            .zip(&counts)
            .filter(|(_, n)| **n > 0)
            .map(|(s, _)| s)
            .collect();
        let c_r = used.len();
        cycles += c_r;
        if c_r >= 2 {
            let mean: Vec<f64> = (0..p)
                .map(|j| used.iter().map(|s| s[j]).sum::<f64>() / c_r as f64)
                .collect();
            let f = c_r as f64 / (c_r as f64 - 1.0);
            for s in &used {
                for j in 0..p {
                    for k in 0..p {
                        meat[j][k] += f * (s[j] - mean[j]) * (s[k] - mean[k]);
                    }
                }
            }
        }
        if let Some((_, sigma)) = t.balance {
            if sigma.is_finite() && sigma > 0.0 {
                for j in 0..p {
                    for k in 0..p {
                        meat[j][k] += sigma * sigma * u[j] * u[k];
                    }
                }
            }
        }
    }
    if cycles < 2 {
        return Err(UncertaintyError::TooFewCycles(cycles));
    }
    let hi = invert(&h).ok_or(UncertaintyError::Singular)?;
    let c = mul(&mul(&hi, &meat), &hi);
    let cov = (0..p)
        .map(|i| (0..p).map(|j| 0.5 * (c[i][j] + c[j][i])).collect())
        .collect();
    Ok(Covariance {
        cov,
        cycles,
        dof: cycles - 1,
    })
}

fn mul(a: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = a.len();
    let m = b.first().map_or(0, Vec::len);
    (0..n)
        .map(|i| {
            (0..m)
                .map(|j| (0..b.len()).map(|k| a[i][k] * b[k][j]).sum())
                .collect()
        })
        .collect()
}

/// Inverse of a symmetric positive semi-definite matrix, scaled to unit diagonal first;
/// `None` when it is singular to ~1e-10 relative (or has a non-positive diagonal).
pub fn invert(m: &[Vec<f64>]) -> Option<Vec<Vec<f64>>> {
    let n = m.len();
    let d: Vec<f64> = (0..n).map(|i| m[i][i]).collect();
    if d.iter().any(|v| !(*v > 0.0 && v.is_finite())) {
        return None;
    }
    let s: Vec<f64> = d.iter().map(|v| 1.0 / v.sqrt()).collect();
    let mut a: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| m[i][j] * s[i] * s[j]).collect())
        .collect();
    let mut inv: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| f64::from(u8::from(i == j))).collect())
        .collect();
    for col in 0..n {
        let piv = (col..n).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].is_nan() || a[piv][col].abs() <= 1e-10 {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let p = a[col][col];
        for j in 0..n {
            a[col][j] /= p;
            inv[col][j] /= p;
        }
        for r in 0..n {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    for j in 0..n {
                        a[r][j] -= f * a[col][j];
                        inv[r][j] -= f * inv[col][j];
                    }
                }
            }
        }
    }
    Some(
        (0..n)
            .map(|i| (0..n).map(|j| inv[i][j] * s[i] * s[j]).collect())
            .collect(),
    )
}

/// The 0.975 quantile of Student's t with `nu` degrees of freedom: exact for 1 and 2, the
/// Cornish–Fisher expansion (Abramowitz & Stegun 26.7.5) above (within 0.2 % at ν = 3).
pub fn student_t_975(nu: f64) -> f64 {
    const Z: f64 = 1.959_963_984_540_054;
    if nu < 1.5 {
        return 12.706_204_736;
    }
    if nu < 2.5 {
        return 4.302_652_730;
    }
    let z = Z;
    let g1 = (z.powi(3) + z) / 4.0;
    let g2 = (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / 96.0;
    let g3 = (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z) / 384.0;
    let g4 = (79.0 * z.powi(9) + 776.0 * z.powi(7) + 1482.0 * z.powi(5)
        - 1920.0 * z.powi(3)
        - 945.0 * z)
        / 92160.0;
    z + g1 / nu + g2 / nu.powi(2) + g3 / nu.powi(3) + g4 / nu.powi(4)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn the_t_quantile_matches_the_tables() {
        for (nu, t) in [
            (1.0, 12.706),
            (2.0, 4.303),
            (3.0, 3.182),
            (5.0, 2.571),
            (10.0, 2.228),
            (30.0, 2.042),
            (1e6, 1.960),
        ] {
            assert!(
                (student_t_975(nu) / t - 1.0).abs() < 2e-3,
                "ν = {nu}: {}",
                student_t_975(nu)
            );
        }
    }

    #[test]
    fn inversion_refuses_a_singular_matrix() {
        let m = vec![vec![4.0, 2.0], vec![2.0, 3.0]];
        let i = invert(&m).unwrap();
        let id = mul(&m, &i);
        for (r, row) in id.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!((v - f64::from(u8::from(r == c))).abs() < 1e-12);
            }
        }
        assert!(invert(&[vec![1.0, 1.0], vec![1.0, 1.0]]).is_none());
        assert!(invert(&[vec![0.0]]).is_none());
    }

    /// Mean of y fitted as x: J = −1 per sample; with noise constant within a cycle (fully
    /// correlated) the error is σ/√cycles, not σ/√samples.
    #[test]
    fn correlated_noise_within_cycles_gives_the_per_cycle_error() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let (cycles, per) = (400, 50);
        let mut t = Terms::default();
        let mut y = Vec::new();
        for c in 0..cycles {
            let v = noise.sample(&mut rng);
            for _ in 0..per {
                y.push(v + 0.01 * noise.sample(&mut rng));
                t.cycle.push(c);
            }
        }
        let mean = y.iter().sum::<f64>() / y.len() as f64;
        t.residual = y.iter().map(|v| v - mean).collect();
        t.measured = y.clone();
        t.jacobian = vec![-1.0; y.len()];
        let cov = sandwich(&[t], 1).unwrap();
        let se = cov.stderr()[0];
        let expect = 1.0 / (cycles as f64).sqrt();
        assert!((se / expect - 1.0).abs() < 0.15, "se {se} vs {expect}");
        assert_eq!(cov.cycles, cycles);
    }

    #[test]
    fn the_balance_error_adds_through_the_q_av_term() {
        // One parameter that only the balance determines: a tiny waveform gradient, a Q_av
        // gradient of 1 µL/s per unit x, w large: se(x) → σ_b.
        let n = 100;
        let t = Terms {
            residual: vec![0.0; n],
            measured: vec![0.0; n],
            cycle: (0..n).map(|i| i / 10).collect(),
            jacobian: vec![1e-6; n],
            q_av_gradient: vec![1.0],
            q_av_weight: 100.0,
            balance: Some((1.0, 0.03)),
        };
        let se = sandwich(&[t], 1).unwrap().stderr()[0];
        assert!((se / 0.03 - 1.0).abs() < 1e-3, "{se}");
    }
}
