//! The static Young modulus from a table of (p, w0) measurements (paper §2).
//!
//! The paper's static formula for a clamped circular plate under a uniform load p with centre
//! deflection w0 is E = (3/16)(R⁴/h³)(1−ν²) p/w0. With several measurements the slope
//! k = w0/p is fitted by least squares through the origin (k = Σ p w0 / Σ p²), and
//! E = (3/16)(R⁴/h³)(1−ν²)/k. The standard error of k comes from the residuals with n−1 degrees
//! of freedom, σ_E = E σ_k / k. A fit with an intercept (w0 = a + k p) is reported as a check.
//!
//! The table is CSV with a header naming the units: one pressure column (`p_kpa` or `p_pa`) and
//! one deflection column (`w0_um`, `w0_mm` or `w0_m`); other columns are ignored. Lines whose
//! first non-blank character is `#` and blank lines are skipped.

/// Why a fit was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum YoungError {
    /// Fewer than two measurements.
    #[error("need at least 2 (p, w0) points, got {0}")]
    TooFewPoints(usize),
    /// A measurement is NaN or infinite.
    #[error("point {index} is not finite: p = {p} Pa, w0 = {w0} m")]
    NonFinite {
        /// Zero-based index of the point.
        index: usize,
        /// Its pressure in Pa.
        p: f64,
        /// Its deflection in m.
        w0: f64,
    },
    /// Every pressure is zero, so the slope is undefined.
    #[error("all pressures are 0: the slope w0/p is undefined")]
    AllPressuresZero,
    /// The fitted slope w0/p is not positive, so E would be infinite or negative.
    #[error("fitted slope w0/p = {0:e} m/Pa is not positive (check the signs of p and w0)")]
    NonPositiveSlope(f64),
    /// A geometry or material parameter outside its allowed range.
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        /// The parameter's name.
        field: &'static str,
        /// The value given.
        value: f64,
        /// The allowed range, in words.
        allowed: &'static str,
    },
}

/// Result of [`fit_young`], in SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct YoungFit {
    /// Young modulus E in Pa.
    pub youngs_modulus_pa: f64,
    /// Standard error of E in Pa (propagated from the slope's).
    pub youngs_modulus_stderr_pa: f64,
    /// Slope k = w0/p of the fit through the origin, in m/Pa.
    pub slope_m_per_pa: f64,
    /// Standard error of k in m/Pa (residuals, n−1 degrees of freedom).
    pub slope_stderr_m_per_pa: f64,
    /// Number of points.
    pub points: usize,
    /// R² = 1 − SS_res/SS_tot of the fit through the origin, SS_tot taken about the mean w0.
    pub r_squared: f64,
    /// The check fit w0 = a + k p; `None` when all pressures are equal.
    pub with_intercept: Option<InterceptFit>,
}

/// The check fit w0 = a + k p.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InterceptFit {
    /// Intercept a in m.
    pub intercept_m: f64,
    /// Slope k in m/Pa.
    pub slope_m_per_pa: f64,
}

/// Fits E from `(p_pa, w0_m)` points by the paper's static formula (see the module docs).
///
/// `radius_m` must be in (0, 0.1], `thickness_m` in (0, radius_m], `nu` in [0, 0.5).
pub fn fit_young(
    points: &[(f64 /* p_pa */, f64 /* w0_m */)],
    radius_m: f64,
    thickness_m: f64,
    nu: f64,
) -> Result<YoungFit, YoungError> {
    if !(radius_m > 0.0 && radius_m <= 0.1) {
        return Err(YoungError::OutOfRange {
            field: "radius_m",
            value: radius_m,
            allowed: "(0, 0.1] m",
        });
    }
    if !(thickness_m > 0.0 && thickness_m <= radius_m) {
        return Err(YoungError::OutOfRange {
            field: "thickness_m",
            value: thickness_m,
            allowed: "(0, radius] m",
        });
    }
    if !(0.0..0.5).contains(&nu) {
        return Err(YoungError::OutOfRange {
            field: "poisson_ratio",
            value: nu,
            allowed: "[0, 0.5)",
        });
    }
    let n = points.len();
    if n < 2 {
        return Err(YoungError::TooFewPoints(n));
    }
    if let Some((index, &(p, w0))) = points
        .iter()
        .enumerate()
        .find(|(_, (p, w))| !p.is_finite() || !w.is_finite())
    {
        return Err(YoungError::NonFinite { index, p, w0 });
    }
    let spp: f64 = points.iter().map(|(p, _)| p * p).sum();
    if spp == 0.0 {
        return Err(YoungError::AllPressuresZero);
    }
    let spw: f64 = points.iter().map(|(p, w)| p * w).sum();
    let k = spw / spp;
    if !(k > 0.0 && k.is_finite()) {
        return Err(YoungError::NonPositiveSlope(k));
    }
    let nf = n as f64;
    let ss_res: f64 = points.iter().map(|(p, w)| (w - k * p).powi(2)).sum();
    let sigma_k = (ss_res / (nf - 1.0) / spp).sqrt();
    let w_mean = points.iter().map(|(_, w)| w).sum::<f64>() / nf;
    let ss_tot: f64 = points.iter().map(|(_, w)| (w - w_mean).powi(2)).sum();
    let r_squared = if ss_tot > 0.0 {
        1.0 - ss_res / ss_tot
    } else if ss_res == 0.0 {
        1.0
    } else {
        0.0
    };

    let p_mean = points.iter().map(|(p, _)| p).sum::<f64>() / nf;
    let sxx: f64 = points.iter().map(|(p, _)| (p - p_mean).powi(2)).sum();
    let with_intercept = if sxx > 0.0 {
        let sxy: f64 = points
            .iter()
            .map(|(p, w)| (p - p_mean) * (w - w_mean))
            .sum();
        let slope = sxy / sxx;
        Some(InterceptFit {
            intercept_m: w_mean - slope * p_mean,
            slope_m_per_pa: slope,
        })
    } else {
        None
    };

    let geometry = 3.0 / 16.0 * radius_m.powi(4) / thickness_m.powi(3) * (1.0 - nu * nu);
    let e = geometry / k;
    Ok(YoungFit {
        youngs_modulus_pa: e,
        youngs_modulus_stderr_pa: e * sigma_k / k,
        slope_m_per_pa: k,
        slope_stderr_m_per_pa: sigma_k,
        points: n,
        r_squared,
        with_intercept,
    })
}

/// Why a measurement table could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    /// The file has no header line.
    #[error("the table is empty: expected a header line naming {ACCEPTED}")]
    Empty,
    /// The header lacks a pressure or deflection column, or has two of one.
    #[error("line {line}: bad header {header:?}: {problem}; accepted columns are {ACCEPTED}")]
    BadHeader {
        /// One-based line number of the header.
        line: usize,
        /// The header as read.
        header: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A data row has fewer cells than the header needs.
    #[error("line {line}: expected at least {expected} comma-separated cells, found {found}")]
    ShortRow {
        /// One-based line number.
        line: usize,
        /// Cells needed.
        expected: usize,
        /// Cells found.
        found: usize,
    },
    /// A cell that is not a finite number.
    #[error("line {line}, column {column:?}: {cell:?} is not a finite number")]
    BadNumber {
        /// One-based line number.
        line: usize,
        /// The column's header name.
        column: String,
        /// The cell's text.
        cell: String,
    },
}

const ACCEPTED: &str =
    "one pressure column (p_kpa or p_pa) and one deflection column (w0_um, w0_mm or w0_m)";

/// Pressure column names and their factor to Pa.
const P_COLUMNS: [(&str, f64); 2] = [("p_kpa", 1e3), ("p_pa", 1.0)];
/// Deflection column names and their factor to m.
const W_COLUMNS: [(&str, f64); 3] = [("w0_um", 1e-6), ("w0_mm", 1e-3), ("w0_m", 1.0)];

/// Parses a measurement table (see the module docs) into `(p_pa, w0_m)` points.
pub fn parse_table(text: &str) -> Result<Vec<(f64, f64)>, TableError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (header_line, header) = lines.next().ok_or(TableError::Empty)?;
    let names: Vec<String> = header
        .split(',')
        .map(|c| c.trim().trim_matches('"').to_ascii_lowercase())
        .collect();
    let find = |table: &[(&str, f64)], what: &str| -> Result<(usize, f64), TableError> {
        let found: Vec<(usize, f64)> = names
            .iter()
            .enumerate()
            .filter_map(|(i, n)| {
                table
                    .iter()
                    .find(|(name, _)| name == n)
                    .map(|&(_, f)| (i, f))
            })
            .collect();
        match found.as_slice() {
            [one] => Ok(*one),
            [] => Err(TableError::BadHeader {
                line: header_line,
                header: header.to_string(),
                problem: format!("no {what} column"),
            }),
            _ => Err(TableError::BadHeader {
                line: header_line,
                header: header.to_string(),
                problem: format!("more than one {what} column"),
            }),
        }
    };
    let (p_col, p_factor) = find(&P_COLUMNS, "pressure")?;
    let (w_col, w_factor) = find(&W_COLUMNS, "deflection")?;
    let needed = p_col.max(w_col) + 1;

    let mut points = Vec::new();
    for (line, row) in lines {
        let cells: Vec<&str> = row.split(',').map(str::trim).collect();
        if cells.len() < needed {
            return Err(TableError::ShortRow {
                line,
                expected: needed,
                found: cells.len(),
            });
        }
        let number = |col: usize| -> Result<f64, TableError> {
            let cell = cells[col].trim_matches('"');
            cell.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| TableError::BadNumber {
                    line,
                    column: names[col].clone(),
                    cell: cell.to_string(),
                })
        };
        let p = number(p_col)? * p_factor;
        let w0 = number(w_col)? * w_factor;
        points.push((p, w0));
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    const E: f64 = 760e3;
    const R: f64 = 1.25e-3;
    const H: f64 = 440e-6;
    const NU: f64 = 0.499;

    fn slope(e: f64) -> f64 {
        3.0 / 16.0 * R.powi(4) / H.powi(3) * (1.0 - NU * NU) / e
    }

    fn synthetic(noise: f64) -> Vec<(f64, f64)> {
        let k = slope(E);
        // Deterministic, zero-ish mean "noise" pattern.
        let pattern = [0.7, -1.1, 0.3, 0.9, -0.4, -0.6, 1.2, -0.8, 0.1, -0.3];
        (1..=10)
            .map(|i| {
                let p = 1e3 * f64::from(i);
                (p, k * p * (1.0 + noise * pattern[i as usize - 1]))
            })
            .collect()
    }

    #[test]
    fn noisy_data_recovers_e_within_three_stderr() {
        let fit = fit_young(&synthetic(0.01), R, H, NU).expect("fit");
        assert_eq!(fit.points, 10);
        assert!(fit.youngs_modulus_stderr_pa > 0.0);
        let err = (fit.youngs_modulus_pa - E).abs();
        assert!(
            err < 3.0 * fit.youngs_modulus_stderr_pa,
            "E = {} ± {}",
            fit.youngs_modulus_pa,
            fit.youngs_modulus_stderr_pa
        );
        assert!(fit.r_squared > 0.99 && fit.r_squared < 1.0);
        let c = fit.with_intercept.expect("intercept fit");
        assert!(c.intercept_m.abs() < 0.05 * slope(E) * 10e3);
    }

    #[test]
    fn exact_data_has_zero_stderr() {
        let fit = fit_young(&synthetic(0.0), R, H, NU).expect("fit");
        assert!((fit.youngs_modulus_pa / E - 1.0).abs() < 1e-12);
        assert!(fit.youngs_modulus_stderr_pa < 1e-9 * E);
        assert!((fit.r_squared - 1.0).abs() < 1e-12);
        let c = fit.with_intercept.expect("intercept fit");
        assert!(c.intercept_m.abs() < 1e-15);
        assert!((c.slope_m_per_pa / slope(E) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn single_ratio_matches_the_paper_formula() {
        // Two identical points: E = (3/16)(R⁴/h³)(1−ν²) p/w0 exactly, no intercept fit.
        let w0 = 50e-6;
        let p = 10e3;
        let fit = fit_young(&[(p, w0), (p, w0)], R, H, NU).expect("fit");
        let e = 3.0 / 16.0 * R.powi(4) / H.powi(3) * (1.0 - NU * NU) * p / w0;
        assert!((fit.youngs_modulus_pa / e - 1.0).abs() < 1e-12);
        assert_eq!(fit.with_intercept, None);
    }

    #[test]
    fn refusals() {
        let good = synthetic(0.0);
        assert_eq!(
            fit_young(&good[..1], R, H, NU),
            Err(YoungError::TooFewPoints(1))
        );
        assert_eq!(fit_young(&[], R, H, NU), Err(YoungError::TooFewPoints(0)));
        assert_eq!(
            fit_young(&[(0.0, 1e-6), (0.0, 2e-6)], R, H, NU),
            Err(YoungError::AllPressuresZero)
        );
        assert!(matches!(
            fit_young(&[(1e3, -1e-6), (2e3, -2e-6)], R, H, NU),
            Err(YoungError::NonPositiveSlope(_))
        ));
        assert!(matches!(
            fit_young(&[(1e3, 0.0), (2e3, 0.0)], R, H, NU),
            Err(YoungError::NonPositiveSlope(_))
        ));
        assert!(matches!(
            fit_young(&[(1e3, f64::NAN), (2e3, 1e-6)], R, H, NU),
            Err(YoungError::NonFinite { index: 0, .. })
        ));
        for (r, h, nu, field) in [
            (0.0, H, NU, "radius_m"),
            (0.2, H, NU, "radius_m"),
            (f64::NAN, H, NU, "radius_m"),
            (R, 0.0, NU, "thickness_m"),
            (R, 2.0 * R, NU, "thickness_m"),
            (R, H, 0.5, "poisson_ratio"),
            (R, H, -0.1, "poisson_ratio"),
        ] {
            match fit_young(&good, r, h, nu) {
                Err(YoungError::OutOfRange { field: f, .. }) => assert_eq!(f, field),
                other => panic!("expected {field} out of range, got {other:?}"),
            }
        }
    }

    #[test]
    fn parses_tables_with_units_comments_and_extra_columns() {
        let t = "# measured 2024\n\nid, P_kPa , w0_um\n1,10,50\n# mid comment\n2,20,100\n";
        let pts = parse_table(t).expect("parse");
        assert_eq!(pts.len(), 2);
        assert!((pts[0].0 - 10e3).abs() < 1e-9);
        assert!((pts[1].1 - 100e-6).abs() < 1e-15);

        let pts = parse_table("w0_mm,p_pa\r\n0.05,10000\r\n").expect("parse");
        assert!((pts[0].0 - 1e4).abs() < 1e-9 && (pts[0].1 - 5e-5).abs() < 1e-15);
        let pts = parse_table("\u{feff}p_pa,w0_m\n1e4,5e-5\n").expect("parse");
        assert_eq!(pts.len(), 1);
    }

    #[test]
    fn table_errors_name_the_line_and_column() {
        assert_eq!(parse_table("# only\n\n"), Err(TableError::Empty));
        let e = parse_table("pressure,deflection\n1,2\n").unwrap_err();
        assert!(matches!(e, TableError::BadHeader { line: 1, .. }));
        assert!(e.to_string().contains("p_kpa"));
        assert!(matches!(
            parse_table("p_kpa,p_pa,w0_um\n"),
            Err(TableError::BadHeader { .. })
        ));
        let e = parse_table("p_kpa,w0_um\n1,2\n# c\n3,abc\n").unwrap_err();
        assert_eq!(
            e,
            TableError::BadNumber {
                line: 4,
                column: "w0_um".into(),
                cell: "abc".into()
            }
        );
        assert!(matches!(
            parse_table("p_kpa,w0_um\n1,nan\n"),
            Err(TableError::BadNumber { line: 2, .. })
        ));
        assert!(matches!(
            parse_table("p_kpa,w0_um\n1\n"),
            Err(TableError::ShortRow { line: 2, .. })
        ));
    }
}
