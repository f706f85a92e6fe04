//! Levenberg–Marquardt minimisation of a sum of squares ‖r(x)‖², with a forward-difference
//! Jacobian (Marquardt's scaling by the diagonal of JᵀJ; the damping starts nearly at 0, is
//! raised ×2, ×4, … (to at least 1e-3) on a rejected step and lowered by
//! max(1/3, 1 − (2ρ − 1)³) on an accepted one, ρ the ratio of the actual to the predicted
//! reduction; a step is at most `max_step` long in any component).
//!
//! Why this method: the fit's objective is a sum of squares (the mean square of measured −
//! model Q over the compared samples plus w·(Q_av,model − Q_av,balance)², see
//! [`crate::fit::objective`]), and each evaluation gives the whole residual vector for the
//! price of the objective alone ([`crate::fit::series::Prepared::residuals`]). A
//! Gauss–Newton step uses all of it: near the minimum it converges in a few iterations of
//! p + 1 evaluations (p Jacobian columns, which run in parallel, and one trial step), where
//! the simplex ([`crate::fit::nelder_mead`]) needs about 50·p evaluations, one after the
//! other. The damping makes it a gradient step far from the minimum and where the model is
//! not linear enough; a trial outside the parameters' valid ranges counts as rejected.
//!
//! Convergence: when the undamped Gauss–Newton step computed from the Jacobian at the current
//! point is at most `x_tolerance` in every component (x = ln(parameter/nominal): a relative
//! change), that step is tried once more and the better of the two points is the result.
//! Near the minimum the Gauss–Newton iteration contracts the error by a factor that is small
//! when the residuals are small or nearly linear in x, so the result is well within
//! `x_tolerance` of the minimum. Not converged: the evaluation budget ran out, the start is
//! outside the domain, or no step lowers the sum (the damping grew beyond 1e12 times the
//! diagonal); the caller falls back to the simplex (`crate::fit::fit_joint`).

/// When to stop and how to step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Most evaluations of the residual vector (each point of a Jacobian counts).
    pub max_evaluations: usize,
    /// Converged when the Gauss–Newton step is within this in every component (in x).
    pub x_tolerance: f64,
    /// Forward-difference step of the Jacobian, in x.
    pub jacobian_step: f64,
    /// Largest step per iteration in any component (in x); longer steps are scaled down.
    pub max_step: f64,
    /// Initial damping λ, relative to the diagonal of JᵀJ.
    pub initial_damping: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            max_evaluations: 400,
            x_tolerance: 1e-4,
            jacobian_step: 1e-4,
            max_step: 1.0,
            initial_damping: 1e-6,
        }
    }
}

/// Why the iteration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// The Gauss–Newton step met `x_tolerance`.
    Converged,
    /// `max_evaluations` ran out.
    Budget,
    /// No step lowered the sum of squares (damping beyond 1e12).
    Stalled,
    /// The start is outside the domain (or its residuals are not finite).
    StartOutside,
}

/// The result.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    /// The best point.
    pub x: Vec<f64>,
    /// ‖r‖² there (+∞ when the start is outside the domain).
    pub f: f64,
    /// Evaluations of the residual vector.
    pub evaluations: usize,
    /// Jacobians computed.
    pub iterations: usize,
    /// Why it ended.
    pub stop: Stop,
}

impl Minimum {
    /// Whether the tolerance was met.
    pub fn converged(&self) -> bool {
        self.stop == Stop::Converged
    }
}

/// Damping beyond which the iteration is stalled.
const MAX_DAMPING: f64 = 1e12;
/// Least damping after a rejected step: the iteration starts nearly undamped (Gauss–Newton,
/// `initial_damping` 1e-6), and a rejection there goes at once to a damping that shortens
/// the step noticeably.
const MIN_REJECTED_DAMPING: f64 = 1e-3;

fn sum_sq(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// A residual vector that can be used: present, finite, of the expected length.
fn usable(r: Option<Vec<f64>>, m: usize) -> Option<Vec<f64>> {
    r.filter(|r| r.len() == m && r.iter().all(|v| v.is_finite()))
}

/// Minimises ‖r(x)‖² from `start`. `residuals` evaluates r at each of a batch of points (the
/// Jacobian's columns come as one batch, so the caller may evaluate them in parallel) and
/// gives `None` for a point outside its domain; a residual vector that is not finite counts
/// as outside. Its length must not depend on x (a different length counts as outside). An
/// error of `residuals` stops the search and is returned.
pub fn minimize<E>(
    mut residuals: impl FnMut(&[Vec<f64>]) -> Result<Vec<Option<Vec<f64>>>, E>,
    start: &[f64],
    settings: &Settings,
) -> Result<Minimum, E> {
    let n = start.len();
    let mut evaluations = 1usize;
    let first = residuals(&[start.to_vec()])?.into_iter().next().flatten();
    let Some(mut r) = first.filter(|r| r.iter().all(|v| v.is_finite())) else {
        return Ok(Minimum {
            x: start.to_vec(),
            f: f64::INFINITY,
            evaluations,
            iterations: 0,
            stop: Stop::StartOutside,
        });
    };
    let m = r.len();
    let mut x = start.to_vec();
    let mut f = sum_sq(&r);
    let done = |x: Vec<f64>, f: f64, evaluations: usize, iterations: usize, stop: Stop| {
        Ok(Minimum {
            x,
            f,
            evaluations,
            iterations,
            stop,
        })
    };
    if n == 0 || m == 0 {
        return done(x, f, evaluations, 0, Stop::Converged);
    }
    let h = settings.jacobian_step;
    let mut lambda = settings.initial_damping;
    let mut nu = 2.0;
    let mut iterations = 0usize;
    loop {
        // The Jacobian by forward differences (backward where the forward point is outside).
        if evaluations + n > settings.max_evaluations {
            return done(x, f, evaluations, iterations, Stop::Budget);
        }
        let at = |j: usize, s: f64| {
            let mut p = x.clone();
            p[j] += s;
            p
        };
        let fwd: Vec<Vec<f64>> = (0..n).map(|j| at(j, h)).collect();
        let mut cols: Vec<Option<Vec<f64>>> = residuals(&fwd)?
            .into_iter()
            .map(|c| usable(c, m))
            .chain(std::iter::repeat(None))
            .take(n)
            .collect();
        evaluations += n;
        let mut step_of = vec![h; n];
        let missing: Vec<usize> = (0..n).filter(|&j| cols[j].is_none()).collect();
        if !missing.is_empty() {
            if evaluations + missing.len() > settings.max_evaluations {
                return done(x, f, evaluations, iterations, Stop::Budget);
            }
            let back: Vec<Vec<f64>> = missing.iter().map(|&j| at(j, -h)).collect();
            let got = residuals(&back)?;
            evaluations += missing.len();
            for (&j, c) in missing.iter().zip(got.into_iter().map(|c| usable(c, m))) {
                cols[j] = c;
                step_of[j] = -h;
            }
        }
        iterations += 1;
        // J column j = (r(x + s e_j) − r(x)) / s; a column whose both points are outside
        // stays zero (that parameter does not move in this iteration).
        let jac: Vec<Vec<f64>> = cols
            .into_iter()
            .zip(&step_of)
            .map(|(c, s)| match c {
                Some(c) => c.iter().zip(&r).map(|(a, b)| (a - b) / s).collect(),
                None => vec![0.0; m],
            })
            .collect();
        let mut a = vec![vec![0.0; n]; n];
        let mut g = vec![0.0; n];
        for j in 0..n {
            g[j] = dot(&jac[j], &r);
            for k in j..n {
                let v = dot(&jac[j], &jac[k]);
                a[j][k] = v;
                a[k][j] = v;
            }
        }
        let max_diag = (0..n).map(|j| a[j][j]).fold(0.0, f64::max);
        if !(max_diag > 0.0 && max_diag.is_finite()) {
            // r does not depend on x here: nothing to step along.
            return done(x, f, evaluations, iterations, Stop::Converged);
        }
        let d: Vec<f64> = (0..n).map(|j| a[j][j].max(1e-12 * max_diag)).collect();
        let gauss_newton = solve_damped(&a, &d, 1e-12, &g);
        let gn_small = gauss_newton
            .as_ref()
            .is_some_and(|s| s.iter().all(|v| v.abs() <= settings.x_tolerance));
        if gn_small {
            lambda = lambda.min(1e-12);
        }
        // Damped steps until one lowers the sum.
        loop {
            let Some(mut step) = solve_damped(&a, &d, lambda, &g) else {
                lambda *= nu;
                nu *= 2.0;
                if lambda > MAX_DAMPING {
                    return done(x, f, evaluations, iterations, Stop::Stalled);
                }
                continue;
            };
            let longest = step.iter().fold(0.0f64, |s, v| s.max(v.abs()));
            if longest > settings.max_step {
                for v in &mut step {
                    *v *= settings.max_step / longest;
                }
            }
            // Predicted reduction of the linear model: −2gᵀδ − δᵀAδ.
            let a_step: Vec<f64> = a.iter().map(|row| dot(row, &step)).collect();
            let predicted = -2.0 * dot(&g, &step) - dot(&step, &a_step);
            if evaluations >= settings.max_evaluations {
                return done(x, f, evaluations, iterations, Stop::Budget);
            }
            let trial: Vec<f64> = x.iter().zip(&step).map(|(a, b)| a + b).collect();
            let got = residuals(std::slice::from_ref(&trial))?
                .into_iter()
                .next()
                .flatten();
            evaluations += 1;
            let got = usable(got, m).map(|r| {
                let f = sum_sq(&r);
                (r, f)
            });
            match got {
                Some((r_new, f_new)) if f_new < f => {
                    let rho = if predicted > 0.0 {
                        (f - f_new) / predicted
                    } else {
                        1.0
                    };
                    x = trial;
                    r = r_new;
                    f = f_new;
                    if gn_small {
                        return done(x, f, evaluations, iterations, Stop::Converged);
                    }
                    lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    lambda = lambda.max(1e-12);
                    nu = 2.0;
                    break;
                }
                _ => {
                    if gn_small {
                        // Within tolerance already: the step is below the model's noise.
                        return done(x, f, evaluations, iterations, Stop::Converged);
                    }
                    lambda = (lambda * nu).max(MIN_REJECTED_DAMPING);
                    nu *= 2.0;
                    if lambda > MAX_DAMPING {
                        return done(x, f, evaluations, iterations, Stop::Stalled);
                    }
                }
            }
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Solves (A + λ·diag(d)) δ = −g by Gaussian elimination with partial pivoting on the
/// system scaled to unit diagonal; `None` when it is singular or not finite.
fn solve_damped(a: &[Vec<f64>], d: &[f64], lambda: f64, g: &[f64]) -> Option<Vec<f64>> {
    let n = g.len();
    let s: Vec<f64> = d.iter().map(|v| 1.0 / v.sqrt()).collect();
    let mut m: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            let mut row: Vec<f64> = (0..n).map(|j| a[i][j] * s[i] * s[j]).collect();
            row[i] += lambda;
            row.push(-g[i] * s[i]);
            row
        })
        .collect();
    for col in 0..n {
        let piv = (col..n).max_by(|&p, &q| m[p][col].abs().total_cmp(&m[q][col].abs()))?;
        let pivot = m[piv][col].abs();
        if pivot.is_nan() || pivot <= 1e-14 {
            return None;
        }
        m.swap(col, piv);
        let (top, below) = m.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for row in below.iter_mut() {
            let factor = row[col] / pivot_row[col];
            if factor != 0.0 {
                for (v, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                    *v -= factor * p;
                }
            }
        }
    }
    let mut y = vec![0.0; n];
    for i in (0..n).rev() {
        let mut v = m[i][n];
        for k in i + 1..n {
            v -= m[i][k] * y[k];
        }
        y[i] = v / m[i][i];
    }
    let step: Vec<f64> = y.iter().zip(&s).map(|(y, s)| y * s).collect();
    step.iter().all(|v| v.is_finite()).then_some(step)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(r: impl Fn(&[f64]) -> Option<Vec<f64>>, start: &[f64], settings: &Settings) -> Minimum {
        minimize(
            |points: &[Vec<f64>]| Ok::<_, ()>(points.iter().map(|p| r(p)).collect()),
            start,
            settings,
        )
        .unwrap()
    }

    /// Linear least squares y ≈ a + b·t + c·t² against the normal equations' solution.
    #[test]
    fn linear_least_squares_meets_the_normal_equations() {
        let t: Vec<f64> = (0..40).map(|i| f64::from(i) * 0.25).collect();
        // Data off any quadratic (a cosine), so the residual at the minimum is not zero.
        let y: Vec<f64> = t
            .iter()
            .map(|t| 1.0 + 0.5 * t - 0.02 * t * t + 0.3 * (1.7 * t).cos())
            .collect();
        let r = |x: &[f64]| {
            Some(
                t.iter()
                    .zip(&y)
                    .map(|(t, y)| x[0] + x[1] * t + x[2] * t * t - y)
                    .collect(),
            )
        };
        // Closed form: (XᵀX) β = Xᵀy, solved here by Cramer's rule.
        let mut xtx = [[0.0; 3]; 3];
        let mut xty = [0.0; 3];
        for (t, y) in t.iter().zip(&y) {
            let row = [1.0, *t, t * t];
            for i in 0..3 {
                xty[i] += row[i] * y;
                for j in 0..3 {
                    xtx[i][j] += row[i] * row[j];
                }
            }
        }
        let det3 = |m: [[f64; 3]; 3]| {
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        };
        let det = det3(xtx);
        let beta: Vec<f64> = (0..3)
            .map(|k| {
                let mut mk = xtx;
                for i in 0..3 {
                    mk[i][k] = xty[i];
                }
                det3(mk) / det
            })
            .collect();
        let s = Settings {
            x_tolerance: 1e-8,
            ..Settings::default()
        };
        let min = run(r, &[0.0, 0.0, 0.0], &s);
        assert!(min.converged(), "{min:?} vs {beta:?}");
        for (a, b) in min.x.iter().zip(&beta) {
            assert!(
                (a - b).abs() < 1e-8 * (1.0 + b.abs()),
                "{min:?} vs {beta:?}"
            );
        }
        // A linear problem: nearly one Gauss–Newton step (the small initial damping shortens
        // it along the poorly determined directions), then the steps that confirm it.
        assert!(min.iterations <= 4, "{min:?}");
        let f_beta: f64 = r(&beta).unwrap().iter().map(|v| v * v).sum();
        assert!(min.f <= f_beta * (1.0 + 1e-12), "{} vs {f_beta}", min.f);
    }

    /// Rosenbrock's function as residuals (10(x₂ − x₁²), 1 − x₁): minimum 0 at (1, 1),
    /// from the classical start (−1.2, 1) through the curved valley.
    #[test]
    fn rosenbrock_residuals_reach_the_minimum() {
        let r = |x: &[f64]| Some(vec![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]);
        let s = Settings {
            x_tolerance: 1e-9,
            jacobian_step: 1e-7,
            ..Settings::default()
        };
        let min = run(r, &[-1.2, 1.0], &s);
        assert!(min.converged(), "{min:?}");
        assert!(
            (min.x[0] - 1.0).abs() < 1e-6 && (min.x[1] - 1.0).abs() < 1e-6,
            "{min:?}"
        );
        assert!(min.f < 1e-12, "{min:?}");
        // Far fewer evaluations than the simplex's ~200 on the same problem.
        assert!(min.evaluations < 100, "{min:?}");
    }

    /// A nonlinear fit with noise (exponential decay, the parameter in ln form as the fit's
    /// x) against the minimum found by a fine grid search.
    #[test]
    fn a_nonlinear_fit_with_a_residual_matches_a_grid_search() {
        let t: Vec<f64> = (0..60).map(|i| f64::from(i) * 0.05).collect();
        // Deterministic "noise" (a fixed pseudo-random sequence).
        let y: Vec<f64> = t
            .iter()
            .enumerate()
            .map(|(i, t)| 2.0 * (-1.3 * t).exp() + 0.01 * ((i * 7919 % 13) as f64 - 6.0))
            .collect();
        let ss = |x: &[f64]| -> f64 {
            t.iter()
                .zip(&y)
                .map(|(t, y)| (2.0 * x[0].exp() * (-1.3 * x[1].exp() * t).exp() - y).powi(2))
                .sum()
        };
        let r = |x: &[f64]| {
            Some(
                t.iter()
                    .zip(&y)
                    .map(|(t, y)| 2.0 * x[0].exp() * (-1.3 * x[1].exp() * t).exp() - y)
                    .collect(),
            )
        };
        let min = run(r, &[0.3, -0.3], &Settings::default());
        assert!(min.converged(), "{min:?}");
        // Grid of ±0.002 around the result, 1e-5 apart: nothing lower than the result by
        // more than rounding.
        let mut best = f64::INFINITY;
        for i in -200..=200 {
            for j in -200..=200 {
                let p = [
                    min.x[0] + 1e-5 * f64::from(i),
                    min.x[1] + 1e-5 * f64::from(j),
                ];
                best = best.min(ss(&p));
            }
        }
        assert!(min.f <= best * (1.0 + 1e-6), "{} vs grid {best}", min.f);
        assert!((min.f - ss(&min.x)).abs() <= 1e-12 * min.f);
    }

    #[test]
    fn a_trial_outside_the_domain_is_a_rejected_step() {
        // Minimum of (x − 3)² beyond a wall at x = 2: the result stays inside, at the wall's
        // side, and the solver does not fail.
        let r = |x: &[f64]| (x[0] <= 2.0).then(|| vec![x[0] - 3.0]);
        let min = run(r, &[0.0], &Settings::default());
        assert!(min.x[0] <= 2.0 && min.x[0] > 1.9, "{min:?}");
        // Outside at the start: reported, no iteration.
        let min = run(|_| None, &[0.0], &Settings::default());
        assert_eq!(min.stop, Stop::StartOutside);
        assert_eq!(min.evaluations, 1);
    }

    #[test]
    fn stops_at_the_evaluation_budget_and_passes_errors_on() {
        let s = Settings {
            max_evaluations: 5,
            ..Settings::default()
        };
        let r = |x: &[f64]| Some(vec![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]);
        let min = run(r, &[-1.2, 1.0], &s);
        assert_eq!(min.stop, Stop::Budget);
        assert!(min.evaluations <= 5, "{min:?}");
        let e = minimize(
            |p: &[Vec<f64>]| {
                if p.iter().any(|p| p[0] > 0.5) {
                    Err("boom")
                } else {
                    Ok(p.iter().map(|p| Some(vec![p[0] - 1.0])).collect())
                }
            },
            &[0.0],
            &Settings::default(),
        );
        assert_eq!(e, Err("boom"));
    }
}
