//! Nelder–Mead simplex minimisation (Lagarias, Reeds, Wright & Wright, "Convergence
//! properties of the Nelder–Mead simplex method in low dimensions", SIAM J. Optim. 9 (1998)):
//! reflection 1, expansion 2, contraction ½, shrink ½.
//!
//! Why this method: the objective (RMS of measured − model Q over a recording) comes from a
//! full replay of the model, has no analytic gradient, and has one to five parameters; the
//! simplex needs only values, tolerates an infinite value for an invalid point, and
//! converges in a few hundred evaluations in that range.

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Most objective evaluations.
    pub max_evaluations: usize,
    /// Stop when every vertex is within this of the best (∞-norm, in x).
    pub x_tolerance: f64,
    /// … and every value within this (relative to |f_best|, absolute below 1e-30).
    pub f_tolerance: f64,
    /// Initial simplex: the start plus `initial_step` along each axis.
    pub initial_step: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            max_evaluations: 400,
            x_tolerance: 1e-4,
            f_tolerance: 1e-6,
            initial_step: 0.1,
        }
    }
}

/// The result.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    /// The best point.
    pub x: Vec<f64>,
    /// f there.
    pub f: f64,
    /// Evaluations used.
    pub evaluations: usize,
    /// Whether the tolerances were met (false: `max_evaluations` ran out).
    pub converged: bool,
}

/// Minimises `f` from `start`. `f` may return +∞ (or NaN, treated as +∞) for points outside
/// its domain. An error of `f` stops the search and is returned.
pub fn minimize<E>(
    mut f: impl FnMut(&[f64]) -> Result<f64, E>,
    start: &[f64],
    settings: &Settings,
) -> Result<Minimum, E> {
    let n = start.len();
    let mut evaluations = 0usize;
    let mut eval = |x: &[f64], evaluations: &mut usize| -> Result<f64, E> {
        *evaluations += 1;
        let v = f(x)?;
        Ok(if v.is_nan() { f64::INFINITY } else { v })
    };
    let mut simplex: Vec<(Vec<f64>, f64)> = Vec::with_capacity(n + 1);
    let f0 = eval(start, &mut evaluations)?;
    simplex.push((start.to_vec(), f0));
    for i in 0..n {
        let mut x = start.to_vec();
        x[i] += settings.initial_step;
        let fx = eval(&x, &mut evaluations)?;
        simplex.push((x, fx));
    }
    if n == 0 {
        return Ok(Minimum {
            x: Vec::new(),
            f: f0,
            evaluations,
            converged: true,
        });
    }
    let mut converged = false;
    while evaluations < settings.max_evaluations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best_x, best_f) = (simplex[0].0.clone(), simplex[0].1);
        let x_spread = simplex[1..]
            .iter()
            .flat_map(|(x, _)| x.iter().zip(&best_x).map(|(a, b)| (a - b).abs()))
            .fold(0.0, f64::max);
        let f_spread = simplex[1..]
            .iter()
            .map(|(_, v)| (v - best_f).abs())
            .fold(0.0, f64::max);
        if x_spread <= settings.x_tolerance
            && f_spread <= settings.f_tolerance * best_f.abs().max(1e-30)
        {
            converged = true;
            break;
        }
        // Centroid of all but the worst.
        let mut c = vec![0.0; n];
        for (x, _) in &simplex[..n] {
            for (ci, xi) in c.iter_mut().zip(x) {
                *ci += xi / n as f64;
            }
        }
        let worst = simplex[n].clone();
        let along = |t: f64| -> Vec<f64> {
            c.iter()
                .zip(&worst.0)
                .map(|(ci, wi)| ci + t * (ci - wi))
                .collect()
        };
        let xr = along(1.0);
        let fr = eval(&xr, &mut evaluations)?;
        if fr < simplex[0].1 {
            let xe = along(2.0);
            let fe = eval(&xe, &mut evaluations)?;
            simplex[n] = if fe < fr { (xe, fe) } else { (xr, fr) };
            continue;
        }
        if fr < simplex[n - 1].1 {
            simplex[n] = (xr, fr);
            continue;
        }
        // Contraction: outside if the reflection improved on the worst, inside otherwise.
        let (xc, fc) = if fr < worst.1 {
            let xc = along(0.5);
            let fc = eval(&xc, &mut evaluations)?;
            (xc, fc)
        } else {
            let xc = along(-0.5);
            let fc = eval(&xc, &mut evaluations)?;
            (xc, fc)
        };
        if fc < worst.1.min(fr) {
            simplex[n] = (xc, fc);
            continue;
        }
        // Shrink towards the best.
        let best = simplex[0].0.clone();
        for v in simplex.iter_mut().skip(1) {
            let x: Vec<f64> = best
                .iter()
                .zip(&v.0)
                .map(|(b, xi)| b + 0.5 * (xi - b))
                .collect();
            let fx = eval(&x, &mut evaluations)?;
            *v = (x, fx);
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    let (x, f) = simplex.swap_remove(0);
    Ok(Minimum {
        x,
        f,
        evaluations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(f: impl Fn(&[f64]) -> f64, start: &[f64], s: &Settings) -> Minimum {
        minimize(|x| Ok::<_, ()>(f(x)), start, s).unwrap()
    }

    #[test]
    fn finds_the_minimum_of_a_shifted_quadratic() {
        let f = |x: &[f64]| (x[0] - 1.5).powi(2) + 10.0 * (x[1] + 0.5).powi(2) + 3.0;
        let s = Settings {
            x_tolerance: 1e-8,
            f_tolerance: 1e-14,
            ..Settings::default()
        };
        let m = run(f, &[0.0, 0.0], &s);
        assert!(m.converged, "{m:?}");
        assert!(
            (m.x[0] - 1.5).abs() < 1e-6 && (m.x[1] + 0.5).abs() < 1e-6,
            "{m:?}"
        );
        assert!((m.f - 3.0).abs() < 1e-10);
    }

    #[test]
    fn follows_the_rosenbrock_valley() {
        let f = |x: &[f64]| 100.0 * (x[1] - x[0] * x[0]).powi(2) + (1.0 - x[0]).powi(2);
        let s = Settings {
            max_evaluations: 2000,
            x_tolerance: 1e-9,
            f_tolerance: 1e-12,
            initial_step: 0.5,
        };
        let m = run(f, &[-1.2, 1.0], &s);
        assert!(
            (m.x[0] - 1.0).abs() < 1e-4 && (m.x[1] - 1.0).abs() < 1e-4,
            "{m:?}"
        );
    }

    #[test]
    fn one_dimension_and_an_infinite_wall() {
        // ln-parameter with a forbidden region: x < −1 is outside the domain.
        let f = |x: &[f64]| {
            if x[0] < -1.0 {
                f64::INFINITY
            } else {
                (x[0] + 0.9).powi(2)
            }
        };
        let m = run(f, &[0.5], &Settings::default());
        assert!((m.x[0] + 0.9).abs() < 1e-3, "{m:?}");
        assert!(m.converged);
    }

    #[test]
    fn stops_at_the_evaluation_budget_and_passes_errors_on() {
        let s = Settings {
            max_evaluations: 10,
            ..Settings::default()
        };
        let m = run(|x| (x[0] - 100.0).powi(2), &[0.0], &s);
        assert!(!m.converged);
        assert!(m.evaluations <= 12, "{m:?}");
        let e = minimize(
            |x| if x[0] > 0.05 { Err("boom") } else { Ok(1.0) },
            &[0.0],
            &s,
        );
        assert_eq!(e, Err("boom"));
    }
}
