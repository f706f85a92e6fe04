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
    /// Phase of each sample in its cycle, [0, 1) (empty: no discrepancy term).
    pub phase: Vec<f64>,
    /// The fitted model's Q_av, µL/s (with `balance`: the Q_av tension of the discrepancy).
    pub q_av_model: Option<f64>,
    /// Consecutive cycles the discrepancy, the noise floor and the systematic part take as
    /// one (0 or 1: each cycle on its own): a recording whose records were thinned to a
    /// share s has them 1/s at a time, so that each holds about one whole cycle's samples at
    /// every phase, as the phase bins need. The statistical part is per cycle regardless.
    pub discrepancy_group: usize,
}

/// The Newey–West bandwidth (cycles) of the statistical part for `c` cycles: ⌈c^(1/3)⌉.
pub fn hac_lags(c: usize) -> usize {
    (c as f64).cbrt().ceil() as usize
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

/// The sandwich covariance for `p` parameters from each recording's terms: the statistical
/// part and the calibration's (the budget without its discrepancy term).
pub fn sandwich(terms: &[Terms], p: usize) -> Result<Covariance, UncertaintyError> {
    let b = budget(terms, p)?;
    let cov = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| b.statistical.cov[i][j] + b.calibration[i][j])
                .collect()
        })
        .collect();
    Ok(Covariance {
        cov,
        ..b.statistical
    })
}

/// The error budget of a fit: Cov(x) in three parts that add up to the total.
#[derive(Debug, Clone, PartialEq)]
pub struct Budget {
    /// What averages away with more cycles: the cycle-clustered sandwich of the residuals.
    pub statistical: Covariance,
    /// The Q_av calibration's error (the balance's standard error, or the stated error of a
    /// given Q_av) through the calibration scale and the Q_av term: the same in every cycle.
    pub calibration: Vec<Vec<f64>>,
    /// The model–data discrepancy: the mean residual waveform (the part of the mismatch that
    /// is the same in every cycle, less its cycle-to-cycle noise) taken as one draw of a
    /// stationary random function on the cycle, propagated through the fit.
    pub discrepancy: Vec<Vec<f64>>,
    /// statistical + calibration + discrepancy.
    pub total: Covariance,
    /// Per recording (in the order of the terms): how well the model describes it.
    pub spread: Vec<Spread>,
}

/// The residuals of one recording split into noise and systematic mismatch, µL/s.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Spread {
    /// The noise floor: RMS of the residuals' cycle-to-cycle spread at a fixed phase
    /// (per sample; what no model can fit). None: fewer than 2 cycles.
    pub noise_floor_ul_s: Option<f64>,
    /// RMS of the mean residual waveform over the cycle, less what the noise puts in it:
    /// the part of the mismatch that is the same in every cycle. None: fewer than 2 cycles.
    pub systematic_ul_s: Option<f64>,
    /// RMS of the residuals at the records' samples (the same samples as the two above).
    pub rms_ul_s: Option<f64>,
}

/// Phase bins of the discrepancy's spectrum (at most; fewer when a cycle holds fewer samples).
pub const DISCREPANCY_BINS: usize = 128;

/// The full error budget (see [`Budget`]) for `p` parameters.
pub fn budget(terms: &[Terms], p: usize) -> Result<Budget, UncertaintyError> {
    let mut h = vec![vec![0.0; p]; p];
    let mut meat_stat = vec![vec![0.0; p]; p];
    let mut meat_cal = vec![vec![0.0; p]; p];
    let mut meat_disc = vec![vec![0.0; p]; p];
    let mut cycles = 0usize;
    let mut spread = Vec::with_capacity(terms.len());
    for t in terms {
        let n = t.residual.len();
        if t.jacobian.len() != n * p || t.measured.len() != n || t.cycle.len() != n {
            return Err(UncertaintyError::Shape("samples"));
        }
        if !t.q_av_gradient.is_empty() && t.q_av_gradient.len() != p {
            return Err(UncertaintyError::Shape("Q_av gradient"));
        }
        if !t.phase.is_empty() && t.phase.len() != n {
            return Err(UncertaintyError::Shape("phase"));
        }
        if n == 0 {
            spread.push(Spread::default());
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
            let d: Vec<Vec<f64>> = used
                .iter()
                .map(|s| (0..p).map(|j| s[j] - mean[j]).collect())
                .collect();
            // Newey–West (Bartlett weights) over the cycles in their order: neighbouring
            // cycles' scores may be correlated (a slow drift, a transient), which clusters
            // of single cycles cannot see.
            let lags = hac_lags(c_r).min(c_r - 1);
            for l in 0..=lags {
                let w = if l == 0 {
                    1.0
                } else {
                    2.0 * (1.0 - l as f64 / (lags as f64 + 1.0))
                };
                for c in 0..c_r - l {
                    for j in 0..p {
                        for k in 0..p {
                            let v = if l == 0 {
                                d[c][j] * d[c][k]
                            } else {
                                0.5 * (d[c][j] * d[c + l][k] + d[c + l][j] * d[c][k])
                            };
                            meat_stat[j][k] += f * w * v;
                        }
                    }
                }
            }
        }
        if let Some((b, sigma)) = t.balance {
            if sigma.is_finite() && sigma > 0.0 {
                for j in 0..p {
                    for k in 0..p {
                        meat_cal[j][k] += sigma * sigma * u[j] * u[k];
                    }
                }
            }
            // The Q_av tension: where the fitted model's Q_av misses the calibration's, the
            // waveform and the calibration disagree by that much; the calibration target is
            // then uncertain by the miss too (a discrepancy, the same in every cycle).
            if let Some(m) = t.q_av_model.filter(|_| !t.q_av_gradient.is_empty()) {
                let miss = m - b;
                if miss.is_finite() {
                    for j in 0..p {
                        for k in 0..p {
                            meat_disc[j][k] += miss * miss * u[j] * u[k];
                        }
                    }
                }
            }
        }
        let (d, sp) = discrepancy(t, p, n_cycles);
        for j in 0..p {
            for k in 0..p {
                meat_disc[j][k] += d[j][k];
            }
        }
        spread.push(sp);
    }
    if cycles < 2 {
        return Err(UncertaintyError::TooFewCycles(cycles));
    }
    let hi = invert(&h).ok_or(UncertaintyError::Singular)?;
    let sandwich_of = |m: &[Vec<f64>]| {
        let c = mul(&mul(&hi, m), &hi);
        (0..p)
            .map(|i| (0..p).map(|j| 0.5 * (c[i][j] + c[j][i])).collect())
            .collect::<Vec<Vec<f64>>>()
    };
    let stat = sandwich_of(&meat_stat);
    let cal = sandwich_of(&meat_cal);
    let disc = sandwich_of(&meat_disc);
    let total = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| stat[i][j] + cal[i][j] + disc[i][j])
                .collect()
        })
        .collect();
    Ok(Budget {
        statistical: Covariance {
            cov: stat,
            cycles,
            dof: cycles - 1,
        },
        calibration: cal,
        discrepancy: disc,
        total: Covariance {
            cov: total,
            cycles,
            dof: cycles - 1,
        },
        spread,
    })
}

/// Σ_k P(k)·conj(A_j(k))·A_l(k) / B² with A the DFT of `a` (B bins): Σ_bb' a_b c(b − b') a'_b'
/// for the circular autocovariance c whose periodogram is P.
fn dft(x: &[f64]) -> Vec<num_complex::Complex64> {
    let b = x.len();
    let w = -2.0 * std::f64::consts::PI / b as f64;
    (0..b)
        .map(|k| {
            x.iter()
                .enumerate()
                .map(|(i, v)| num_complex::Complex64::from_polar(*v, w * ((k * i) % b) as f64))
                .sum()
        })
        .collect()
}

/// The discrepancy's contribution to the score's covariance for one recording, and the
/// residuals' noise floor and systematic part.
///
/// The residuals folded over the cycle: at each phase bin their mean over the cycles (the
/// part that is the same in every cycle) and their spread (the noise). The periodogram of
/// the mean waveform less the noise's share of it (1/C of the noise's own periodogram) is
/// the discrepancy's spectrum; taking the discrepancy δ(φ) as a stationary random function
/// on the cycle with that spectrum (Kennedy & O'Hagan 2001's discrepancy term, with its
/// covariance estimated from the data instead of given a prior), it moves the score by
/// Σ_b w_b J̄_b δ_b (w_b the bin's share of the samples, J̄_b its mean Jacobian row), whose
/// covariance is Σ_k P(k) conj(A_j(k)) A_l(k) / B² with A the DFT of w J̄.
fn discrepancy(t: &Terms, p: usize, n_cycles: usize) -> (Vec<Vec<f64>>, Spread) {
    let zero = vec![vec![0.0; p]; p];
    let n = t.residual.len();
    // A thinned recording's cycles taken `group` at a time, so that each holds about the
    // samples of one whole cycle (`Terms::discrepancy_group`).
    let group = t.discrepancy_group.max(1);
    let n_cycles = n_cycles.div_ceil(group);
    let used_cycles = {
        let mut seen = vec![false; n_cycles];
        for c in &t.cycle {
            seen[*c / group] = true;
        }
        seen.iter().filter(|s| **s).count()
    };
    if t.phase.is_empty() || used_cycles < 2 {
        return (zero, Spread::default());
    }
    let rms = (t.residual.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let per_cycle = n as f64 / used_cycles as f64;
    let bin_of =
        |phase: f64, bins: usize| ((phase.rem_euclid(1.0) * bins as f64) as usize).min(bins - 1);
    // Fine bins (about one sample per cycle and bin): the noise floor and the systematic RMS.
    let fine = (per_cycle.round() as usize).max(4);
    let mut sum = vec![0.0; fine];
    let mut cnt = vec![0usize; fine];
    for i in 0..n {
        let b = bin_of(t.phase[i], fine);
        sum[b] += t.residual[i];
        cnt[b] += 1;
    }
    let mean: Vec<f64> = sum
        .iter()
        .zip(&cnt)
        .map(|(s, c)| if *c > 0 { s / *c as f64 } else { 0.0 })
        .collect();
    let mut ss = 0.0;
    for i in 0..n {
        let b = bin_of(t.phase[i], fine);
        ss += (t.residual[i] - mean[b]).powi(2);
    }
    let filled = cnt.iter().filter(|c| **c > 0).count();
    let noise2 = if n > filled {
        ss / (n - filled) as f64
    } else {
        0.0
    };
    let (mut sys2, mut wsum) = (0.0, 0.0);
    for (m, c) in mean.iter().zip(&cnt) {
        if *c > 0 {
            let w = *c as f64;
            sys2 += w * (m * m - noise2 / w);
            wsum += w;
        }
    }
    let sys2 = if wsum > 0.0 {
        (sys2 / wsum).max(0.0)
    } else {
        0.0
    };
    let spread = Spread {
        noise_floor_ul_s: Some(noise2.sqrt()),
        systematic_ul_s: Some(sys2.sqrt()),
        rms_ul_s: Some(rms),
    };
    // Coarse bins: the discrepancy's spectrum.
    let bins = fine.min(DISCREPANCY_BINS);
    let mut cell = vec![vec![(0.0, 0usize); bins]; n_cycles];
    let mut jbar = vec![vec![0.0; p]; bins];
    for i in 0..n {
        let b = bin_of(t.phase[i], bins);
        let c = &mut cell[t.cycle[i] / group][b];
        c.0 += t.residual[i];
        c.1 += 1;
        for (acc, v) in jbar[b].iter_mut().zip(&t.jacobian[i * p..(i + 1) * p]) {
            *acc += v;
        }
    }
    // The mean waveform over the cycles that hold each bin.
    let mut rbar = vec![0.0; bins];
    let mut rc = vec![0usize; bins];
    for cyc in &cell {
        for (b, (s, k)) in cyc.iter().enumerate() {
            if *k > 0 {
                rbar[b] += s / *k as f64;
                rc[b] += 1;
            }
        }
    }
    for b in 0..bins {
        if rc[b] > 0 {
            rbar[b] /= rc[b] as f64;
        }
    }
    // The noise's periodogram from the whole cycles' deviations from the mean waveform.
    let mut pn = vec![0.0; bins];
    let mut whole = 0usize;
    for cyc in &cell {
        if cyc.iter().all(|(_, k)| *k > 0) {
            let d: Vec<f64> = cyc
                .iter()
                .zip(&rbar)
                .map(|((s, k), m)| s / *k as f64 - m)
                .collect();
            for (acc, x) in pn.iter_mut().zip(dft(&d)) {
                *acc += x.norm_sqr();
            }
            whole += 1;
        }
    }
    let pr = dft(&rbar);
    let c_eff = used_cycles as f64;
    let pd: Vec<f64> = pr
        .iter()
        .enumerate()
        .map(|(k, x)| {
            let noise = if whole >= 2 {
                pn[k] / whole as f64 * whole as f64 / (whole as f64 - 1.0) / c_eff
            } else {
                0.0
            };
            (x.norm_sqr() - noise).max(0.0)
        })
        .collect();
    let a: Vec<Vec<num_complex::Complex64>> = (0..p)
        .map(|j| {
            let v: Vec<f64> = (0..bins).map(|b| jbar[b][j] / n as f64).collect();
            dft(&v)
        })
        .collect();
    let b2 = (bins * bins) as f64;
    let mut d = zero;
    for j in 0..p {
        for l in 0..p {
            d[j][l] = (0..bins)
                .map(|k| pd[k] * (a[j][k].conj() * a[l][k]).re)
                .sum::<f64>()
                / b2;
        }
    }
    (d, spread)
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
            phase: Vec::new(),
            q_av_model: None,
            discrepancy_group: 1,
        };
        let se = sandwich(&[t], 1).unwrap().stderr()[0];
        assert!((se / 0.03 - 1.0).abs() < 1e-3, "{se}");
    }
}
